"""The compiled action path (RMPPolicy.compile, torch.compile) equals eager."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from policies import make_policy

torch.set_num_threads(1)

pytestmark = pytest.mark.skipif(
    shutil.which("g++") is None and shutil.which("c++") is None,
    reason="torch.compile's CPU backend needs a C++ compiler",
)


def _obs(B: int, K: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    centers = torch.rand(B, K, 2, generator=g, dtype=torch.float64) * 4 - 2
    return {
        "q": torch.rand(B, 2, generator=g, dtype=torch.float64) * 8 - 4,
        "qd": torch.randn(B, 2, generator=g, dtype=torch.float64),
        "goal": torch.rand(B, 2, generator=g, dtype=torch.float64) * 6 - 3,
        "obstacles": torch.cat((centers, torch.full((B, K, 1), 0.3, dtype=torch.float64)), -1),
    }


@pytest.mark.parametrize("name", ["expert", pytest.param("rmpfusion", marks=pytest.mark.slow)])
def test_compiled_equals_eager(name):
    policy = make_policy(name, "2d2level", seed=1).double()
    obs = _obs(8, 2)
    with torch.no_grad():
        eager = policy.act(obs)
        assert not policy.compiled
        policy.compile()
        assert policy.compiled
        compiled = policy.act(obs)
        single, _ = policy.predict({k: v[0].numpy() for k, v in obs.items()})
    torch.testing.assert_close(compiled, eager, rtol=1e-12, atol=1e-12)
    policy.float().compile()
    with torch.no_grad():
        obs32 = {k: v.float() for k, v in obs.items()}
        torch.testing.assert_close(policy.act(obs32), eager.float(), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(single, eager[0].numpy().astype(np.float32), rtol=1e-6, atol=1e-6)
    policy.eager()
    assert not policy.compiled


def _clear_obs(B: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """States clear of both obstacles (well-conditioned metrics), float64."""
    g = torch.Generator().manual_seed(seed)
    ang = torch.rand(B, generator=g, dtype=torch.float64) * 6.283
    rad = 1.0 + torch.rand(B, generator=g, dtype=torch.float64) * 2.0
    obstacles = torch.tensor([[0.0, 0.0, 0.6], [4.0, 4.0, 0.5]], dtype=torch.float64)
    return {
        "q": torch.stack([rad * torch.cos(ang), rad * torch.sin(ang)], -1),
        "qd": torch.randn(B, 2, generator=g, dtype=torch.float64),
        "goal": torch.rand(B, 2, generator=g, dtype=torch.float64) * 6 - 3,
        "obstacles": obstacles.expand(B, 2, 3).clone(),
    }


@pytest.mark.parametrize("name", ["expert", "rmpfusion"])
def test_compiled_wide_batch_equals_eager(name):
    """At a wide batch a 2-D policy's compiled graph gives the same actions as eager, and the
    same values of V."""
    policy = make_policy(name, "2d2level", seed=1).double()
    obs = _clear_obs(600)
    with torch.no_grad():
        eager, (_, V) = policy.act(obs), policy.act_and_lyapunov(obs)
        policy.compile()
        compiled, (qdd, V_c) = policy.act(obs), policy.act_and_lyapunov(obs)
    torch.testing.assert_close(compiled, eager, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(qdd, eager, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(V_c, V, rtol=1e-12, atol=1e-12)


def test_compiled_first_call_in_inference_mode_leaves_plain_constants():
    """The constant caches are filled outside ``inference_mode``, never while compiling: a
    compiled policy called first under ``inference_mode`` (a rollout) must not leave inference
    tensors in them, or eager training in the same process fails ("Inference tensors cannot be
    saved for backward", seen with the Franka learner after a compiled expert rollout)."""
    from policies.rmp import algebra

    algebra._CONSTANTS.clear()
    expert = make_policy("expert", "2d2level").compile()
    obs = {k: v.float() for k, v in _obs(4, 2).items()}
    with torch.inference_mode():
        expert.act(obs)
    cached = list(algebra._CONSTANTS.values())
    assert not any(t.is_inference() for t in cached)
    learner = make_policy("rmpfusion", "2d2level", seed=0)
    loss = learner.act(obs).square().mean()
    loss.backward()
    grads = [p.grad for p in learner.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads)


def test_compiled_policies_of_one_structure_share_graphs_and_keep_their_parameters():
    """Two learners of one structure in one process: each compiled ``act`` equals its own eager
    action (parameters are inputs of the graph), even with a recompile budget of one."""
    obs = {k: v.float() for k, v in _obs(3, 2, seed=4).items()}
    with torch._dynamo.config.patch(recompile_limit=1), torch.no_grad():
        actions = []
        for seed in (0, 1):
            policy = make_policy("rmpfusion", "2d2level", seed=seed).compile()
            got = policy.act(obs)
            torch.testing.assert_close(got, policy.act_eager(obs), rtol=1e-5, atol=1e-5)
            actions.append(got)
    assert not torch.allclose(actions[0], actions[1])


def _attractor(policy):
    (edge,) = [e for e in policy.tree.root.edges if e.child.name == "attractor"]
    return edge.child.leaf


def test_compiled_graphs_recompile_for_new_shapes_and_read_the_current_parameters():
    """A new batch size gets its own graph; new parameter values (``load_state_dict``) take
    effect at the next call."""
    policy = make_policy("rmpfusion", "2d2level", seed=1).double()
    other = make_policy("rmpfusion", "2d2level", seed=2).double()
    obs3, obs5 = _obs(3, 2, seed=1), _obs(5, 2, seed=2)
    with torch.no_grad():
        policy.compile()
        for obs in (obs3, obs5, obs3):
            torch.testing.assert_close(
                policy.act(obs), policy.act_eager(obs), rtol=1e-12, atol=1e-12
            )
        policy.load_state_dict(other.state_dict())
        got = policy.act(obs3)
        torch.testing.assert_close(got, other.act_eager(obs3), rtol=1e-12, atol=1e-12)
        assert not torch.allclose(
            got, make_policy("rmpfusion", "2d2level", seed=1).double().act(obs3)
        )


def test_a_changed_gain_recompiles_instead_of_returning_a_stale_action():
    """Dynamo's normal guards: a leaf gain changed after the first compiled call gives the
    action of the changed tree at the next call, for this policy and for another policy of the
    same structure compiled afterwards with the original gain."""
    obs = _obs(4, 2, seed=3)
    policy = make_policy("expert", "2d2level").double().compile()
    other = make_policy("expert", "2d2level").double()
    with torch.no_grad():
        before = policy.act(obs)
        _attractor(policy).gain *= 3.0
        after = policy.act(obs)
        torch.testing.assert_close(after, policy.act_eager(obs), rtol=1e-12, atol=1e-12)
        assert not torch.allclose(after, before)
        other.compile()
        torch.testing.assert_close(other.act(obs), before, rtol=1e-12, atol=1e-12)


def test_compile_without_a_cpp_compiler_stays_eager_with_one_warning(monkeypatch):
    from policies import rmp_policy

    rmp_policy._warn_once.cache_clear()
    monkeypatch.setenv("PATH", "")
    monkeypatch.delenv("CXX", raising=False)
    policy = make_policy("expert", "2d2level")
    msg = (
        "RMPPolicy.compile: no C++ compiler found (g++, c++, clang++ or $CXX); torch.compile's "
        "CPU backend needs one, so this policy stays eager"
    )
    with pytest.warns(RuntimeWarning) as record:
        assert policy.compile() is policy
        make_policy("expert", "2d1level").compile()
    assert [str(w.message) for w in record] == [msg]
    assert not policy.compiled
    obs = {k: v.float() for k, v in _obs(2, 2).items()}
    with torch.no_grad():
        torch.testing.assert_close(policy.act(obs), policy.act_eager(obs))
