"""The RMP-tree* of the Franka obstacle task (paper Sec. 4.2, Fig. 1b, Appendix D.2).

Tree (node names in quotes; every name is visible in ``evaluate(obs, nodes=True)``)::

    "root" q (7)
     |-- PandaPointMap(ee) --> "ee" (3)
     |     `-- TranslationMap(goal), w_a(ee, goal) --> "attractor" (3): GoalAttractor
     |-- JointLimitMap(j, upper) --> "joint{j}_upper" (1): JointLimit         j = 0..6
     |-- JointLimitMap(j, lower) --> "joint{j}_lower" (1): JointLimit
     |-- PandaPointMap(cp_i) --> "cp{i}" (3)                                   i = 0..23
     |     `-- cylinder distance, w_i(cp_i, obstacle k) --> "cp{i}_obstacle{k}" (1): CollisionAvoidance
     |-- PandaFloorMap --> "floor" (24): DiagonalBarrier        heights of the 24 spheres
     |-- IdentityMap --> "damper" (7): JointSpeedLimit           inertia/damping growing with speed
     `-- IdentityMap --> "identity" (7): IdentityMetric

* ``ee`` and ``cp{i}`` are the points of :func:`policies.panda.panda_points` (the MuJoCo site ``ee``
  and the centres of the collision spheres). Their task maps are :class:`PandaPointMap` objects
  that share one :class:`SharedPandaFK`: within one evaluation of a :class:`FrankaTree` the forward
  kinematics of all 25 points (positions, Jacobians, curvature terms) are computed once and each
  map returns its slice. Outside a tree evaluation a map computes the kinematics itself.
* The distance space ``cp{i}_obstacle{k}`` is RMPflow's normalised distance
  ``(D - rho_i) / (r_k + rho_i)`` of control point ``i``'s sphere (radius ``rho_i``) to obstacle
  ``k``'s upright cylinder of FINITE height (:class:`CylinderDistanceMap`, ``D`` the C2 distance
  of :func:`cylinder_distance` to the solid cylinder with its top rim filleted, radius
  :data:`CYLINDER_FILLET` = 2 cm), so 0 is contact. Beside the cylinder this is exactly
  ``SphereDistanceMap(3, axes=(0, 1))`` (the infinite cylinder, ``|P (cp_i - c_k)| / (r_k + rho_i) - 1``);
  above its top it lets the arm pass over it. With the infinite cylinder the expert reached only
  about 40 % of the goals in 10 s (it had to swing the whole arm around the virtual column);
  ``build_tree(..., finite_height=False)`` keeps that variant.
* ``floor``: one 24-D node, the normalised heights ``(z_i - rho_i) / 0.1 m`` of the control-point
  spheres above the floor (:class:`PandaFloorMap`), with a diagonal barrier
  (:class:`policies.limits.DiagonalBarrier`, CollisionAvoidance's form per sphere). Without it a
  low goal with three cylinders let the expert put its hand on the floor (a collision).
* ``damper``: :class:`policies.limits.JointSpeedLimit`, a joint-space inertia and damping that
  grow with the joint speeds relative to Franka's velocity limits, and an inertia at rest
  inversely proportional to each joint's acceleration limit: what keeps the expert inside the
  env's acceleration bounds (:data:`EXPERT_LEAVES`).
* Weights: ``w_a`` on ``ee -> attractor`` is a function of the ee position and the goal;
  ``w_i`` on ``cp{i} -> cp{i}_obstacle{k}`` is a function of the control point position and obstacle
  ``k``'s geometry (and, for the learner, the goal). The function of control point ``i`` is SHARED by
  all obstacles ``k``: one core weight (its parameters) per control point, bound to obstacle ``k``'s
  auxiliary keys by a parameter-free :class:`ObstacleBoundWeight` on each edge. A tree for more
  cylinders therefore has exactly the parameters of the one-obstacle tree (train with one, run with
  many). (One literal ``Weight`` object on all ``k`` edges is not possible: it would not know which
  obstacle its edge belongs to.) Joint-limit and floor edges and the root-native damper / identity
  metric carry no weight (constant 1): the paper's figure puts weight functions only where the subtask
  inertia is uncertain, and a joint-limit barrier should never be switched off by a learned weight.
* Every distance a weight uses is computed inside the tree from its parent configuration; the
  observation's ``ee``, ``goal_distance`` and ``obstacle_distance`` are never read by the tree.

Auxiliary (static task) state, built from the observation by :func:`obs_adapter`: ``goal`` ``(3,)``,
``obstacle{k}_center`` ``(2,)`` (x, y), ``obstacle{k}_radius`` ``()``, ``obstacle{k}_height``
``()`` (m).

Expert weights (hand-designed, hidden from the learner, closed-form gradients):

* ``w_a = 3 - exp(-|ee - goal|^2 / (2 * 0.5^2))``: 2 at the goal, 3 far away. It grows AWAY from the
  goal on purpose: through ``Phi_a grad w_a`` in the reshaped potential ``w_a Phi_a`` a weight that
  grew towards the goal would create a spurious minimum ring around it.
* ``w_i = b_i + exp(-d / 0.05)`` with ``d`` the clearance of sphere ``i`` to the finite cylinder
  (m, :func:`cylinder_distance`) and ``b_i`` = 1 on the hand and wrist (links 6-7), 0.5 on the forearm (link 5), 0.25 on links
  1-4: obstacle avoidance is emphasised close to the cylinder and on the parts that go near it.

Leaf parameters (:data:`EXPERT_LEAVES`, shared by expert and learner) are documented there.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping, Sequence

import torch
from torch import Tensor

from policies import panda
from policies.limits import DiagonalBarrier, JointSpeedLimit
from policies.point2d import GoalProximityWeight
from policies.rmp import (
    CollisionAvoidance,
    Features,
    GoalAttractor,
    IdentityMap,
    IdentityMetric,
    JointLimit,
    JointLimitMap,
    MLPWeight,
    Node,
    RMPOutput,
    RMPTree,
    ShapeError,
    SphereDistanceMap,
    TaskMap,
    TranslationMap,
    Weight,
)
from policies.rmp_policy import RMPPolicy

__all__ = [
    "EXPERT_LEAVES",
    "OBS_DIMS",
    "OBS_KEYS",
    "CylinderProximityWeight",
    "FrankaTree",
    "ObstacleBoundWeight",
    "PandaPointMap",
    "SharedPandaFK",
    "aux_spec",
    "build_tree",
    "franka_policy",
    "obs_adapter",
    "obs_dims",
]

#: Observation keys the RMP policies read (the tree never reads ``ee`` / ``*_distance``).
OBS_KEYS = ("q", "qd", "goal", "obstacles")


def obs_dims(n_obstacles: int = 1) -> dict[str, tuple[int, ...]]:
    """Observation key -> per-sample shape, the input of the MLP baselines (flattened, in order).

    Everything the env observes: the state, the static task (goal, obstacles) and the auxiliary
    distances of the paper's learner-un ("state + aux": ``ee``, ``goal_distance``,
    ``obstacle_distance``), 26 numbers for one obstacle.
    """
    return {
        "q": (7,),
        "qd": (7,),
        "goal": (3,),
        "obstacles": (n_obstacles, 4),
        "ee": (3,),
        "goal_distance": (1,),
        "obstacle_distance": (1,),
    }


#: :func:`obs_dims` for the one-obstacle task (what ``make_policy`` uses for the MLP baselines).
OBS_DIMS = obs_dims(1)

N_CONTROL_POINTS = len(panda.CONTROL_POINT_LINKS)

#: Leaf parameters of the Franka tree (expert and learner).
#:
#: * ``attractor`` (GoalAttractor on ee - goal, m): force ``gain`` 8 far from the goal (a terminal
#:   ee speed of gain / eta = 2.3 m/s were it not for the other RMPs), ``alpha`` 5 1/m (spring
#:   gain * alpha / w_u = 20 s^-2 at the goal), ``eta`` 3.5 1/s damping per unit metric, metric
#:   ``w_u`` 2 at the goal to ``w_l`` 1 over ``sigma`` 0.1 m. A large ``w_u`` would make the
#:   final approach crawl (the acceleration is grad Phi / w). ``eta`` was 5: with it, 3 of 5
#:   tasks that missed in 10 s (sliding slowly along the cylinder's barrier) reached the goal in
#:   30 s; 3.5 lets them arrive in time.
#: * ``obstacle`` (CollisionAvoidance on the normalised cylinder distance): metric floor
#:   ``epsilon`` 0.05 (small, so that sliding along the cylinder is not smothered), repulsion
#:   ``alpha`` 1e-4, damping ``eta`` 0.5 per unit metric.
#: * ``joint_limit`` (JointLimit on the distance to each limit, rad): ``epsilon`` 0.1,
#:   ``alpha`` 1e-5 (acts only within about 0.2 rad of a limit), damping ``eta`` 1 per unit
#:   metric: a joint drifting into its limit is braked over a longer way (before: eps 0.02, no
#:   damping, and a bounce off the limit reached 1.05x joint 5's acceleration bound).
#: * ``floor`` (DiagonalBarrier on the 24 sphere heights / ``scale`` 0.1 m): as ``obstacle``.
#: * ``damper`` (JointSpeedLimit, ``s_j = qd_j / VELOCITY_LIMITS[j]``): inertia at rest
#:   ``metric * min(A) / A_j`` (0.25 on joint 2, the lowest acceleration limit A_j = 7.5 rad/s^2,
#:   down to 0.094 on joints 6-7), growing by ``metric_gain`` 1 * s^2 (M by 2 s^2); damping
#:   ``damping`` 0.5 + ``damping_gain`` 2 * s^2 (1/s). ``identity``: root metric ``scale`` 0.25.
#:
#: Why: the old expert (a scalar damper 0.5 and the identity metric 0.25 only) left the bounds on
#: ~5 % of the tasks, worst 1.57x on joint 2: at the start, where the attractor's full force acts on
#: an arm at rest (the pull on the shoulder, joint 2, against a metric of 0.25), and in the fast
#: part of the reach past the cylinder (curvature terms grow with speed^2). The heavier slow joints
#: take the first, the speed-dependent inertia the second; the goal pull is unchanged, so the
#: reach keeps its speed. ``python -m benchmarks.check_franka_expert`` (raw actions, nothing
#: clipped): largest |qdd_j| / A_j 0.86 on the 130 protocol tasks, 0.88 on 200 fresh ``reset``
#: tasks, <= 0.78 with 2 and 3 cylinders; no collision and no torque saturation anywhere; success
#: 126/130 protocol, 195/200 fresh, 20/20 and 19/20 on the 2- and 3-cylinder generalisation tasks.
#: The misses stall 0.08-0.25 m from a goal low (z 0.17-0.30 m) behind the cylinder, a forearm,
#: wrist or hand sphere (links 5-7) 5-6 cm from it: a local minimum of the reshaped potential
#: (the arm would have to swing around the cylinder; with eta 5, 4 of 9 such misses had come to
#: rest there after 30 s, the other 5 arrived late).
EXPERT_LEAVES: dict[str, dict[str, float]] = {
    "attractor": {"gain": 8.0, "alpha": 5.0, "eta": 3.5, "w_u": 2.0, "w_l": 1.0, "sigma": 0.1},
    "obstacle": {"epsilon": 0.05, "alpha": 1e-4, "eta": 0.5},
    "joint_limit": {"epsilon": 0.1, "alpha": 1e-5, "eta": 1.0},
    "floor": {"scale": 0.1, "epsilon": 0.05, "alpha": 1e-4, "eta": 0.5},
    "damper": {"damping": 0.5, "damping_gain": 2.0, "metric": 0.25, "metric_gain": 1.0},
    "identity": {"scale": 0.25},
}
LEARNER_HIDDEN = (16, 16)
OBSTACLE_HIDDEN = (8, 8)


# --------------------------------------------------------------------------------------------------
# Shared forward kinematics and the point maps
# --------------------------------------------------------------------------------------------------


class SharedPandaFK:
    """:func:`policies.panda.panda_points` computed once per tree evaluation for all point maps.

    Inside :meth:`scope` (entered by :meth:`FrankaTree.forward`), the first call for a given
    ``(q, qd)`` pair of tensor *objects* computes all 25 points and stores them; later calls with the
    same objects (same in-place version) return the stored result. The store is emptied when the
    outermost scope exits, so nothing outlives one evaluation and a new evaluation never sees old
    kinematics. Outside a scope every call computes afresh.
    """

    def __init__(self) -> None:
        self._depth = 0
        self._key: tuple | None = None
        self._value: tuple[Tensor, Tensor, Tensor] | None = None

    @contextlib.contextmanager
    def scope(self) -> Iterator[None]:
        """Cache the kinematics for the duration of one evaluation."""
        self._depth += 1
        try:
            yield
        finally:
            self._depth -= 1
            if self._depth == 0:
                self._key = self._value = None

    @staticmethod
    def _version(t: Tensor) -> int:
        try:
            return t._version
        except (AttributeError, RuntimeError):  # functorch wrappers may not expose it
            return -1

    def __call__(self, q: Tensor, qd: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(x (B, 25, 3), J (B, 25, 3, 7), Jdot_qd (B, 25, 3))`` of all points."""
        if self._depth:
            key = (q, qd, self._version(q), self._version(qd))
            k = self._key
            if k is not None and k[0] is q and k[1] is qd and k[2:] == key[2:]:
                return self._value
            value = panda.panda_points(q, qd)
            self._key, self._value = key, value
            return value
        return panda.panda_points(q, qd)


class PandaPointMap(TaskMap):
    """``y = p_i(q)``: the world position of Panda point ``i`` (:data:`policies.panda.POINT_NAMES`).

    Closed form (Jacobian and curvature from :func:`policies.panda.panda_points`), shared through a
    :class:`SharedPandaFK`.

    Args:
        index: Point index, 0 = ``ee``, ``1 + i`` = ``cp{i}``.
        fk: The shared kinematics (a private one if ``None``).
    """

    in_dim = panda.N_JOINTS
    out_dim = 3

    def __init__(self, index: int, fk: SharedPandaFK | None = None):
        if not 0 <= index < len(panda.POINT_NAMES):
            raise ShapeError(
                f"PandaPointMap: index must lie in [0, {len(panda.POINT_NAMES)}), got {index}"
            )
        self.index = index
        self.fk = fk if fk is not None else SharedPandaFK()

    def forward(self, x, xd, aux):
        p, J, Jd = self.fk(x, xd)
        i = self.index
        return p[:, i], J[:, i], Jd[:, i]

    def __repr__(self) -> str:
        return f"PandaPointMap({panda.POINT_NAMES[self.index]!r})"


#: Fillet radius of the cylinders' top rim in the expert's and learner's distance (m), see
#: :func:`cylinder_distance`.
CYLINDER_FILLET = 0.02


def _fillet_square(t: Tensor, fillet: float) -> tuple[Tensor, Tensor, Tensor]:
    """``Q(t)`` with ``Q'``, ``Q''``: 0 for ``t <= 0``, ``t^2`` for ``t >= fillet``, C2 between.

    On ``(0, fillet)``, ``Q = fillet^2 P(t / fillet)`` with ``P(u) = 3u^3 - 3u^4 + u^5``, the
    quintic with ``P(0) = P'(0) = P''(0) = 0``, ``P(1) = 1``, ``P'(1) = 2``, ``P''(1) = 2``;
    ``P'`` and ``P''`` are positive on ``(0, 1)`` (their quadratic factors have no real roots), so
    ``Q`` is increasing and convex.
    """
    u = (t / fillet).clamp(0.0, 1.0)
    u2 = u * u
    P = u2 * u * (3.0 + u * (u - 3.0))
    dP = u2 * (9.0 + u * (5.0 * u - 12.0))
    ddP = u * (18.0 + u * (20.0 * u - 36.0))
    far = t >= fillet
    Q = torch.where(far, t * t, fillet * fillet * P)
    dQ = torch.where(far, 2.0 * t, fillet * dP)
    ddQ = torch.where(far, torch.full_like(t, 2.0), ddP)
    return Q, dQ, ddQ


def cylinder_distance(
    x: Tensor,
    center: Tensor,
    radius: Tensor,
    height: Tensor,
    xd: Tensor | None = None,
    fillet: float = CYLINDER_FILLET,
) -> tuple[Tensor, Tensor, Tensor | None]:
    """C2 distance from points to upright cylinders on the floor with a filleted top rim.

    With the radial excess ``a = |x_xy - c| - r`` and the height excess ``b = x_z - h`` (both
    shifted by the fillet radius ``f``: ``a' = a + f``, ``b' = b + f``)::

        D = sqrt(Q(a') + Q(b')) - f,      Q(t) = 0 (t <= 0), t^2 (t >= f), C2 quintic between

    (:func:`_fillet_square`). This is exactly the Euclidean distance to the solid cylinder beside
    it (``b <= -f``: ``D = a``) and above its top disc (``a <= -f``: ``D = b``), and beyond the rim
    (``a, b >= 0``) the distance to the cylinder whose rim is rounded with radius ``f``. Near the
    rim the level sets are rounded, so ``D`` is C2 everywhere outside the cylinder (C1 with a
    curvature jump of ``1/a`` across ``b = 0`` for the sharp rim, which made ``V`` kink). The body
    ``D <= 0`` lies inside the true cylinder: at the rim edge itself ``D = (sqrt 2 - 1) f``
    (8.3 mm for the default ``f = 0.02`` m), everywhere else the difference is smaller. The floor
    (``z = 0``) is not part of this distance. Deep inside (``a, b <= -f``) ``D = -f`` with a zero
    gradient (the envs terminate on contact long before).

    Any leading shape ``(...)``: the grouped tree calls it on ``(B, 24, K)`` rows.

    Args:
        x: Points ``(..., 3)``, m.
        center: Axes ``(..., 2)`` (x, y), m.
        radius: ``(...)``, m.
        height: ``(...)``, m.
        xd: Point velocities ``(..., 3)`` for the curvature term, or ``None``.
        fillet: Fillet radius ``f`` of the rim, m (> 0).

    Returns:
        ``D (...)``, ``grad D (..., 3)`` and ``d^2 D [xd, xd] (...)`` (``None`` without ``xd``).
    """
    tiny = torch.finfo(x.dtype).tiny
    e = x[..., :2] - center
    rho = e.norm(dim=-1).clamp_min(tiny)
    u = e / rho.unsqueeze(-1)
    a = rho - radius + fillet
    b = x[..., 2] - height + fillet
    Qa, dQa, ddQa = _fillet_square(a, fillet)
    Qb, dQb, ddQb = _fillet_square(b, fillet)
    Ds = torch.sqrt(Qa + Qb).clamp_min(tiny)
    D = Ds - fillet
    ga, gb = 0.5 * dQa / Ds, 0.5 * dQb / Ds
    grad = torch.cat((ga.unsqueeze(-1) * u, gb.unsqueeze(-1)), -1)
    if xd is None:
        return D, grad, None
    vxy, vz = xd[..., :2], xd[..., 2]
    adot = (u * vxy).sum(-1)
    add = ((vxy * vxy).sum(-1) - adot * adot) / rho  # d^2 a [v, v]; d^2 b [v, v] = 0
    Sdot = dQa * adot + dQb * vz
    Sdd = ddQa * adot * adot + dQa * add + ddQb * vz * vz
    Dsdot = 0.5 * Sdot / Ds
    curv = (0.5 * Sdd - Dsdot * Dsdot) / Ds
    return D, grad, curv


class CylinderDistanceMap(TaskMap):
    """Normalised distance from a sphere to an upright cylinder of finite height on the floor.

    ``y = (D - margin) / (r + margin)`` with ``D`` the C2 distance of :func:`cylinder_distance`
    (the cylinder with its top rim filleted, radius :data:`CYLINDER_FILLET`): RMPflow's
    normalised distance, 0 at contact of the sphere, and beside the cylinder (more than the
    fillet radius below its top) exactly :class:`~policies.rmp.SphereDistanceMap` with
    ``axes=(0, 1)``. Closed-form Jacobian and curvature, continuous everywhere outside the cylinder.

    Args:
        center_key: Auxiliary key of the centre ``(B, 2)`` (x, y), m.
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
        lead = x.shape[:-1]
        r = aux[self.radius_key].reshape(lead)
        D, gD, curv = cylinder_distance(
            x, aux[self.center_key], r, aux[self.height_key].reshape(lead), xd
        )
        s = r + self.margin
        y = (D - self.margin) / s
        J = (gD / s.unsqueeze(-1)).unsqueeze(-2)
        return y.unsqueeze(-1), J, (curv / s).unsqueeze(-1)

    def __repr__(self) -> str:
        return f"CylinderDistanceMap({self.center_key!r}, margin={self.margin})"


class PandaFloorMap(TaskMap):
    """Normalised heights of the 24 control-point spheres above the floor, one 24-D node.

    ``y_i = (z_i - rho_i) / scale`` (0 at contact of sphere ``i`` with the floor ``z = 0``), from
    the shared kinematics (:class:`SharedPandaFK`); Jacobian ``J_i[z] / scale``.

    Args:
        fk: The shared kinematics (a private one if ``None``).
        scale: Normalising length, m (> 0).
    """

    in_dim = panda.N_JOINTS
    out_dim = len(panda.CONTROL_POINT_LINKS)

    def __init__(self, fk: SharedPandaFK | None = None, scale: float = 0.1):
        if not scale > 0:
            raise ShapeError(f"PandaFloorMap: scale must be > 0, got {scale!r}")
        self.fk = fk if fk is not None else SharedPandaFK()
        self.scale = float(scale)

    def forward(self, x, xd, aux):
        p, J, Jd = self.fk(x, xd)
        radii = torch.tensor(panda.CONTROL_POINT_RADII, dtype=x.dtype, device=x.device)
        s = self.scale
        return (p[..., 1:, 2] - radii) / s, J[..., 1:, 2, :] / s, Jd[..., 1:, 2] / s

    def __repr__(self) -> str:
        return f"PandaFloorMap(scale={self.scale})"


class FrankaTree(RMPTree):
    """An :class:`~policies.rmp.RMPTree` whose evaluation shares one Panda FK among its point maps."""

    def __init__(self, root: Node, aux_spec: Mapping[str, tuple[int, ...]], fk: SharedPandaFK):
        super().__init__(root, aux_spec)
        self.fk = fk

    def forward(self, q, qd, aux=None, *, nodes: bool = False) -> RMPOutput:
        with self.fk.scope():
            return super().forward(q, qd, aux, nodes=nodes)

    evaluate = forward


# --------------------------------------------------------------------------------------------------
# Weights
# --------------------------------------------------------------------------------------------------

#: Generic auxiliary keys a per-control-point core weight reads (bound to obstacle k on each edge).
OBSTACLE_CENTER, OBSTACLE_RADIUS, OBSTACLE_HEIGHT = (
    "obstacle_center",
    "obstacle_radius",
    "obstacle_height",
)


def _obstacle_keys(k: int) -> dict[str, str]:
    return {
        OBSTACLE_CENTER: f"obstacle{k}_center",
        OBSTACLE_RADIUS: f"obstacle{k}_radius",
        OBSTACLE_HEIGHT: f"obstacle{k}_height",
    }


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
        self.mapping = {g: a for g, a in _obstacle_keys(k).items() if g in core.aux_keys}
        self.aux_keys = tuple(self.mapping.get(key, key) for key in core.aux_keys)
        self.in_dim = core.in_dim

    def value_and_grad(self, x, aux):
        sub = {key: aux[self.mapping.get(key, key)] for key in self.core.aux_keys}
        return self.core.value_and_grad(x, sub)

    def extra_repr(self) -> str:
        return f"k={self.k}"


class CylinderProximityWeight(Weight):
    """Expert weight ``w = base + amp * exp(-d / length)``, ``d = D(x) - margin``.

    ``d`` is the clearance (m) of a sphere of radius ``margin`` at ``x`` (3-D, any leading shape)
    to the upright cylinder (centre, radius, height from the auxiliary state;
    :func:`cylinder_distance`), computed from ``x``; closed-form gradient.
    """

    in_dim = 3

    def __init__(self, base: float, amp: float, length: float, margin: float = 0.0):
        super().__init__()
        self.base, self.amp, self.length, self.margin = base, amp, length, margin
        self.aux_keys = (OBSTACLE_CENTER, OBSTACLE_RADIUS, OBSTACLE_HEIGHT)

    def value_and_grad(self, x, aux):
        lead = x.shape[:-1]
        D, gD, _ = cylinder_distance(
            x,
            aux[OBSTACLE_CENTER],
            aux[OBSTACLE_RADIUS].reshape(lead),
            aux[OBSTACLE_HEIGHT].reshape(lead),
        )
        g = torch.exp(-(D - self.margin) / self.length)
        return self.base + self.amp * g, (-self.amp / self.length) * g.unsqueeze(-1) * gD

    def extra_repr(self) -> str:
        return f"base={self.base}, amp={self.amp}, length={self.length}, margin={self.margin}"


class CylinderFeatures(Features):
    """:class:`~policies.rmp.Features` plus the clearance ``D(x)`` to the bound obstacle's finite
    cylinder (:func:`cylinder_distance`, m), appended last with its gradient."""

    def __init__(self, dim: int, **kwargs):
        super().__init__(dim, **kwargs)
        self.size += 1
        self.aux_keys = tuple(
            dict.fromkeys((*self.aux_keys, OBSTACLE_CENTER, OBSTACLE_RADIUS, OBSTACLE_HEIGHT))
        )

    def __call__(self, x, aux):
        z, J = super().__call__(x, aux)
        B = x.shape[0]
        D, gD, _ = cylinder_distance(
            x,
            aux[OBSTACLE_CENTER],
            aux[OBSTACLE_RADIUS].reshape(B),
            aux[OBSTACLE_HEIGHT].reshape(B),
        )
        return torch.cat((z, D[:, None]), -1), torch.cat((J, gD[:, None]), 1)


def _expert_cp_weight(i: int) -> Weight:
    link = panda.CONTROL_POINT_LINKS[i]
    base = 1.0 if link >= 6 else 0.5 if link == 5 else 0.25
    return CylinderProximityWeight(base, 1.0, 0.05, margin=panda.CONTROL_POINT_RADII[i])


def _expert_attractor_weight() -> Weight:
    return GoalProximityWeight(base=3.0, amp=-1.0, length=0.5)


def _learner_attractor_weight(g: torch.Generator) -> Weight:
    feats = Features(3, aux_keys=["goal"], aux_sizes={"goal": 3}, distances=[("goal", None, None)])
    return MLPWeight(feats, hidden=LEARNER_HIDDEN, generator=g, floor=1e-2)


def _learner_cp_weight(g: torch.Generator) -> Weight:
    keys = ["goal", OBSTACLE_CENTER, OBSTACLE_RADIUS, OBSTACLE_HEIGHT]
    sizes = {"goal": 3, OBSTACLE_CENTER: 2, OBSTACLE_RADIUS: 1, OBSTACLE_HEIGHT: 1}
    feats = CylinderFeatures(
        3, aux_keys=keys, aux_sizes=sizes, distances=[(OBSTACLE_CENTER, OBSTACLE_RADIUS, (0, 1))]
    )
    return MLPWeight(feats, hidden=OBSTACLE_HIDDEN, generator=g, floor=1e-2)


# --------------------------------------------------------------------------------------------------
# Tree, adapter, policy
# --------------------------------------------------------------------------------------------------


def aux_spec(n_obstacles: int) -> dict[str, tuple[int, ...]]:
    """The tree's auxiliary state: ``goal (3,)`` and per obstacle centre (2,), radius, height."""
    spec: dict[str, tuple[int, ...]] = {"goal": (3,)}
    for k in range(n_obstacles):
        keys = _obstacle_keys(k)
        spec[keys[OBSTACLE_CENTER]] = (2,)
        spec[keys[OBSTACLE_RADIUS]] = ()
        spec[keys[OBSTACLE_HEIGHT]] = ()
    return spec


def obs_adapter(obs: Mapping[str, Tensor]) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
    """Batched observation tensors -> ``(q (B, 7), qd (B, 7), aux)`` of the Franka tree.

    Reads ``q``, ``qd``, ``goal`` ``(B, 3)`` and ``obstacles`` ``(B, n, 4)`` only.
    """
    obstacles = obs["obstacles"]
    if obstacles.ndim == 2:  # (B, 4): one obstacle per sample
        obstacles = obstacles[:, None]
    aux = {"goal": obs["goal"]}
    for k in range(obstacles.shape[1]):
        keys = _obstacle_keys(k)
        aux[keys[OBSTACLE_CENTER]] = obstacles[:, k, :2]
        aux[keys[OBSTACLE_RADIUS]] = obstacles[:, k, 2]
        aux[keys[OBSTACLE_HEIGHT]] = obstacles[:, k, 3]
    return obs["q"], obs["qd"], aux


def build_tree(
    n_obstacles: int,
    attractor_weight: Weight | None,
    cp_weights: Sequence[Weight | None],
    leaves: Mapping[str, Mapping[str, float]] | None = None,
    finite_height: bool = True,
) -> FrankaTree:
    """The Franka RMP-tree* (module docstring) with the given weights.

    Args:
        n_obstacles: Number of cylinders (>= 1).
        attractor_weight: Weight of the ``ee -> attractor`` edge.
        cp_weights: One core weight per control point (24), shared across obstacles.
        leaves: Leaf parameters; default :data:`EXPERT_LEAVES`.
        finite_height: Distance to the finite cylinder (:class:`CylinderDistanceMap`, default) or
            to the infinite one (:class:`~policies.rmp.SphereDistanceMap` on x, y).
    """
    if not isinstance(n_obstacles, int) or isinstance(n_obstacles, bool) or n_obstacles < 1:
        raise ShapeError(f"n_obstacles must be a positive int, got {n_obstacles!r}")
    if len(cp_weights) != N_CONTROL_POINTS:
        raise ShapeError(f"give {N_CONTROL_POINTS} control-point weights, got {len(cp_weights)}")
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
            keys = _obstacle_keys(k)
            margin = panda.CONTROL_POINT_RADII[i]
            c_key, r_key, h_key = (
                keys[OBSTACLE_CENTER],
                keys[OBSTACLE_RADIUS],
                keys[OBSTACLE_HEIGHT],
            )
            dmap = (
                CylinderDistanceMap(c_key, r_key, h_key, margin)
                if finite_height
                else SphereDistanceMap(
                    3, center_key=c_key, radius_key=r_key, margin=margin, axes=(0, 1)
                )
            )
            cp.add(
                Node(f"cp{i}_obstacle{k}", 1, CollisionAvoidance(**p["obstacle"])),
                dmap,
                weight=None if core is None else ObstacleBoundWeight(core, k),
            )
    fl = dict(p["floor"])
    scale = fl.pop("scale")
    root.add(
        Node("floor", N_CONTROL_POINTS, DiagonalBarrier(N_CONTROL_POINTS, **fl)),
        PandaFloorMap(fk, scale),
    )
    root.add(Node("damper", n, _damper_leaf(p["damper"])), IdentityMap(n))
    root.add(Node("identity", n, IdentityMetric(n, **p["identity"])), IdentityMap(n))
    return FrankaTree(root, aux_spec(n_obstacles), fk)


def _damper_leaf(p: Mapping[str, float]) -> JointSpeedLimit:
    """The root's speed-dependent inertia and damping (:data:`EXPERT_LEAVES` ``"damper"``)."""
    amax = panda.ACCELERATION_LIMITS
    metric = [p["metric"] * min(amax) / a for a in amax]
    return JointSpeedLimit(
        panda.N_JOINTS,
        velocity_limits=panda.VELOCITY_LIMITS,
        metric=metric,
        metric_gain=p["metric_gain"],
        damping=p["damping"],
        damping_gain=p["damping_gain"],
    )


def franka_policy(
    name: str, env_id: str, *, seed: int = 0, n_obstacles: int = 1, **kwargs
) -> RMPPolicy:
    """The Franka expert (``name="expert"``) or RMPfusion learner (``"rmpfusion"``).

    Args:
        name: ``"expert"`` or ``"rmpfusion"``.
        env_id: The env id (recorded in the policy).
        seed: Seed of the learner's initialisation (``torch.Generator().manual_seed(seed)``); the
            expert has no random parts and does not record it.
        n_obstacles: Number of cylinders of the task (the learner's parameters do not depend on it).

    Returns:
        An :class:`~policies.rmp_policy.RMPPolicy` (float32; ``.double()`` for float64).
    """
    if kwargs:
        raise TypeError(f"unexpected arguments {sorted(kwargs)} for {env_id}")
    if not isinstance(n_obstacles, int) or isinstance(n_obstacles, bool) or n_obstacles < 1:
        raise ValueError(f"n_obstacles must be a positive int, got {n_obstacles!r}")
    if name == "expert":
        wa = _expert_attractor_weight()
        wcp = [_expert_cp_weight(i) for i in range(N_CONTROL_POINTS)]
        config = {"n_obstacles": n_obstacles}
    elif name == "rmpfusion":
        g = torch.Generator().manual_seed(seed)
        wa = _learner_attractor_weight(g)
        wcp = [_learner_cp_weight(g) for _ in range(N_CONTROL_POINTS)]
        config = {"seed": seed, "n_obstacles": n_obstacles}
    else:
        raise ValueError(f"unknown Franka RMP policy {name!r}; use 'expert' or 'rmpfusion'")
    return RMPPolicy(
        build_tree(n_obstacles, wa, wcp),
        obs_adapter,
        name=name,
        env_id=env_id,
        obs_keys=OBS_KEYS,
        config=config,
    )
