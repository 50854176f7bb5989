"""rmp-envs: gymnasium environments of the RMPfusion paper, each shipping its RMP-tree* expert.

Importing the package registers (string entry points, gymnasium 1.x has no plugin loading):

- ``rmp_envs/2d1level-v0``: 2-D point robot, goal + 1 circular obstacle.
- ``rmp_envs/2d2level-v0``: 2-D point robot, goal + 2 circular obstacles.
- ``rmp_envs/FrankaObstacle-v0``: MuJoCo Franka Panda reaching around a cylinder (needs the
  ``mujoco`` extra at ``gym.make`` time only).
"""

from __future__ import annotations

import gymnasium as gym

__version__ = "0.1.0"
__all__ = ["ENV_IDS", "__version__"]

_POINT2D_STEPS = 4000  # = rmp_envs.point2d.MAX_EPISODE_STEPS (40 s at 100 Hz); literal keeps the import lazy (a test checks)
_FRANKA_STEPS = 500  # 10 s at 50 Hz

_SPECS = {
    "rmp_envs/2d1level-v0": ("rmp_envs.point2d:Point2D1LevelEnv", _POINT2D_STEPS),
    "rmp_envs/2d2level-v0": ("rmp_envs.point2d:Point2D2LevelEnv", _POINT2D_STEPS),
    "rmp_envs/FrankaObstacle-v0": ("rmp_envs.franka.env:FrankaObstacleEnv", _FRANKA_STEPS),
}
ENV_IDS = tuple(_SPECS)

for _id, (_entry, _steps) in _SPECS.items():
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_entry, max_episode_steps=_steps)
