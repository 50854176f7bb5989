"""The 2-D trees with one edge per obstacle (``"obstacle{k}"``, no node group): the reference the
tests compare the shipped grouped trees of :mod:`policies.tasks.point2d` with (same functions,
same parameter values for a seed, other parameter names)."""

from __future__ import annotations

from policies.rmp import (
    CollisionAvoidance,
    ConstantWeight,
    GoalAttractor,
    IdentityMap,
    Node,
    RMPTree,
    SphereDistanceMap,
    TranslationMap,
    Weight,
)
from policies.rmp_policy import RMPPolicy
from policies.tasks.point2d import (
    ACTION_BOUND,
    ATTRACTOR,
    OBS_KEYS,
    aux_spec,
    expert_weights,
    learner_weights,
    obs_adapter,
)

__all__ = ["unrolled_policy", "unrolled_tree"]


def unrolled_tree(num_obstacles: int, weights: dict[str, Weight]) -> RMPTree:
    """The 2-D tree with K obstacle edges ``"obstacle{k}"`` (``weights["obstacle{k}"]`` each)."""
    root = Node("root", 2)
    root.add(
        Node("attractor", 2, GoalAttractor(2, **ATTRACTOR)),
        TranslationMap(2, "goal"),
        weight=weights["attractor"],
    )
    parent = root
    if num_obstacles > 1:
        parent = root.add(Node("obstacles", 2), IdentityMap(2), weight=weights["obstacles"])
    for k in range(num_obstacles):
        parent.add(
            Node(f"obstacle{k}", 1, CollisionAvoidance()),
            SphereDistanceMap(
                2, center_key=f"obstacle{k}_center", radius_key=f"obstacle{k}_radius"
            ),
            weight=weights[f"obstacle{k}"],
        )
    return RMPTree(root, aux_spec(num_obstacles))


def unrolled_policy(name: str, env_id: str, num_obstacles: int, seed: int = 0) -> RMPPolicy:
    """:func:`policies.tasks.point2d.point2d_policy` on the unrolled tree."""
    if name == "expert":
        weights = expert_weights(num_obstacles)
    elif name == "rmpfusion":
        weights = learner_weights(num_obstacles, seed)
    else:
        weights = {"attractor": ConstantWeight(1.0), "obstacles": ConstantWeight(1.0)}
        weights.update({f"obstacle{k}": ConstantWeight(1.0) for k in range(num_obstacles)})
    policy = RMPPolicy(
        unrolled_tree(num_obstacles, weights),
        obs_adapter,
        name=name,
        env_id=env_id,
        obs_keys=OBS_KEYS,
        config={} if name != "rmpfusion" else {"seed": seed},
    )
    policy.set_action_bounds((-ACTION_BOUND, -ACTION_BOUND), (ACTION_BOUND, ACTION_BOUND))
    return policy
