"""`import rmp_envs` registers the public ids with string entry points and consistent horizons."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import rmp_envs
from rmp_envs import point2d as P


def test_ids_are_registered_with_string_entry_points():
    assert set(rmp_envs.ENV_IDS) == {
        "rmp_envs/2d1level-v0",
        "rmp_envs/2d2level-v0",
        "rmp_envs/FrankaObstacle-v0",
    }
    for env_id in rmp_envs.ENV_IDS:
        spec = gym.spec(env_id)
        assert isinstance(spec.entry_point, str) and spec.entry_point.startswith("rmp_envs.")


def test_horizons_match_the_env_modules():
    for env_id in ("rmp_envs/2d1level-v0", "rmp_envs/2d2level-v0"):
        assert gym.spec(env_id).max_episode_steps == P.MAX_EPISODE_STEPS
        assert pytest.approx(40.0) == P.MAX_EPISODE_STEPS * P.DT


@pytest.mark.mujoco
def test_franka_horizon_is_ten_seconds_and_variants_make():
    pytest.importorskip("mujoco")
    env = gym.make("rmp_envs/FrankaObstacle-v0")
    assert env.spec.max_episode_steps * env.unwrapped.control_period == pytest.approx(10.0)
    env3 = gym.make("rmp_envs/FrankaObstacle-v0", n_obstacles=3)
    obs, _ = env3.reset(seed=0)
    assert obs["obstacles"].shape == (3, 4)
    action, _ = env3.unwrapped.expert().predict(obs)
    assert action.shape == (7,) and np.all(np.isfinite(action))
