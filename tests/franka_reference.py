"""Reference constructions of the Franka RMP-tree that tests compare the shipped tree with.

:func:`unrolled_tree` / :func:`unrolled_policy`: the same tree as
:func:`policies.tasks.franka.build_tree` with one edge per control point, obstacle, floor sphere and
joint limit (``"cp{i}"``, ``"cp{i}_obstacle{k}"``, ``"floor{i}"``, ``"joint{j}_upper"`` /
``"_lower"``), no node groups and no stacked weights: each control point's core weight shared by
its K obstacle edges through a parameter-free :class:`ObstacleBoundWeight`, the distances from
:class:`CylinderDistanceMap` and :class:`PandaFloorMap`.

:func:`reference_tree`: a plain hand-fused torch RMPflow tree of the same work (serial-chain FK of
the 25 points with Jacobians and curvature by velocity propagation, 24 finite-cylinder barriers,
goal attractor, floor barriers, 14 joint-limit barriers, damper, identity metric, Cholesky solve;
no weights). ``tools/perf/bench_franka.py`` times the shipped expert against it.
"""

from __future__ import annotations

import torch
from torch import Tensor

from policies.rmp import (
    CollisionAvoidance,
    ConstantWeight,
    GoalAttractor,
    IdentityMap,
    IdentityMetric,
    JointLimit,
    JointLimitMap,
    Node,
    ShapeError,
    TaskMap,
    TranslationMap,
    Weight,
)
from policies.rmp.algebra import cached, scalar
from policies.rmp_policy import RMPPolicy
from policies.robots import panda
from policies.tasks.franka import (
    EXPERT_LEAVES,
    N_CONTROL_POINTS,
    OBS_KEYS,
    FrankaTree,
    PandaPointMap,
    SharedPandaFK,
    aux_spec,
    cylinder_distance,
    obs_adapter,
)
from policies.tasks.franka.cylinders import (
    OBSTACLE_CENTER,
    OBSTACLE_HEIGHT,
    OBSTACLE_RADIUS,
    obstacle_keys,
)
from policies.tasks.franka.expert import expert_attractor_weight, expert_cp_weight
from policies.tasks.franka.learner import learner_attractor_weight, learner_cp_weight
from policies.tasks.franka.tree import damper_leaf

__all__ = [
    "REFERENCE_LEAVES",
    "CylinderDistanceMap",
    "ObstacleBoundWeight",
    "PandaFloorMap",
    "RefConstants",
    "reference_tree",
    "unrolled_policy",
    "unrolled_tree",
]


# --------------------------------------------------------------------------------------------------
# The hand-written reference tree
# --------------------------------------------------------------------------------------------------


def _cross(a: Tensor, b: Tensor) -> Tensor:
    """Explicit cross product over the last axis (broadcasting; no ``linalg.cross``)."""
    ax, ay, az = a.unbind(-1)
    bx, by, bz = b.unbind(-1)
    return torch.stack((ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx), -1)


#: The reference tree's leaf parameters (the expert's of issue 9's measurement; fixed here so that
#: the reference stays the same work when the expert is retuned).
REFERENCE_LEAVES: dict[str, dict[str, float]] = EXPERT_LEAVES


class RefConstants:
    def __init__(self, dtype: torch.dtype):
        rot = torch.tensor(
            [panda._quat_to_mat(qq) for qq in panda.BODY_QUAT], dtype=torch.float64
        )  # (8, 3, 3)
        self.R0 = rot[0].to(dtype)
        self.F = rot[1:].to(dtype)
        self.t = torch.tensor(panda.BODY_POS, dtype=dtype)
        self.links = panda.POINT_LINKS
        offs = torch.tensor((panda.EE_OFFSET, *panda.CONTROL_POINT_OFFSETS), dtype=dtype)
        # points grouped by link: (link, point indices, offsets (n, 3))
        self.by_link = []
        for link in range(1, 8):
            idx = [k for k, lk in enumerate(panda.POINT_LINKS) if lk == link]
            self.by_link.append((link, idx, offs[idx]))
        order = [k for _, idx, _ in self.by_link for k in idx]
        self.inverse = torch.argsort(torch.tensor(order))
        self.radii = torch.tensor(panda.CONTROL_POINT_RADII, dtype=dtype)
        self.upper = torch.tensor(panda.JOINT_UPPER, dtype=dtype)
        self.lower = torch.tensor(panda.JOINT_LOWER, dtype=dtype)
        self.p = REFERENCE_LEAVES
        amax = panda.ACCELERATION_LIMITS
        self.vlim = torch.tensor(panda.VELOCITY_LIMITS, dtype=dtype)
        self.metric0 = torch.tensor(
            [self.p["damper"]["metric"] * min(amax) / a for a in amax], dtype=dtype
        )


def _ref_kinematics(q: Tensor, qd: Tensor, C: RefConstants):
    """Serial-chain FK of the 25 points by velocity propagation: ``x, J, Jdot qd``."""
    B = q.shape[0]
    cq, sq = torch.cos(q), torch.sin(q)
    zero = q.new_zeros(B)
    one = q.new_ones(B)
    R = C.R0.expand(B, 3, 3)
    o = C.t[0].expand(B, 3)
    w = q.new_zeros(B, 3)
    al = q.new_zeros(B, 3)
    a = q.new_zeros(B, 3)
    zs, os_, frames = [], [], []
    for i in range(7):
        delta = R @ C.t[i + 1]
        a = a + _cross(al, delta) + _cross(w, _cross(w, delta))
        o = o + delta
        rz = torch.stack(
            (
                torch.stack((cq[:, i], -sq[:, i], zero), -1),
                torch.stack((sq[:, i], cq[:, i], zero), -1),
                torch.stack((zero, zero, one), -1),
            ),
            -2,
        )
        R = R @ C.F[i] @ rz
        z = R[:, :, 2]
        u = z * qd[:, i : i + 1]
        al = al + _cross(w, u)
        w = w + u
        zs.append(z)
        os_.append(o)
        frames.append((R, o, w, al, a))
    Zs, Os = torch.stack(zs, 1), torch.stack(os_, 1)  # (B, 7, 3)
    xs, Js, cs = [], [], []
    for link, idx, r in C.by_link:
        if not idx:
            continue
        R, o, w, al, a = frames[link - 1]
        d = (R[:, None] @ r[..., None])[..., 0]  # (B, n, 3)
        x = o[:, None] + d
        acc = a[:, None] + _cross(al[:, None], d) + _cross(w[:, None], _cross(w[:, None], d))
        cols = _cross(Zs[:, None, :link], x[:, :, None] - Os[:, None, :link])  # (B, n, link, 3)
        J = torch.cat((cols, cols.new_zeros(B, len(idx), 7 - link, 3)), 2).transpose(-1, -2)
        xs.append(x)
        Js.append(J)
        cs.append(acc)
    inv = C.inverse
    return torch.cat(xs, 1)[:, inv], torch.cat(Js, 1)[:, inv], torch.cat(cs, 1)[:, inv]


def _barrier(y: Tensor, yd: Tensor, power: float, eps: float, alpha: float, eta: float):
    """RMPflow's 1-D barrier: metric ``m`` (M = G + Xi) and force ``f``."""
    w = y ** (-power)
    vm = torch.clamp(yd, max=0.0)
    u = eps + vm * yd
    f = (power * w / y) * (alpha * w + 0.5 * yd * yd * u) - eta * w * u * yd
    return w * (u + vm * yd), f


def reference_tree(
    q: Tensor, qd: Tensor, goal: Tensor, obstacles: Tensor, C: RefConstants
) -> Tensor:
    """Hand-fused RMPflow policy for the Panda (no weights): ``qdd (B, 7)``.

    Leaves and parameters :data:`REFERENCE_LEAVES` (the expert's, :data:`policies.tasks.franka.EXPERT_LEAVES`),
    one cylinder per sample (``obstacles (B, 1, 4)``: x, y, radius, height), the filleted cylinder
    distance (:func:`policies.tasks.franka.cylinder_distance`), the floor barrier and the speed-dependent
    joint inertia/damping of the shipped expert.
    """
    p = C.p
    x, J, c = _ref_kinematics(q, qd, C)  # (B, 25, 3), (B, 25, 3, 7), (B, 25, 3)
    v = (J @ qd[:, None, :, None])[..., 0]  # (B, 25, 3)
    # attractor on ee - goal
    pa = p["attractor"]
    e, ve, Je = x[:, 0] - goal, v[:, 0], J[:, 0]
    x2 = (e * e).sum(-1)
    beta = torch.exp(-x2 / (2 * pa["sigma"] ** 2))
    wa = (pa["w_u"] - pa["w_l"]) * beta + pa["w_l"]
    gw = (-(pa["w_u"] - pa["w_l"]) / pa["sigma"] ** 2) * beta[:, None] * e
    r = torch.sqrt(x2 + 1e-12)
    xi = (ve * gw).sum(-1, keepdim=True) * ve - 0.5 * (ve * ve).sum(-1, keepdim=True) * gw
    fa = -(pa["gain"] * torch.tanh(pa["alpha"] * r) / r)[:, None] * e - pa["eta"] * wa[:, None] * ve
    fa = fa - xi - wa[:, None] * c[:, 0]
    M = wa[:, None, None] * (Je.transpose(1, 2) @ Je)
    f = (Je.transpose(1, 2) @ fa[..., None])[..., 0]
    # 24 cylinder barriers
    po = p["obstacle"]
    xc, vc, Jc, cc = x[:, 1:], v[:, 1:], J[:, 1:], c[:, 1:]
    ob = obstacles[:, 0]
    ctr, rad, hgt = ob[:, None, :2], ob[:, None, 2], ob[:, None, 3]
    # filleted rim; the distance takes the coordinates first: (3, B, 24) -> D (B, 24)
    D, grad, curv = cylinder_distance(
        xc.movedim(-1, 0), ctr.movedim(-1, 0), rad, hgt, vc.movedim(-1, 0)
    )
    grad = grad.movedim(0, -1)  # (B, 24, 3)
    s = rad + C.radii
    y = (D - C.radii) / s
    g = grad / s[..., None]
    jrow = (g[..., None, :] @ Jc)[..., 0, :]  # (B, 24, 7)
    yd = (jrow * qd[:, None]).sum(-1)
    cy = (g * cc).sum(-1) + curv / s
    m, fo = _barrier(y, yd, 4.0, po["epsilon"], po["alpha"], po["eta"])
    M = M + jrow.transpose(1, 2) @ (m[..., None] * jrow)
    f = f + (jrow * (fo - m * cy)[..., None]).sum(1)
    # 24 floor barriers on the sphere heights
    pf = p["floor"]
    jz = Jc[..., 2, :] / pf["scale"]  # (B, 24, 7)
    yz = (xc[..., 2] - C.radii) / pf["scale"]
    mz, fz = _barrier(yz, vc[..., 2] / pf["scale"], 4.0, pf["epsilon"], pf["alpha"], pf["eta"])
    M = M + jz.transpose(1, 2) @ (mz[..., None] * jz)
    f = f + (jz * (fz - mz * cc[..., 2] / pf["scale"])[..., None]).sum(1)
    # 14 joint limits
    pj = p["joint_limit"]
    mu, fu = _barrier(C.upper - q, -qd, 2.0, pj["epsilon"], pj["alpha"], pj["eta"])
    ml, fl = _barrier(q - C.lower, qd, 2.0, pj["epsilon"], pj["alpha"], pj["eta"])
    # speed-dependent joint inertia and damping (JointSpeedLimit), identity metric
    pd = p["damper"]
    s2 = (qd / C.vlim) ** 2
    md = C.metric0 + 2 * pd["metric_gain"] * s2
    bd = pd["damping"] + pd["damping_gain"] * s2
    M = M + torch.diag_embed(mu + ml + md + p["identity"]["scale"])
    f = f - fu + fl - bd * qd
    L, _ = torch.linalg.cholesky_ex(M)
    return torch.cholesky_solve(f[..., None], L)[..., 0]


# --------------------------------------------------------------------------------------------------
# The unrolled construction
# --------------------------------------------------------------------------------------------------


class ObstacleBoundWeight(Weight):
    """A shared core weight bound to one obstacle: renames the generic obstacle keys.

    ``core`` reads ``obstacle_center`` / ``obstacle_radius`` / ``obstacle_height`` (and e.g.
    ``goal``, passed through); this wrapper feeds it obstacle ``k``'s entries. It has no parameters
    of its own, so several wrappers around one core share its parameters (counted once by
    ``parameters()``).

    Args:
        core: The shared weight of a control point.
        k: The obstacle index.
    """

    def __init__(self, core: Weight, k: int):
        super().__init__()
        self.core = core
        self.k = int(k)
        self.mapping = {g: a for g, a in obstacle_keys(k).items() if g in core.aux_keys}
        self.aux_keys = tuple(self.mapping.get(key, key) for key in core.aux_keys)
        self.in_dim = core.in_dim

    def value_and_grad(self, x, aux):
        sub = {key: aux[self.mapping.get(key, key)] for key in self.core.aux_keys}
        return self.core.value_and_grad(x, sub)

    def extra_repr(self) -> str:
        return f"k={self.k}"


class CylinderDistanceMap(TaskMap):
    """Normalised distance from a sphere to an upright cylinder of finite height on the floor.

    ``y = (D - margin) / (r + margin)`` with ``D`` the C2 distance of :func:`cylinder_distance`
    (the cylinder with its top rim filleted, radius :data:`CYLINDER_FILLET`): RMPflow's
    normalised distance, 0 at contact of the sphere, and beside the cylinder (more than the
    fillet radius below its top) exactly :class:`~policies.rmp.SphereDistanceMap` with
    ``axes=(0, 1)``. Closed-form Jacobian and curvature, continuous everywhere outside the cylinder.

    Dims-first, as every task map of the core: ``x (3, B)`` -> ``y (1, B)``, ``J (1, 3, B)``.

    Args:
        center_key: Auxiliary key of the centre ``(2, B)`` (x, y), m.
        radius_key: Auxiliary key of the radius ``(B,)``, m.
        height_key: Auxiliary key of the height ``(B,)``, m.
        margin: The sphere's radius, m (>= 0).
    """

    in_dim = 3
    out_dim = 1

    def __init__(self, center_key: str, radius_key: str, height_key: str, margin: float = 0.0):
        if not margin >= 0:
            raise ShapeError(f"CylinderDistanceMap: margin must be >= 0, got {margin!r}")
        self.center_key, self.radius_key, self.height_key = center_key, radius_key, height_key
        self.margin = float(margin)
        self.aux_keys = (center_key, radius_key, height_key)

    def forward(self, x, xd, aux):
        trail = x.shape[1:]
        r = aux[self.radius_key].reshape(trail)
        D, gD, curv = cylinder_distance(
            x, aux[self.center_key], r, aux[self.height_key].reshape(trail), xd
        )
        s = r + self.margin
        y = (D - self.margin) / s
        return y.unsqueeze(0), (gD / s).unsqueeze(0), (curv / s).unsqueeze(0)

    def __repr__(self) -> str:
        return f"CylinderDistanceMap({self.center_key!r}, margin={self.margin})"


class PandaFloorMap(TaskMap):
    """Normalised heights of the control-point spheres above the floor.

    ``y_i = (z_i - rho_i) / scale`` (0 at contact of sphere ``i`` with the floor ``z = 0``), from
    the shared kinematics (:class:`SharedPandaFK`); Jacobian ``J_i[z] / scale``, curvature
    ``(Jdot_i qd)[z] / scale``. With ``index=None`` all 24 heights (a 24-D map); with an index the
    1-D height of that sphere (one edge of the unrolled tree's ``floor{i}`` nodes).

    Args:
        fk: The shared kinematics (a private one if ``None``).
        scale: Normalising length, m (> 0).
        index: Control point ``i`` (0..23), or ``None`` for all of them.
    """

    in_dim = panda.N_JOINTS

    def __init__(
        self, fk: SharedPandaFK | None = None, scale: float = 0.1, index: int | None = None
    ):
        if not scale > 0:
            raise ShapeError(f"PandaFloorMap: scale must be > 0, got {scale!r}")
        if index is not None and not 0 <= index < N_CONTROL_POINTS:
            raise ShapeError(
                f"PandaFloorMap: index must lie in [0, {N_CONTROL_POINTS}) or be None, got {index!r}"
            )
        self.fk = fk if fk is not None else SharedPandaFK()
        self.scale = float(scale)
        self.index = index
        self.out_dim = N_CONTROL_POINTS if index is None else 1
        self._radii: dict = {}

    def heights(self, x: Tensor, xd: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """All 24 heights of the dims-first ``x, xd (7, B)``: ``y (24, B)``, ``J (24, 7, B)``,
        ``Jdot_qd (24, B)``."""
        p, J, Jd = self.fk(x, xd)  # (3, 25, B), (3, 7, 25, B), (3, 25, B)
        radii = cached(
            self._radii,
            (x.dtype, x.device),
            lambda: torch.tensor(
                panda.CONTROL_POINT_RADII, dtype=x.dtype, device=x.device
            ).unsqueeze(-1),
        )
        s = scalar(self.scale, x)
        return (p[2, 1:] - radii) / s, J[2, :, 1:].transpose(0, 1) / s, Jd[2, 1:] / s

    def forward(self, x, xd, aux):
        y, J, Jd = self.heights(x, xd)
        if self.index is None:
            return y, J, Jd
        i = self.index
        return y[i : i + 1], J[i : i + 1], Jd[i : i + 1]

    def __repr__(self) -> str:
        at = "" if self.index is None else f", index={self.index}"
        return f"PandaFloorMap(scale={self.scale}{at})"


def unrolled_tree(
    n_obstacles: int,
    attractor_weight: Weight | None,
    cp_weights: list[Weight | None],
    leaves: dict | None = None,
) -> FrankaTree:
    """The Franka tree with one edge per control point, obstacle, floor sphere and joint limit."""
    p = {**EXPERT_LEAVES, **(leaves or {})}
    n = panda.N_JOINTS
    fk = SharedPandaFK()
    root = Node("root", n)
    ee = root.add(Node("ee", 3), PandaPointMap(0, fk))
    ee.add(
        Node("attractor", 3, GoalAttractor(3, **p["attractor"])),
        TranslationMap(3, "goal"),
        weight=attractor_weight,
    )
    for j in range(n):
        for side, limit in (("upper", panda.JOINT_UPPER[j]), ("lower", panda.JOINT_LOWER[j])):
            root.add(
                Node(f"joint{j}_{side}", 1, JointLimit(**p["joint_limit"])),
                JointLimitMap(n, j, limit, side),
            )
    for i in range(N_CONTROL_POINTS):
        cp = root.add(Node(f"cp{i}", 3), PandaPointMap(1 + i, fk))
        core = cp_weights[i]
        for k in range(n_obstacles):
            keys = obstacle_keys(k)
            dmap = CylinderDistanceMap(
                keys[OBSTACLE_CENTER],
                keys[OBSTACLE_RADIUS],
                keys[OBSTACLE_HEIGHT],
                panda.CONTROL_POINT_RADII[i],
            )
            cp.add(
                Node(f"cp{i}_obstacle{k}", 1, CollisionAvoidance(**p["obstacle"])),
                dmap,
                weight=None if core is None else ObstacleBoundWeight(core, k),
            )
    fl = dict(p["floor"])
    scale = fl.pop("scale")
    for i in range(N_CONTROL_POINTS):
        root.add(Node(f"floor{i}", 1, CollisionAvoidance(**fl)), PandaFloorMap(fk, scale, index=i))
    root.add(Node("damper", n, damper_leaf(p["damper"])), IdentityMap(n))
    root.add(Node("identity", n, IdentityMetric(n, **p["identity"])), IdentityMap(n))
    return FrankaTree(root, aux_spec(n_obstacles), fk, None)


def unrolled_policy(name: str, seed: int = 0, n_obstacles: int = 1) -> RMPPolicy:
    """:func:`policies.tasks.franka.franka_policy` on the unrolled tree: the same weights drawn
    from the same generator (the same parameter values for a seed)."""
    if name == "expert":
        wa, wcp = expert_attractor_weight(), [expert_cp_weight(i) for i in range(N_CONTROL_POINTS)]
    elif name == "rmpfusion":
        g = torch.Generator().manual_seed(seed)
        wa = learner_attractor_weight(g)
        wcp = [learner_cp_weight(g) for _ in range(N_CONTROL_POINTS)]
    else:
        wa, wcp = ConstantWeight(1.0), [ConstantWeight(1.0) for _ in range(N_CONTROL_POINTS)]
    return RMPPolicy(
        unrolled_tree(n_obstacles, wa, wcp),
        obs_adapter,
        name=name,
        env_id="rmp_envs/FrankaObstacle-v0",
        obs_keys=OBS_KEYS,
        config={"n_obstacles": n_obstacles},
    )
