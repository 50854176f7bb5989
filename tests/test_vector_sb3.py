"""SB3 on the native vector envs: the adapter equals SB3's DummyVecEnv; PPO trains on 64 envs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env

import rmp_envs  # noqa: F401
from rmp_envs.sb3 import SB3VecEnv, make_sb3_vec_env
from rmp_envs.wrappers import TimeCost

torch.set_num_threads(1)
ENV_ID = "rmp_envs/2d2level-v0"


def test_adapter_steps_as_dummy_vec_env_with_resets():
    """With the fine-tuning reward (TimeCost of 0.3 per second) on both sides."""
    n, horizon = 4, 20
    ours = make_sb3_vec_env(ENV_ID, n, seed=3, cost_per_second=0.3, max_episode_steps=horizon)
    ref = make_vec_env(
        ENV_ID,
        n_envs=n,
        seed=3,
        env_kwargs={"max_episode_steps": horizon},
        wrapper_class=TimeCost,
        wrapper_kwargs={"cost_per_second": 0.3},
    )
    o1, o2 = ours.reset(), ref.reset()
    assert all(np.array_equal(o1[k], o2[k]) for k in o2)
    for a, b in zip(ours.reset_infos, ref.reset_infos, strict=True):
        assert a.keys() == b.keys() and all(a[k] == b[k] for k in b)
    rng = np.random.default_rng(0)
    dones_seen = 0
    for _ in range(2 * horizon + 3):
        act = rng.uniform(-80, 80, (n, 2)).astype(np.float32)
        o1, r1, d1, i1 = ours.step(act)
        o2, r2, d2, i2 = ref.step(act)
        assert all(np.array_equal(o1[k], o2[k]) for k in o2)
        assert np.array_equal(r1, r2) and r1.dtype == r2.dtype and np.array_equal(d1, d2)
        for a, b in zip(i1, i2, strict=True):
            b = {k: v for k, v in b.items() if k != "episode"}
            assert a.keys() == b.keys()
            for k, v in b.items():
                if k == "terminal_observation":
                    assert all(np.array_equal(a[k][kk], v[kk]) for kk in v)
                else:
                    assert a[k] == v, k
        dones_seen += int(d1.sum())
    assert dones_seen >= n  # every env truncated and was reset at least once


def test_adapter_refuses_other_autoreset_modes_and_uneven_options():
    venv = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="vector_entry_point")
    with pytest.raises(ValueError, match="autoreset_mode=SAME_STEP"):
        SB3VecEnv(venv)
    with pytest.raises(ValueError, match="cost_per_second must be a finite number >= 0"):
        make_sb3_vec_env(ENV_ID, 2, cost_per_second=-1.0)
    env = make_sb3_vec_env(ENV_ID, 2)
    env.set_options([{"qd": np.zeros(2)}, {}])
    with pytest.raises(ValueError, match="every env the same keys"):
        env.reset()
    env.set_options({"qd": np.zeros(2)})
    obs = env.reset()
    assert np.array_equal(obs["qd"], np.zeros((2, 2)))


def test_ppo_learns_on_64_batched_envs():
    env = make_sb3_vec_env(ENV_ID, 64, seed=0, max_episode_steps=50)
    model = PPO("MultiInputPolicy", env, n_steps=8, batch_size=128, n_epochs=1, seed=0,
                device="cpu")  # fmt: skip
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(3 * 64 * 8)
    assert model.num_timesteps == 3 * 64 * 8
    assert any(
        not torch.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True)
    )
    obs = env.reset()
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (64, 2) and np.all(np.abs(action) <= 100.0)
