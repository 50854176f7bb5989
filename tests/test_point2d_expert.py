"""The 2-D experts: reach every goal without collision, stay in the action bounds, V monotone.

Reduced size here (a few hundred sampled tasks); the full-size check is `-m slow` and the paper
protocol itself is checked when its dataset is generated (generation refuses a failed episode).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import rmp_envs  # noqa: F401
from benchmarks.protocol.evaluate import LYAPUNOV_RTOL, lyapunov_stats
from policies import make_policy
from rmp_envs import point2d as P
from rmp_envs.rollout import rollout
from tests.point2d_reference import fused_expert

torch.set_num_threads(1)


def _tasks(k: int, n_scenes: int, per_scene: int, seed: int):
    return P.sample_tasks(np.random.default_rng(seed), k, n_scenes, per_scene)


def _check(env_id: str, k: int, n_scenes: int, per_scene: int, seed: int):
    expert = make_policy("expert", env_id)
    g, o, q, qd = _tasks(k, n_scenes, per_scene, seed)
    r = rollout(expert, env_id, {"goal": g, "obstacles": o, "q0": q, "qd0": qd})
    assert r.success.all(), np.flatnonzero(~r.success)
    assert not r.collision.any()
    assert np.abs(r.action).max() <= P.ACTION_BOUND  # raise-mode would have refused anyway
    mono, rises = lyapunov_stats(r.V, r.length)
    assert mono.all(), rises.max()
    return rises.max()


@pytest.mark.parametrize(
    ("env_id", "k"), [("rmp_envs/2d1level-v0", 1), ("rmp_envs/2d2level-v0", 2)]
)
def test_expert_reaches_goals_reduced(env_id, k):
    _check(env_id, k, n_scenes=20, per_scene=10, seed=123)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("env_id", "k"), [("rmp_envs/2d1level-v0", 1), ("rmp_envs/2d2level-v0", 2)]
)
def test_expert_reaches_goals_thousands(env_id, k):
    _check(env_id, k, n_scenes=200, per_scene=15, seed=7)


def test_expert_V_rises_only_by_integration_error():
    """The rise of V between steps shrinks with the control period (it is integration error)."""
    expert = make_policy("expert", "rmp_envs/2d2level-v0").double()
    g, o, q, qd = _tasks(2, 4, 3, seed=5)
    rises = []
    for dt in (0.02, 0.01):
        qq, vv = torch.tensor(q), torch.tensor(qd)
        aux = {"goal": torch.tensor(g), "obstacles": torch.tensor(o)}
        worst, V_prev = 0.0, None
        with torch.no_grad():
            for _ in range(int(12 / dt)):
                out = expert.evaluate({"q": qq, "qd": vv, **aux})
                if V_prev is None:
                    V0 = out.V.abs()
                else:
                    worst = max(worst, float(((out.V - V_prev) / V0).max()))
                V_prev = out.V
                qq, vv = qq + dt * vv + 0.5 * dt * dt * out.qdd, vv + dt * out.qdd
        rises.append(worst)
    assert rises[1] < LYAPUNOV_RTOL
    assert rises[1] < 0.5 * rises[0]


def test_env_expert_and_make_policy_agree():
    env = gym.make("rmp_envs/2d1level-v0")
    obs, _ = env.reset(seed=3)
    a1, _ = env.unwrapped.expert().predict(obs)
    a2, _ = make_policy("expert", "2d1level").predict(obs)
    np.testing.assert_array_equal(a1, a2)
    assert a1.dtype == np.float32 and a1.shape == (2,)
    obs, *_ = env.step(a1)
    assert env.observation_space.contains(obs)


def test_bench_fused_expert_is_the_2d2level_expert():
    """The hand-fused expert of tools/perf/bench_rmp.py computes the expert's action (float64):
    weights, their gradients and the h terms included."""
    pol = make_policy("expert", "2d2level").double()
    g, o, q, qd = _tasks(2, 16, 4, seed=7)
    t, _ = pol.as_tensors(
        {
            "q": q,
            "qd": qd + np.random.default_rng(0).normal(0, 1, qd.shape),
            "goal": g,
            "obstacles": o,
        }
    )
    torch.testing.assert_close(fused_expert()(t), pol.act(t), rtol=1e-10, atol=1e-10)
