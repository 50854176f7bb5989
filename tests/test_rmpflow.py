"""The untrained RMPflow row: rmpfusion's tree with unit weights (paper Sec. 3.3), a fixed method
on the 2-D envs; the method registry's ``envs=`` / ``default=`` restrictions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from benchmarks.pipeline.runner import SuiteConfig, cell_configs, default_methods
from benchmarks.protocol.evaluate import lyapunov_stats
from benchmarks.protocol.methods import MethodError, build_policy, get_method, register_method
from policies import make_policy
from policies.rmp import (
    CollisionAvoidance,
    GoalAttractor,
    IdentityMap,
    Node,
    RMPTree,
    SphereDistanceMap,
    TranslationMap,
)
from policies.tasks.point2d import ATTRACTOR, aux_spec, obs_adapter
from rmp_envs import point2d as P
from rmp_envs.rollout import rollout
from tests.point2d_reference import plain_tree
from tests.rmp_trees import energy_residual

torch.set_num_threads(1)


def _obs(k: int, n: int = 6, seed: int = 0):
    rng = np.random.default_rng(seed)
    scenes = [P.sample_scene(rng, k) for _ in range(n)]
    starts = [P.sample_initial_state(rng, s) for s in scenes]
    return {
        "q": np.array([s[0] for s in starts]),
        "qd": np.array([s[1] for s in starts]) + rng.normal(0, 0.5, (n, 2)),
        "goal": np.array([s["goal"] for s in scenes]),
        "obstacles": np.array([s["obstacles"] for s in scenes]),
    }


def _hand_built_rmpflow(k: int) -> RMPTree:
    """The 2-D tree written out edge by edge, every edge without a weight (plain RMPflow)."""
    root = Node("root", 2)
    root.add(Node("attractor", 2, GoalAttractor(2, **ATTRACTOR)), TranslationMap(2, "goal"))
    parent = root if k == 1 else root.add(Node("obstacles", 2), IdentityMap(2))
    for i in range(k):
        parent.add(
            Node(f"obstacle{i}", 1, CollisionAvoidance()),
            SphereDistanceMap(
                2, center_key=f"obstacle{i}_center", radius_key=f"obstacle{i}_radius"
            ),
        )
    return RMPTree(root, aux_spec(k))


@pytest.mark.parametrize(("env", "k"), [("2d1level", 1), ("2d2level", 2)])
def test_rmpflow_is_the_tree_with_unit_weights(env, k):
    pol = make_policy("rmpflow", env).double()
    assert pol.n_params == 0 and pol.name == "rmpflow"
    ref = _hand_built_rmpflow(k).double()
    t, _ = pol.as_tensors(_obs(k, seed=k))
    q, qd, aux = obs_adapter(t)
    out, want = pol.tree(q, qd, aux), ref(q, qd, aux)
    torch.testing.assert_close(out.qdd, want.qdd, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out.V, want.V, rtol=1e-12, atol=1e-12)
    # and it differs from the expert and from an untrained rmpfusion (the weights matter)
    for other in ("expert", "rmpfusion"):
        assert not torch.allclose(make_policy(other, env).double().act(t), out.qdd)


def test_bench_plain_tree_is_the_2d2level_rmpflow():
    """The speed reference of tools/perf/bench_rmp.py computes RMPflow's action (float64)."""
    pol = make_policy("rmpflow", "2d2level").double()
    t, _ = pol.as_tensors(_obs(2, n=64, seed=5))
    want = pol.act(t)
    torch.testing.assert_close(plain_tree()(t), want, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize(("env", "k"), [("2d1level", 1), ("2d2level", 2)])
def test_rmpflow_energy_identity_and_monotone_v(env, k):
    pol = make_policy("rmpflow", env).double()
    t, _ = pol.as_tensors(_obs(k, seed=10 + k))
    q, qd, aux = obs_adapter(t)
    assert energy_residual(pol.tree, q, qd, aux) <= 1e-6
    o = _obs(k, n=6, seed=20 + k)
    ep = {"goal": o["goal"], "obstacles": o["obstacles"], "q0": o["q"], "qd0": o["qd"]}
    r = rollout(pol, f"rmp_envs/{env}-v0", ep, max_steps=1000)
    mono, rises = lyapunov_stats(r.V, r.length)
    assert mono.all(), rises


def test_rmpflow_method_is_fixed_and_in_the_default_suite():
    spec = get_method("rmpflow")
    assert not spec.trainable and spec.envs is None and spec.scales_to_variants
    cells = cell_configs(SuiteConfig(), {e: {} for e in SuiteConfig().resolved_envs()})
    got = {(c.short, c.seed) for c in cells if c.method == "rmpflow"}
    assert got == {("2d1level", 0), ("2d2level", 0), ("FrankaObstacle", 0)}  # one seed
    rf = next(c for c in cells if c.method == "rmpflow")
    assert rf.train is None and rf.checkpoint_rule == "fixed, untrained (snapshot 0)"
    a = build_policy("rmpflow", "2d2level").predict(_obs(2))[0]
    np.testing.assert_array_equal(a, make_policy("rmpflow", "2d2level").predict(_obs(2))[0])


def test_franka_rmpflow_is_the_unit_weight_tree_for_any_number_of_cylinders():
    from policies.rmp import ConstantWeight
    from policies.robots import panda
    from policies.tasks.franka import obs_dims
    from tests.franka_reference import unrolled_tree

    for n in (1, 3):
        pol = make_policy("rmpflow", "FrankaObstacle", n_obstacles=n).double()
        assert pol.n_params == 0 and pol.config == {"n_obstacles": n}
        ref = unrolled_tree(n, ConstantWeight(1.0), [None] * 24).double()
        g = torch.Generator().manual_seed(n)
        obs = {
            k: torch.rand(4, *s, generator=g, dtype=torch.float64) for k, s in obs_dims(n).items()
        }
        # near the home pose, inside the joint limits (the barriers saturate beyond d_min)
        obs["q"] = torch.as_tensor(panda.HOME_Q, dtype=torch.float64) + 0.3 * (obs["q"] - 0.5)
        obs["obstacles"][..., :2] += 0.6  # cylinders away from the arm
        obs["obstacles"][..., 2] = 0.05 + 0.05 * obs["obstacles"][..., 2]  # radius 5-10 cm
        q, qd, aux = pol.adapter(obs)
        torch.testing.assert_close(pol.tree(q, qd, aux).qdd, ref(q, qd, aux).qdd)
        assert energy_residual(pol.tree, q, qd, aux) <= 1e-6


def test_method_envs_restriction():
    from benchmarks.protocol.methods.registry import _METHODS

    def f(env_id, seed=0):
        return make_policy("rmpflow", env_id, seed=seed)

    try:
        register_method(
            "test-2d-only", f, trainable=False, envs=("rmp_envs/2d1level-v0", "2d2level")
        )
        spec = get_method("test-2d-only")
        assert spec.envs == ("2d1level", "2d2level")
        cells = cell_configs(SuiteConfig(), {e: {} for e in SuiteConfig().resolved_envs()})
        assert {c.short for c in cells if c.method == "test-2d-only"} == {"2d1level", "2d2level"}
        with pytest.raises(
            MethodError,
            match=r"method 'test-2d-only' is defined on the envs \['2d1level', '2d2level'\] only, "
            r"not on 'FrankaObstacle'; drop it from --method or pick one of those envs",
        ):
            build_policy("test-2d-only", "FrankaObstacle")
        explicit = SuiteConfig(envs=("FrankaObstacle",), methods=("test-2d-only",))
        with pytest.raises(MethodError, match="defined on the envs"):
            cell_configs(explicit, {"rmp_envs/FrankaObstacle-v0": {}})
    finally:
        _METHODS.pop("test-2d-only", None)


def test_register_method_validates_per_env_settings():
    def f(env_id, seed=0):
        return make_policy("mlp", env_id, seed=seed)

    with pytest.raises(
        MethodError, match="method 'x': lr for env '2d1level' must be a finite number > 0, got 0"
    ):
        register_method("x", f, lr={"2d1level": 0})
    with pytest.raises(
        MethodError, match="method 'x': weight_decay must be a finite number >= 0, got -1"
    ):
        register_method("x", f, weight_decay=-1)
    with pytest.raises(MethodError, match="method 'x': envs: unknown env id 'cartpole'"):
        register_method("x", f, envs=("cartpole",))
    from benchmarks.protocol.methods.registry import _METHODS

    try:
        spec = register_method(
            "test-per-env", f, lr={"2d1level": 2e-3}, weight_decay={"2d2level": 1e-4}, default=False
        )
        from benchmarks.algorithms.bc import train_config
        from benchmarks.protocol.tasks import get_protocol

        one, two = (
            train_config(get_protocol(e), spec, 0, "paper") for e in ("2d1level", "2d2level")
        )
        assert spec.name == "test-per-env" and one.lr == 2e-3 and one.weight_decay == 0
        # not in the mapping: the protocol's default learning rate
        assert two.lr == get_protocol("2d2level").train_for("paper").default_lr
        assert two.weight_decay == 1e-4 and "settings" not in one.extra
        assert "test-per-env" not in default_methods()
    finally:
        _METHODS.pop("test-per-env", None)


def test_rmpflow_cell_evaluates_the_unit_weight_tree_not_the_expert(tmp_path):
    """A fixed method other than the expert is built and evaluated itself (snapshot 0)."""
    from benchmarks.cli import main
    from benchmarks.report.leaderboard import read_leaderboard

    args = ["run", "--suite", "quick", "--env", "2d1level", "--method", "expert", "rmpflow"]
    args += ["--out", str(tmp_path), "--no-plots", "--workers", "1"]
    assert main(args) == 0
    rows = {r["method"]: r for r in read_leaderboard(tmp_path / "leaderboard.csv")}
    rf, ex = rows["rmpflow"], rows["expert"]
    assert rf["snapshot"] == 0 and rf["n_params"] == 0 and rf["train_iterations"] == 0
    assert rf["checkpoint_rule"] == "fixed, untrained (snapshot 0)"
    assert ex["batch_loss"] < 1e-9 < rf["batch_loss"]  # its own actions, not the expert's
    assert rf["collision_rate"] == 0.0 and rf["lyapunov_monotone"] == 1.0
    assert not list(tmp_path.glob("cells/2d1level__rmpflow__*/policy.pt"))  # nothing trained


@pytest.mark.mujoco
def test_franka_rmpflow_row_and_its_cylinder_variants(tmp_path):
    from benchmarks.cli import main
    from benchmarks.report.leaderboard import read_leaderboard

    args = ["run", "--suite", "quick", "--env", "FrankaObstacle", "--method", "expert", "rmpflow"]
    assert main([*args, "--out", str(tmp_path), "--no-plots", "--workers", "1"]) == 0
    rows = [r for r in read_leaderboard(tmp_path / "leaderboard.csv") if r["method"] == "rmpflow"]
    kinds = sorted((r["env_kwargs"] or "") for r in rows)
    assert kinds == ["", "n_obstacles=2", "n_obstacles=3"]  # the tree grows with the cylinders
    base = next(r for r in rows if r["env_kwargs"] is None)
    assert base["snapshot"] == 0 and base["batch_loss"] > 1e-9
    assert all(r["collision_rate"] == 0.0 for r in rows)
