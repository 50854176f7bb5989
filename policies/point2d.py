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
"""

from __future__ import annotations

import torch
from torch import Tensor

from policies.rmp import (
    CollisionAvoidance,
    Features,
    GoalAttractor,
    IdentityMap,
    MLPWeight,
    Node,
    RMPTree,
    SphereDistanceMap,
    TranslationMap,
    Weight,
)
from policies.rmp_policy import RMPPolicy

__all__ = [
    "GoalProximityWeight",
    "ObstacleProximityWeight",
    "obs_adapter",
    "point2d_policy",
]

OBS_KEYS = ("q", "qd", "goal", "obstacles")
LEARNER_HIDDEN = (16, 16)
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
        g = torch.exp(-(e * e).sum(-1) / (2 * self.length**2))
        w = self.base + self.amp * g
        return w, (-self.amp / self.length**2) * g[:, None] * e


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
        n = e.norm(dim=-1)
        d = n - aux[self.radius_key]
        g = torch.exp(-d / self.length)
        return self.base + self.amp * g, (-self.amp / self.length) * (g / n)[:, None] * e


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
    obstacles = obs["obstacles"]
    for k in range(obstacles.shape[1]):
        c, r = _obstacle_keys(k)
        aux[c] = obstacles[:, k, :2]
        aux[r] = obstacles[:, k, 2]
    return obs["q"], obs["qd"], aux


def _learner_weight(num_obstacles: int, generator: torch.Generator) -> MLPWeight:
    spec = aux_spec(num_obstacles)
    keys = list(spec)
    sizes = {k: max(1, int(torch.tensor(spec[k]).prod())) if spec[k] else 1 for k in keys}
    distances = [("goal", None, None)] + [(*_obstacle_keys(k), None) for k in range(num_obstacles)]
    feats = Features(2, aux_keys=keys, aux_sizes=sizes, distances=distances)
    return MLPWeight(feats, hidden=LEARNER_HIDDEN, generator=generator, floor=1e-2)


def _expert_weights(num_obstacles: int) -> dict[str, Weight]:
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
    """The 2-D tree: depth 1 for one obstacle, depth 2 (all-obstacle node) for two or more."""
    root = Node("root", 2)
    root.add(
        Node("attractor", 2, GoalAttractor(2, **ATTRACTOR)),
        TranslationMap(2, "goal"),
        weight=weights["attractor"],
    )
    if num_obstacles == 1:
        c, r = _obstacle_keys(0)
        root.add(
            Node("obstacle0", 1, CollisionAvoidance()),
            SphereDistanceMap(2, center_key=c, radius_key=r),
            weight=weights["obstacle0"],
        )
    else:
        allobs = root.add(Node("obstacles", 2), IdentityMap(2), weight=weights["obstacles"])
        for k in range(num_obstacles):
            c, r = _obstacle_keys(k)
            allobs.add(
                Node(f"obstacle{k}", 1, CollisionAvoidance()),
                SphereDistanceMap(2, center_key=c, radius_key=r),
                weight=weights[f"obstacle{k}"],
            )
    return RMPTree(root, aux_spec(num_obstacles))


def point2d_policy(name: str, env_id: str, num_obstacles: int, seed: int = 0) -> RMPPolicy:
    """The expert (``name="expert"``) or RMPfusion learner (``"rmpfusion"``) of a 2-D task."""
    if name == "expert":
        weights = _expert_weights(num_obstacles)
        config = {}
    else:
        g = torch.Generator().manual_seed(seed)
        keys = ["attractor"] + (["obstacle0"] if num_obstacles == 1 else ["obstacles"])
        keys += [f"obstacle{k}" for k in range(num_obstacles)] if num_obstacles > 1 else []
        weights = {k: _learner_weight(num_obstacles, g) for k in keys}
        config = {"seed": seed}
    return RMPPolicy(
        build_tree(num_obstacles, weights),
        obs_adapter,
        name=name,
        env_id=env_id,
        obs_keys=OBS_KEYS,
        config=config,
    )
