"""The RMP-tree* of the Franka obstacle task (paper Sec. 4.2, Fig. 1b, Appendix D.2).

Tree (node names in quotes; every name is visible in ``evaluate(obs, nodes=True)``; a group's
copies are recorded with the copy axes after the batch axis, ``out.node("cp", i)``,
``out.node("cp_obstacle", i, k)``, and each copy also under its own name,
``out.nodes["cp3_obstacle0"]``)::

    "root" q (7)
     |-- PandaPointMap(ee) --> "ee" (3)
     |     `-- TranslationMap(goal), w_a(ee, goal) --> "attractor" (3): GoalAttractor
     |-- [group of 14] JointLimitGroupMap --> "joint_limit" (1): JointLimit    copy 2j upper, 2j+1 lower
     |-- [group of 24] PandaPointsGroupMap (ONE FK call) --> "cp" (3)          per copy: cp_margin
     |     `-- [nested group of K] CylinderGroupMap, stacked w --> "cp_obstacle" (1): CollisionAvoidance
     |-- [group of 24] FloorGroupMap --> "floor" (1): CollisionAvoidance      height of sphere i
     |-- IdentityMap --> "damper" (7): JointSpeedLimit           inertia/damping growing with speed
     `-- IdentityMap --> "identity" (7): IdentityMetric

(copies named ``joint{j}_upper`` / ``joint{j}_lower``, ``cp{i}``, ``cp{i}_obstacle{k}``,
``floor{i}``). The maps are in :mod:`policies.tasks.franka.maps`, the weights in
:mod:`~policies.tasks.franka.weights`, :mod:`~policies.tasks.franka.expert` and
:mod:`~policies.tasks.franka.learner`, the fused evaluation of the control-point group in
:mod:`~policies.tasks.franka.fused`.

* ``ee`` and ``cp{i}`` are the points of :func:`policies.robots.panda.panda_points` (the MuJoCo
  site ``ee`` and the centres of the collision spheres), sharing one
  :class:`~policies.tasks.franka.maps.SharedPandaFK` per evaluation.
* ``cp{i}_obstacle{k}``: RMPflow's normalised distance of control point ``i``'s sphere to obstacle
  ``k``'s upright cylinder of FINITE height (its top rim filleted,
  :func:`~policies.tasks.franka.cylinders.cylinder_distance`), so the arm may pass over it (with
  an infinite cylinder the expert reached only about 40 % of the goals in 10 s).
* ``floor{i}``: the normalised height of control-point sphere ``i`` above the floor, a 1-D
  barrier each (without it a low goal with three cylinders let the expert put its hand on the
  floor).
* ``damper``: :class:`policies.limits.JointSpeedLimit`, a joint-space inertia and damping that
  grow with the joint speeds relative to Franka's velocity limits, and an inertia at rest
  inversely proportional to each joint's acceleration limit: what keeps the expert inside the
  env's acceleration bounds (:data:`EXPERT_LEAVES`).
* Weights: ``w_a`` on ``ee -> attractor`` is a function of the ee position and the goal; ``w_i``
  on the cylinder barriers of control point ``i`` a function of the point, obstacle ``k``'s
  geometry (and, for the learner, the goal), SHARED by all obstacles: a tree for more cylinders
  has exactly the parameters of the one-obstacle tree. Joint-limit and floor edges and the
  root-native damper / identity metric carry no weight (constant 1): the paper's figure puts
  weight functions only where the subtask inertia is uncertain, and a joint-limit barrier should
  never be switched off by a learned weight.

Leaf parameters (:data:`EXPERT_LEAVES`, shared by expert and learner) are documented there.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch

from policies.limits import JointSpeedLimit
from policies.rmp import (
    CollisionAvoidance,
    GoalAttractor,
    IdentityMap,
    IdentityMetric,
    JointLimit,
    MLPWeight,
    Node,
    RMPOutput,
    RMPTree,
    ShapeError,
    TranslationMap,
    Weight,
)
from policies.robots import panda
from policies.tasks.franka.adapter import aux_spec
from policies.tasks.franka.cylinders import obstacle_keys
from policies.tasks.franka.expert import ControlPointProximityWeights, CylinderProximityWeight
from policies.tasks.franka.fused import fusable_cp_group, fused_cp_group
from policies.tasks.franka.learner import ControlPointMLPWeights, CylinderFeatures
from policies.tasks.franka.maps import (
    CP_MARGIN,
    N_CONTROL_POINTS,
    CylinderGroupMap,
    FloorGroupMap,
    JointLimitGroupMap,
    PandaPointMap,
    PandaPointsGroupMap,
    SharedPandaFK,
)
from policies.tasks.franka.weights import (
    BoundCPWeights,
    ControlPointCoreWeights,
    ControlPointWeights,
)

__all__ = ["EXPERT_LEAVES", "FrankaTree", "build_tree", "damper_leaf", "stack_cp_weights"]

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


class FrankaTree(RMPTree):
    """An :class:`~policies.rmp.RMPTree` whose evaluation shares one Panda FK among its point maps.

    Args:
        root, aux_spec: As for :class:`~policies.rmp.RMPTree`.
        fk: The kinematics shared by the point maps (cached for one evaluation).
        cp_weights: The stacked control-point weights
            (:class:`~policies.tasks.franka.weights.ControlPointWeights`), registered here ONCE
            under ``cp_weights`` whatever the number of cylinders (the nested obstacle group only
            binds it; its state dict holds ``cp_weights.weight{l} (24, out, in)`` /
            ``cp_weights.bias{l} (24, out)``), or ``None`` (no control-point weights).

    Without recorded nodes the control-point group is evaluated fused
    (:mod:`policies.tasks.franka.fused`); ``nodes=True`` or ``tree.fused = False`` take the
    generic group evaluation.
    """

    def __init__(
        self,
        root: Node,
        aux_spec: Mapping[str, tuple[int, ...]],
        fk: SharedPandaFK,
        cp_weights: ControlPointWeights | None = None,
    ):
        super().__init__(root, aux_spec)
        self.fk = fk
        self.cp_weights = cp_weights
        self.fused = True
        self._cp_group = next((g for g in root.groups if fusable_cp_group(g)), None)

    def forward(self, q, qd, aux=None, *, nodes: bool = False, metrics: bool = True) -> RMPOutput:
        with self.fk.scope():
            return super().forward(q, qd, aux, nodes=nodes, metrics=metrics)

    evaluate = forward

    def _eval_group(self, g, x, xd, aux, record, metrics=True):
        if record is None and self.fused and g is self._cp_group:
            return fused_cp_group(g, x, xd, aux, metrics)
        return super()._eval_group(g, x, xd, aux, record, metrics)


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


def build_tree(
    n_obstacles: int,
    attractor_weight: Weight | None,
    cp_weights: Sequence[Weight | None],
    leaves: Mapping[str, Mapping[str, float]] | None = None,
) -> FrankaTree:
    """The Franka RMP-tree* (module docstring) with the given weights.

    Args:
        n_obstacles: Number of cylinders (>= 1).
        attractor_weight: Weight of the ``ee -> attractor`` edge.
        cp_weights: One core weight per control point (24), shared across obstacles (stacked by
            :func:`stack_cp_weights`), or 24 ``None`` for none.
        leaves: Leaf parameters; default :data:`EXPERT_LEAVES`.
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
    stacked = stack_cp_weights(cp_weights)
    root.add_group(
        Node("joint_limit", 1, JointLimit(**p["joint_limit"])),
        JointLimitGroupMap(),
        copy_names=[f"joint{j}_{side}" for j in range(n) for side in ("upper", "lower")],
    )
    cp = root.add_group(
        Node("cp", 3),
        PandaPointsGroupMap(fk),
        per_copy_aux={CP_MARGIN: torch.tensor(panda.CONTROL_POINT_RADII, dtype=torch.float64)},
        copy_names="cp{}",
    )
    keys = [obstacle_keys(k) for k in range(n_obstacles)]
    cp.add_group(
        Node("cp_obstacle", 1, CollisionAvoidance(**p["obstacle"])),
        CylinderGroupMap(n_obstacles, fk),
        weight=None if stacked is None else BoundCPWeights(stacked, n_obstacles, fk),
        per_copy_aux={g: [kk[g] for kk in keys] for g in keys[0]},
        copy_names="cp{}_obstacle{}",
    )
    fl = dict(p["floor"])
    scale = fl.pop("scale")
    root.add_group(
        Node("floor", 1, CollisionAvoidance(**fl)), FloorGroupMap(fk, scale), copy_names="floor{}"
    )
    root.add(Node("damper", n, damper_leaf(p["damper"])), IdentityMap(n))
    root.add(Node("identity", n, IdentityMetric(n, **p["identity"])), IdentityMap(n))
    return FrankaTree(root, aux_spec(n_obstacles), fk, stacked)


def damper_leaf(p: Mapping[str, float]) -> JointSpeedLimit:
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
