"""The Franka RMP-tree* (policies.tasks.franka): energy identity, shared obstacle weights, named nodes,
the expert on lockstep rollouts, the untrained learner's stability, the registry round trips."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policies import make_policy
from policies.limits import JointSpeedLimit
from policies.rmp import AutodiffMap, FunctionalGDSLeaf, GainError, ShapeError
from policies.robots import panda
from policies.tasks.franka import (
    CYLINDER_FILLET,
    PandaPointMap,
    SharedPandaFK,
    cylinder_distance,
    franka_policy,
    obs_adapter,
)
from tests.franka_reference import CylinderDistanceMap, PandaFloorMap, unrolled_policy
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
    q, qd = obs["q"].t(), obs["qd"].t()  # the maps take the core's dims-first (7, B)
    calls = []
    orig = panda.panda_points

    def counting(q, qd=None):
        calls.append(1)
        return orig(q, qd)

    panda.panda_points = counting
    try:
        with fk.scope():
            outs = [m(q, qd, {}) for m in maps]
        assert len(calls) == 1  # once per evaluation
        maps[3](q, qd, {})  # outside a scope: computed afresh
        assert len(calls) == 2
    finally:
        panda.panda_points = orig
    for i, (y, Ji, Jdi) in enumerate(outs):  # (3, B), (3, 7, B), (3, B)
        torch.testing.assert_close(y, x[:, i].t(), rtol=0, atol=0)
        torch.testing.assert_close(Ji, J[:, i].permute(1, 2, 0), rtol=0, atol=0)
        torch.testing.assert_close(Jdi, Jd[:, i].t(), rtol=0, atol=0)


def _fillet_reference(x, c, r, h, f):
    """The filleted cylinder distance written directly (autodiff gives its derivatives)."""

    def Q(t):
        u = (t / f).clamp(0.0, 1.0)
        poly = f * f * (3 * u**3 - 3 * u**4 + u**5)
        return torch.where(t <= 0, torch.zeros_like(t), torch.where(t >= f, t * t, poly))

    a = (x[:2] - c).norm() - r + f
    b = x[2] - h + f
    return torch.sqrt(Q(a) + Q(b)) - f


def _cylinder_points(n: int, seed: int, near_rim: bool = False):
    """Points around the train layout's cylinder (outside it), half of them within 3 cm of the rim."""
    g = torch.Generator().manual_seed(seed)
    c = torch.tensor([0.5, 0.0], dtype=torch.float64)
    r, h = 0.06, 0.45
    pts = []
    while len(pts) < n:
        phi = 2 * torch.pi * torch.rand((), generator=g, dtype=torch.float64)
        if near_rim or len(pts) % 2:
            da, db = 0.06 * torch.rand(2, generator=g, dtype=torch.float64) - 0.03
        else:
            da = 0.4 * torch.rand((), generator=g, dtype=torch.float64) - 0.05
            db = 0.6 * torch.rand((), generator=g, dtype=torch.float64) - 0.4
        if da <= 0 and db <= 0:
            continue
        rho = r + da
        if rho <= 1e-3:
            continue
        pts.append(torch.stack((c[0] + rho * torch.cos(phi), c[1] + rho * torch.sin(phi), h + db)))
    x = torch.stack(pts)
    return x, c.expand(n, 2), torch.full((n,), r, dtype=torch.float64), torch.full((n,), h)


def test_cylinder_distance_matches_autodiff_on_any_trailing_shape():
    f = CYLINDER_FILLET
    x, c, r, h = _cylinder_points(240, seed=0)
    xd = torch.randn(240, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    # coordinates first (the core's dims-first layout): x (3, 240), grad D (3, 240)
    D, gD, curv = cylinder_distance(x.t(), c.t(), r, h.double(), xd.t())
    for i in range(len(x)):
        args = (c[i], r[i], h[i].double(), f)
        ref = _fillet_reference(x[i], *args)
        grad = torch.func.grad(lambda z, a=args: _fillet_reference(z, *a))(x[i])
        hess = torch.func.hessian(lambda z, a=args: _fillet_reference(z, *a))(x[i])
        torch.testing.assert_close(D[i], ref, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(gD[:, i], grad, rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(curv[i], xd[i] @ hess @ xd[i], rtol=1e-8, atol=1e-8)
    # the same rows as (2, 24, 5) blocks
    shape = (2, 24, 5)
    D2, g2, c2 = cylinder_distance(
        x.t().reshape(3, *shape),
        c.t().reshape(2, *shape),
        r.reshape(shape),
        h.double().reshape(shape),
        xd.t().reshape(3, *shape),
    )
    torch.testing.assert_close(D2.reshape(-1), D, rtol=0, atol=0)
    torch.testing.assert_close(g2.reshape(3, -1), gD, rtol=0, atol=0)
    torch.testing.assert_close(c2.reshape(-1), curv, rtol=0, atol=0)
    # points (3, 1, R) against K = 2 cylinders (2, K, R), as the nested obstacle group calls it
    far = torch.stack((c.t(), c.t() + 0.7), 1)  # (2, 2, 240)
    rk, hk = r.expand(2, 240), h.double().expand(2, 240)
    D3, g3, c3 = cylinder_distance(x.t().unsqueeze(1), far, rk, hk, xd.t().unsqueeze(1))
    assert D3.shape == (2, 240) and g3.shape == (3, 2, 240) and c3.shape == (2, 240)
    torch.testing.assert_close(D3[0], D, rtol=0, atol=0)
    torch.testing.assert_close(g3[:, 0], gD, rtol=0, atol=0)
    torch.testing.assert_close(c3[0], curv, rtol=0, atol=0)
    D4, g4, c4 = cylinder_distance(x.t(), far[:, 1], r, h.double(), xd.t())
    torch.testing.assert_close(D3[1], D4, rtol=0, atol=0)
    torch.testing.assert_close(g3[:, 1], g4, rtol=0, atol=0)
    torch.testing.assert_close(c3[1], c4, rtol=0, atol=0)


def test_cylinder_distance_is_exact_away_from_the_rim():
    f = CYLINDER_FILLET
    x, c, r, h = _cylinder_points(400, seed=2)
    h = h.double()
    D, _, _ = cylinder_distance(x.t(), c.t(), r, h)
    a = (x[:, :2] - c).norm(dim=-1) - r
    b = x[:, 2] - h
    side, top, rim = b <= -f, a <= -f, (a >= 0) & (b >= 0)
    assert side.sum() > 50 and top.sum() > 10 and rim.sum() > 50
    torch.testing.assert_close(D[side], a[side], rtol=0, atol=1e-12)
    torch.testing.assert_close(D[top], b[top], rtol=0, atol=1e-12)
    torch.testing.assert_close(D[rim], torch.hypot(a[rim] + f, b[rim] + f) - f, rtol=0, atol=1e-12)
    # at the rim edge itself the filleted body is (sqrt 2 - 1) f inside the true cylinder
    edge = torch.tensor([[0.56, 0.0, 0.45]], dtype=torch.float64)
    De, _, _ = cylinder_distance(edge.t(), c[:1].t(), r[:1], h[:1])
    torch.testing.assert_close(De, torch.tensor([(2**0.5 - 1) * f], dtype=torch.float64))


def _sharp_rim_distance(x, c, r, h):
    """The previous, C1-only distance (a sharp rim): the control case of the C2 test."""
    a = (x[..., :2] - c).norm(dim=-1) - r
    b = x[..., 2] - h
    rim = torch.sqrt(a.clamp_min(0) ** 2 + b.clamp_min(0) ** 2 + 1e-300)
    return torch.where(b <= 0, a, torch.where(a <= 0, b, rim))


@pytest.mark.parametrize("boundary", ["b=0", "b=-f", "a=0", "a=-f"])
def test_cylinder_distance_is_c2_across_the_rim(boundary):
    """Value, gradient and curvature are continuous across every boundary of the rim region; the
    sharp rim's curvature jumps there by 1/a (the kink of V the fillet removes)."""
    f = CYLINDER_FILLET
    c = torch.tensor([[0.5, 0.0]], dtype=torch.float64)
    r = torch.tensor([0.06], dtype=torch.float64)
    h = torch.tensor([0.45], dtype=torch.float64)
    eps = 1e-9
    g = torch.Generator().manual_seed(3)
    for _ in range(20):
        t = 0.04 * torch.rand((), generator=g, dtype=torch.float64) + 0.002  # the other excess
        s = {"b=0": (t, 0.0), "b=-f": (t, -f), "a=0": (0.0, t), "a=-f": (-f, t)}[boundary]
        a0, b0 = float(s[0]), float(s[1])
        normal = torch.tensor([0.0, 0.0, 1.0] if boundary[0] == "b" else [1.0, 0.0, 0.0])
        base = torch.tensor([0.56 + a0, 0.0, 0.45 + b0], dtype=torch.float64)
        xd = torch.randn(1, 3, generator=g, dtype=torch.float64)
        lo, hi = base - eps * normal.double(), base + eps * normal.double()
        out_lo = cylinder_distance(lo[:, None], c.t(), r, h, xd.t())
        out_hi = cylinder_distance(hi[:, None], c.t(), r, h, xd.t())
        for k, (u, v) in enumerate(zip(out_lo, out_hi, strict=True)):
            # a jump would be O(1) (O(1/t) for the curvature); continuity gives O(eps) changes
            # (the third derivative reaches ~3e4 where Q'' starts at t = 0: 18 / f / (2 D))
            scale = max(1.0, float(v.abs().max()))
            assert float((u - v).abs().max()) <= 1e5 * eps * scale, (boundary, k)
        if boundary == "b=0":  # the control: the sharp rim's curvature term jumps by xd_z^2 / a
            hess = [
                torch.func.hessian(lambda z: _sharp_rim_distance(z, c[0], r[0], h[0]))(p)
                for p in (lo, hi)
            ]
            jump = float(xd[0] @ (hess[1] - hess[0]) @ xd[0])
            assert abs(jump) >= 0.5 * float(xd[0, 2] ** 2) / float(t)


def test_cylinder_distance_map_matches_autodiff():
    m = CylinderDistanceMap("c", "r", "h", margin=0.05)
    f = CYLINDER_FILLET

    def fn(x, aux):
        D = _fillet_reference(x, aux["c"], aux["r"], aux["h"], f)
        return ((D - 0.05) / (aux["r"] + 0.05)).reshape(1)

    ad = AutodiffMap(fn, 3, 1, ("c", "r", "h"))
    x, c, r, h = _cylinder_points(200, seed=4)
    xd = torch.randn(200, 3, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    aux = {"c": c.t(), "r": r, "h": h.double()}  # dims-first, as the tree passes them
    for a, b in zip(m(x.t(), xd.t(), aux), ad(x.t(), xd.t(), aux), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10)


def test_floor_map_matches_panda_points():
    obs = _random_states(6, batch=4)
    q, qd = obs["q"], obs["qd"]

    def heights(q):  # the map is dims-first: (24, B), (24, 7, B), (24, B) in batch-first views
        y, J, Jd = PandaFloorMap(scale=0.1)(q.t(), qd.t(), {})
        return y.t(), J.permute(2, 0, 1), Jd.t()

    y, J, Jd = heights(q)
    p, _, _ = panda.panda_points(q, qd)
    radii = torch.tensor(panda.CONTROL_POINT_RADII, dtype=torch.float64)
    torch.testing.assert_close(y, (p[:, 1:, 2] - radii) / 0.1, rtol=0, atol=1e-14)
    # Jacobian and curvature against finite differences along qd
    h = 1e-4
    yp, _, _ = heights(q + h * qd)
    ym, _, _ = heights(q - h * qd)
    Jqd = (J @ qd[..., None])[..., 0]
    torch.testing.assert_close((yp - ym) / (2 * h), Jqd, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close((yp - 2 * y + ym) / h**2, Jd, rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------------------------------
# Limit leaves (policies.limits)
# --------------------------------------------------------------------------------------------------

_LIMIT_LEAVES = [
    (
        "speed",
        lambda: JointSpeedLimit(
            7,
            velocity_limits=panda.VELOCITY_LIMITS,
            metric=[0.1 * (j + 1) for j in range(7)],
            metric_gain=1.5,
            damping=0.5,
            damping_gain=2.0,
        ),
        7,
    ),
]


@pytest.mark.parametrize("case", _LIMIT_LEAVES, ids=[c[0] for c in _LIMIT_LEAVES])
def test_limit_leaves_equal_the_generic_gds(case):
    _, make, dim = case
    leaf = make()
    g = torch.Generator().manual_seed(7)
    # the leaf is dims-first (x (dim, 6)); FunctionalGDSLeaf takes batch-first callables
    x = (0.2 + torch.rand(6, dim, generator=g, dtype=torch.float64)).t()
    xd = (2.0 * torch.randn(6, dim, generator=g, dtype=torch.float64)).t()
    closed = leaf.evaluate(x, xd, {})
    generic = FunctionalGDSLeaf(
        dim,
        lambda x, xd, aux: leaf.metric(x.t(), xd.t(), aux).permute(2, 0, 1),
        lambda x, xd, aux: leaf.damping(x.t(), xd.t(), aux).permute(2, 0, 1),
        lambda x, aux: leaf.potential(x.t(), aux),
    ).evaluate(x, xd, {})
    for k in ("f", "M", "G", "B", "L", "V", "Phi"):
        torch.testing.assert_close(getattr(closed, k), getattr(generic, k), rtol=1e-10, atol=1e-10)


def test_speed_limit_leaf_inertia_grows_with_speed():
    leaf = JointSpeedLimit(
        2, velocity_limits=(2.0, 1.0), metric=0.5, metric_gain=3.0, damping=0.1, damping_gain=1.0
    )
    x = torch.zeros(2, 1, dtype=torch.float64)  # dims-first (2, B)
    out = leaf.evaluate(x, torch.tensor([[1.0], [1.0]], dtype=torch.float64), {})
    # s = (0.5, 1): M = 0.5 + 2 * 3 s^2, B = 0.1 + s^2, f = -B v
    torch.testing.assert_close(
        torch.diagonal(out.M[..., 0]), torch.tensor([2.0, 6.5], dtype=torch.float64)
    )
    torch.testing.assert_close(out.f[:, 0], -torch.tensor([0.35, 1.1], dtype=torch.float64))


def test_limit_leaves_reject_bad_parameters():
    with pytest.raises(ShapeError, match="velocity_limits needs 7 values"):
        JointSpeedLimit(7, velocity_limits=(1.0, 2.0))
    with pytest.raises(GainError, match="every velocity_limits must be finite and > 0"):
        JointSpeedLimit(2, velocity_limits=(1.0, 0.0))
    with pytest.raises(GainError, match="every metric_gain must be finite and >= 0"):
        JointSpeedLimit(2, velocity_limits=(1.0, 1.0), metric_gain=-1.0)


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
    w = unrolled_policy("rmpfusion", seed=0, n_obstacles=3).tree.weights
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

# max (V[t+1] - V[t]) / V[0]: the one-step integration error at 50 Hz (zero-order hold).
V_TOLERANCE = 3e-2
LIMITS = np.array(panda.ACCELERATION_LIMITS)
#: Tasks where the previous expert left the acceleration bounds (the dataset generator rejected
#: them): training-protocol draws 28, 46, 59, 69 (1.57x, joint 2) and 97, test-protocol draw 6.
HARD_TRAIN, HARD_TEST = (28, 46, 59, 69, 97), (6,)


def _check_rollout(r, min_success: float, v_tolerance: float = V_TOLERANCE) -> None:
    raw = np.abs(r["raw_action"]) / LIMITS
    mask = np.arange(raw.shape[1])[None, :] < r["length"][:, None]
    assert raw[mask].max() < 1.0, f"largest |qdd_j| / limit_j = {raw[mask].max():.3f}"
    assert r["clipped"].sum() == 0
    assert not r["collision"].any(), np.flatnonzero(r["collision"])
    assert not r["torque_clipped_any"].any()
    assert r["success"].mean() >= min_success, np.flatnonzero(~r["success"])
    V = r["V"]
    assert np.all((V[:, 1:] - V[:, :-1]) / V[:, :1] <= v_tolerance)


@pytest.mark.mujoco
def test_expert_lockstep_rollouts_stay_inside_the_limits():
    """The tasks that made the previous expert exceed its bounds, plus fresh ``reset`` draws:
    inside every acceleration bound (raw output, nothing clipped), no collision, all reached."""
    pytest.importorskip("mujoco")
    from rmp_envs.franka.tasks import tasks_for_protocol
    from rmp_envs.franka.vector import rollout_tasks as rollout
    from tests.franka_tasks import fresh_tasks

    train, test = tasks_for_protocol(1000, 110, "train"), tasks_for_protocol(2000, 20, "test")
    tasks = [train[i] for i in HARD_TRAIN] + [test[i] for i in HARD_TEST]
    tasks += fresh_tasks(123_450, 5)
    policy = franka_policy("expert", ENV_ID)
    r = rollout(policy, tasks, action_bounds="clip")
    _check_rollout(r, min_success=1.0)
    n = len(tasks)
    assert r["q"].shape[0] == n and r["action"].shape[1] + 1 == r["q"].shape[1]
    ok = r["success"]
    assert np.all(np.isfinite(r["time_to_goal"][ok])) and np.all(np.isinf(r["time_to_goal"][~ok]))
    # finished envs keep their last state
    i = int(np.argmin(r["length"]))
    assert np.all(r["q"][i, r["length"][i] :] == r["q"][i, r["length"][i]])


@pytest.mark.mujoco
def test_three_cylinder_expert_does_not_collide():
    """Generalisation task 1 with 3 cylinders: the old expert put its hand on the floor (no floor
    barrier; torques then saturated at 5x). Now: no contact, inside the bounds."""
    pytest.importorskip("mujoco")
    from rmp_envs.franka.tasks import tasks_for_protocol
    from rmp_envs.franka.vector import rollout_tasks as rollout

    tasks = tasks_for_protocol(3003, 20, "test", n_obstacles=3)[:3]
    r = rollout(franka_policy("expert", ENV_ID, n_obstacles=3), tasks, n_obstacles=3)
    _check_rollout(r, min_success=1.0)
    assert r["min_clearance"].min() > 0.02


@pytest.mark.slow
@pytest.mark.mujoco
@pytest.mark.parametrize("n_obstacles", [1, 2, 3])
def test_expert_on_many_tasks(n_obstacles):
    """``python -m tools.studies.check_franka_expert`` in test form: 200 fresh one-cylinder tasks
    plus the 130 protocol tasks; 2 and 3 cylinders on the generalisation tasks plus fresh ones."""
    pytest.importorskip("mujoco")
    from rmp_envs.franka.vector import rollout_tasks as rollout
    from tests.franka_tasks import task_sets

    names = (
        ["protocol", "fresh"] if n_obstacles == 1 else [f"gen{n_obstacles}", f"fresh{n_obstacles}"]
    )
    tasks = [t for _, ts in task_sets(names, n_fresh_multi=10).values() for t in ts]
    r = rollout(
        franka_policy("expert", ENV_ID, n_obstacles=n_obstacles), tasks, n_obstacles=n_obstacles
    )
    # V rises up to 3.6e-2 of V0 on the fresh 2-cylinder tasks (a hand sphere braking in a
    # cylinder's barrier at 50 Hz), measured by tools.studies.check_franka_expert
    _check_rollout(r, min_success=0.95 if n_obstacles == 1 else 0.85, v_tolerance=5e-2)


@pytest.mark.mujoco
def test_untrained_learner_is_stable():
    pytest.importorskip("mujoco")
    from rmp_envs.franka.tasks import tasks_for_protocol
    from rmp_envs.franka.vector import rollout_tasks as rollout

    tasks = tasks_for_protocol(7, 4, "test")
    for seed in (0, 1):
        r = rollout(franka_policy("rmpfusion", ENV_ID, seed=seed), tasks, max_steps=150)
        V = r["V"]
        assert np.all((V[:, 1:] - V[:, :-1]) / V[:, :1] <= V_TOLERANCE)
        assert np.all(np.abs(r["action"]) <= np.array(panda.ACCELERATION_LIMITS))


def test_tasks_for_protocol_is_deterministic():
    pytest.importorskip("mujoco")
    from rmp_envs.franka.tasks import tasks_for_protocol

    a, b = tasks_for_protocol(3, 2, "test"), tasks_for_protocol(3, 2, "test")
    for ta, tb in zip(a, b, strict=True):
        for k in ta:
            np.testing.assert_array_equal(ta[k], tb[k])


# --------------------------------------------------------------------------------------------------
# Registry
# --------------------------------------------------------------------------------------------------


def test_make_policy_double_and_save_load(tmp_path):
    from policies import make_policy
    from policies.files import load_policy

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
    loaded = load_policy(path)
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


@pytest.mark.mujoco
def test_dataset_generator_records_every_drawn_task():
    """No task rejection: episode i of the quick Franka dataset is draw i of the protocol stream,
    and its recorded actions are the expert's raw outputs (inside the bounds, nothing clipped)."""
    pytest.importorskip("mujoco")
    from benchmarks.protocol.datasets import dataset_spec
    from benchmarks.protocol.generate import generate_franka
    from rmp_envs.franka.tasks import tasks_for_protocol

    spec = dataset_spec(ENV_ID, "train", "quick")
    arrays = generate_franka(spec)
    tasks = tasks_for_protocol(spec.seed, spec.n_traj, spec.layout)
    np.testing.assert_array_equal(arrays["episode_q0"], np.array([t["q"] for t in tasks]))
    np.testing.assert_array_equal(arrays["episode_goal"], np.array([t["goal"] for t in tasks]))
    assert not any("reject" in k for k in arrays)
    assert np.all(np.abs(arrays["action"]) < LIMITS)
    expert = franka_policy("expert", ENV_ID).double()
    obs = {k: torch.as_tensor(arrays[k][:40]) for k in ("q", "qd", "goal", "obstacles")}
    with torch.no_grad():
        pred = expert(obs).numpy()
    np.testing.assert_allclose(pred, arrays["action"][:40], rtol=1e-4, atol=1e-4)


def test_float32_trees_stay_finite_next_to_contact_and_past_a_joint_limit():
    """A state PPO's exploration reached: 40 um from the cylinder, joint 7 0.06 rad past its
    upper limit. Without the barriers' saturation (d_min) both float32 trees returned NaN."""
    import copy

    import policies.tasks.franka as F

    obs = {
        "q": [[2.6456351, -1.1015679, -2.6650355, -1.2746098, -2.1321349, -0.5900319, 2.9579024]],
        "qd": [[2.5421391, -1.988157, -1.1955806, 4.3751535, -4.2731771, -5.6630836, 0.7047845]],
        "goal": [[0.70516193, -0.23705868, 0.30388021]],
        "obstacles": [[[0.5, 0.0, 0.06, 0.45]]],
    }
    obs = {k: torch.tensor(v, dtype=torch.float32) for k, v in obs.items()}
    for name in ("expert", "rmpfusion"):
        a = make_policy(name, ENV_ID, seed=0).act(obs)
        assert torch.isfinite(a).all(), name
    saved = copy.deepcopy(F.EXPERT_LEAVES)
    try:
        for k in ("obstacle", "joint_limit", "floor"):
            F.EXPERT_LEAVES[k]["d_min"] = 0.0
        assert not torch.isfinite(make_policy("expert", ENV_ID).act(obs)).all()
    finally:
        F.EXPERT_LEAVES.clear()
        F.EXPERT_LEAVES.update(saved)
