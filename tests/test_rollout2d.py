"""The batched rollout engine equals stepping the gym env, step for step (float64)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import rmp_envs  # noqa: F401  (registers the envs)
from policies import make_policy
from rmp_envs import point2d as P
from rmp_envs.rollout2d import rollout_point2d

torch.set_num_threads(1)


@pytest.mark.parametrize("env_id", ["rmp_envs/2d1level-v0", "rmp_envs/2d2level-v0"])
def test_engine_matches_gym_env(env_id):
    expert = make_policy("expert", env_id).double()
    env = gym.make(env_id)
    goals, obst, q0, qd0, trajs = [], [], [], [], []
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        goals.append(obs["goal"])
        obst.append(obs["obstacles"])
        q0.append(obs["q"])
        qd0.append(obs["qd"])
        qs = [obs["q"]]
        for _ in range(P.MAX_EPISODE_STEPS):
            with torch.no_grad():
                a = expert(obs).numpy()  # float64 action, no float32 round trip
            obs, _, term, trunc, info = env.step(a)
            qs.append(obs["q"])
            if term or trunc:
                break
        trajs.append((np.array(qs), info))
    r = rollout_point2d(expert, np.array(goals), np.array(obst), np.array(q0), np.array(qd0))
    for i, (qs, info) in enumerate(trajs):
        assert r.length[i] == len(qs) - 1
        np.testing.assert_allclose(r.q[i, : len(qs)], qs, rtol=0, atol=1e-9)
        assert bool(r.success[i]) == info["is_success"]
        assert bool(r.collision[i]) == info["collision"]


def test_engine_raises_or_clips_out_of_bound_actions():
    policy = make_policy("mlp", "rmp_envs/2d1level-v0", seed=0)
    with torch.no_grad():
        policy.out_mean.fill_(10 * P.ACTION_BOUND)  # every action far out of bounds
    args = (
        np.zeros((2, 2)),
        np.array([[[3.0, 3.0, 0.5]]] * 2),
        np.full((2, 2), -3.0),
        np.zeros((2, 2)),
    )
    with pytest.raises(ValueError, match="outside the action bounds"):
        rollout_point2d(policy, *args, max_steps=5, record_V=False)
    r = rollout_point2d(policy, *args, max_steps=5, record_V=False, out_of_bounds_action="clip")
    assert r.clipped.sum() == r.length.sum() > 0
    assert np.all(np.abs(r.action) <= P.ACTION_BOUND)
