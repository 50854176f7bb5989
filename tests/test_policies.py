"""make_policy, the SB3 predict protocol, save/load, parameter matching, untrained stability."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import rmp_envs  # noqa: F401
from benchmarks.protocol.evaluate import lyapunov_stats
from policies import POLICY_NAMES, make_policy
from policies.files import load_policy
from rmp_envs import point2d as P
from rmp_envs.rollout import rollout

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
        match=r"unknown policy name 'ppo'; valid names: \['expert', 'rmpfusion', 'mlp', 'mlp-large', 'mlp-ego', 'rmpflow'\]",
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
    back = load_policy(tmp_path / "p.pt", type(pol))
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
        ep = {"goal": o["goal"], "obstacles": o["obstacles"], "q0": o["q"], "qd0": o["qd"]}
        r = rollout(pol, env_id, ep, max_steps=1500)
        mono, rises = lyapunov_stats(r.V, r.length)
        assert mono.all(), rises
        assert not r.collision.any()


# --------------------------------------------------------------------------------------------------
# Action bounds and SB3 predict semantics; clear errors on non-finite observations
# --------------------------------------------------------------------------------------------------

ALL_ENVS = [*ENVS_2D, pytest.param("rmp_envs/FrankaObstacle-v0", marks=pytest.mark.mujoco)]


def _franka_obs(n: int = 3):
    rng = np.random.default_rng(1)
    q = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 0.0, 0.785]) + rng.uniform(-0.1, 0.1, (n, 7))
    return {
        "q": q,
        "qd": rng.uniform(-0.5, 0.5, (n, 7)),
        "goal": np.tile([0.6, 0.1, 0.3], (n, 1)),
        "obstacles": np.tile([[0.5, 0.0, 0.06, 0.45]], (n, 1, 1)),
        "ee": np.tile([0.3, 0.0, 0.5], (n, 1)),
        "goal_distance": np.full((n, 1), 0.4),
        "obstacle_distance": np.full((n, 1), 0.1),
    }


def _obs_for(env_id: str, n: int = 3):
    return _franka_obs(n) if "Franka" in env_id else _obs(1 if "1level" in env_id else 2, n=n)


@pytest.mark.parametrize("env_id", ALL_ENVS)
def test_action_bounds_come_from_the_task_spec(env_id):
    import gymnasium as gym

    from policies.registry import action_bounds

    space = gym.make(env_id).action_space
    low, high = action_bounds(env_id)
    np.testing.assert_array_equal(np.float32(low), space.low)
    np.testing.assert_array_equal(np.float32(high), space.high)
    for name in POLICY_NAMES:
        pol = make_policy(name, env_id)
        assert pol.action_low.dtype == np.float32 and pol.action_high.dtype == np.float32
        np.testing.assert_array_equal(pol.action_low, space.low)
        np.testing.assert_array_equal(pol.action_high, space.high)
    assert action_bounds("somebody/else-v0") is None


def test_point2d_bound_matches_the_env_constant():
    from policies.tasks.point2d import ACTION_BOUND

    assert ACTION_BOUND == P.ACTION_BOUND


@pytest.mark.parametrize("env_id", ENVS_2D)
def test_expert_predict_clips_act_stays_raw(env_id):
    """Fast toward the obstacle: the barrier asks for 514 m/s^2; predict gives SB3's clip of it."""
    k = 1 if "1level" in env_id else 2
    obs = {
        "q": np.array([0.0, 1.05]),
        "qd": np.array([0.0, -5.0]),
        "goal": np.array([0.0, -3.0]),
        "obstacles": np.array([[0.0, 0.0, 1.0]] + [[3.0, -3.0, 0.5]] * (k - 1)),
    }
    pol = make_policy("expert", env_id)
    raw = pol.forward(obs).detach().numpy()
    assert raw[1] > 5 * P.ACTION_BOUND
    t, _ = pol.as_tensors(obs)
    np.testing.assert_array_equal(pol.act(t)[0].detach().numpy(), raw)
    np.testing.assert_array_equal(pol.evaluate(obs).qdd[0].detach().numpy(), raw)
    a, _ = pol.predict(obs)
    np.testing.assert_array_equal(a, np.clip(raw.astype(np.float32), -100.0, 100.0))
    assert a[1] == P.ACTION_BOUND
    batch = {key: np.stack([v, v]) for key, v in obs.items()}
    np.testing.assert_array_equal(pol.predict(batch)[0], np.stack([a, a]))
    np.testing.assert_array_equal(
        pol.clip_action(pol.forward(batch)).detach().numpy(), np.stack([a, a])
    )


@pytest.mark.parametrize("env_id", ALL_ENVS)
def test_mlp_predict_clips_to_each_tasks_box(env_id):
    pol = make_policy("mlp", env_id)
    with torch.no_grad():
        pol.out_mean.copy_(
            10
            * torch.as_tensor(pol.action_high)
            * torch.tensor([1.0, -1.0]).repeat(pol.out_mean.numel())[: pol.out_mean.numel()]
        )
    obs = _obs_for(env_id)
    raw = pol.forward(obs).detach().numpy()
    assert np.all(np.abs(raw) > pol.action_high)  # every entry out of the box
    a, _ = pol.predict(obs)
    np.testing.assert_array_equal(
        a, np.clip(raw.astype(np.float32), pol.action_low, pol.action_high)
    )
    np.testing.assert_array_equal(np.abs(a), np.broadcast_to(pol.action_high, a.shape))
    pol.double()  # the box does not depend on the policy's dtype
    np.testing.assert_array_equal(pol.predict(obs)[0], a)


def test_policy_without_a_known_task_has_no_box():
    from policies.mlp import MLPPolicy

    pol = MLPPolicy("mlp", "somebody/else-v0", {"q": (2,)}, 2)
    assert pol.action_low is None
    with torch.no_grad():
        pol.out_mean.fill_(1e3)
    a, _ = pol.predict({"q": np.zeros(2)})
    assert np.all(a > 900)  # raw: there is no box to clip to
    pol.set_action_bounds([-1, -2], [1, 2])
    np.testing.assert_array_equal(pol.predict({"q": np.zeros(2)})[0], [1.0, 2.0])
    with pytest.raises(ValueError, match=r"action bounds need low < high of the same shape"):
        pol.set_action_bounds([1, 0], [0, 1])


def test_non_finite_observation_names_key_and_index():
    from policies.base import ObservationError

    pol = make_policy("rmpfusion", "2d2level")
    obs = _obs(2, n=4)
    obs["obstacles"][2, 1, 0] = np.nan
    msg = (
        "rmpfusion policy for rmp_envs/2d2level-v0: observation['obstacles'] has a non-finite "
        "value nan at index (2, 1, 0) (shape (4, 2, 3), float32; 1 non-finite entries in all); "
        "every observation entry must be finite (check the env or the code that built the "
        "observation)"
    )
    for call in (pol.predict, pol.forward, pol.evaluate):
        with pytest.raises(ObservationError) as info:
            call(obs)
        assert str(info.value) == msg
    single = {k: v[0].copy() for k, v in _obs(2).items()}
    single["qd"][1] = -np.inf
    with pytest.raises(
        ValueError,
        match=r"observation\['qd'\] has a non-finite value -inf at index \(1,\) \(shape \(2,\), float32;",
    ):
        make_policy("expert", "2d2level").predict(single)
    with pytest.raises(
        ObservationError, match=r"observation\['q'\] has a non-finite value inf at index \(0, 0\)"
    ):
        make_policy("mlp", "2d2level").predict(
            {**_obs(2, n=2), "q": np.array([[1e300, 0], [0, 0]])}
        )


def test_numpy_observations_convert_like_torch():
    """as_tensors' numpy path (cast and finiteness check in numpy) gives the same tensors, bit
    for bit, as torch.as_tensor of the same values, for float64 (rounded to float32), float32
    (shared), int and non-contiguous inputs, single and batched, float32 and float64 policies."""
    rng = np.random.default_rng(0)
    for dtype in (torch.float32, torch.float64):
        pol = make_policy("rmpfusion", "2d2level")
        pol = pol.double() if dtype == torch.float64 else pol
        for batched in (False, True):
            shape = (5,) if batched else ()
            obs = {
                "q": rng.normal(size=(*shape, 2)) * 10.0 ** rng.integers(-30, 30, size=(*shape, 2)),
                "qd": rng.normal(size=(*shape, 4)).astype(np.float32)[..., ::2],
                "goal": rng.integers(-3, 3, size=(*shape, 2)),
                "obstacles": rng.normal(size=(*shape, 2, 3)),
            }
            t, b = pol.as_tensors(obs)
            assert b == batched
            for k, v in obs.items():
                want = torch.as_tensor(v, dtype=dtype)
                want = want if batched else want[None]
                assert t[k].dtype == dtype and t[k].shape == want.shape
                assert torch.equal(t[k], want), k
    # negative strides (a reversed view) and a 0-d entry keep torch.as_tensor's values and shape
    pol = make_policy("rmpfusion", "2d2level")
    obs = {
        "q": np.arange(4.0)[::-2],
        "qd": np.zeros(2),
        "goal": np.ones(2),
        "obstacles": np.ones((2, 3)),
    }
    t, _ = pol.as_tensors(obs)
    assert torch.equal(t["q"], torch.tensor([[3.0, 1.0]]))
    obs0 = {**obs, "extra": np.array(2.0)}
    pol.obs_keys = (*pol.obs_keys, "extra")
    t, _ = pol.as_tensors(obs0)
    assert t["extra"].shape == (1,) and t["extra"].item() == 2.0


def test_non_finite_action_is_an_error_not_clipped():
    pol = make_policy("mlp", "2d1level")
    with torch.no_grad():
        pol.out_mean.fill_(float("nan"))
    with pytest.raises(ValueError) as info:
        pol.predict(_obs(1, n=3))
    assert str(info.value) == (
        "mlp policy for rmp_envs/2d1level-v0 produced a non-finite action (rows [0, 1, 2]) from a "
        "finite observation; this is a bug of the policy (or its weights), not something predict "
        "may clip"
    )


def test_finite_check_overflowing_sum_is_not_an_error():
    """The fast path sums each key; finite values whose sum overflows are checked exactly."""
    from policies.base import ObservationError, check_finite_observation

    big = {"q": torch.tensor([3e38, 3e38]), "qd": torch.zeros(2, dtype=torch.float64)}
    assert not torch.isfinite(big["q"].sum())
    check_finite_observation(big, "p")  # no error
    with pytest.raises(
        ObservationError,
        match=r"^p: observation\['qd'\] has a non-finite value nan at index \(1,\)",
    ):
        check_finite_observation({**big, "qd": torch.tensor([0.0, float("nan")])}, "p")
    with pytest.raises(ObservationError, match=r"value inf at index \(0,\)"):
        check_finite_observation({"a": torch.tensor([float("inf"), -float("inf")])}, "p")
