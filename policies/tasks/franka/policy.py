"""The Franka RMP policies: the expert, the RMPfusion learner and RMPflow (unit weights)."""

from __future__ import annotations

import torch

from policies.rmp import ConstantWeight
from policies.rmp_policy import RMPPolicy
from policies.robots import panda
from policies.tasks.franka.adapter import OBS_KEYS, obs_adapter
from policies.tasks.franka.expert import expert_attractor_weight, expert_cp_weight
from policies.tasks.franka.learner import learner_attractor_weight, learner_cp_weight
from policies.tasks.franka.maps import N_CONTROL_POINTS
from policies.tasks.franka.tree import build_tree

__all__ = ["INDUCTOR_OPTIONS", "franka_policy"]

INDUCTOR_OPTIONS: dict[str, int] = {
    "realize_cpu_opcount_threshold": 8,
    "realize_reads_threshold": 2,
}
"""Inductor settings of the Franka trees' compiled path (:meth:`RMPPolicy.compile`). Inductor's
defaults (50 ops, 4 reads) inline long pointwise chains into every consumer, so the Panda
kinematics and per-point Jacobians would be recomputed inside the loops over control points and
cylinders; a buffer is materialised after 8 ops or 2 reads instead. Not for the 2-D trees, whose
short chains run faster inlined."""


def franka_policy(
    name: str,
    env_id: str,
    *,
    seed: int = 0,
    n_obstacles: int = 1,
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

    Returns:
        An :class:`~policies.rmp_policy.RMPPolicy` (float32; ``.double()`` for float64).
    """
    if kwargs:
        raise TypeError(f"unexpected arguments {sorted(kwargs)} for {env_id}")
    if not isinstance(n_obstacles, int) or isinstance(n_obstacles, bool) or n_obstacles < 1:
        raise ValueError(f"n_obstacles must be a positive int, got {n_obstacles!r}")
    if name == "expert":
        wa = expert_attractor_weight()
        wcp = [expert_cp_weight(i) for i in range(N_CONTROL_POINTS)]
        config = {"n_obstacles": n_obstacles}
    elif name == "rmpfusion":
        g = torch.Generator().manual_seed(seed)
        wa = learner_attractor_weight(g)
        wcp = [learner_cp_weight(g) for _ in range(N_CONTROL_POINTS)]
        config = {"seed": seed, "n_obstacles": n_obstacles}
    elif name == "rmpflow":  # the learner's tree with every weight the constant 1
        wa = ConstantWeight(1.0)
        wcp = [ConstantWeight(1.0) for _ in range(N_CONTROL_POINTS)]
        config = {"n_obstacles": n_obstacles}
    else:
        raise ValueError(
            f"unknown Franka RMP policy {name!r}; use 'expert', 'rmpfusion' or 'rmpflow'"
        )
    policy = RMPPolicy(
        build_tree(n_obstacles, wa, wcp),
        obs_adapter,
        name=name,
        env_id=env_id,
        obs_keys=OBS_KEYS,
        config=config,
        inductor_options=INDUCTOR_OPTIONS,
    )
    limits = tuple(float(a) for a in panda.ACCELERATION_LIMITS)
    policy.set_action_bounds(tuple(-a for a in limits), limits)
    return policy
