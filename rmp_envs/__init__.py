"""rmp-envs: gymnasium environments of the RMPfusion paper, each shipping its RMP-tree* expert.

Importing the package registers (string entry points, gymnasium 1.x has no plugin loading):

- ``rmp_envs/2d1level-v0``: 2-D point robot, goal + 1 circular obstacle.
- ``rmp_envs/2d2level-v0``: 2-D point robot, goal + 2 circular obstacles.
- ``rmp_envs/FrankaObstacle-v0``: MuJoCo Franka Panda reaching around a cylinder (needs the
  ``mujoco`` extra at ``gym.make`` time only).

Each id also has a native batched ``vector_entry_point``:
``gym.make_vec(id, num_envs=N, vectorization_mode="vector_entry_point")``.
"""

from __future__ import annotations

import gymnasium as gym

__version__ = "0.1.0"
__all__ = ["ENV_IDS", "FRAME_RENDERERS", "__version__"]

_POINT2D_STEPS = 4000  # = rmp_envs.point2d.MAX_EPISODE_STEPS (40 s at 100 Hz); literal keeps the import lazy (a test checks)
_FRANKA_STEPS = 500  # 10 s at 50 Hz

_POINT2D_ROLLOUT = "rmp_envs.point2d.vector:rollout_backend"
_FRANKA_ROLLOUT = "rmp_envs.franka.vector:rollout_backend"

# The one registration of each task in this layer: gymnasium id -> (entry point, horizon, batched
# rollout backend of rmp_envs.rollout; None: the generic gym.make lockstep backend, vector entry
# point of gym.make_vec).
_SPECS = {
    "rmp_envs/2d1level-v0": (
        "rmp_envs.point2d:Point2D1LevelEnv",
        _POINT2D_STEPS,
        _POINT2D_ROLLOUT,
        "rmp_envs.point2d.vector:Point2D1LevelVectorEnv",
    ),
    "rmp_envs/2d2level-v0": (
        "rmp_envs.point2d:Point2D2LevelEnv",
        _POINT2D_STEPS,
        _POINT2D_ROLLOUT,
        "rmp_envs.point2d.vector:Point2D2LevelVectorEnv",
    ),
    "rmp_envs/FrankaObstacle-v0": (
        "rmp_envs.franka.env:FrankaObstacleEnv",
        _FRANKA_STEPS,
        _FRANKA_ROLLOUT,
        "rmp_envs.franka.vector:FrankaObstacleVectorEnv",
    ),
}
ENV_IDS = tuple(_SPECS)
ROLLOUT_BACKENDS = {k: v[2] for k, v in _SPECS.items()}
"""Env id -> ``"module:function"`` batched backend of :func:`rmp_envs.rollout.rollout`."""
FRAME_RENDERERS = {
    "rmp_envs/2d1level-v0": "rmp_envs.render2d:PlaneFrameRenderer",
    "rmp_envs/2d2level-v0": "rmp_envs.render2d:PlaneFrameRenderer",
    "rmp_envs/FrankaObstacle-v0": "rmp_envs.franka.render:FrankaFrameRenderer",
}
"""Env id -> ``"module:Class"`` of its frame renderer (:func:`rmp_envs.frames.frame_renderer`)."""

for _id, (_entry, _steps, _, _vector) in _SPECS.items():
    if _id not in gym.registry:
        gym.register(
            id=_id, entry_point=_entry, vector_entry_point=_vector, max_episode_steps=_steps
        )
