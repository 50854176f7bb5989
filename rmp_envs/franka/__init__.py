"""Franka Panda obstacle-avoidance task in MuJoCo (needs the ``mujoco`` extra).

Importing this package does not import MuJoCo, nor does :mod:`rmp_envs.franka.tasks` (the task
constants, sampling and validation); :mod:`~rmp_envs.franka.model`, :mod:`~rmp_envs.franka.sim`,
:mod:`~rmp_envs.franka.env` and :mod:`~rmp_envs.franka.vector` do.
"""

__all__ = ["FrankaObstacleEnv"]


def __getattr__(name: str):
    if name == "FrankaObstacleEnv":
        from rmp_envs.franka.env import FrankaObstacleEnv

        return FrankaObstacleEnv
    raise AttributeError(f"module 'rmp_envs.franka' has no attribute {name!r}")
