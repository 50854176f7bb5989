"""A policy reads its tree as it is now: a gain changed after the first call changes the next
``act``, ``predict``, ``evaluate`` and compiled ``act`` (no cache, recording or compiled graph
returns the action of an earlier tree)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from policies import make_policy

torch.set_num_threads(1)


def _obs(B: int = 4, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    centers = torch.rand(B, 2, 2, generator=g) * 4 - 2
    return {
        "q": torch.rand(B, 2, generator=g) * 8 - 4,
        "qd": torch.randn(B, 2, generator=g),
        "goal": torch.rand(B, 2, generator=g) * 6 - 3,
        "obstacles": torch.cat((centers, torch.full((B, 2, 1), 0.3)), -1),
    }


def _attractor(policy):
    (edge,) = [e for e in policy.tree.root.edges if e.child.name == "attractor"]
    return edge.child.leaf


def _fresh_with_gain(factor: float):
    policy = make_policy("expert", "2d2level")
    _attractor(policy).gain *= factor
    return policy


def _paths(policy, obs):
    single = {k: v[0].numpy() for k, v in obs.items()}
    with torch.no_grad():
        return {
            "act": policy.act(obs),
            "predict": torch.as_tensor(policy.predict(single)[0]),
            "evaluate": policy.evaluate(obs).qdd,
        }


def test_a_changed_gain_changes_act_predict_and_evaluate():
    obs = _obs()
    policy = make_policy("expert", "2d2level")
    first = _paths(policy, obs)
    _paths(policy, obs)  # the same inputs twice: anything keyed on them would now be warm
    _attractor(policy).gain *= 5.0
    after = _paths(policy, obs)
    want = _paths(_fresh_with_gain(5.0), obs)
    for key in first:
        assert not torch.allclose(after[key], first[key]), key
        torch.testing.assert_close(after[key], want[key], rtol=1e-6, atol=1e-6)


def test_a_changed_buffer_in_a_task_map_takes_effect_in_every_dtype():
    """Constants converted to another dtype are cached by identity and version: an in-place
    change of the source tensor is seen at the next call."""
    from policies.rmp.algebra import constant_like

    class Owner:
        pass

    owner, src = Owner(), torch.tensor([1.0, 2.0], dtype=torch.float64)
    x = torch.zeros(1, dtype=torch.float32)
    assert torch.equal(constant_like(owner, "c", src, x), torch.tensor([1.0, 2.0]))
    src.mul_(3.0)
    assert torch.equal(constant_like(owner, "c", src, x), torch.tensor([3.0, 6.0]))
    assert constant_like(owner, "c", src, src) is not None
    assert torch.equal(constant_like(owner, "c", src, src), src)


@pytest.mark.skipif(
    shutil.which("g++") is None and shutil.which("c++") is None,
    reason="torch.compile's CPU backend needs a C++ compiler",
)
def test_a_changed_gain_changes_the_compiled_act():
    obs = _obs(seed=1)
    policy = make_policy("expert", "2d2level").compile()
    with torch.no_grad():
        first = policy.act(obs)
        policy.act(obs)
        _attractor(policy).gain *= 5.0
        after = policy.act(obs)
        want = _fresh_with_gain(5.0).act(obs)
    assert not torch.allclose(after, first)
    torch.testing.assert_close(after, want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(
        policy.predict({k: v[0].numpy() for k, v in obs.items()})[0],
        want[0].numpy(),
        rtol=1e-5,
        atol=1e-5,
    )
