"""Tests for the 2-D point-robot environments (rmp_envs.point2d) and the rasteriser (render2d)."""

from __future__ import annotations

import sys
import types
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from hypothesis import given, settings
from hypothesis import strategies as st
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from rmp_envs import point2d as p2
from rmp_envs import render2d
from rmp_envs.point2d import (
    ACTION_BOUND,
    COLLISION_PENALTY,
    DT,
    GOAL_CLEARANCE,
    GOAL_TOLERANCE,
    MAX_EPISODE_STEPS,
    MIN_OBSTACLE_GAP,
    OBSTACLE_RADIUS_RANGE,
    START_CLEARANCE,
    START_RADIUS,
    SUCCESS_BONUS,
    Point2D1LevelEnv,
    Point2D2LevelEnv,
    Point2DEnv,
    clearances,
    sample_initial_state,
    sample_scene,
    step_dynamics,
)

IDS = {
    "rmp_envs/2d1level-v0": ("rmp_envs.point2d:Point2D1LevelEnv", 1),
    "rmp_envs/2d2level-v0": ("rmp_envs.point2d:Point2D2LevelEnv", 2),
}

# Warnings the checkers emit by design of the task (DESIGN.md sec. 4), filtered with the reason:
EXPECTED_WARNINGS = (
    # actions are accelerations in physical units (m/s^2, +-ACTION_BOUND), not normalised to [-1, 1]
    "symmetric and normalized",
    # obstacles is a (K, 3) table of rows (cx, cy, r) by contract; SB3's MultiInput policy flattens it
    "Your observation obstacles has an unconventional shape",
)


@pytest.fixture(scope="module", autouse=True)
def registered():
    for env_id, (entry, _) in IDS.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=entry, max_episode_steps=MAX_EPISODE_STEPS)


def _unexpected(record) -> list[str]:
    msgs = [str(w.message) for w in record]
    return [m for m in msgs if not any(e in m for e in EXPECTED_WARNINGS)]


def _seg_clearance(a: np.ndarray, b: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """Signed clearance of the segment a->b from each obstacle (K,)."""
    d = b - a
    c = obstacles[:, :2]
    t = np.clip(((c - a) @ d) / (d @ d), 0.0, 1.0)
    closest = a + t[:, None] * d
    return np.linalg.norm(c - closest, axis=1) - obstacles[:, 2]


def _rollout(env, seed, actions, options=None):
    obs, info = env.reset(seed=seed, options=options)
    traj = [(obs, 0.0, False, False, info)]
    for a in actions:
        out = env.step(a)
        traj.append(out)
        if out[2] or out[3]:
            break
    return traj


def _assert_same_traj(t1, t2):
    assert len(t1) == len(t2)
    for (o1, r1, te1, tr1, i1), (o2, r2, te2, tr2, i2) in zip(t1, t2, strict=True):
        assert o1.keys() == o2.keys()
        for k in o1:
            np.testing.assert_array_equal(o1[k], o2[k])
        assert (r1, te1, tr1) == (r2, te2, tr2)
        assert i1 == i2


# --------------------------------------------------------------------------------------------------
# Checkers
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", list(IDS))
@pytest.mark.parametrize("render_mode", [None, "rgb_array"])
def test_env_checkers(env_id, render_mode):
    env = gym.make(env_id, render_mode=render_mode)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        gym_check_env(env.unwrapped, skip_render_check=render_mode is None)
        sb3_check_env(env, warn=True)
    assert _unexpected(record) == []
    assert env.spec.max_episode_steps == MAX_EPISODE_STEPS
    env.close()


@pytest.mark.parametrize("env_id", list(IDS))
def test_spaces(env_id):
    k = IDS[env_id][1]
    env = gym.make(env_id)
    space = env.observation_space
    assert set(space.spaces) == {"q", "qd", "goal", "obstacles"}
    assert space["q"].shape == (2,) and space["qd"].shape == (2,) and space["goal"].shape == (2,)
    assert space["obstacles"].shape == (k, 3)
    for s in space.spaces.values():
        assert s.dtype == np.float64
        assert np.all(np.isfinite(s.low)) and np.all(np.isfinite(s.high))
    assert env.action_space.shape == (2,)
    np.testing.assert_array_equal(env.action_space.high, [ACTION_BOUND, ACTION_BOUND])
    assert env.unwrapped.dt == DT
    obs, _ = env.reset(seed=3)
    assert obs["obstacles"].shape == (k, 3)
    assert obs in space


def test_one_step_from_limits_stays_in_observation_bounds():
    """Worst case: a state at the termination limits plus a full action stays inside the bounds."""
    env = Point2D1LevelEnv()
    q = np.array([p2.POSITION_LIMIT, -p2.POSITION_LIMIT])
    qd = np.array([p2.VELOCITY_LIMIT, -p2.VELOCITY_LIMIT])
    a = np.array([ACTION_BOUND, -ACTION_BOUND])
    q1, qd1 = step_dynamics(q, qd, a)
    assert env.observation_space["q"].contains(q1)
    assert env.observation_space["qd"].contains(qd1)
    assert p2.out_of_bounds(q1, qd1)


# --------------------------------------------------------------------------------------------------
# Determinism and replay
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", list(IDS))
def test_seeded_determinism(env_id):
    actions = np.random.default_rng(0).uniform(-3, 3, size=(50, 2)).astype(np.float32)
    e1, e2 = gym.make(env_id), gym.make(env_id)
    _assert_same_traj(_rollout(e1, 7, actions), _rollout(e2, 7, actions))
    o_a, _ = e1.reset(seed=7)
    o_b, _ = e1.reset(seed=8)
    assert not np.array_equal(o_a["goal"], o_b["goal"])
    assert not np.array_equal(o_a["obstacles"], o_b["obstacles"])
    # unseeded resets continue the stream: successive tasks differ
    o_c, _ = e1.reset()
    assert not np.array_equal(o_b["obstacles"], o_c["obstacles"])


@pytest.mark.parametrize("env_id", list(IDS))
def test_replay_through_options(env_id):
    actions = np.random.default_rng(1).uniform(-5, 5, size=(60, 2))
    src = gym.make(env_id)
    src.reset(seed=11)
    opts = src.unwrapped.episode_options()
    ref = _rollout(src, 11, actions)
    dst = gym.make(env_id)
    replay = _rollout(dst, 999, actions, options=opts)  # the seed must not matter
    _assert_same_traj(ref, replay)
    # options taken from the observation itself (what a dataset stores) replay too
    obs0 = ref[0][0]
    replay2 = _rollout(dst, None, actions, options=dict(obs0))
    _assert_same_traj(ref, replay2)


def test_one_scene_many_initial_states():
    """The paper's protocol: several unique initial states in one fixed scene."""
    env = Point2D2LevelEnv()
    obs, _ = env.reset(seed=5)
    scene = {"goal": obs["goal"], "obstacles": obs["obstacles"]}
    starts = []
    for s in range(20):
        o, info = env.reset(seed=100 + s, options=scene)
        np.testing.assert_array_equal(o["goal"], scene["goal"])
        np.testing.assert_array_equal(o["obstacles"], scene["obstacles"])
        assert info["min_clearance"] >= START_CLEARANCE
        starts.append(np.concatenate([o["q"], o["qd"]]))
    assert len({tuple(x) for x in starts}) == 20


def test_partial_options_sample_the_rest():
    env = Point2D2LevelEnv()
    goal = np.array([1.0, -2.0])
    for seed in range(30):
        obs, info = env.reset(seed=seed, options={"goal": goal, "qd": None})
        np.testing.assert_array_equal(obs["goal"], goal)
        assert np.min(clearances(goal, obs["obstacles"])) >= GOAL_CLEARANCE
        assert info["min_clearance"] >= START_CLEARANCE
    q = np.array([-3.0, 3.0])
    obs, _ = env.reset(seed=0, options={"q": q, "qd": [0.5, 0.0]})
    np.testing.assert_array_equal(obs["q"], q)
    np.testing.assert_array_equal(obs["qd"], [0.5, 0.0])
    assert np.min(clearances(q, obs["obstacles"])) >= START_CLEARANCE


def test_constructor_fixed_task():
    obstacles = np.array([[0.0, 0.0, 1.0]])
    env = gym.make("rmp_envs/2d1level-v0", goal=[3.0, 0.0], obstacles=obstacles)
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        np.testing.assert_array_equal(obs["goal"], [3.0, 0.0])
        np.testing.assert_array_equal(obs["obstacles"], obstacles)
    obs, _ = env.reset(seed=0, options={"goal": [-3.0, 0.0]})  # options override kwargs
    np.testing.assert_array_equal(obs["goal"], [-3.0, 0.0])


# --------------------------------------------------------------------------------------------------
# Pure functions
# --------------------------------------------------------------------------------------------------


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 40),
    batch=st.lists(st.integers(1, 3), min_size=0, max_size=2),
)
def test_step_dynamics_constant_acceleration_closed_form(seed, n, batch):
    rng = np.random.default_rng(seed)
    shape = (*batch, 2)
    q0, v0, a = (rng.uniform(-3, 3, shape) for _ in range(3))
    q, v = q0, v0
    for _ in range(n):
        q, v = step_dynamics(q, v, a)
    t = n * DT
    np.testing.assert_allclose(q, q0 + v0 * t + 0.5 * a * t**2, rtol=0, atol=1e-11)
    np.testing.assert_allclose(v, v0 + a * t, rtol=0, atol=1e-12)


def test_step_dynamics_matches_fine_integration_piecewise_constant():
    rng = np.random.default_rng(0)
    acc = rng.uniform(-ACTION_BOUND, ACTION_BOUND, size=(30, 2))
    q, v = np.array([0.3, -0.2]), np.array([1.0, 0.5])
    qf, vf = q.copy(), v.copy()
    sub = 2000
    h = DT / sub
    for a in acc:
        q, v = step_dynamics(q, v, a)
        for _ in range(sub):  # midpoint-velocity Euler, exact for constant a up to rounding
            vn = vf + h * a
            qf = qf + 0.5 * h * (vf + vn)
            vf = vn
    np.testing.assert_allclose(q, qf, atol=1e-9)
    np.testing.assert_allclose(v, vf, atol=1e-9)
    # ... and the exact formula as stated in the docstring, bit for bit
    qa, va = step_dynamics(np.ones(2), np.ones(2), np.ones(2))
    np.testing.assert_array_equal(qa, 1.0 + DT * 1.0 + (0.5 * DT**2) * 1.0)
    np.testing.assert_array_equal(va, 1.0 + DT * 1.0)


def test_clearances_hand_made():
    obstacles = np.array([[0.0, 0.0, 1.0], [3.0, 4.0, 2.0]])
    np.testing.assert_allclose(clearances(np.array([0.0, 0.0]), obstacles), [-1.0, 3.0])
    np.testing.assert_allclose(clearances(np.array([2.0, 0.0]), obstacles), [1.0, np.sqrt(17) - 2])
    np.testing.assert_allclose(clearances(np.array([3.0, 2.0]), obstacles), [np.sqrt(13) - 1, 0.0])
    # batched: (B, 2) points with shared (K, 3) and with per-item (B, K, 3) obstacles
    pts = np.array([[0.0, 0.0], [3.0, 4.0]])
    np.testing.assert_allclose(clearances(pts, obstacles), [[-1.0, 3.0], [4.0, -2.0]])
    per = np.stack([obstacles, obstacles[::-1]])
    np.testing.assert_allclose(clearances(pts, per), [[-1.0, 3.0], [-2.0, 4.0]])
    assert p2.collided(pts, obstacles).tolist() == [True, True]
    assert p2.collided(np.array([3.0, 2.0]), obstacles)  # on the surface counts as collision
    assert p2.reached_goal(np.array([0.0, 0.0999]), np.zeros(2))
    assert not p2.reached_goal(np.array([0.0, GOAL_TOLERANCE]), np.zeros(2))


@pytest.mark.parametrize("k", [1, 2])
def test_scene_and_start_distribution_properties(k):
    rng = np.random.default_rng(123)
    n = 400
    blocked = 0
    for _ in range(n):
        scene = sample_scene(rng, k)
        g, obs, s = scene["goal"], scene["obstacles"], scene["start_center"]
        assert obs.shape == (k, 3) and g.shape == (2,) and s.shape == (2,)
        r = obs[:, 2]
        assert np.all(r >= OBSTACLE_RADIUS_RANGE[0]) and np.all(r <= OBSTACLE_RADIUS_RANGE[1])
        assert np.min(clearances(g, obs)) >= GOAL_CLEARANCE
        assert np.min(clearances(s, obs)) >= START_RADIUS + START_CLEARANCE
        assert np.all(np.abs(g) <= p2.ARENA) and np.all(np.abs(obs[:, :2]) <= p2.ARENA)
        # by construction every obstacle crosses the start_center->goal segment (>= 0.25 m deep)
        assert np.all(_seg_clearance(s, g, obs) <= -0.25 + 1e-12)
        if k == 2:
            gap = np.linalg.norm(obs[0, :2] - obs[1, :2]) - r.sum()
            assert gap >= MIN_OBSTACLE_GAP
        q0, qd0 = sample_initial_state(rng, scene)
        assert np.linalg.norm(q0 - s) <= START_RADIUS
        assert np.min(clearances(q0, obs)) >= START_CLEARANCE
        assert np.all(np.abs(qd0) <= p2.INITIAL_SPEED)
        blocked += np.min(_seg_clearance(q0, g, obs)) <= 0.0
    # from the actual initial position, the straight line to the goal hits an obstacle in >= 95 %
    # of scenes (measured: 99.9 % for K=1, 100 % for K=2 over 2000 scenes)
    assert blocked / n >= 0.95


def test_sample_scene_is_deterministic_and_rejects_bad_k():
    a = sample_scene(np.random.default_rng(4), 2)
    b = sample_scene(np.random.default_rng(4), 2)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    with pytest.raises(ValueError, match=r"num_obstacles must be an int in \[1, 3\], got 0"):
        sample_scene(np.random.default_rng(0), 0)


# --------------------------------------------------------------------------------------------------
# Episode end and rewards
# --------------------------------------------------------------------------------------------------


def test_collision_terminates_with_penalty():
    env = gym.make("rmp_envs/2d1level-v0")
    opts = {"goal": [-4.0, 0.0], "obstacles": [[1.0, 0.0, 0.5]], "q": [0.0, 0.0], "qd": [0.0, 0.0]}
    _, info = env.reset(seed=0, options=opts)
    assert not info["collision"] and info["min_clearance"] == pytest.approx(0.5)
    for _ in range(100):
        prev = info["goal_distance"]
        _, reward, terminated, truncated, info = env.step(np.array([ACTION_BOUND, 0.0], np.float32))
        if terminated:
            break
    assert terminated and not truncated
    assert info["collision"] and not info["is_success"] and info["min_clearance"] <= 0
    assert reward == pytest.approx(prev - info["goal_distance"] - COLLISION_PENALTY)


def test_goal_terminates_with_bonus():
    env = gym.make("rmp_envs/2d1level-v0")
    opts = {"goal": [1.0, 0.0], "obstacles": [[-3.0, 3.0, 0.5]], "q": [0.0, 0.0], "qd": [0.0, 0.0]}
    obs, info = env.reset(seed=0, options=opts)
    total = 0.0
    for _ in range(400):
        # PD toward the goal, well inside the action bound
        a = np.clip(8.0 * (obs["goal"] - obs["q"]) - 5.0 * obs["qd"], -ACTION_BOUND, ACTION_BOUND)
        prev = info["goal_distance"]
        obs, reward, terminated, _, info = env.step(a)
        total += reward
        if terminated:
            break
    assert terminated and info["is_success"] and not info["collision"]
    assert info["goal_distance"] < GOAL_TOLERANCE
    assert reward == pytest.approx(prev - info["goal_distance"] + SUCCESS_BONUS)
    # dense progress telescopes: total = initial distance - final distance + bonus
    assert total == pytest.approx(1.0 - info["goal_distance"] + SUCCESS_BONUS)


def test_out_of_bounds_terminates_and_truncation_from_time_limit():
    env = gym.make("rmp_envs/2d1level-v0")
    opts = {
        "goal": [0.0, -4.0],
        "obstacles": [[0.0, -2.0, 0.5]],
        "q": [9.99, 0.0],
        "qd": [5.0, 0.0],
    }
    env.reset(seed=0, options=opts)
    _, _, terminated, _, info = env.step([0.0, 0.0])
    assert terminated and info["out_of_bounds"] and not info["collision"]
    # standing still: never terminates, truncated by the registered TimeLimit (MAX_EPISODE_STEPS)
    opts = {"goal": [0.0, -4.0], "obstacles": [[0.0, -2.0, 0.5]], "q": [0.0, 3.0], "qd": [0.0, 0.0]}
    env.reset(seed=0, options=opts)
    for t in range(MAX_EPISODE_STEPS):
        _, _, terminated, truncated, _ = env.step(np.zeros(2))
        assert not terminated
        assert truncated == (t == MAX_EPISODE_STEPS - 1)
    assert env.unwrapped.step(np.zeros(2))[3] is False  # step itself never truncates


def test_info_keys_and_fresh_copies():
    env = Point2D2LevelEnv()
    obs, info = env.reset(seed=0)
    keys = {"is_success", "collision", "out_of_bounds", "goal_distance", "min_clearance"}
    assert set(info) == keys
    obs["q"][:] = 1e6
    obs["obstacles"][:] = 0.0
    info["collision"] = True
    obs2, _, _, _, info2 = env.step(np.zeros(2))
    assert set(info2) == keys and info2 is not info
    assert np.all(np.abs(obs2["q"]) < 10) and np.all(obs2["obstacles"][:, 2] > 0)
    assert isinstance(info2["is_success"], bool) and isinstance(info2["goal_distance"], float)


@pytest.mark.parametrize(
    "action",
    [np.array([1.0, -2.0], np.float32), np.array([1.0, -2.0]), [1.0, -2.0], np.array([1, -2])],
)
def test_accepted_action_types_give_same_result(action):
    env = Point2D1LevelEnv()
    env.reset(seed=0)
    o1 = env.step(action)[0]
    env.reset(seed=0)
    o2 = env.step(np.array([1.0, -2.0]))[0]
    np.testing.assert_array_equal(o1["q"], o2["q"])


# --------------------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("action", "match"),
    [
        (np.zeros(3), r"action must have shape \(2,\), got \(3,\)"),
        (np.zeros((1, 2)), r"action must have shape \(2,\), got \(1, 2\)"),
        (np.array(["a", "b"]), r"action must be a numeric .* got dtype <U1"),
        (np.array([True, False]), r"action must be a numeric .* got dtype bool"),
        (np.array([np.nan, 0.0]), r"action must be finite, got \[nan, 0.0\]"),
        (np.array([np.inf, 0.0]), r"action must be finite"),
        (np.array([100.5, 0.0]), r"action must lie within \[-100.0, 100.0\] m/s\^2 per axis"),
        ([[1.0], [2.0, 3.0]], r"action must be a numeric array of shape \(2,\)"),
    ],
)
def test_bad_actions(action, match):
    env = Point2D1LevelEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)


def test_step_before_reset():
    with pytest.raises(RuntimeError, match=r"call reset\(\) before step\(\)"):
        Point2D1LevelEnv().step(np.zeros(2))


OBS1 = [[0.0, 0.0, 1.0]]


@pytest.mark.parametrize(
    ("options", "match"),
    [
        (
            {"start": [0, 0]},
            r"unknown reset option\(s\) \['start'\]; valid keys are \['goal', 'obstacles', 'q', 'qd'\]",
        ),
        (
            {"goal": [0.0, 1.0, 2.0]},
            r"options\['goal'\] must have shape \(2,\) \(x, y in m\), got \(3,\)",
        ),
        ({"goal": [np.nan, 1.0]}, r"options\['goal'\] must be finite"),
        ({"goal": ["a", "b"]}, r"options\['goal'\] must be a numeric array"),
        ({"goal": [11.0, 0.0]}, r"options\['goal'\] must lie within \+-10.0 m per axis"),
        (
            {"obstacles": [[0.0, 0.0, 1.0], [2.0, 2.0, 1.0]]},
            r"options\['obstacles'\] must have shape \(1, 3\)",
        ),
        (
            {"obstacles": [[0.0, 0.0, 0.0]]},
            r"options\['obstacles'\] radius must be positive, got radii \[0.0\]",
        ),
        ({"obstacles": [[0.0, 0.0, -1.0]]}, r"put a radius > 0 m in column 2"),
        ({"obstacles": [[0.0, np.inf, 1.0]]}, r"options\['obstacles'\] must be finite"),
        (
            {"goal": [0.5, 0.0], "obstacles": OBS1},
            r"goal \[0.5, 0.0\] lies inside obstacle 0 .*; move the goal or the obstacle",
        ),
        (
            {"q": [0.0, 0.2], "obstacles": OBS1},
            r"initial position q \[0.0, 0.2\] lies inside obstacle 0 .*; choose a q outside every obstacle",
        ),
        ({"q": [0.0]}, r"options\['q'\] must have shape \(2,\)"),
        ({"qd": [60.0, 0.0]}, r"options\['qd'\] must lie within \+-50.0 m/s per axis"),
    ],
)
def test_bad_reset_options(options, match):
    env = Point2D1LevelEnv()
    with pytest.raises(ValueError, match=match):
        env.reset(seed=0, options=options)


def test_infeasible_fixed_parts_are_reported():
    # a fixed goal in a corner behind a fixed obstacle wall: the sampled start region cannot fit
    env = Point2D1LevelEnv()
    with pytest.raises(
        ValueError,
        match=r"could not sample an admissible scene around the fixed \['goal', 'obstacles'\]",
    ):
        env.reset(seed=0, options={"goal": [0.0, 9.5], "obstacles": [[0.0, 0.0, 9.0]]})


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"num_obstacles": 0}, r"num_obstacles must be an int in \[1, 3\], got 0"),
        ({"num_obstacles": 2.0}, r"num_obstacles must be an int in \[1, 3\], got 2.0"),
        ({"num_obstacles": True}, r"num_obstacles must be an int in \[1, 3\], got True"),
        (
            {"render_mode": "human"},
            r"render_mode must be None or one of \['rgb_array'\], got 'human'",
        ),
        ({"goal": [1.0]}, r"goal must have shape \(2,\)"),
        ({"obstacles": [[0.0, 0.0, -0.5]]}, r"obstacles radius must be positive"),
        (
            {"goal": [0.0, 0.0], "obstacles": [[0.0, 0.0, 1.0]]},
            r"goal \[0.0, 0.0\] lies inside obstacle 0",
        ),
    ],
)
def test_bad_constructor_kwargs(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Point2DEnv(**kwargs)


# --------------------------------------------------------------------------------------------------
# Expert hook and rendering
# --------------------------------------------------------------------------------------------------


def test_expert_hook(monkeypatch):
    calls = []
    fake = types.ModuleType("policies")
    fake.make_policy = lambda name, env_id: calls.append((name, env_id)) or "expert-object"
    monkeypatch.setitem(sys.modules, "policies", fake)
    assert Point2D1LevelEnv().expert() == "expert-object"
    assert Point2D2LevelEnv().expert() == "expert-object"
    assert calls == [("expert", "rmp_envs/2d1level-v0"), ("expert", "rmp_envs/2d2level-v0")]
    with pytest.raises(RuntimeError, match="no registered id and no shipped expert"):
        Point2DEnv(num_obstacles=3).expert()


def test_render_rgb_array():
    env = gym.make("rmp_envs/2d2level-v0", render_mode="rgb_array")
    obs, _ = env.reset(seed=2)
    img0 = env.render()
    assert img0.dtype == np.uint8 and img0.shape == (400, 400, 3)
    view = env.unwrapped._viewport
    for i, (cx, cy, _) in enumerate(obs["obstacles"]):
        col, row = view.to_pixel(np.array([cx, cy])).astype(int)
        assert tuple(img0[row, col]) == render2d.OBSTACLE_COLORS[i]
    gcol, grow = view.to_pixel(obs["goal"]).astype(int)
    assert tuple(img0[grow, gcol]) == render2d.ORANGE
    for _ in range(10):
        env.step(np.array([5.0, 5.0]))
    img1 = env.render()
    assert not np.array_equal(img0, img1)
    rcol, rrow = view.to_pixel(env.unwrapped._q).astype(int)
    assert tuple(img1[rrow, rcol]) == render2d.BLACK
    assert np.any(np.all(img1 == render2d.TRAIL, axis=-1))  # the trail is drawn
    assert Point2D1LevelEnv().render() is None  # render_mode=None renders nothing


def test_render2d_primitives():
    view = render2d.Viewport(50, 50, 5.0)
    img = view.blank()
    render2d.fill_circle(img, view, np.array([0.0, 0.0]), 1.0, (255, 0, 0))
    assert tuple(img[25, 25]) == (255, 0, 0) and tuple(img[0, 0]) == render2d.WHITE
    # area close to pi r^2 in pixels (5 px per m)
    n = np.all(img == (255, 0, 0), axis=-1).sum()
    assert abs(n - np.pi * 25) < 10
    render2d.fill_square(img, view, np.array([4.0, 4.0]), 0.5, (0, 255, 0))
    assert tuple(img[5, 45]) == (0, 255, 0)  # +y is up: y=4 m is near the top row
    render2d.polyline(
        img, view, np.array([[-4.0, -4.0], [4.0, -4.0], [20.0, 20.0]]), (0, 0, 255), 1
    )
    row = np.all(img[45] == (0, 0, 255), axis=-1)
    assert row[5:45].all()  # gap-free horizontal segment; off-canvas parts are clipped silently


OBS2 = [[-2.0, 0.0, 1.0], [2.0, 0.5, 0.8]]


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (
            {"goal": [2.0, 0.0], "obstacles": OBS2},
            "goal [2.0, 0.0] lies inside obstacle 1 [2.0, 0.5, 0.8] (clearance -0.3 m <= 0); "
            "move the goal or the obstacle",
        ),
        (
            {"goal": [2.0, 1.3], "obstacles": OBS2},  # on the surface counts as inside
            "goal [2.0, 1.3] lies inside obstacle 1 [2.0, 0.5, 0.8] (clearance 0 m <= 0); "
            "move the goal or the obstacle",
        ),
        (
            {"q": [-2.5, 0.0], "goal": [0.0, 3.0], "obstacles": OBS2},
            "initial position q [-2.5, 0.0] lies inside obstacle 0 [-2.0, 0.0, 1.0] (clearance "
            "-0.5 m <= 0); choose a q outside every obstacle",
        ),
    ],
)
def test_2d2level_goal_or_start_inside_an_obstacle(options, message):
    env = Point2D2LevelEnv()
    with pytest.raises(ValueError) as info:
        env.reset(seed=0, options=options)
    assert str(info.value) == message


def test_2d2level_option_goal_checked_against_constructor_obstacles():
    env = Point2D2LevelEnv(obstacles=OBS2)
    with pytest.raises(ValueError, match=r"^goal \[-2.0, 0.5\] lies inside obstacle 0 "):
        env.reset(seed=0, options={"goal": [-2.0, 0.5]})
    # sampled parts never put the goal or the start inside an obstacle
    for seed in range(20):
        obs, info = env.reset(seed=seed, options={"goal": [0.0, 4.0]})
        assert np.min(p2.clearances(obs["goal"], obs["obstacles"])) >= p2.GOAL_CLEARANCE
        assert info["min_clearance"] >= p2.START_CLEARANCE


def test_sample_tasks_is_seeded_and_draws_scenes_then_their_starts():
    from rmp_envs.point2d import sample_tasks

    g, o, q, qd = sample_tasks(np.random.default_rng(5), 2, 3, 4)
    assert g.shape == (12, 2) and o.shape == (12, 2, 3) and q.shape == qd.shape == (12, 2)
    again = sample_tasks(np.random.default_rng(5), 2, 3, 4)
    for a, b in zip((g, o, q, qd), again, strict=True):
        np.testing.assert_array_equal(a, b)
    # four starts per scene, in order: the same goal and obstacles within a scene, new ones after
    np.testing.assert_array_equal(g[0], g[3])
    assert not np.array_equal(g[3], g[4])
    rng = np.random.default_rng(5)
    scene = sample_scene(rng, 2)
    np.testing.assert_array_equal(scene["goal"], g[0])
    np.testing.assert_array_equal(sample_initial_state(rng, scene)[0], q[0])
