"""make_policy, the SB3 predict protocol, save/load, parameter matching, untrained stability."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import rmp_envs  # noqa: F401
from benchmarks.evaluate import lyapunov_stats
from policies import POLICY_NAMES, make_policy
from rmp_envs import point2d as P
from rmp_envs.rollout2d import rollout_point2d

torch.set_num_threads(1)
ENVS_2D = ["rmp_envs/2d1level-v0", "rmp_envs/2d2level-v0"]


def _obs(k: int, n: int = 5, seed: int = 0):
    rng = np.random.default_rng(seed)
    scenes = [P.sample_scene(rng, k) for _ in range(n)]
    starts = [P.sample_initial_state(rng, s) for s in scenes]
    return {
        "q": np.array([s[0] for s in starts]),
        "qd": np.array([s[1] for s in starts]),
        "goal": np.array([s["goal"] for s in scenes]),
        "obstacles": np.array([s["obstacles"] for s in scenes]),
    }


def test_unknown_name_lists_valid_names():
    with pytest.raises(
        ValueError,
        match=r"unknown policy name 'ppo'; valid names: \['expert', 'rmpfusion', 'mlp', 'mlp-large'\]",
    ):
        make_policy("ppo", "2d1level")
    with pytest.raises(ValueError, match="unknown env id 'cartpole'"):
        make_policy("expert", "cartpole")


@pytest.mark.parametrize("env_id", ENVS_2D)
def test_parameter_counts_match(env_id):
    n_rmp = make_policy("rmpfusion", env_id).n_params
    n_mlp = make_policy("mlp", env_id).n_params
    n_large = make_policy("mlp-large", env_id).n_params
    assert abs(n_mlp - n_rmp) / n_rmp <= 0.10
    assert abs(n_large / n_rmp - 5.8) / 5.8 <= 0.10
    assert make_policy("expert", env_id).n_params == 0


@pytest.mark.parametrize("name", POLICY_NAMES)
def test_predict_protocol_batched_and_single(name):
    pol = make_policy(name, "2d2level", seed=1)
    obs = _obs(2)
    a, state = pol.predict(obs, state=None, episode_start=None, deterministic=True)
    assert state is None and a.shape == (5, 2) and a.dtype == np.float32
    single = {k: v[0] for k, v in obs.items()}
    a0, _ = pol.predict(single)
    assert a0.shape == (2,)
    np.testing.assert_allclose(a0, a[0], rtol=1e-5, atol=1e-5)
    torch_obs = {k: torch.as_tensor(v) for k, v in obs.items()}
    np.testing.assert_allclose(pol.predict(torch_obs)[0], a, rtol=1e-6)


def test_double_gives_float64_and_nodes():
    pol = make_policy("rmpfusion", "2d2level").double()
    out = pol.evaluate(_obs(2), nodes=True)
    assert out.qdd.dtype == torch.float64 and out.V.shape == (5,)
    assert {"root", "attractor", "obstacles", "obstacle0", "obstacle1"} <= set(out.nodes)
    np.testing.assert_allclose(out.nodes["attractor"].x.numpy(), _obs(2)["q"] - _obs(2)["goal"])


@pytest.mark.parametrize("name", ["rmpfusion", "mlp", "mlp-large"])
def test_save_load_roundtrip(tmp_path, name):
    pol = make_policy(name, "2d1level", seed=3)
    with torch.no_grad():
        for p in pol.parameters():
            p.add_(0.01 * torch.randn_like(p))
    pol.save(tmp_path / "p.pt")
    back = type(pol).load(tmp_path / "p.pt")
    obs = _obs(1)
    np.testing.assert_array_equal(back.predict(obs)[0], pol.predict(obs)[0])
    assert back.name == name and back.config["seed"] == 3


def test_seeds_change_initialisation():
    a = make_policy("rmpfusion", "2d1level", seed=0).predict(_obs(1))[0]
    b = make_policy("rmpfusion", "2d1level", seed=1).predict(_obs(1))[0]
    c = make_policy("rmpfusion", "2d1level", seed=0).predict(_obs(1))[0]
    assert not np.allclose(a, b) and np.array_equal(a, c)


@pytest.mark.parametrize(("env_id", "k"), [(ENVS_2D[0], 1), (ENVS_2D[1], 2)])
def test_untrained_rmpfusion_is_stable(env_id, k):
    """Theorem 2: random positive weights already give a policy whose V decays, and it never collides."""
    for seed in (0, 1):
        pol = make_policy("rmpfusion", env_id, seed=seed)
        o = _obs(k, n=8, seed=seed)
        r = rollout_point2d(pol, o["goal"], o["obstacles"], o["q"], o["qd"], max_steps=1500)
        mono, rises = lyapunov_stats(r.V, r.length)
        assert mono.all(), rises
        assert not r.collision.any()
