"""The Franka trees (policies.tasks.franka) against the unrolled reference (tests/franka_reference.py).

Float64 throughout: the shipped tree (control-point group with one FK call, nested cylinder
group, joint-limit and floor groups, stacked weights; fused and generic evaluation) equals the
unrolled tree in every root quantity, every recorded node and the gradient of a behaviour-cloning
loss with respect to every learnable parameter; the hand-written reference tree equals the
unweighted tree.
"""

from __future__ import annotations

import pytest
import torch

from policies.rmp import ShapeError
from policies.robots import panda
from policies.tasks.franka import (
    N_CONTROL_POINTS,
    ControlPointCoreWeights,
    ControlPointMLPWeights,
    ControlPointProximityWeights,
    build_tree,
    franka_policy,
    obs_adapter,
    stack_cp_weights,
)
from tests.franka_reference import (
    REFERENCE_LEAVES,
    RefConstants,
    reference_tree,
    unrolled_policy,
    unrolled_tree,
)
from tests.rmp_trees import energy_residual
from tests.test_franka_expert import _random_states

torch.set_num_threads(1)

ENV_ID = "rmp_envs/FrankaObstacle-v0"
FIELDS = ("qdd", "f", "M", "G", "B", "L", "V", "Phi")
NODE_FIELDS = ("x", "xd", "f", "M", "G", "B", "L", "V", "Phi")
RTOL = 1e-10


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach(), b.detach()
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-300))


def _pair(name: str, k: int, seed: int = 0):
    g = franka_policy(name, ENV_ID, seed=seed, n_obstacles=k).double()
    u = unrolled_policy(name, seed=seed, n_obstacles=k).double()
    return g, u


def _stacked(state: dict) -> dict:
    """An unrolled tree's tensors by the shipped tree's names: control point i's shared core
    (named by its first edge, ``weights.cp{i}->cp{i}_obstacle0.core.*``) stacked over i."""
    out = {k: v for k, v in state.items() if "_obstacle" not in k}
    for layer in range(3):
        for kind in ("weight", "bias"):
            out[f"cp_weights.{kind}{layer}"] = torch.stack(
                [
                    state[f"weights.cp{i}->cp{i}_obstacle0.core.layers.{layer}.{kind}"]
                    for i in range(N_CONTROL_POINTS)
                ]
            )
    return out


def _inputs(k: int, seed: int = 3, batch: int = 6):
    obs = _random_states(seed, batch=batch, n_obstacles=k)
    if k > 1:  # move the extra cylinders near the arm so that they matter
        obs["obstacles"][:, 1:, 0] = 0.3 + 0.2 * torch.arange(k - 1, dtype=torch.float64)
        obs["obstacles"][:, 1:, 1] = -0.45
    return obs_adapter(obs)


@pytest.mark.parametrize("name", ["expert", "rmpfusion"])
@pytest.mark.parametrize("k", [1, 2, 3])
def test_grouped_equals_unrolled(name, k):
    g, u = _pair(name, k)
    assert g.n_params == u.n_params
    q, qd, aux = _inputs(k)
    ref = u.tree(q, qd, aux)
    for fused in (True, False):
        g.tree.fused = fused
        out = g.tree(q, qd, aux)
        for f in FIELDS:
            assert _rel(getattr(out, f), getattr(ref, f)) <= RTOL, (fused, f)


@pytest.mark.parametrize("name", ["expert", "rmpfusion"])
def test_grouped_nodes_equal_unrolled_nodes(name):
    k = 2
    g, u = _pair(name, k)
    q, qd, aux = _inputs(k)
    out = g.tree(q, qd, aux, nodes=True)
    ref = u.tree(q, qd, aux, nodes=True)
    assert out.nodes["cp"].x.shape == (q.shape[0], N_CONTROL_POINTS, 3)
    assert out.nodes["cp_obstacle"].x.shape == (q.shape[0], N_CONTROL_POINTS, k, 1)
    pairs = [(out.node(n), ref.nodes[n]) for n in ("root", "ee", "attractor", "damper", "identity")]
    for j in range(panda.N_JOINTS):
        pairs.append((out.node("joint_limit", 2 * j), ref.nodes[f"joint{j}_upper"]))
        pairs.append((out.node("joint_limit", 2 * j + 1), ref.nodes[f"joint{j}_lower"]))
    for i in range(N_CONTROL_POINTS):
        pairs.append((out.node("cp", i), ref.nodes[f"cp{i}"]))
        for kk in range(k):
            pairs.append((out.node(f"cp_obstacle[{i},{kk}]"), ref.nodes[f"cp{i}_obstacle{kk}"]))
    # every unrolled name is recorded too (the copies' views)
    assert set(ref.nodes) <= set(out.nodes)
    pairs += [(out.nodes[n], ref.nodes[n]) for n in ref.nodes]
    for a, b in pairs:
        for f in NODE_FIELDS:
            assert _rel(getattr(a, f), getattr(b, f)) <= RTOL, f
    for f in FIELDS:  # recording (generic evaluation) does not change the result
        assert _rel(getattr(out, f), getattr(g.tree(q, qd, aux), f)) <= RTOL


@pytest.mark.parametrize("k", [1, 3])
def test_bc_gradients_equal_unrolled(k):
    g, u = _pair("rmpfusion", k, seed=1)
    q, qd, aux = _inputs(k, seed=5)
    target = torch.randn(q.shape, generator=torch.Generator().manual_seed(0), dtype=q.dtype)
    grads = {}
    for tag, pol in (("g", g), ("u", u)):
        pol.zero_grad()
        ((pol.tree(q, qd, aux).qdd - target) ** 2).mean().backward()
        grads[tag] = {n: p.grad for n, p in pol.tree.named_parameters()}
    # the unrolled tree's shared core of control point i is one parameter (counted once)
    conv = _stacked(grads["u"])
    assert sorted(conv) == sorted(grads["g"])
    for n, gg in grads["g"].items():
        assert gg is not None and float(gg.abs().max()) > 0, n
        assert _rel(gg, conv[n]) <= 1e-9, n


def test_seeded_parameters_equal_and_load_into_more_cylinders():
    g, u = _pair("rmpfusion", 1, seed=7)
    sg = g.tree.state_dict()
    assert {k for k in sg if k.startswith("cp_weights.")} == {
        f"cp_weights.{kind}{layer}" for kind in ("weight", "bias") for layer in range(3)
    }
    assert sg["cp_weights.weight0"].shape == (N_CONTROL_POINTS, 8, 12)
    conv = _stacked(u.tree.state_dict())
    assert sorted(conv) == sorted(sg)
    for key in sg:
        torch.testing.assert_close(conv[key], sg[key], rtol=0, atol=0)
    # the one-cylinder state dict loads into a tree for three (same parameters)
    other = franka_policy("rmpfusion", ENV_ID, seed=8, n_obstacles=3).double()
    other.load_state_dict(g.state_dict())
    q, qd, aux = _inputs(3)
    ref = unrolled_policy("rmpfusion", seed=7, n_obstacles=3).double()
    assert _rel(other.tree(q, qd, aux).qdd, ref.tree(q, qd, aux).qdd) <= RTOL


def test_stacked_weight_kinds():
    expert = franka_policy("expert", ENV_ID)
    learner = franka_policy("rmpfusion", ENV_ID)
    assert isinstance(expert.tree.cp_weights, ControlPointProximityWeights)
    assert isinstance(learner.tree.cp_weights, ControlPointMLPWeights)
    assert stack_cp_weights([None] * N_CONTROL_POINTS) is None
    with pytest.raises(ShapeError, match="or None for all of them"):
        stack_cp_weights([None] * 23 + [1.0])


def test_generic_core_weights_equal_unrolled():
    """Any per-point core (here plain constants and the expert's own weights mixed) goes through
    the generic :class:`ControlPointCoreWeights` and still equals the unrolled tree."""
    from policies.rmp import ConstantWeight
    from policies.tasks.franka.expert import expert_cp_weight

    cores = [ConstantWeight(0.5 + 0.1 * i) if i % 2 else expert_cp_weight(i) for i in range(24)]
    k = 2
    g = build_tree(k, None, cores).double()
    u = unrolled_tree(k, None, cores).double()
    assert isinstance(g.cp_weights, ControlPointCoreWeights)
    q, qd, aux = _inputs(k)
    a, b = g(q, qd, aux), u(q, qd, aux)
    for f in FIELDS:
        assert _rel(getattr(a, f), getattr(b, f)) <= RTOL, f


@pytest.mark.parametrize("name", ["expert", "rmpfusion"])
def test_energy_identity_grouped_multi_obstacle(name):
    pol = franka_policy(name, ENV_ID, seed=2, n_obstacles=2).double()
    q, qd, aux = _inputs(2, seed=11)
    assert energy_residual(pol.tree, q, qd, aux) <= 1e-6


def test_bench_reference_tree_equals_unweighted_tree():
    tree = build_tree(1, None, [None] * 24, REFERENCE_LEAVES).double()
    obs = _random_states(4, batch=7)
    q, qd, aux = obs_adapter(obs)
    ref = reference_tree(
        obs["q"], obs["qd"], obs["goal"], obs["obstacles"], RefConstants(torch.float64)
    )
    assert _rel(ref, tree(q, qd, aux).qdd) <= 1e-10


@pytest.mark.slow
@pytest.mark.parametrize("name", ["expert", "rmpfusion"])
def test_compiled_path_equals_eager(name):
    """``policy.compile()`` (one graph, no break) gives the eager actions (float32)."""
    pol = franka_policy(name, ENV_ID, seed=0, n_obstacles=2)
    obs = {k: v.float() for k, v in _random_states(6, batch=3, n_obstacles=2).items()}
    with torch.no_grad():
        eager = pol.act(obs)
        pol.compile()
        compiled = pol.act(obs)
        pol.eager()
    # float32: the compiled graph sums in another order (measured: largest difference 6.8e-5)
    assert _rel(compiled, eager) <= 2e-4
    assert compiled.shape == eager.shape and compiled.dtype == torch.float32
