"""The Franka observation adapter: observation dict -> ``(q, qd, aux)`` of the tree.

The tree reads ``q``, ``qd``, ``goal`` and ``obstacles`` only; every distance a weight uses is
computed inside the tree from its parent configuration (the observation's ``ee``,
``goal_distance`` and ``obstacle_distance`` are never read).
"""

from __future__ import annotations

from collections.abc import Mapping

from torch import Tensor

from policies.tasks.franka.cylinders import (
    OBSTACLE_CENTER,
    OBSTACLE_HEIGHT,
    OBSTACLE_RADIUS,
    obstacle_keys,
)

__all__ = ["OBS_DIMS", "OBS_KEYS", "aux_spec", "obs_adapter", "obs_dims"]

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


def aux_spec(n_obstacles: int) -> dict[str, tuple[int, ...]]:
    """The tree's auxiliary state: ``goal (3,)`` and per obstacle centre (2,), radius, height."""
    spec: dict[str, tuple[int, ...]] = {"goal": (3,)}
    for k in range(n_obstacles):
        keys = obstacle_keys(k)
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
        keys = obstacle_keys(k)
        aux[keys[OBSTACLE_CENTER]] = obstacles[:, k, :2]
        aux[keys[OBSTACLE_RADIUS]] = obstacles[:, k, 2]
        aux[keys[OBSTACLE_HEIGHT]] = obstacles[:, k, 3]
    return obs["q"], obs["qd"], aux
