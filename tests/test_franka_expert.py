"""The Franka RMP-tree* (policies.franka): energy identity, shared obstacle weights, named nodes,
the expert on lockstep rollouts, the untrained learner's stability, the registry round trips."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policies import panda
from policies.franka import (
    CylinderDistanceMap,
    PandaPointMap,
    SharedPandaFK,
    franka_policy,
    obs_adapter,
)
from policies.rmp import AutodiffMap
from tests.rmp_trees import energy_residual

torch.set_num_threads(1)

ENV_ID = "rmp_envs/FrankaObstacle-v0"
OBSTACLE = (0.5, 0.0, 0.06, 0.45)


def _random_states(seed: int, batch: int = 8, n_obstacles: int = 1, dtype=torch.float64):
    """Configurations near the home pose, 0.2 rad inside the joint limits, every control-point
    sphere at least 5 cm from the obstacle (the train layout's cylinder) and off region edges."""
    g = torch.Generator().manual_seed(seed)
    home = torch.tensor(panda.HOME_Q, dtype=dtype)
    lo = torch.tensor(panda.JOINT_LOWER, dtype=dtype) + 0.2
    hi = torch.tensor(panda.JOINT_UPPER, dtype=dtype) - 0.2
    radii = torch.tensor(panda.CONTROL_POINT_RADII, dtype=dtype)
    qs = []
    while len(qs) < batch:
        q = torch.minimum(
            torch.maximum(home + 0.6 * (torch.rand(7, generator=g, dtype=dtype) - 0.5) * 2, lo), hi
        )
        pts = panda.panda_fk(q).points[1:]
        a = (pts[:, :2] - torch.tensor(OBSTACLE[:2], dtype=dtype)).norm(dim=-1) - OBSTACLE[2]
        b = pts[:, 2] - OBSTACLE[3]
        D = torch.where(
            b <= 0, a, torch.where(a <= 0, b, torch.hypot(a.clamp_min(0), b.clamp_min(0)))
        )
        if (D - radii).min() > 0.05 and a.abs().min() > 1e-3 and b.abs().min() > 1e-3:
            qs.append(q)
    q = torch.stack(qs)
    qd = 0.5 * torch.randn(batch, 7, generator=g, dtype=dtype)
    goal = torch.tensor([0.6, 0.1, 0.3], dtype=dtype) + 0.1 * torch.randn(
        batch, 3, generator=g, dtype=dtype
    )
    obstacles = torch.tensor(OBSTACLE, dtype=dtype).expand(batch, 1, 4)
    if n_obstacles > 1:
        far = torch.tensor([-1.4, 1.4, 0.05, 0.3], dtype=dtype).expand(batch, n_obstacles - 1, 4)
        obstacles = torch.cat((obstacles, far), 1)
    return {"q": q, "qd": qd, "goal": goal, "obstacles": obstacles.clone()}


# --------------------------------------------------------------------------------------------------
# Maps
# --------------------------------------------------------------------------------------------------


def test_point_maps_share_one_fk_and_match_panda_points():
    fk = SharedPandaFK()
    maps = [PandaPointMap(i, fk) for i in range(len(panda.POINT_NAMES))]
    obs = _random_states(0, batch=4)
    x, J, Jd = panda.panda_points(obs["q"], obs["qd"])
    calls = []
    orig = panda.panda_points

    def counting(q, qd=None):
        calls.append(1)
        return orig(q, qd)

    panda.panda_points = counting
    try:
        with fk.scope():
            outs = [m(obs["q"], obs["qd"], {}) for m in maps]
        assert len(calls) == 1  # once per evaluation
        maps[3](obs["q"], obs["qd"], {})  # outside a scope: computed afresh
        assert len(calls) == 2
    finally:
        panda.panda_points = orig
    for i, (y, Ji, Jdi) in enumerate(outs):
        torch.testing.assert_close(y, x[:, i], rtol=0, atol=0)
        torch.testing.assert_close(Ji, J[:, i], rtol=0, atol=0)
        torch.testing.assert_close(Jdi, Jd[:, i], rtol=0, atol=0)


def test_cylinder_distance_map_matches_autodiff():
    m = CylinderDistanceMap("c", "r", "h", margin=0.05)

    def fn(x, aux):
        a = (x[:2] - aux["c"]).norm() - aux["r"]
        b = x[2] - aux["h"]
        rim = torch.sqrt(a.clamp_min(0) ** 2 + b.clamp_min(0) ** 2 + 1e-300)
        D = torch.where(b <= 0, a, torch.where(a <= 0, b, rim))
        return ((D - 0.05) / (aux["r"] + 0.05)).reshape(1)

    ad = AutodiffMap(fn, 3, 1, ("c", "r", "h"))
    g = torch.Generator().manual_seed(0)
    B = 500
    x = torch.rand(B, 3, generator=g, dtype=torch.float64) * torch.tensor(
        [1.2, 1.2, 0.9], dtype=torch.float64
    )
    x = x - torch.tensor([0.1, 0.6, 0.0], dtype=torch.float64)
    xd = torch.randn(B, 3, generator=g, dtype=torch.float64)
    aux = {
        "c": torch.tensor([[0.5, 0.0]], dtype=torch.float64).expand(B, 2),
        "r": torch.full((B,), 0.06, dtype=torch.float64),
        "h": torch.full((B,), 0.45, dtype=torch.float64),
    }
    outside = ((x[:, :2] - aux["c"]).norm(dim=-1) > 0.06) | (x[:, 2] > 0.45)
    for a, b in zip(m(x, xd, aux), ad(x, xd, aux), strict=True):
        torch.testing.assert_close(a[outside], b[outside], rtol=1e-9, atol=1e-11)


# --------------------------------------------------------------------------------------------------
# The tree
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name,seed", [("rmpfusion", 0), ("rmpfusion", 1), ("expert", 0)])
def test_energy_identity(name, seed):
    policy = franka_policy(name, ENV_ID, seed=seed).double()
    obs = _random_states(10 + seed, batch=6)
    q, qd, aux = obs_adapter(obs)
    assert energy_residual(policy.tree, q, qd, aux) <= 1e-6


def test_obstacle_weight_shared_across_obstacles():
    p1, p2, p3 = (franka_policy("rmpfusion", ENV_ID, seed=0, n_obstacles=n) for n in (1, 2, 3))
    assert p1.n_params == p2.n_params == p3.n_params > 0
    # one core per control point: the k edges of cp0 hold the same module (unrolled tree), and
    # the grouped tree registers its stacked weights once, whatever the number of cylinders
    w = franka_policy("rmpfusion", ENV_ID, seed=0, n_obstacles=3, grouped=False).tree.weights
    assert w["cp0->cp0_obstacle0"].core is w["cp0->cp0_obstacle2"].core
    assert p1.state_dict().keys() == p3.state_dict().keys()
    p1, p2 = p1.double(), p2.double()
    obs2 = _random_states(3, batch=5, n_obstacles=2)
    obs1 = {**obs2, "obstacles": obs2["obstacles"][:, :1]}
    with torch.no_grad():
        a1, a2 = p1(obs1), p2(obs2)
    # the far cylinder (2 m away) changes the acceleration by < 1 % (measured 0.4 %)
    assert float((a1 - a2).abs().max()) <= 1e-2 * float(a1.abs().max())
    assert not torch.equal(a1, a2)  # the far obstacle is in the tree


@pytest.mark.mujoco
def test_named_nodes_and_ee_match_mujoco():
    pytest.importorskip("mujoco")
    from rmp_envs.franka.env import FrankaObstacleEnv

    env = FrankaObstacleEnv()
    policy = franka_policy("expert", ENV_ID).double()
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        out = policy.evaluate(obs, nodes=True)
        names = {"root", "ee", "attractor", "damper", "identity", "joint0_upper", "joint6_lower"}
        names |= {f"cp{i}" for i in range(24)} | {f"cp{i}_obstacle0" for i in range(24)}
        assert names | {"joint_limit", "cp", "cp_obstacle"} <= set(out.nodes)
        assert out.nodes["cp_obstacle"].x.shape == (1, 24, 1, 1)
        assert out.qdd.dtype == torch.float64 and out.qdd.shape == (1, 7)
        np.testing.assert_allclose(out.nodes["ee"].x[0].numpy(), obs["ee"], atol=1e-6, rtol=0)
        np.testing.assert_allclose(
            out.nodes["attractor"].x[0].numpy(), obs["ee"] - obs["goal"], atol=1e-6, rtol=0
        )
    env.close()


def test_batched_and_single_observations_agree():
    policy = franka_policy("expert", ENV_ID).double()
    obs = _random_states(5, batch=3)
    batched = policy(obs)
    for i in range(3):
        single = {k: v[i].numpy() for k, v in obs.items()}
        torch.testing.assert_close(policy(single), batched[i])
    a, _ = policy.predict({k: v.numpy() for k, v in obs.items()})
    assert a.shape == (3, 7) and a.dtype == np.float32


# --------------------------------------------------------------------------------------------------
# Rollouts
# --------------------------------------------------------------------------------------------------

# max (V[t+1] - V[t]) / V[0]: the one-step integration error at 50 Hz. The cylinder distance is C1
# but not C2 at the top rim (its curvature term jumps there), which gives one-step kinks of up to
# 1.4e-2 (expert, full protocol) and 2.4e-2 (untrained learner, seed 1) where a sphere passes the rim.
V_TOLERANCE = 3e-2


@pytest.mark.mujoco
def test_expert_lockstep_rollouts():
    pytest.importorskip("mujoco")
    from rmp_envs.franka.rollout import rollout, tasks_for_protocol

    tasks = tasks_for_protocol(100, 12, "train") + tasks_for_protocol(101, 8, "test")
    policy = franka_policy("expert", ENV_ID)
    # clip mode, to measure how often the raw acceleration leaves the bounds (the dataset
    # generator rejects those tasks; see policies.franka.EXPERT_LEAVES)
    r = rollout(policy, tasks, action_bounds="clip")
    n = len(tasks)
    limits = np.array(panda.ACCELERATION_LIMITS)
    assert (r["clipped"] > 0).mean() <= 0.1
    assert np.abs(r["raw_action"]).max(axis=(0, 1)).max() <= 2.0 * limits.max()
    assert np.all((np.abs(r["raw_action"]) <= limits).all(-1).sum(1) >= r["length"] - 3)
    assert r["q"].shape[0] == n and r["action"].shape[1] + 1 == r["q"].shape[1]
    assert r["success"].mean() >= 0.9
    assert not r["collision"].any()
    assert not r["torque_clipped_any"].any()
    assert np.all(np.abs(r["action"]) <= limits)
    V = r["V"]
    assert np.all((V[:, 1:] - V[:, :-1]) / V[:, :1] <= V_TOLERANCE)
    ok = r["success"]
    assert np.all(np.isfinite(r["time_to_goal"][ok])) and np.all(np.isinf(r["time_to_goal"][~ok]))
    # finished envs keep their last state
    i = int(np.argmin(r["length"]))
    assert np.all(r["q"][i, r["length"][i] :] == r["q"][i, r["length"][i]])


@pytest.mark.mujoco
def test_untrained_learner_is_stable():
    pytest.importorskip("mujoco")
    from rmp_envs.franka.rollout import rollout, tasks_for_protocol

    tasks = tasks_for_protocol(7, 4, "test")
    for seed in (0, 1):
        r = rollout(franka_policy("rmpfusion", ENV_ID, seed=seed), tasks, max_steps=150)
        V = r["V"]
        assert np.all((V[:, 1:] - V[:, :-1]) / V[:, :1] <= V_TOLERANCE)
        assert np.all(np.abs(r["action"]) <= np.array(panda.ACCELERATION_LIMITS))


def test_tasks_for_protocol_is_deterministic():
    pytest.importorskip("mujoco")
    from rmp_envs.franka.rollout import tasks_for_protocol

    a, b = tasks_for_protocol(3, 2, "test"), tasks_for_protocol(3, 2, "test")
    for ta, tb in zip(a, b, strict=True):
        for k in ta:
            np.testing.assert_array_equal(ta[k], tb[k])


# --------------------------------------------------------------------------------------------------
# Registry
# --------------------------------------------------------------------------------------------------


def test_make_policy_double_and_save_load(tmp_path):
    from policies import make_policy
    from policies.base import BasePolicy

    expert = make_policy("expert", ENV_ID)
    assert expert.config == {"n_obstacles": 1}
    obs = _random_states(2, batch=3, dtype=torch.float32)
    assert expert(obs).dtype == torch.float32
    obs64 = {k: v.double() for k, v in obs.items()}
    assert expert.double()(obs64).dtype == torch.float64

    learner = make_policy("rmpfusion", ENV_ID, seed=3, n_obstacles=2)
    assert learner.config == {"seed": 3, "n_obstacles": 2}
    with torch.no_grad():
        for p in learner.parameters():
            p.add_(0.01 * torch.randn_like(p))  # "trained"
    path = tmp_path / "learner.pt"
    learner.save(path)
    loaded = BasePolicy.load(path)
    obs2 = _random_states(4, batch=3, n_obstacles=2, dtype=torch.float32)
    torch.testing.assert_close(loaded(obs2), learner(obs2), rtol=0, atol=0)


@pytest.mark.mujoco
def test_gym_make_expert():
    pytest.importorskip("mujoco")
    import gymnasium as gym

    import rmp_envs  # noqa: F401

    env = gym.make(ENV_ID)
    obs, _ = env.reset(seed=0)
    expert = env.unwrapped.expert()
    action, _ = expert.predict(obs)
    assert action.shape == (7,) and action.dtype == np.float32
    env.step(action)
    env.close()
