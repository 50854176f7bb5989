"""The RMP-trees* of the 2-D tasks (paper Appendix D.1, Fig. 2b-c): expert and learner.

``2d1level`` (depth 1)::

    q --(x - goal, w_a)--> attractor space: GoalAttractor
    q --(|x - c| / r - 1, w_o)--> obstacle distance: CollisionAvoidance

``2d2level`` (depth 2)::

    q --(x - goal, w_a)--> attractor space: GoalAttractor
    q --(identity, w_o)--> all-obstacle node --(|x - c_k| / r_k - 1, w_ok)--> CollisionAvoidance, k = 0, 1

The expert's weights are fixed, hand-designed functions (below; hidden from the learner): the
attractor is emphasised near the goal and each obstacle near its surface. The learner
(``rmpfusion``) has the same tree and leaves with every weight an :class:`~policies.rmp.MLPWeight`
of the parent configuration and the static task parameters, plus distances computed from the
parent configuration inside the tree.

The K obstacle leaves are built as ONE stacked group (:mod:`policies.rmp.groups`): template node
``"obstacle"`` (``out.nodes["obstacle"].x`` is ``(B, K, 1)``, ``out.node("obstacle", k)`` copy k),
copies also recorded as ``"obstacle{k}"``; group map ``PerCopyMap(SphereDistanceMap)`` on the
per-copy ``center``/``radius``, the expert's K weights as one
:class:`ObstacleProximityGroupWeight`, the learner's K MLP weights as one
:class:`~policies.rmp.StackedMLPWeight` (the tests compare the tree with the same tree built
with one edge per obstacle, ``tests/point2d_reference.py``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from policies.rmp import (
    CollisionAvoidance,
    ConstantGroupWeight,
    ConstantWeight,
    Features,
    GoalAttractor,
    GroupWeight,
    IdentityMap,
    MLPWeight,
    Node,
    PerCopyMap,
    RMPTree,
    SphereDistanceMap,
    StackedMLPWeight,
    TranslationMap,
    Weight,
)
from policies.rmp.algebra import constant_like, dot, norm, scalar
from policies.rmp_policy import RMPPolicy

__all__ = [
    "ACTION_BOUND",
    "GoalProximityWeight",
    "ObstacleProximityGroupWeight",
    "ObstacleProximityWeight",
    "aux_spec",
    "build_tree",
    "expert_weights",
    "learner_weight",
    "learner_weights",
    "obs_adapter",
    "point2d_policy",
]

ACTION_BOUND = 100.0
"""Per-axis acceleration bound (m/s^2) of the 2-D tasks' action box; the same number as
``rmp_envs.point2d.ACTION_BOUND`` (policies does not import rmp_envs; a test checks they agree)."""

OBS_KEYS = ("q", "qd", "goal", "obstacles")
LEARNER_HIDDEN = (16, 16)
INDUCTOR_OPTIONS = {"cpp.enable_tiling_heuristics": False}
"""Inductor settings of the 2-D policies' :meth:`~policies.rmp_policy.RMPPolicy.compile`: the
CPU backend's tiling heuristics off (the compiled rmpfusion BC step at batch 200: 1.77 ms
without them, 1.85 ms with them)."""
ATTRACTOR: dict[str, float] = {"gain": 5.0, "alpha": 2.0, "eta": 2.0}
"""Attractor leaf parameters of the 2-D tasks (the core defaults: spring 1 s^-2 near the goal, critically damped)."""


class GoalProximityWeight(Weight):
    """Expert weight ``w = base + amp * exp(-|x - goal|^2 / (2 length^2))``, closed-form gradient."""

    def __init__(self, base: float, amp: float, length: float, goal_key: str = "goal"):
        super().__init__()
        self.base, self.amp, self.length = base, amp, length
        self.aux_keys = (goal_key,)
        self.goal_key = goal_key

    def value_and_grad(self, x, aux):
        e = x - aux[self.goal_key]
        g = torch.exp(dot(e, e) * scalar(-0.5 / self.length**2, x))
        w = scalar(self.base, x) + scalar(self.amp, x) * g
        return w, scalar(-self.amp / self.length**2, x) * g * e


class ObstacleProximityWeight(Weight):
    """Expert weight ``w = base + amp * exp(-d / length)``, ``d = |x - c| - r`` the clearance of the
    parent configuration to one obstacle (computed from ``x``); closed-form gradient."""

    def __init__(self, base: float, amp: float, length: float, center_key: str, radius_key: str):
        super().__init__()
        self.base, self.amp, self.length = base, amp, length
        self.center_key, self.radius_key = center_key, radius_key
        self.aux_keys = (center_key, radius_key)

    def value_and_grad(self, x, aux):
        e = x - aux[self.center_key]
        n = norm(e)
        d = n - aux[self.radius_key]
        g = torch.exp(-d / scalar(self.length, x))
        w = scalar(self.base, x) + scalar(self.amp, x) * g
        return w, scalar(-self.amp / self.length, x) * (g / n) * e


class ObstacleProximityGroupWeight(GroupWeight):
    """:class:`ObstacleProximityWeight` for N obstacles at once (a stacked group's weight):
    ``w_k = base_k + amp * exp(-d_k / length)`` with ``d_k = |x - c_k| - r_k`` from the per-copy
    entries ``center (2, N, B)`` and ``radius (N, B)``; ``(N, B)`` and ``(2, N, B)``."""

    def __init__(
        self,
        base,
        amp: float,
        length: float,
        center_key: str = "center",
        radius_key: str = "radius",
    ):
        super().__init__()
        b = torch.as_tensor(base, dtype=torch.float64).reshape(-1, 1)
        self.n = b.shape[0]
        self.register_buffer("base", b, persistent=False)
        self.amp, self.length = amp, length
        self.center_key, self.radius_key = center_key, radius_key
        self.aux_keys = (center_key, radius_key)

    def value_and_grad(self, x, aux):
        base = constant_like(self, "base", self.base, x)  # (N, 1), converted once per dtype/device
        e = x.unsqueeze(1) - aux[self.center_key]  # (2, N, B)
        n = norm(e)
        g = torch.exp((aux[self.radius_key] - n) * scalar(1.0 / self.length, x))
        w = base + scalar(self.amp, x) * g
        return w, (scalar(-self.amp / self.length, x) * g / n) * e


def _obstacle_keys(k: int) -> tuple[str, str]:
    return f"obstacle{k}_center", f"obstacle{k}_radius"


def aux_spec(num_obstacles: int) -> dict[str, tuple[int, ...]]:
    spec: dict[str, tuple[int, ...]] = {"goal": (2,)}
    for k in range(num_obstacles):
        c, r = _obstacle_keys(k)
        spec[c], spec[r] = (2,), ()
    return spec


def obs_adapter(obs: dict[str, Tensor]) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
    """Batched observation -> ``(q, qd, aux)`` of the 2-D trees."""
    aux = {"goal": obs["goal"]}
    for k, o in enumerate(obs["obstacles"].unbind(1)):
        c, r = _obstacle_keys(k)
        aux[c], aux[r] = o[:, :2], o[:, 2]
    return obs["q"], obs["qd"], aux


def learner_weight(num_obstacles: int, generator: torch.Generator) -> MLPWeight:
    """One learner weight of a 2-D tree (an MLP of the configuration, the task and distances)."""
    spec = aux_spec(num_obstacles)
    keys = list(spec)
    sizes = {k: max(1, int(torch.tensor(spec[k]).prod())) if spec[k] else 1 for k in keys}
    distances = [("goal", None, None)] + [(*_obstacle_keys(k), None) for k in range(num_obstacles)]
    feats = Features(2, aux_keys=keys, aux_sizes=sizes, distances=distances)
    return MLPWeight(feats, hidden=LEARNER_HIDDEN, generator=generator, floor=1e-2)


def expert_weights(num_obstacles: int) -> dict[str, Weight]:
    """The expert's edge weights by child name (``"obstacle{k}"`` per obstacle)."""
    # The attractor weight grows away from the goal (1 at the goal, 2 far away): a weight that
    # grew towards the goal would, through Phi_a grad w_a in the reshaped potential, create a
    # spurious minimum ring around the goal.
    w = {"attractor": GoalProximityWeight(base=2.0, amp=-1.0, length=1.5)}
    if num_obstacles == 1:
        w["obstacle0"] = ObstacleProximityWeight(1.0, 4.0, 0.5, *_obstacle_keys(0))
    else:
        w["obstacles"] = GoalProximityWeight(base=1.5, amp=-1.0, length=1.0)  # relax near the goal
        for k in range(num_obstacles):
            w[f"obstacle{k}"] = ObstacleProximityWeight(0.5 + 0.5 * k, 3.0, 0.6, *_obstacle_keys(k))
    return w


def build_tree(num_obstacles: int, weights: dict[str, Weight]) -> RMPTree:
    """The 2-D tree: depth 1 for one obstacle, depth 2 (all-obstacle node) for two or more; the
    K obstacle leaves ONE stacked group (node ``"obstacle"``, recorded as ``(B, K, ...)``).

    Args:
        num_obstacles: Number of obstacles ``K``.
        weights: Edge weights by child name: ``"attractor"``, ``"obstacles"`` (K >= 2) and
            ``"obstacle"`` (a :class:`~policies.rmp.GroupWeight` of the K copies) or
            ``"obstacle{k}"`` (one per obstacle, stacked into one group weight).
    """
    root = Node("root", 2)
    root.add(
        Node("attractor", 2, GoalAttractor(2, **ATTRACTOR)),
        TranslationMap(2, "goal"),
        weight=weights["attractor"],
    )
    parent = root
    if num_obstacles > 1:
        parent = root.add(Node("obstacles", 2), IdentityMap(2), weight=weights["obstacles"])
    w = weights.get("obstacle")
    if w is None:
        w = _stack_weights([weights[f"obstacle{k}"] for k in range(num_obstacles)])
    keys = [_obstacle_keys(k) for k in range(num_obstacles)]
    parent.add_group(
        Node("obstacle", 1, CollisionAvoidance()),
        PerCopyMap(SphereDistanceMap(2, center_key="center", radius_key="radius"), num_obstacles),
        weight=w,
        per_copy_aux={"center": [c for c, _ in keys], "radius": [r for _, r in keys]},
        copy_names="obstacle{}",
    )
    return RMPTree(root, aux_spec(num_obstacles))


def _stack_weights(ws: list[Weight]) -> GroupWeight:
    """Per-obstacle weights as one group weight (the same functions)."""
    if all(isinstance(w, MLPWeight) for w in ws):
        return StackedMLPWeight.from_weights(ws)
    if all(isinstance(w, ObstacleProximityWeight) for w in ws):
        amp, length = {w.amp for w in ws}, {w.length for w in ws}
        if len(amp) == 1 and len(length) == 1:
            return ObstacleProximityGroupWeight([w.base for w in ws], amp.pop(), length.pop())
    raise TypeError("no stacked form for these obstacle weights; pass weights['obstacle']")


def _unit_weights(num_obstacles: int) -> dict[str, Weight | GroupWeight]:
    """RMPflow: the learner's edges with every weight the constant 1 (paper Sec. 3.3)."""
    w: dict[str, Weight | GroupWeight] = {"attractor": ConstantWeight(1.0)}
    if num_obstacles > 1:
        w["obstacles"] = ConstantWeight(1.0)
    w["obstacle"] = ConstantGroupWeight(1.0, num_obstacles)
    return w


def learner_weights(num_obstacles: int, seed: int) -> dict[str, Weight]:
    """The learner's edge weights by child name, initialised from ``seed`` (in this order)."""
    g = torch.Generator().manual_seed(seed)
    keys = ["attractor"] + (["obstacle0"] if num_obstacles == 1 else ["obstacles"])
    keys += [f"obstacle{k}" for k in range(num_obstacles)] if num_obstacles > 1 else []
    return {k: learner_weight(num_obstacles, g) for k in keys}


def point2d_policy(name: str, env_id: str, num_obstacles: int, seed: int = 0) -> RMPPolicy:
    """The expert (``name="expert"``), RMPfusion learner (``"rmpfusion"``) or RMPflow
    (``"rmpflow"``: the learner's tree with unit weights, nothing to learn) of a 2-D task."""
    if name == "expert":
        weights = expert_weights(num_obstacles)
        config = {}
    elif name == "rmpflow":
        weights = _unit_weights(num_obstacles)
        config = {}
    elif name != "rmpfusion":
        raise ValueError(f"unknown 2-D RMP policy {name!r}; use 'expert', 'rmpfusion' or 'rmpflow'")
    else:
        weights = learner_weights(num_obstacles, seed)
        config = {"seed": seed}
    policy = RMPPolicy(
        build_tree(num_obstacles, weights),
        obs_adapter,
        name=name,
        env_id=env_id,
        obs_keys=OBS_KEYS,
        config=config,
        inductor_options=INDUCTOR_OPTIONS,
    )
    policy.set_action_bounds((-ACTION_BOUND, -ACTION_BOUND), (ACTION_BOUND, ACTION_BOUND))
    return policy
