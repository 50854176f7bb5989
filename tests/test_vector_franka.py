"""The native Franka vector env steps bit for bit as N single ``gym.make`` envs (autoreset included)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("mujoco")
pytest.importorskip("gymnasium_robotics")  # the Franka assets (found without importing it)

import gymnasium as gym
from gymnasium.vector import AutoresetMode

import rmp_envs  # noqa: F401
from policies.robots import panda
from rmp_envs.franka.env import FrankaObstacleEnv
from rmp_envs.franka.tasks import LAYOUTS
from rmp_envs.franka.vector import FrankaObstacleVectorEnv

pytestmark = pytest.mark.mujoco
torch.set_num_threads(1)
ENV_ID = "rmp_envs/FrankaObstacle-v0"
KEYS = (
    "is_success",
    "collision",
    "goal_distance",
    "min_clearance",
    "torque_clipped",
    "max_torque_ratio",
)


def _assert_row(obs, rew, term, trunc, info, i, single):
    s_obs, s_rew, s_term, s_trunc, s_info = single
    assert set(obs) == set(s_obs)
    for k, v in s_obs.items():
        assert np.array_equal(obs[k][i], v), (i, k)
    assert rew[i] == s_rew and term[i] == s_term and trunc[i] == s_trunc, i
    assert set(s_info) == set(KEYS)
    for k in KEYS:
        assert info[k][i] == s_info[k] and info[f"_{k}"][i], (i, k)


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_vector_equals_single_envs_with_autoreset(mode):
    """Random layouts (each env's obstacles reloaded into the one model), random in-bound actions
    (torque clipping, collisions), truncation after 6 steps: every output equal, bitwise."""
    n, horizon, seed = 3, 6, 4
    kw = dict(layout="random", n_obstacles=2, max_episode_steps=horizon)
    venv = gym.make_vec(
        ENV_ID, num_envs=n, vectorization_mode="vector_entry_point", autoreset_mode=mode, **kw
    )
    assert isinstance(venv, FrankaObstacleVectorEnv) and venv.metadata["autoreset_mode"] == mode
    singles = [gym.make(ENV_ID, **kw) for _ in range(n)]
    obs, info = venv.reset(seed=seed)
    zero = np.zeros(n)
    for i, e in enumerate(singles):
        s_obs, s_info = e.reset(seed=seed + i)
        _assert_row(
            obs,
            zero,
            zero.astype(bool),
            zero.astype(bool),
            info,
            i,
            (s_obs, 0.0, False, False, s_info),
        )
    assert len({tuple(o.ravel()) for o in obs["obstacles"]}) == n  # distinct tasks
    space = venv.single_action_space
    rng = np.random.default_rng(1)
    done = np.zeros(n, bool)
    resets = 0
    for _ in range(2 * horizon + 2):
        a = rng.uniform(space.low, space.high, (n, 7)).astype(np.float32)
        obs, rew, term, trunc, info = venv.step(a)
        for i, e in enumerate(singles):
            if mode == AutoresetMode.NEXT_STEP and done[i]:
                s_obs, s_info = e.reset()
                single = (s_obs, 0.0, False, False, s_info)
                resets += 1
            else:
                single = e.step(a[i])
                if mode == AutoresetMode.SAME_STEP and (single[2] or single[3]):
                    for k, v in single[0].items():
                        assert np.array_equal(info["final_obs"][i][k], v)
                    assert all(info["final_info"][k][i] == single[4][k] for k in KEYS)
                    s_obs, s_info = e.reset()
                    single = (s_obs, *single[1:4], s_info)
                    resets += 1
            _assert_row(obs, rew, term, trunc, info, i, single)
        done = term | trunc
    assert resets >= n


def test_shared_and_own_obstacles_step_as_single_envs():
    """Envs sharing their obstacles between envs with their own: the model is reloaded between
    them and after a masked reset, and contacts (a collision in one obstacle, none in the other)
    show which obstacles the model held for each env."""
    a = np.array(LAYOUTS["train"][:1])
    c = np.array([[0.3 * np.cos(np.pi / 4), 0.3 * np.sin(np.pi / 4), 0.05, 0.6]])  # on the path
    n = 4
    task = dict(q=np.tile(panda.HOME_Q, (n, 1)), goal=np.tile((0.5, -0.2, 0.4), (n, 1)))
    venv = FrankaObstacleVectorEnv(n, max_episode_steps=100, autoreset_mode=AutoresetMode.DISABLED)
    obs, info = venv.reset(seed=7, options={**task, "obstacles": np.stack([a, a, c, a])})
    singles = [FrankaObstacleEnv() for _ in range(n)]
    for i, e in enumerate(singles):
        s_obs, s_info = e.reset(
            seed=7 + i, options={k: v[i] for k, v in venv.episode_options().items()}
        )
        _assert_row(
            obs, np.zeros(n), *np.zeros((2, n), bool), info, i, (s_obs, 0.0, False, False, s_info)
        )
    rng = np.random.default_rng(2)
    ended = np.zeros(n, bool)
    for t in range(100):
        if t == 3:  # env 1 turns into c too, after a reset between envs 0 and 2 of obstacles a
            mask = np.array([False, True, False, False])
            venv.reset(options={**task, "obstacles": np.stack([c] * n), "reset_mask": mask})
            singles[1].reset(options={k: v[1] for k, v in venv.episode_options().items()})
        act = rng.uniform(-0.5, 0.5, (n, 7)).astype(np.float32)
        act[:, 0] = 5.0  # joint 1 turns the arm towards +y, through c
        obs, rew, term, trunc, info = venv.step(act)
        for i in np.flatnonzero(~ended):  # DISABLED: an ended env holds its last state
            _assert_row(obs, rew, term, trunc, info, i, singles[i].step(act[i]))
        ended |= term | trunc
        if ended[1:3].all():
            break
    assert info["collision"].tolist() == [False, True, True, False] and not ended[[0, 3]].any()


def test_per_env_options_replay_and_expert_acts_on_the_batch():
    venv = FrankaObstacleVectorEnv(4, max_episode_steps=50)
    obs, _ = venv.reset(seed=[3, 1, 4, 1])
    again = FrankaObstacleVectorEnv(4)
    obs2, _ = again.reset(options=venv.episode_options())
    assert all(np.array_equal(obs[k], obs2[k]) for k in obs)
    expert = venv.expert()
    for _ in range(3):
        batched, _ = expert.predict(obs)
        rows = np.stack([expert.predict({k: v[i] for k, v in obs.items()})[0] for i in range(4)])
        assert batched.shape == (4, 7)
        np.testing.assert_allclose(batched, rows, rtol=1e-5, atol=1e-5)
        obs, *_ = venv.step(batched)


def test_bad_actions_name_the_env_and_the_fix():
    venv = FrankaObstacleVectorEnv(2)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions must have shape \(2, 7\)"):
        venv.step(np.zeros(7, np.float32))
    bad = np.zeros((2, 7), np.float32)
    bad[1, 0] = 100.0
    with pytest.raises(ValueError, match=r"env 1: action out of bounds at joints \[0\]"):
        venv.step(bad)
    with pytest.raises(ValueError, match=r"options\['goal'\] must have a leading dimension"):
        venv.reset(options={"goal": np.zeros(3)})
