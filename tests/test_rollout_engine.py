"""The one rollout engine: every batched backend equals the generic gym.make lockstep backend."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import rmp_envs  # noqa: F401
from benchmarks.protocol.generate import franka_random_tasks, franka_tasks
from policies import make_policy
from rmp_envs import point2d as P
from rmp_envs.rollout import rollout

torch.set_num_threads(1)


def _episodes_2d(k: int, n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    ep: dict[str, list] = {"goal": [], "obstacles": [], "q0": [], "qd0": []}
    for _ in range(n):
        scene = P.sample_scene(rng, k)
        q, qd = P.sample_initial_state(rng, scene)
        for key, v in (
            ("goal", scene["goal"]),
            ("obstacles", scene["obstacles"]),
            ("q0", q),
            ("qd0", qd),
        ):
            ep[key].append(v)
    return {key: np.array(v) for key, v in ep.items()}


def _same(a, b, atol: float) -> None:
    np.testing.assert_array_equal(a.length, b.length)
    np.testing.assert_array_equal(a.success, b.success)
    np.testing.assert_array_equal(a.collision, b.collision)
    np.testing.assert_array_equal(a.clipped, b.clipped)
    np.testing.assert_allclose(a.q, b.q, rtol=0, atol=atol)
    np.testing.assert_allclose(a.qd, b.qd, rtol=0, atol=atol)
    np.testing.assert_allclose(a.action, b.action, rtol=0, atol=atol)
    np.testing.assert_allclose(a.returns, b.returns, rtol=0, atol=1e-7)
    assert a.dt == b.dt
    if a.V is not None:
        np.testing.assert_allclose(a.V, b.V, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize(
    ("env_id", "k"), [("rmp_envs/2d1level-v0", 1), ("rmp_envs/2d2level-v0", 2)]
)
def test_point2d_backend_equals_gym(env_id, k):
    expert = make_policy("expert", env_id).double()
    ep = _episodes_2d(k, 3, seed=5)
    a = rollout(expert, env_id, ep, max_steps=400)
    b = rollout(expert, env_id, ep, max_steps=400, backend="gym")
    _same(a, b, atol=1e-9)
    assert a.V is not None and a.V.shape == a.q.shape[:2]


def test_clip_counts_and_raise_names_the_fix():
    env_id = "rmp_envs/2d1level-v0"
    ep = _episodes_2d(1, 2, seed=1)

    class Wild(torch.nn.Module):
        dtype = torch.float64

        def forward(self, obs):
            return 500.0 * torch.ones(obs["q"].shape[0], 2, dtype=obs["q"].dtype)

    for backend in (None, "gym"):
        r = rollout(Wild(), env_id, ep, max_steps=5, action_bounds="clip", backend=backend)
        assert (r.clipped == r.length).all() and np.abs(r.action).max() == P.ACTION_BOUND
        with pytest.raises(ValueError, match="use action_bounds='clip'"):
            rollout(Wild(), env_id, ep, max_steps=5, backend=backend)
    with pytest.raises(ValueError, match="action_bounds must be 'raise' or 'clip'"):
        rollout(Wild(), env_id, ep, action_bounds="wrap")


@pytest.mark.mujoco
@pytest.mark.parametrize("tasks", [franka_tasks, franka_random_tasks])
def test_franka_backend_equals_gym(tasks):
    """Fixed and random layouts (the vector env reloads each env's obstacles into its one model)."""
    env_id = "rmp_envs/FrankaObstacle-v0"
    expert = make_policy("expert", env_id)
    ep = tasks(7, 2)
    a = rollout(expert, env_id, ep, max_steps=40, action_bounds="clip")
    b = rollout(expert, env_id, ep, max_steps=40, action_bounds="clip", backend="gym")
    _same(a, b, atol=1e-12)
    assert a.extras["ee"].shape == (2, a.q.shape[1], 3) and a.dt == 0.02


@pytest.mark.parametrize("env_id", ["rmp_envs/2d1level-v0", "rmp_envs/2d2level-v0"])
def test_point2d_backend_matches_the_gym_env_to_the_end(env_id):
    """Whole expert episodes (to success, 4000-step horizon) against ``gym.make`` stepped by hand
    with float64 actions."""
    expert = make_policy("expert", env_id).double()
    env = gym.make(env_id)
    ep: dict[str, list] = {"goal": [], "obstacles": [], "q0": [], "qd0": []}
    trajs = []
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        for key, k in (("goal", "goal"), ("obstacles", "obstacles"), ("q0", "q"), ("qd0", "qd")):
            ep[key].append(obs[k])
        qs = [obs["q"]]
        for _ in range(P.MAX_EPISODE_STEPS):
            with torch.no_grad():
                a = expert(obs).numpy()  # float64 action, no float32 round trip
            obs, _, term, trunc, info = env.step(a)
            qs.append(obs["q"])
            if term or trunc:
                break
        trajs.append((np.array(qs), info))
    r = rollout(expert, env_id, {k: np.array(v) for k, v in ep.items()})
    for i, (qs, info) in enumerate(trajs):
        assert r.length[i] == len(qs) - 1
        np.testing.assert_allclose(r.q[i, : len(qs)], qs, rtol=0, atol=1e-9)
        assert bool(r.success[i]) == info["is_success"] and r.success[i]
        assert bool(r.collision[i]) == info["collision"]
