"""The native 2-D vector envs step for step equal N single ``gym.make`` envs (autoreset included)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import rmp_envs  # noqa: F401
from rmp_envs import point2d as P
from rmp_envs.point2d.vector import Point2D2LevelVectorEnv, Point2DVectorEnv

IDS = [("rmp_envs/2d1level-v0", 1), ("rmp_envs/2d2level-v0", 2)]
KEYS = ("is_success", "collision", "out_of_bounds", "goal_distance", "min_clearance")


def _assert_row(obs, rew, term, trunc, info, i, single):
    s_obs, s_rew, s_term, s_trunc, s_info = single
    for k, v in s_obs.items():
        assert np.array_equal(obs[k][i], v), (i, k)
    assert rew[i] == s_rew and term[i] == s_term and trunc[i] == s_trunc, i
    assert set(s_info) == set(KEYS)
    for k in KEYS:
        assert info[k][i] == s_info[k] and info[f"_{k}"][i], (i, k)


def _ending_options(k: int, n: int, seed: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Tasks for n envs where env 0 succeeds, env 1 leaves the bounds and env 2 collides at step 1
    under the returned actions; the others are ordinary sampled tasks."""
    g, o, q, qd = P.sample_tasks(np.random.default_rng(seed), k, n, 1)
    a = np.zeros((n, 2), np.float32)
    q[0], qd[0] = g[0] + [0.02, 0.0], [0.0, 0.0]
    q[1], qd[1], a[1] = g[1] - [1.0, 0.0], [P.VELOCITY_LIMIT - 0.1, 0.0], [100.0, 0.0]
    c, r = o[2, 0, :2], o[2, 0, 2]
    q[2], qd[2] = c - [r + 0.01, 0.0], [5.0, 0.0]
    return {"goal": g, "obstacles": o, "q": q, "qd": qd}, a


@pytest.mark.parametrize(("env_id", "k"), IDS)
@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_vector_equals_single_envs_with_autoreset(env_id, k, mode):
    n, horizon, seed = 6, 25, 11
    venv = gym.make_vec(
        env_id,
        num_envs=n,
        vectorization_mode="vector_entry_point",
        max_episode_steps=horizon,
        autoreset_mode=mode,
    )
    assert venv.metadata["autoreset_mode"] == mode
    singles = [gym.make(env_id, max_episode_steps=horizon) for _ in range(n)]
    options, first = _ending_options(k, n, seed)
    obs, info = venv.reset(seed=seed, options=options)
    for i, e in enumerate(singles):
        s_obs, s_info = e.reset(seed=seed + i, options={kk: v[i] for kk, v in options.items()})
        _assert_row(
            obs,
            np.zeros(n),
            np.zeros(n, bool),
            np.zeros(n, bool),
            info,
            i,
            (s_obs, 0.0, False, False, s_info),
        )
    rng = np.random.default_rng(0)
    done = np.zeros(n, bool)
    ends = resets = 0
    for t in range(3 * horizon):
        a = first if t == 0 else rng.uniform(-40, 40, (n, 2)).astype(np.float32)
        obs, rew, term, trunc, info = venv.step(a)
        for i, e in enumerate(singles):
            if mode == AutoresetMode.NEXT_STEP and done[i]:
                s_obs, s_info = e.reset()
                single = (s_obs, 0.0, False, False, s_info)
                resets += 1
            else:
                single = e.step(a[i])
                if mode == AutoresetMode.SAME_STEP and (single[2] or single[3]):
                    f_obs, _, _, _, f_info = single
                    assert info["_final_obs"][i] and info["_final_info"][i]
                    for kk, v in f_obs.items():
                        assert np.array_equal(info["final_obs"][i][kk], v)
                    for kk in KEYS:
                        assert info["final_info"][kk][i] == f_info[kk]
                    s_obs, s_info = e.reset()
                    single = (s_obs, single[1], single[2], single[3], s_info)
                    resets += 1
            _assert_row(obs, rew, term, trunc, info, i, single)
        if t == 0:  # the three constructed endings
            end = info["final_info"] if mode == AutoresetMode.SAME_STEP else info
            assert term[:3].all() and not term[3:].any()
            assert end["is_success"][0] and end["out_of_bounds"][1] and end["collision"][2]
        ends += int((term | trunc).sum())
        done = term | trunc
        if mode == AutoresetMode.SAME_STEP and not done.any():
            assert "final_obs" not in info
    assert ends >= n + 3 and resets >= n + 3  # every env truncated at least once


def test_disabled_mode_freezes_ended_envs_until_a_masked_reset():
    n = 4
    venv = Point2D2LevelVectorEnv(n, max_episode_steps=100, autoreset_mode="Disabled")
    options, first = _ending_options(2, n, seed=3)
    _obs0, _ = venv.reset(seed=1, options=options)
    obs1, _rew, term, _trunc, _info = venv.step(first)
    assert term.tolist() == [True, True, True, False]
    obs2, rew2, term2, _trunc2, _ = venv.step(np.full((n, 2), 50.0, np.float32))
    for key in ("q", "qd"):
        assert np.array_equal(obs2[key][:3], obs1[key][:3])  # not stepped
        assert not np.array_equal(obs2[key][3], obs1[key][3])
    assert rew2[:3].tolist() == [0.0] * 3 and term2.tolist() == term.tolist()
    mask = np.array([True, False, False, False])
    obs3, info3 = venv.reset(seed=[7, None, None, None], options={"reset_mask": mask})
    single = gym.make("rmp_envs/2d2level-v0").unwrapped
    s_obs, s_info = single.reset(seed=7)
    assert all(np.array_equal(obs3[k][0], s_obs[k]) for k in s_obs)
    assert all(np.array_equal(obs3[k][1:], obs2[k][1:]) for k in s_obs)
    assert info3["goal_distance"][0] == s_info["goal_distance"]
    _, _, term4, _, _ = venv.step(np.zeros((n, 2), np.float32))
    assert term4.tolist() == [False, True, True, term2[3]]


@pytest.mark.parametrize(("env_id", "k"), IDS)
def test_make_vec_picks_the_native_env_by_default(env_id, k):
    venv = gym.make_vec(env_id, num_envs=3)
    assert isinstance(venv, Point2DVectorEnv) and venv.num_obstacles == k
    assert venv.max_episode_steps == P.MAX_EPISODE_STEPS  # the registered horizon
    assert venv.observation_space["obstacles"].shape == (3, k, 3)
    assert venv.action_space.shape == (3, 2)


def test_episode_options_replay_and_seed_lists():
    venv = Point2D2LevelVectorEnv(3)
    obs, _ = venv.reset(seed=[4, 9, 2])
    again = Point2D2LevelVectorEnv(3)
    obs2, _ = again.reset(options=venv.episode_options())
    assert all(np.array_equal(obs[k], obs2[k]) for k in obs)
    s = gym.make("rmp_envs/2d2level-v0")
    s_obs, _ = s.reset(seed=9)
    assert all(np.array_equal(obs[k][1], s_obs[k]) for k in s_obs)


def test_bad_input_raises_with_the_fix():
    venv = Point2D2LevelVectorEnv(3)
    with pytest.raises(RuntimeError, match="call reset"):
        venv.step(np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"leading dimension num_envs=3"):
        venv.reset(options={"goal": np.zeros(2)})
    with pytest.raises(ValueError, match=r"unknown reset option\(s\) \['start'\]"):
        venv.reset(options={"start": np.zeros((3, 2))})
    with pytest.raises(ValueError, match=r"list of num_envs=3 seeds"):
        venv.reset(seed=[1, 2])
    with pytest.raises(ValueError, match="autoreset_mode must be"):
        Point2D2LevelVectorEnv(2, autoreset_mode="sometimes")
    with pytest.raises(ValueError, match="num_envs must be an int >= 1"):
        Point2D2LevelVectorEnv(0)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must have shape \(3, 2\)"):
        venv.step(np.zeros(2))
    with pytest.raises(ValueError, match="nothing is clipped"):
        venv.step(np.array([[0, 0], [0, 0], [0, 101.0]]))
    with pytest.raises(ValueError, match="reset_mask"):
        venv.reset(options={"reset_mask": np.array([1, 0, 1])})


def test_render_tiles_the_single_env_frames():
    venv = Point2DVectorEnv(5, num_obstacles=1, render_mode="rgb_array", render_envs=3)
    venv.reset(seed=2)
    venv.step(np.full((5, 2), 30.0, np.float32))
    grid = venv.render()
    assert grid.shape == (800, 800, 3) and grid.dtype == np.uint8
    for i, (r, c) in enumerate([(0, 0), (0, 1), (1, 0)]):
        e = P.Point2DEnv(num_obstacles=1, render_mode="rgb_array")
        e.reset(seed=2 + i)
        e.step(np.full(2, 30.0, np.float32))
        assert np.array_equal(grid[400 * r : 400 * (r + 1), 400 * c : 400 * (c + 1)], e.render())
    assert not grid[400:, 400:].any()  # the unused cell is black
    assert Point2DVectorEnv(2).render() is None


@pytest.mark.parametrize(("env_id", "k"), IDS)
def test_expert_predicts_on_the_batched_observation(env_id, k):
    venv = gym.make_vec(env_id, num_envs=8, vectorization_mode="vector_entry_point")
    obs, _ = venv.reset(seed=0)
    expert = venv.unwrapped.expert()
    for _ in range(5):
        batched, _ = expert.predict(obs)
        rows = np.stack([expert.predict({kk: v[i] for kk, v in obs.items()})[0] for i in range(8)])
        assert batched.shape == (8, 2)
        np.testing.assert_allclose(batched, rows, rtol=1e-6, atol=1e-5)
        obs, *_ = venv.step(batched)
