"""The RMP-tree* of the Franka obstacle task (paper Sec. 4.2, Fig. 1b, Appendix D.2).

Tree (node names in quotes; every name is visible in ``evaluate(obs, nodes=True)``)::

    "root" q (7)
     |-- PandaPointMap(ee) --> "ee" (3)
     |     `-- TranslationMap(goal), w_a(ee, goal) --> "attractor" (3): GoalAttractor
     |-- JointLimitMap(j, upper) --> "joint{j}_upper" (1): JointLimit         j = 0..6
     |-- JointLimitMap(j, lower) --> "joint{j}_lower" (1): JointLimit
     |-- PandaPointMap(cp_i) --> "cp{i}" (3)                                   i = 0..23
     |     `-- cylinder distance, w_i(cp_i, obstacle k) --> "cp{i}_obstacle{k}" (1): CollisionAvoidance
     |-- PandaFloorMap(i) --> "floor{i}" (1): CollisionAvoidance   height of sphere i, i = 0..23
     |-- IdentityMap --> "damper" (7): JointSpeedLimit           inertia/damping growing with speed
     `-- IdentityMap --> "identity" (7): IdentityMetric

That is the unrolled reference (``build_tree(..., grouped=False)``). The default construction is
the same tree with stacked node groups (:mod:`policies.rmp.groups`), recorded per group with the
copy axes after the batch axis (``out.node("cp", i)``, ``out.node("cp_obstacle", i, k)``) and
every copy also under its unrolled name above (``out.nodes["cp3_obstacle0"]``)::

    "root" q (7)
     |-- PandaPointMap(ee) --> "ee" (3) --> "attractor" (3)                    as above
     |-- [group of 14] JointLimitGroupMap --> "joint_limit" (1): JointLimit    copy 2j upper, 2j+1 lower
     |-- [group of 24] PandaPointsGroupMap (ONE FK call) --> "cp" (3)          per copy: cp_margin
     |     `-- [nested group of K] CylinderGroupMap, stacked w --> "cp_obstacle" (1): CollisionAvoidance
     |-- "damper", "identity"                                                  as above

The 24 control-point weights are ONE stacked module (:func:`stack_cp_weights`, registered once as
``tree.cp_weights`` whatever K); :class:`FrankaTree` documents the state-dict layouts (converted
both ways on load) and the fused evaluation of the control-point group.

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
* ``floor{i}``: the normalised height ``(z_i - rho_i) / 0.1 m`` of control-point sphere ``i`` above
  the floor (:class:`PandaFloorMap`), each with a 1-D :class:`~policies.rmp.CollisionAvoidance`
  barrier; in the grouped tree ONE group of 24 copies (:class:`FloorGroupMap`, node ``"floor"``,
  the copies also recorded as ``floor{i}``). Without it a low goal with three cylinders let the
  expert put its hand on the floor (a collision). (The same barriers as one 24-D node with a
  diagonal metric, :class:`policies.limits.DiagonalBarrier`, give the same RMP but pull back a
  dense 24 x 24 metric: 27 % of the batch time.)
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
import re
from collections.abc import Iterator, Mapping, Sequence

import torch
from torch import Tensor, nn

from policies import panda
from policies.limits import JointSpeedLimit
from policies.panda import _mm
from policies.point2d import GoalProximityWeight
from policies.rmp import (
    CollisionAvoidance,
    ConstantWeight,
    Features,
    GoalAttractor,
    GroupMap,
    GroupWeight,
    IdentityMap,
    IdentityMetric,
    JointLimit,
    JointLimitMap,
    MLPWeight,
    NaturalRMP,
    Node,
    RMPOutput,
    RMPTree,
    ShapeError,
    SphereDistanceMap,
    TaskMap,
    TranslationMap,
    Weight,
    stacked_mlp,
)
from policies.rmp.algebra import cached, scalar
from policies.rmp_policy import RMPPolicy

__all__ = [
    "EXPERT_LEAVES",
    "INDUCTOR_OPTIONS",
    "OBS_DIMS",
    "OBS_KEYS",
    "ControlPointCoreWeights",
    "ControlPointMLPWeights",
    "ControlPointProximityWeights",
    "ControlPointWeights",
    "CylinderGroupMap",
    "CylinderProximityWeight",
    "FrankaTree",
    "JointLimitGroupMap",
    "ObstacleBoundWeight",
    "PandaPointMap",
    "PandaPointsGroupMap",
    "SharedPandaFK",
    "aux_spec",
    "build_tree",
    "convert_state_dict",
    "franka_policy",
    "obs_adapter",
    "obs_dims",
    "stack_cp_weights",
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
#: * ``floor`` (CollisionAvoidance on each of the 24 sphere heights / ``scale`` 0.1 m): as ``obstacle``.
#: * ``d_min`` 0.01 on the three barriers (normalised distance: ~1 mm from a cylinder or the floor,
#:   0.01 rad from a joint limit): below it the barrier is held at its value there
#:   (:class:`~policies.rmp.CollisionAvoidance`), so the float32 policy stays finite at and beyond
#:   contact. Without it, a state 40 um from the cylinder (reached by PPO's exploration) gave
#:   ``w = 4e13`` and NaN actions in float32, and a joint past its (soft) limit was pushed further
#:   out. The expert never comes that close (its recorded actions are unchanged to 1e-8).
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
#: reach keeps its speed. ``python -m tools.studies.check_franka_expert`` (raw actions, nothing
#: clipped): largest |qdd_j| / A_j 0.86 on the 130 protocol tasks, 0.88 on 200 fresh ``reset``
#: tasks, <= 0.78 with 2 and 3 cylinders; no collision and no torque saturation anywhere; success
#: 126/130 protocol, 195/200 fresh, 20/20 and 19/20 on the 2- and 3-cylinder generalisation tasks.
#: The misses stall 0.08-0.25 m from a goal low (z 0.17-0.30 m) behind the cylinder, a forearm,
#: wrist or hand sphere (links 5-7) 5-6 cm from it: a local minimum of the reshaped potential
#: (the arm would have to swing around the cylinder; with eta 5, 4 of 9 such misses had come to
#: rest there after 30 s, the other 5 arrived late).
EXPERT_LEAVES: dict[str, dict[str, float]] = {
    "attractor": {"gain": 8.0, "alpha": 5.0, "eta": 3.5, "w_u": 2.0, "w_l": 1.0, "sigma": 0.1},
    "obstacle": {"epsilon": 0.05, "alpha": 1e-4, "eta": 0.5, "d_min": 0.01},
    "joint_limit": {"epsilon": 0.1, "alpha": 1e-5, "eta": 1.0, "d_min": 0.01},
    "floor": {"scale": 0.1, "epsilon": 0.05, "alpha": 1e-4, "eta": 0.5, "d_min": 0.01},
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
        self._memo: dict[str, tuple] = {}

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
                self._memo.clear()

    @staticmethod
    def _version(t: Tensor) -> int:
        # No in-place updates inside one traced evaluation; inference tensors have no version
        # counter (reading it raises, which cost ~10 us per call, 16 calls per Franka predict).
        if torch.compiler.is_compiling() or t.is_inference():
            return -1
        try:
            return t._version
        except (AttributeError, RuntimeError):  # functorch wrappers may not expose it
            return -1

    def memo(self, name: str, tensors: tuple[Tensor, ...], fn):
        """``fn()``, stored under ``name`` for the given tensor objects within the scope (as the
        kinematics are; e.g. the cylinder distances shared by a group map and its weight)."""
        if not self._depth:
            return fn()
        versions = tuple(self._version(t) for t in tensors)
        hit = self._memo.get(name)
        if (
            hit is not None
            and all(a is b for a, b in zip(hit[0], tensors, strict=True))
            and hit[1] == versions
        ):
            return hit[2]
        value = fn()
        self._memo[name] = (tensors, versions, value)
        return value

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
    k = scalar  # the numbers as cached 0-d tensors (bitwise the same arithmetic)
    f = k(fillet, t)
    u = (t / f).clamp(0.0, 1.0)
    u2 = u * u
    P = u2 * u * (k(3.0, t) + u * (u - k(3.0, t)))
    dP = u2 * (k(9.0, t) + u * (k(5.0, t) * u - k(12.0, t)))
    ddP = u * (k(18.0, t) + u * (k(20.0, t) * u - k(36.0, t)))
    far = t >= f
    Q = torch.where(far, t * t, k(fillet * fillet, t) * P)
    dQ = torch.where(far, k(2.0, t) * t, f * dP)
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
    f = scalar(fillet, x)
    a = rho - radius + f
    b = x[..., 2] - height + f
    Qa, dQa, ddQa = _fillet_square(a, fillet)
    Qb, dQb, ddQb = _fillet_square(b, fillet)
    Ds = torch.sqrt(Qa + Qb).clamp_min(tiny)
    D = Ds - f
    half = scalar(0.5, x)
    ga, gb = half * dQa / Ds, half * dQb / Ds
    grad = torch.cat((ga.unsqueeze(-1) * u, gb.unsqueeze(-1)), -1)
    if xd is None:
        return D, grad, None
    vxy, vz = xd[..., :2], xd[..., 2]
    adot = (u * vxy).sum(-1)
    add = ((vxy * vxy).sum(-1) - adot * adot) / rho  # d^2 a [v, v]; d^2 b [v, v] = 0
    Sdot = dQa * adot + dQb * vz
    Sdd = ddQa * adot * adot + dQa * add + ddQb * vz * vz
    Dsdot = half * Sdot / Ds
    curv = (half * Sdd - Dsdot * Dsdot) / Ds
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
        """All 24 heights: ``y (B, 24)``, ``J (B, 24, 7)``, ``Jdot_qd (B, 24)``."""
        p, J, Jd = self.fk(x, xd)
        radii = cached(
            self._radii,
            (x.dtype, x.device),
            lambda: torch.tensor(panda.CONTROL_POINT_RADII, dtype=x.dtype, device=x.device),
        )
        s = scalar(self.scale, x)
        return (p[..., 1:, 2] - radii) / s, J[..., 1:, 2, :] / s, Jd[..., 1:, 2] / s

    def forward(self, x, xd, aux):
        y, J, Jd = self.heights(x, xd)
        if self.index is None:
            return y, J, Jd
        i = self.index
        return y[:, i : i + 1], J[:, i : i + 1], Jd[:, i : i + 1]

    def __repr__(self) -> str:
        at = "" if self.index is None else f", index={self.index}"
        return f"PandaFloorMap(scale={self.scale}{at})"


class FloorGroupMap(GroupMap):
    """The 24 sphere heights above the floor as ONE group map of 1-D copies: ``y (B, 24, 1)``,
    ``J (B, 24, 1, 7)``, ``Jdot_qd (B, 24, 1)`` (:class:`PandaFloorMap`, shared kinematics).

    Args:
        fk: The shared kinematics (a private one if ``None``).
        scale: Normalising length, m (> 0).
    """

    n = N_CONTROL_POINTS
    in_dim = panda.N_JOINTS
    out_dim = 1

    def __init__(self, fk: SharedPandaFK | None = None, scale: float = 0.1):
        self.heights = PandaFloorMap(fk, scale)

    def forward(self, x, xd, aux):
        y, J, Jd = self.heights.heights(x, xd)
        return y.unsqueeze(-1), J.unsqueeze(-2), Jd.unsqueeze(-1)


class FrankaTree(RMPTree):
    """An :class:`~policies.rmp.RMPTree` whose evaluation shares one Panda FK among its point maps.

    Args:
        root, aux_spec: As for :class:`~policies.rmp.RMPTree`.
        fk: The kinematics shared by the point maps (cached for one evaluation).
        cp_weights: The grouped tree's stacked control-point weights
            (:class:`ControlPointWeights`), registered here ONCE under ``cp_weights`` whatever the
            number of cylinders (the nested obstacle group only binds it); ``None`` for the
            unrolled tree or a tree without control-point weights.

    State dicts: the unrolled tree keeps one core per control point under
    ``weights.cp{i}->cp{i}_obstacle{k}.core.*`` (repeated for every ``k``, shared), the grouped
    tree the stacked ``cp_weights.weight{l} (24, out, in)`` / ``cp_weights.bias{l} (24, out)``.
    Each tree converts the other's layout when loading (:meth:`load_state_dict`; the repeated
    unrolled copies must agree), so checkpoints of either construction load into both, for any
    number of cylinders. :func:`convert_state_dict` does the same outside a tree.

    Fused evaluation: without recorded nodes, the grouped tree evaluates its control-point group
    (24 points, each with the nested group of K cylinder barriers) in one fused pass
    (:func:`_fused_cp_group`): the cylinder rows are pulled back straight to the root through
    ``j_ik = J_i^T grad y_ik`` (the 3x3 RMPs of the control points are never formed), with the same
    pullback* sums (``h`` included) as the generic group evaluation, which ``nodes=True`` and
    ``tree.fused = False`` use (tests compare the three: fused, generic grouped, unrolled).
    """

    def __init__(
        self,
        root: Node,
        aux_spec: Mapping[str, tuple[int, ...]],
        fk: SharedPandaFK,
        cp_weights: ControlPointWeights | None = None,
        *,
        grouped: bool = False,
        n_obstacles: int = 1,
    ):
        super().__init__(root, aux_spec)
        self.fk = fk
        self.grouped = bool(grouped)
        self.n_obstacles = int(n_obstacles)
        self.cp_weights = cp_weights
        self.fused = True
        self._cp_group = next((g for g in root.groups if _fusable_cp_group(g)), None)
        self._register_load_state_dict_pre_hook(self._convert_on_load)

    def forward(self, q, qd, aux=None, *, nodes: bool = False) -> RMPOutput:
        with self.fk.scope():
            return super().forward(q, qd, aux, nodes=nodes)

    evaluate = forward

    def _eval_group(self, g, x, xd, aux, record):
        if record is None and self.fused and g is self._cp_group:
            return _fused_cp_group(g, x, xd, aux)
        return super()._eval_group(g, x, xd, aux, record)

    def _convert_on_load(self, state_dict, prefix, *args) -> None:
        converted = convert_state_dict(
            {k[len(prefix) :]: v for k, v in state_dict.items() if k.startswith(prefix)},
            grouped=self.grouped,
            n_obstacles=self.n_obstacles,
        )
        for k in [k for k in state_dict if k.startswith(prefix)]:
            del state_dict[k]
        state_dict.update({prefix + k: v for k, v in converted.items()})


def _fusable_cp_group(g) -> bool:
    """The grouped control-point group as :func:`_build_tree` makes it (one nested group of 1-D
    leaves on a leafless 3-D template)."""
    c = g.child
    if not isinstance(g.group_map, PandaPointsGroupMap) or g.weight is not None:
        return False
    if c.leaf is not None or c.edges or len(c.groups) != 1:
        return False
    inner = c.groups[0]
    leaf = inner.child
    return (
        isinstance(inner.group_map, CylinderGroupMap)
        and leaf.leaf is not None
        and not leaf.edges
        and not leaf.groups
        and not getattr(leaf.leaf, "aux_keys", ())
    )


def _fused_cp_group(g, x: Tensor, xd: Tensor, aux: Mapping[str, Tensor]) -> NaturalRMP:
    """The control-point group's contribution to the root RMP, fused (see :class:`FrankaTree`).

    Exactly the two pullback* levels of the generic evaluation: level 1, the K barriers
    ``y_ik`` (``(B*24*K,)`` rows, Jacobian ``g_ik^T (1, 3)``, curvature ``c1_ik``) to control
    point ``i`` (velocity ``v_i``) with weights ``w_ik``, ``grad w_ik (3,)``::

        a_ik = w_ik (f_ik - M_ik c1_ik) - (v_i . grad w_ik) G_ik (g_ik . v_i)
        f_i = sum_k a_ik g_ik + L_ik grad w_ik,   M_i = sum_k w_ik M_ik g_ik g_ik^T  (G, B alike)

    and level 2, control point ``i`` (Jacobian ``J_i (3, 7)``, curvature ``c_i``, weight 1) to the
    root: ``f += J_i^T (f_i - M_i c_i)``, ``M += J_i^T M_i J_i``. With ``j_ik = J_i^T g_ik`` the
    root sums are ``M = sum_ik w_ik M_ik j_ik j_ik^T`` (one batched product for M, G and B) and
    ``f = sum_i J_i^T (sum_k (a_ik - w_ik M_ik (g_ik . c_i)) g_ik + L_ik grad w_ik)``.
    """
    B, P = x.shape[0], g.n
    stacked = g.stacked_aux(x, aux)
    y, J, c = g.group_map(x, xd, stacked)  # (B, P, 3), (B, P, 3, 7), (B, P, 3)
    n = x.shape[1]
    J2 = J.reshape(B, P * 3, n)  # a view when J is a slice of the FK's (B, 25, 3, n)
    v = _mm(J2, xd.unsqueeze(-1)).view(B, P, 3)
    R = B * P
    xr, vr = y.reshape(R, 3), v.reshape(R, 3)
    inner = g.child.groups[0]
    K = inner.n
    istacked = inner.stacked_aux(xr, g.row_aux(stacked))
    yo, Jo, co = inner.group_map(xr, vr, istacked)  # (R, K, 1), (R, K, 1, 3), (R, K, 1)
    gk = Jo.view(R, K, 3)
    yd = (gk * vr.unsqueeze(1)).sum(-1)  # (R, K)
    leaf = inner.child.leaf.evaluate(yo.reshape(R * K, 1), yd.reshape(R * K, 1), {})
    f = leaf.f.view(R, K)
    Ms = leaf.M.view(R, K)
    Gs = Ms if leaf.G is leaf.M else leaf.G.view(R, K)
    Bs = Gs if leaf.B is leaf.G else leaf.B.view(R, K)
    L, V, Phi = leaf.L.view(R, K), leaf.V.view(R, K), leaf.Phi.view(R, K)
    a = f - Ms * co.view(R, K)
    if inner.weight is not None:
        w, gw = inner.weight.value_and_grad(xr, istacked)
        a = w * a
        wM, wG, wB = w * Ms, w * Gs, w * Bs
        if gw is not None:
            a = a - (gw * vr.unsqueeze(1)).sum(-1) * Gs * yd
        L, V, Phi = w * L, w * V, w * Phi
    else:
        gw = None
        wM, wG, wB = Ms, Gs, Bs
    # level 2: j_ik = J_i^T g_ik, (B, P*K, n); on the FK's contiguous (B, 25, 3, n) Jacobians
    # with a zero row for the ee (J is their slice [:, 1:]; reshaping it to rows would copy it)
    Jf = g.group_map.fk(x, xd)[1]  # the kinematics of this evaluation (cached)
    if Jf.shape == (B, P + 1, 3, n) and Jf.is_contiguous():
        gp = torch.cat((gk.new_zeros(B, 1, K, 3), gk.view(B, P, K, 3)), 1).view(B * (P + 1), K, 3)
        j = _mm(gp, Jf.view(B * (P + 1), 3, n)).view(B, P + 1, K, n)[:, 1:]
        j = j.reshape(B, P * K, n)
    else:
        j = _mm(gk, J.reshape(R, 3, n)).view(B, P * K, n)
    alpha = a - wM * (gk * c.reshape(R, 1, 3)).sum(-1)  # (R, K)
    fi = (gk * alpha.unsqueeze(-1)).sum(1)  # (R, 3)
    if gw is not None:  # h's L grad w, with the unweighted L
        fi = fi + (gw * leaf.L.view(R, K, 1)).sum(1)
    fp = _mm(J2.transpose(1, 2), fi.view(B, P * 3, 1)).squeeze(-1)
    cols = [wM] + ([] if wG is wM else [wG]) + ([] if (wB is wG or wB is wM) else [wB])
    jT = j.transpose(1, 2).contiguous()  # (B, n, P*K)
    wts = torch.stack([cc.view(B, P * K) for cc in cols], 1).unsqueeze(2)  # (B, |cols|, 1, P*K)
    prods = _mm((wts * jT.unsqueeze(1)).view(B, len(cols) * n, P * K), j).split(n, 1)
    Mp = prods[0]
    Gp = Mp if wG is wM else prods[1]
    Bp = Gp if wB is wG else (Mp if wB is wM else prods[-1])
    return NaturalRMP(
        f=fp,
        M=Mp,
        G=Gp,
        B=Bp,
        L=L.view(B, -1).sum(1),
        V=V.view(B, -1).sum(1),
        Phi=Phi.view(B, -1).sum(1),
    )


_UNROLLED_KEY = re.compile(
    r"weights\.cp(\d+)->cp\1_obstacle(\d+)\.core\.layers\.(\d+)\.(weight|bias)"
)
_GROUPED_KEY = re.compile(r"cp_weights\.(weight|bias)(\d+)")


def convert_state_dict(
    state_dict: Mapping[str, Tensor], *, grouped: bool, n_obstacles: int = 1
) -> dict[str, Tensor]:
    """A Franka tree state dict (keys relative to the tree) in the grouped or unrolled layout.

    Args:
        state_dict: Keys of either layout (see :class:`FrankaTree`); other keys pass unchanged.
        grouped: Convert to the grouped layout (``True``) or to the unrolled one (``False``).
        n_obstacles: Cylinders of the target unrolled tree (its per-obstacle copies).

    Raises:
        ShapeError: When the unrolled copies of one control point's core differ, or the stacked
            tensors do not have 24 copies.
    """
    out: dict[str, Tensor] = {}
    unrolled: dict[tuple[str, int], dict[int, Tensor]] = {}  # (kind, layer) -> cp -> tensor
    seen: dict[tuple[str, int, int], Tensor] = {}
    stacked: dict[tuple[str, int], Tensor] = {}
    for key, v in state_dict.items():
        mu = _UNROLLED_KEY.fullmatch(key)
        mg = _GROUPED_KEY.fullmatch(key)
        if mu:
            i, _, layer, kind = int(mu[1]), int(mu[2]), int(mu[3]), mu[4]
            first = seen.setdefault((kind, layer, i), v)
            if first is not v and not torch.equal(first, v):
                raise ShapeError(
                    f"state dict: the copies of control point {i}'s weight differ in {key}; "
                    "the core is shared by the obstacles, so they must be equal"
                )
            unrolled.setdefault((kind, layer), {})[i] = first
        elif mg:
            stacked[(mg[1], int(mg[2]))] = v
        else:
            out[key] = v
    if grouped:
        for (kind, layer), per_cp in unrolled.items():
            if sorted(per_cp) != list(range(N_CONTROL_POINTS)):
                raise ShapeError(
                    f"state dict: layer {layer} {kind} has control points {sorted(per_cp)}, "
                    f"expected 0..{N_CONTROL_POINTS - 1}"
                )
            out[f"cp_weights.{kind}{layer}"] = torch.stack(
                [per_cp[i] for i in range(N_CONTROL_POINTS)]
            )
        for (kind, layer), v in stacked.items():
            out[f"cp_weights.{kind}{layer}"] = v
        return out
    for (kind, layer), v in stacked.items():
        if v.shape[0] != N_CONTROL_POINTS:
            raise ShapeError(
                f"state dict: cp_weights.{kind}{layer} must stack {N_CONTROL_POINTS} control "
                f"points, got shape {tuple(v.shape)}"
            )
        for i in range(N_CONTROL_POINTS):
            unrolled.setdefault((kind, layer), {})[i] = v[i]
    for (kind, layer), per_cp in unrolled.items():
        for i, v in per_cp.items():
            for k in range(n_obstacles):
                out[f"weights.cp{i}->cp{i}_obstacle{k}.core.layers.{layer}.{kind}"] = v
    return out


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
# Grouped construction: stacked maps and weights
# --------------------------------------------------------------------------------------------------

#: Per-copy constant of the control-point group: the sphere radius of control point ``i`` (m),
#: seen by the nested obstacle group as one value per row ``(B*24,)``.
CP_MARGIN = "cp_margin"


class PandaPointsGroupMap(GroupMap):
    """The 24 control points as ONE group map: ``y (B, 24, 3)``, ``J (B, 24, 3, 7)``,
    ``Jdot_qd (B, 24, 3)`` from one :func:`policies.panda.panda_points` call (shared with the
    ``ee`` map through :class:`SharedPandaFK`).

    Args:
        fk: The shared kinematics (a private one if ``None``).
    """

    n = N_CONTROL_POINTS
    in_dim = panda.N_JOINTS
    out_dim = 3

    def __init__(self, fk: SharedPandaFK | None = None):
        self.fk = fk if fk is not None else SharedPandaFK()

    def forward(self, x, xd, aux):
        p, J, Jd = self.fk(x, xd)
        return p[:, 1:], J[:, 1:], Jd[:, 1:]


class JointLimitGroupMap(GroupMap):
    """The 14 joint-limit distances as ONE group map, copy ``2j`` the upper limit of joint ``j``
    (``y = upper_j - q_j``), copy ``2j + 1`` its lower limit (``y = q_j - lower_j``): exactly
    the 14 :class:`~policies.rmp.JointLimitMap` of the unrolled tree, in that order.
    """

    in_dim = panda.N_JOINTS
    out_dim = 1

    def __init__(self):
        n = panda.N_JOINTS
        self.n = 2 * n
        sign = torch.tensor([-1.0, 1.0] * n, dtype=torch.float64)
        limit = torch.tensor(
            [v for j in range(n) for v in (panda.JOINT_UPPER[j], panda.JOINT_LOWER[j])],
            dtype=torch.float64,
        )
        J = torch.zeros(self.n, 1, n, dtype=torch.float64)
        J[torch.arange(self.n), 0, torch.arange(self.n) // 2] = sign
        self._consts = {"sign": sign, "limit": limit, "J": J}
        self._cache: dict = {}
        self.index = torch.arange(self.n) // 2

    def _const(self, x: Tensor) -> dict[str, Tensor]:
        def make() -> dict[str, Tensor]:
            c = {k: v.to(dtype=x.dtype, device=x.device) for k, v in self._consts.items()}
            c["index"] = self.index.to(x.device)
            return c

        return cached(self._cache, (x.dtype, x.device), make)

    def forward(self, x, xd, aux):
        c = self._const(x)
        B = x.shape[0]
        y = c["sign"] * (x.index_select(1, c["index"]) - c["limit"])  # (B, 14)
        return y.unsqueeze(-1), c["J"].expand(B, self.n, 1, x.shape[1]), x.new_zeros(B, self.n, 1)


def _cylinder_rows(x: Tensor, xd: Tensor | None, aux: Mapping[str, Tensor], K: int):
    """:func:`cylinder_distance` of the control-point rows ``x (R, 3)`` to the K cylinders
    (stacked aux ``(R, K, ...)``), evaluated on ``R*K`` flat rows: ``D (R, K)``,
    ``grad D (R, K, 3)``, curvature ``(R, K)`` or ``None``."""
    R = x.shape[0]
    xr = x.unsqueeze(1).expand(R, K, 3).reshape(R * K, 3)
    xdr = None if xd is None else xd.unsqueeze(1).expand(R, K, 3).reshape(R * K, 3)
    D, gD, curv = cylinder_distance(
        xr,
        aux[OBSTACLE_CENTER].reshape(R * K, 2),
        aux[OBSTACLE_RADIUS].reshape(R * K),
        aux[OBSTACLE_HEIGHT].reshape(R * K),
        xdr,
    )
    return D.view(R, K), gD.view(R, K, 3), None if curv is None else curv.view(R, K)


def _cylinder_cached(
    fk: SharedPandaFK | None, x: Tensor, xd: Tensor | None, aux: Mapping[str, Tensor], K: int
):
    """:func:`_cylinder_rows`, computed once per evaluation for the group map (with ``xd``) and
    the weight (without) of the nested obstacle group (through ``fk``'s scope)."""
    if fk is None:
        return _cylinder_rows(x, xd, aux, K)
    key = (x, aux[OBSTACLE_CENTER], aux[OBSTACLE_RADIUS], aux[OBSTACLE_HEIGHT])
    out = fk.memo("cylinder", key, lambda: _cylinder_rows(x, xd, aux, K))
    if xd is not None and out[2] is None:
        out = _cylinder_rows(x, xd, aux, K)
        fk.memo("cylinder", key, lambda: out)
    return out


class CylinderGroupMap(GroupMap):
    """The K cylinders of one control point as ONE (nested) group map.

    Parent: the control-point rows ``(R, 3)`` of the control-point group (``R = B*24``), each
    with its sphere radius ``cp_margin (R,)``; per-copy keys ``obstacle_center (R, K, 2)``,
    ``obstacle_radius (R, K)``, ``obstacle_height (R, K)``. Child ``k`` is the normalised distance
    ``(D - margin) / (r_k + margin)`` of :class:`CylinderDistanceMap` (``D`` from
    :func:`cylinder_distance`), or with ``finite_height=False`` of the infinite cylinder
    (:class:`~policies.rmp.SphereDistanceMap` on x, y).

    Args:
        n: Number of cylinders K.
        finite_height: Finite (default) or infinite cylinders.
        fk: The tree's :class:`SharedPandaFK`, whose evaluation scope shares the distances with
            the weight (:func:`_cylinder_cached`); ``None`` computes them here.
    """

    in_dim = 3
    out_dim = 1

    def __init__(self, n: int, finite_height: bool = True, fk: SharedPandaFK | None = None):
        self.n = int(n)
        self.finite_height = bool(finite_height)
        self.fk = fk
        self.aux_keys = (OBSTACLE_CENTER, OBSTACLE_RADIUS, OBSTACLE_HEIGHT, CP_MARGIN)

    def forward(self, x, xd, aux):
        R, K = x.shape[0], self.n
        if self.finite_height:
            D, gD, curv = _cylinder_cached(self.fk, x, xd, aux, K)
        else:  # the infinite cylinder: D = |P (x - c)| - r, P the projection on x, y
            e = x[:, None, :2] - aux[OBSTACLE_CENTER]  # (R, K, 2)
            rho = e.norm(dim=-1)
            u = e / rho.unsqueeze(-1)
            D = rho - aux[OBSTACLE_RADIUS]
            gD = torch.cat((u, x.new_zeros(R, K, 1)), -1)
            v = xd[:, None, :2]
            adot = (u * v).sum(-1)
            curv = ((v * v).sum(-1) - adot * adot) / rho
        m = aux[CP_MARGIN].unsqueeze(-1)  # (R, 1)
        s = aux[OBSTACLE_RADIUS] + m  # (R, K)
        y = (D - m) / s
        return y.unsqueeze(-1), (gD / s.unsqueeze(-1)).unsqueeze(2), (curv / s).unsqueeze(-1)


class ControlPointWeights(nn.Module):
    """Base of the stacked control-point weights of the grouped tree (:class:`FrankaTree`).

    One weight function per control point ``i`` (24), shared by the K cylinders, evaluated for
    all rows of the nested obstacle group at once: ``value_and_grad(x (B*24, 3), aux) ->
    (w (B*24, K), grad_x w (B*24, K, 3))``, with row ``b * 24 + i`` the control point ``i`` of
    sample ``b`` (the row layout of :mod:`policies.rmp.groups`) and aux as a nested group weight
    sees it (per-copy obstacle keys ``(B*24, K, ...)``, shared keys such as ``goal`` ``(B*24, ...)``).
    """

    n_points = N_CONTROL_POINTS
    aux_keys: tuple[str, ...] = (OBSTACLE_CENTER, OBSTACLE_RADIUS, OBSTACLE_HEIGHT)

    #: Whether :meth:`value_and_grad` reads the clearances ``D, grad D`` (``distance``).
    uses_distance = False

    def value_and_grad(
        self,
        x: Tensor,
        aux: Mapping[str, Tensor],
        distance: tuple[Tensor, Tensor] | None = None,
    ) -> tuple[Tensor, Tensor]:
        """``(w (B*24, K), grad_x w (B*24, K, 3))``; ``distance``: the clearances ``D (B*24, K)``
        and ``grad D (B*24, K, 3)`` of :func:`cylinder_distance` when already computed."""
        raise NotImplementedError


class ControlPointProximityWeights(ControlPointWeights):
    """The expert's 24 :class:`CylinderProximityWeight` stacked (no parameters):
    ``w_ik = base_i + amp * exp(-(D_ik - margin_i) / length)`` with per-point ``base`` and
    ``margin`` and a common ``amp`` and ``length`` (the formula of
    :meth:`CylinderProximityWeight.value_and_grad`, on the clearances ``D`` the nested group map
    already computed; ``tests/test_franka_tree.py`` checks it against the unrolled tree).

    Args:
        weights: The 24 per-point weights.
    """

    uses_distance = True

    def __init__(self, weights: Sequence[CylinderProximityWeight]):
        super().__init__()
        weights = list(weights)
        if len(weights) != N_CONTROL_POINTS or not all(
            isinstance(w, CylinderProximityWeight) for w in weights
        ):
            raise ShapeError(f"give {N_CONTROL_POINTS} CylinderProximityWeight objects")
        amps, lengths = {w.amp for w in weights}, {w.length for w in weights}
        if len(amps) != 1 or len(lengths) != 1:
            raise ShapeError(
                "ControlPointProximityWeights: the weights must share amp and length, got "
                f"amp {sorted(amps)}, length {sorted(lengths)}"
            )
        self.amp, self.length = amps.pop(), lengths.pop()
        self.base = tuple(float(w.base) for w in weights)
        self.margin = tuple(float(w.margin) for w in weights)
        self._consts: dict = {}

    def _per_point(self, x: Tensor) -> tuple[Tensor, Tensor]:
        return cached(
            self._consts,
            (x.dtype, x.device),
            lambda: tuple(
                torch.tensor(v, dtype=x.dtype, device=x.device).view(-1, 1)
                for v in (self.base, self.margin)
            ),
        )

    def value_and_grad(self, x, aux, distance=None):
        R = x.shape[0]
        K = aux[OBSTACLE_RADIUS].shape[1]
        B, P = R // N_CONTROL_POINTS, N_CONTROL_POINTS
        D, gD = distance if distance is not None else _cylinder_rows(x, None, aux, K)[:2]
        base, margin = self._per_point(x)  # (P, 1)
        g = torch.exp((D.view(B, P, K) - margin) * scalar(-1.0 / self.length, x))
        w = (base + scalar(self.amp, x) * g).view(R, K)
        return w, (g.view(R, K, 1) * scalar(-self.amp / self.length, x)) * gD


class ControlPointMLPWeights(ControlPointWeights):
    """The learner's 24 per-point :class:`~policies.rmp.MLPWeight` networks as ONE stacked
    network: parameters ``weight{l} (24, out, in)``, ``bias{l} (24, out)`` (the same count as the
    24 networks), applied to all rows with one batched matmul per layer
    (:func:`policies.rmp.stacked_mlp`), closed-form gradient.

    Features as :class:`CylinderFeatures` (in order): the point ``x (3)``, ``goal (3)``, the
    cylinder's centre (2), radius, height, the radial distance ``|x_xy - c| - r`` and the
    clearance ``D`` (:func:`cylinder_distance`).

    Args:
        weights: The 24 per-point MLP weights (their parameters are copied).
    """

    aux_keys = ("goal", OBSTACLE_CENTER, OBSTACLE_RADIUS, OBSTACLE_HEIGHT)
    uses_distance = True

    def __init__(self, weights: Sequence[MLPWeight]):
        super().__init__()
        weights = list(weights)
        if len(weights) != N_CONTROL_POINTS or not all(isinstance(w, MLPWeight) for w in weights):
            raise ShapeError(f"give {N_CONTROL_POINTS} MLPWeight objects")
        if not all(isinstance(w.features, CylinderFeatures) for w in weights):
            raise ShapeError("ControlPointMLPWeights: the networks must see CylinderFeatures")
        shapes = {tuple(tuple(p.shape) for p in w.parameters()) for w in weights}
        if len(shapes) != 1 or len({w.floor for w in weights}) != 1:
            raise ShapeError("ControlPointMLPWeights: the networks must share widths and floor")
        self.floor = weights[0].floor
        self.n_layers = len(weights[0].layers)
        for layer in range(self.n_layers):
            W = torch.stack([w.layers[layer].weight.detach() for w in weights]).clone()
            b = torch.stack([w.layers[layer].bias.detach() for w in weights]).clone()
            self.register_parameter(f"weight{layer}", nn.Parameter(W))
            self.register_parameter(f"bias{layer}", nn.Parameter(b))

    def value_and_grad(self, x, aux, distance=None):
        R = x.shape[0]
        K = aux[OBSTACLE_RADIUS].shape[1]
        B, P = R // N_CONTROL_POINTS, N_CONTROL_POINTS
        c, r, h = aux[OBSTACLE_CENTER], aux[OBSTACLE_RADIUS], aux[OBSTACLE_HEIGHT]
        D, gD = distance if distance is not None else _cylinder_rows(x, None, aux, K)[:2]
        e = x[:, None, :2] - c  # (R, K, 2)
        nrm = e.norm(dim=-1)
        xk = x.unsqueeze(1).expand(R, K, 3)
        gk = aux["goal"].unsqueeze(1).expand(R, K, 3)
        z = torch.cat(
            (xk, gk, c, r.unsqueeze(-1), h.unsqueeze(-1), (nrm - r).unsqueeze(-1), D.unsqueeze(-1)),
            -1,
        )  # (R, K, 12), R = B*24
        nf = z.shape[-1]
        zT = z.view(B, P, K, nf).permute(1, 3, 0, 2).reshape(P, nf, B * K)
        Ws = [getattr(self, f"weight{i}") for i in range(self.n_layers)]
        bs = [getattr(self, f"bias{i}") for i in range(self.n_layers)]
        w, dz = stacked_mlp(Ws, bs, zT, self.floor)  # (P, B*K), (P, 12, B*K)
        dz = dz.view(P, nf, B, K).permute(2, 0, 3, 1).reshape(R, K, nf)
        # chain with dz/dx: x (identity), radial distance (e / |e|, 0), clearance (grad D)
        g = dz[..., :3] + dz[..., -1:] * gD
        gxy = g[..., :2] + (dz[..., -2] / nrm).unsqueeze(-1) * e
        g = torch.cat((gxy, g[..., 2:]), -1)
        return w.view(P, B, K).permute(1, 0, 2).reshape(R, K), g


class ControlPointCoreWeights(ControlPointWeights):
    """Any 24 per-point core weights (the generic fallback of the grouped tree: a loop over the
    points and cylinders, each core on its rows, reading the generic obstacle keys)."""

    def __init__(self, weights: Sequence[Weight]):
        super().__init__()
        weights = list(weights)
        if len(weights) != N_CONTROL_POINTS:
            raise ShapeError(f"give {N_CONTROL_POINTS} control-point weights, got {len(weights)}")
        self.cores = nn.ModuleList(weights)
        self.aux_keys = tuple(dict.fromkeys(k for w in weights for k in w.aux_keys))

    def value_and_grad(self, x, aux, distance=None):
        R = x.shape[0]
        K = aux[OBSTACLE_RADIUS].shape[1]
        B, P = R // N_CONTROL_POINTS, N_CONTROL_POINTS
        local = (OBSTACLE_CENTER, OBSTACLE_RADIUS, OBSTACLE_HEIGHT)
        xv = x.view(B, P, 3)
        ws = x.new_zeros(B, P, K)
        gs = x.new_zeros(B, P, K, 3)
        for i, core in enumerate(self.cores):
            for k in range(K):
                sub = {
                    key: aux[key].view(B, P, *aux[key].shape[1:])[:, i, k]
                    if key in local
                    else aux[key].view(B, P, *aux[key].shape[1:])[:, i]
                    for key in core.aux_keys
                }
                w, g = core.value_and_grad(xv[:, i], sub)
                ws[:, i, k] = w
                if g is not None:
                    gs[:, i, k] = g
        return ws.view(R, K), gs.view(R, K, 3)


def stack_cp_weights(weights: Sequence[Weight | None]) -> ControlPointWeights | None:
    """The grouped tree's stacked form of 24 per-point core weights: ``None`` (all ``None``),
    :class:`ControlPointProximityWeights` (expert), :class:`ControlPointMLPWeights` (learner) or
    the generic :class:`ControlPointCoreWeights`."""
    weights = list(weights)
    if all(w is None for w in weights):
        return None
    if any(w is None for w in weights):
        raise ShapeError("give a weight for every control point, or None for all of them")
    if all(type(w) is CylinderProximityWeight for w in weights):
        try:
            return ControlPointProximityWeights(weights)
        except ShapeError:
            return ControlPointCoreWeights(weights)
    if all(type(w) is MLPWeight and isinstance(w.features, CylinderFeatures) for w in weights):
        try:
            return ControlPointMLPWeights(weights)
        except ShapeError:
            return ControlPointCoreWeights(weights)
    return ControlPointCoreWeights(weights)


class _BoundCPWeights(GroupWeight):
    """The nested obstacle group's weight: binds the tree's :class:`ControlPointWeights`
    (registered once on the :class:`FrankaTree`, so its state-dict keys do not depend on K;
    this binding has no parameters of its own)."""

    in_dim = 3

    def __init__(
        self,
        core: ControlPointWeights,
        n: int,
        fk: SharedPandaFK | None = None,
        finite_height: bool = True,
    ):
        super().__init__()
        object.__setattr__(self, "_core", core)  # not a submodule (see above)
        self.n = int(n)
        self.aux_keys = tuple(core.aux_keys)
        self.fk = fk
        self.finite_height = bool(finite_height)

    def value_and_grad(self, x, aux):
        distance = None
        if self._core.uses_distance:  # the map's clearances (finite cylinder), computed once
            distance = _cylinder_cached(self.fk, x, None, aux, self.n)[:2]
        return self._core.value_and_grad(x, aux, distance)

    def extra_repr(self) -> str:
        return f"{type(self._core).__name__}, n={self.n}"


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
    *,
    grouped: bool = True,
) -> FrankaTree:
    """The Franka RMP-tree* (module docstring) with the given weights.

    Args:
        n_obstacles: Number of cylinders (>= 1).
        attractor_weight: Weight of the ``ee -> attractor`` edge.
        cp_weights: One core weight per control point (24), shared across obstacles.
        leaves: Leaf parameters; default :data:`EXPERT_LEAVES`.
        finite_height: Distance to the finite cylinder (:class:`CylinderDistanceMap`, default) or
            to the infinite one (:class:`~policies.rmp.SphereDistanceMap` on x, y).
        grouped: Build with stacked node groups (default): the 24 control points as ONE group
            (``"cp"``, one FK call), the K cylinders under them as one nested group
            (``"cp_obstacle"``), the 14 joint limits as one group (``"joint_limit"``, copy ``2j``
            the upper and ``2j + 1`` the lower limit of joint ``j``), the control-point weights
            stacked (:func:`stack_cp_weights`). ``False`` builds the unrolled reference tree (one
            edge per control point, obstacle and limit: ``"cp{i}"``, ``"cp{i}_obstacle{k}"``,
            ``"joint{j}_upper"`` / ``"_lower"``); both compute the same RMPs (tests).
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
    stacked = None
    if grouped:
        stacked = stack_cp_weights(cp_weights)
        _add_groups(root, fk, n_obstacles, stacked, p, finite_height)
    else:
        _add_unrolled(root, fk, n_obstacles, cp_weights, p, finite_height)
    # the floor: one 1-D barrier per control-point sphere (a group of 24 copies, or 24 edges)
    fl = dict(p["floor"])
    scale = fl.pop("scale")
    if grouped:
        root.add_group(
            Node("floor", 1, CollisionAvoidance(**fl)),
            FloorGroupMap(fk, scale),
            copy_names="floor{}",
        )
    else:
        for i in range(N_CONTROL_POINTS):
            root.add(
                Node(f"floor{i}", 1, CollisionAvoidance(**fl)),
                PandaFloorMap(fk, scale, index=i),
            )
    root.add(Node("damper", n, _damper_leaf(p["damper"])), IdentityMap(n))
    root.add(Node("identity", n, IdentityMetric(n, **p["identity"])), IdentityMap(n))
    return FrankaTree(
        root, aux_spec(n_obstacles), fk, stacked, grouped=grouped, n_obstacles=n_obstacles
    )


def _add_groups(
    root: Node,
    fk: SharedPandaFK,
    n_obstacles: int,
    cp_weights: ControlPointWeights | None,
    p: Mapping[str, Mapping[str, float]],
    finite_height: bool,
) -> None:
    """The grouped joint limits and control points (see :func:`build_tree`)."""
    root.add_group(
        Node("joint_limit", 1, JointLimit(**p["joint_limit"])),
        JointLimitGroupMap(),
        copy_names=[
            f"joint{j}_{side}" for j in range(panda.N_JOINTS) for side in ("upper", "lower")
        ],
    )
    cp = root.add_group(
        Node("cp", 3),
        PandaPointsGroupMap(fk),
        per_copy_aux={CP_MARGIN: torch.tensor(panda.CONTROL_POINT_RADII, dtype=torch.float64)},
        copy_names="cp{}",
    )
    keys = [_obstacle_keys(k) for k in range(n_obstacles)]
    cp.add_group(
        Node("cp_obstacle", 1, CollisionAvoidance(**p["obstacle"])),
        CylinderGroupMap(n_obstacles, finite_height, fk),
        weight=None if cp_weights is None else _BoundCPWeights(cp_weights, n_obstacles, fk),
        per_copy_aux={g: [kk[g] for kk in keys] for g in keys[0]},
        copy_names="cp{}_obstacle{}",
    )


def _add_unrolled(
    root: Node,
    fk: SharedPandaFK,
    n_obstacles: int,
    cp_weights: Sequence[Weight | None],
    p: Mapping[str, Mapping[str, float]],
    finite_height: bool,
) -> None:
    """The unrolled joint limits and control points, one edge each (the reference)."""
    n = panda.N_JOINTS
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


INDUCTOR_OPTIONS: dict[str, int] = {
    "realize_cpu_opcount_threshold": 8,
    "realize_reads_threshold": 2,
}
"""Inductor settings of the Franka trees' compiled path (:meth:`RMPPolicy.compile`). Inductor's
defaults (50 ops, 4 reads) inline long pointwise chains into every consumer: the Panda
kinematics and per-point Jacobians were recomputed inside the loops over control points and
cylinders, and one fused loop took two thirds of a batch-10,000 call. Materialising a buffer
after 8 ops or 2 reads: expert at batch 10,000 45k -> 69k states/s, one state unchanged (AMD EPYC,
one thread). Not for the 2-D trees: 3.9M -> 3.1M states/s there."""


def franka_policy(
    name: str,
    env_id: str,
    *,
    seed: int = 0,
    n_obstacles: int = 1,
    grouped: bool = True,
    **kwargs,
) -> RMPPolicy:
    """The Franka expert (``name="expert"``), RMPfusion learner (``"rmpfusion"``) or RMPflow
    (``"rmpflow"``: the learner's tree with unit weights, nothing to learn).

    Args:
        name: ``"expert"`` or ``"rmpfusion"``.
        env_id: The env id (recorded in the policy).
        seed: Seed of the learner's initialisation (``torch.Generator().manual_seed(seed)``); the
            expert has no random parts and does not record it.
        n_obstacles: Number of cylinders of the task (the learner's parameters do not depend on it).
        grouped: Stacked node groups (default) or the unrolled reference tree
            (:func:`build_tree`); same RMPs, same parameter values for a seed, and either's
            state dict loads into the other.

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
    elif name == "rmpflow":  # the learner's tree with every weight the constant 1
        wa = ConstantWeight(1.0)
        wcp = [ConstantWeight(1.0) for _ in range(N_CONTROL_POINTS)]
        config = {"n_obstacles": n_obstacles}
    else:
        raise ValueError(
            f"unknown Franka RMP policy {name!r}; use 'expert', 'rmpfusion' or 'rmpflow'"
        )
    if not grouped:
        config["grouped"] = False
    return RMPPolicy(
        build_tree(n_obstacles, wa, wcp, grouped=grouped),
        obs_adapter,
        name=name,
        env_id=env_id,
        obs_keys=OBS_KEYS,
        config=config,
        inductor_options=INDUCTOR_OPTIONS,
    )
