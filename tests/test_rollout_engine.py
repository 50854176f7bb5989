"""The one rollout engine: every batched backend equals the generic gym.make lockstep backend."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import rmp_envs  # noqa: F401
from benchmarks.protocol.generate import franka_tasks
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
def test_franka_backend_equals_gym():
    env_id = "rmp_envs/FrankaObstacle-v0"
    expert = make_policy("expert", env_id)
    ep = franka_tasks(7, 2)
    a = rollout(expert, env_id, ep, max_steps=40, action_bounds="clip")
    b = rollout(expert, env_id, ep, max_steps=40, action_bounds="clip", backend="gym")
    _same(a, b, atol=1e-12)
    assert a.extras["ee"].shape == (2, a.q.shape[1], 3) and a.dt == 0.02


@pytest.mark.mujoco
def test_franka_envs_are_reused_and_step_as_new_ones(monkeypatch):
    """The lockstep engine keeps the envs of a finished rollout for the next one: a reused env,
    reset to a full task, must give bitwise what a new env gives."""
    import rmp_envs.franka.rollout as FR

    env_id = "rmp_envs/FrankaObstacle-v0"
    policies = [make_policy("expert", env_id), make_policy("rmpfusion", env_id, seed=2)]
    eps = [franka_tasks(3, 3), franka_tasks(5, 2)]

    def runs():
        return [
            rollout(p, env_id, ep, max_steps=60, action_bounds="clip")
            for p in policies
            for ep in eps
        ]

    monkeypatch.setattr(FR, "_POOL", {})
    monkeypatch.setattr(FR, "_POOL_MAX", 0)  # every rollout on new envs
    fresh = runs()
    assert FR._POOL == {} or all(not v for v in FR._POOL.values())
    monkeypatch.setattr(FR, "_POOL_MAX", 24)
    made = []
    real_init = FR.FrankaObstacleEnv.__init__

    def counting_init(self, *a, **k):
        made.append(1)
        real_init(self, *a, **k)

    monkeypatch.setattr(FR.FrankaObstacleEnv, "__init__", counting_init)
    reused = runs()
    assert len(made) == 3  # the first rollout's three envs serve all four rollouts
    for a, b in zip(fresh, reused, strict=True):
        for f in ("q", "qd", "action", "raw_action", "V", "length", "success", "collision"):
            x, y = getattr(a, f), getattr(b, f)
            assert (x is None and y is None) or np.array_equal(x, y), f
        for k in a.extras:
            assert np.array_equal(a.extras[k], b.extras[k]), k


def test_franka_pool_key_refuses_sampled_tasks_and_unhashable_arguments():
    import rmp_envs.franka.rollout as FR

    full = {"q": 1, "qd": 2, "goal": 3, "obstacles": 4}
    assert FR._pool_key({"n_obstacles": 1}, [full]) == (("n_obstacles", 1),)
    assert FR._pool_key({"n_obstacles": 1}, [{**full, "goal": None}]) is None
    assert FR._pool_key({"n_obstacles": 1}, [{"q": 1, "qd": 2, "obstacles": 4}]) is None
    assert FR._pool_key({"fixed_obstacles": np.zeros((1, 4))}, [full]) is None
