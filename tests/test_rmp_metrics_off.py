"""``RMPTree.forward(metrics=False)``, the path of every action: the root's G and B are not
formed, and everything else is the full evaluation's, bit for bit (values and gradients)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policies import make_policy
from tests.rmp_trees import random_group_state, random_group_trees, random_state, random_tree

torch.set_num_threads(1)

KEPT = ("qdd", "f", "M", "L", "V", "Phi")


def _env_obs(env_id: str, n: int) -> dict[str, torch.Tensor]:
    """``n`` env resets with random velocities, float64 tensors."""
    import gymnasium as gym

    import rmp_envs  # noqa: F401

    env = gym.make(env_id)
    resets = [env.reset(seed=i)[0] for i in range(n)]
    env.close()
    obs = {k: torch.as_tensor(np.stack([r[k] for r in resets])) for k in resets[0]}
    obs["qd"] = torch.randn(
        obs["q"].shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64
    )
    return obs


def _assert_same_but_metrics(tree, q, qd, aux):
    full, part = tree(q, qd, aux), tree(q, qd, aux, metrics=False)
    assert part.G is None and part.B is None
    assert full.G is not None and full.B is not None
    for name in KEPT:
        assert torch.equal(getattr(part, name), getattr(full, name)), name


@pytest.mark.parametrize("seed", range(4))
def test_random_trees(seed):
    # root children with nonlinear maps and MLP weights: their h term reads J^T G J
    tree = random_tree(2, seed).double()
    _assert_same_but_metrics(tree, *random_state(seed, batch=7))


@pytest.mark.parametrize("seed", range(3))
def test_random_group_trees(seed):
    grouped, _, spec = random_group_trees(seed)
    grouped = grouped.double()
    _assert_same_but_metrics(grouped, *random_group_state(seed, spec, batch=6))


def test_nodes_form_the_metrics():
    tree = random_tree(1, 0).double()
    out = tree(*random_state(0), nodes=True, metrics=False)
    assert out.G is not None and out.B is not None and out.nodes["root"].G is out.G


@pytest.mark.parametrize(
    "env_id, name",
    [
        ("rmp_envs/2d1level-v0", "expert"),  # a weighted 1-D group on the root
        ("rmp_envs/2d1level-v0", "rmpfusion"),
        ("rmp_envs/2d2level-v0", "expert"),
        ("rmp_envs/2d2level-v0", "rmpfusion"),
        ("rmp_envs/FrankaObstacle-v0", "expert"),  # the fused control-point group
        ("rmp_envs/FrankaObstacle-v0", "rmpfusion"),
    ],
)
def test_policies_act_is_the_evaluated_action(env_id, name):
    pol = make_policy(name, env_id, seed=0).to(torch.float64)
    obs = _env_obs(env_id, 16)
    q, qd, aux = pol.adapter(obs)
    _assert_same_but_metrics(pol.tree, q, qd, aux)
    a, V = pol.act_and_lyapunov(obs)
    full = pol.evaluate(obs)
    assert torch.equal(a, full.qdd) and torch.equal(V, full.V)
    params = [p for p in pol.parameters() if p.requires_grad]
    if params:  # the BC gradient through act is the one through the full evaluation
        g_act = torch.autograd.grad(pol.act(obs).square().sum(), params)
        g_full = torch.autograd.grad(pol.evaluate(obs).qdd.square().sum(), params)
        assert all(torch.equal(x, y) for x, y in zip(g_act, g_full, strict=True))
