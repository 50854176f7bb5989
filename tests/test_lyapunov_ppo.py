"""LyapunovPPO: the one-step prediction of V equals the env, the projection removes violations."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

pytest.importorskip("stable_baselines3")

import rmp_envs  # noqa: F401
from benchmarks.algorithms.lyapunov_ppo import (
    LyapunovPPO,
    LyapunovProjection,
    buffer_reference_index,
    one_step_change,
)
from policies import make_policy
from rmp_envs.rollout import rollout
from tests.test_rollout_engine import _episodes_2d

torch.set_num_threads(1)

ENV = "rmp_envs/2d2level-v0"


def _obs_along(r, ep, i, keys, dtype):
    L = int(r.length[i])
    out = {"q": r.q[i, :L], "qd": r.qd[i, :L]}
    for k in keys:
        if k not in out:
            out[k] = np.repeat(ep[k][i][None], L, 0)
    return {k: torch.as_tensor(v, dtype=dtype) for k, v in out.items()}, L


@pytest.mark.parametrize("name", ["expert", "rmpfusion"])
def test_one_step_change_equals_the_env_rollout(name):
    """The double-integrator prediction of V(s') - V(s) is the rollout's recorded change."""
    pol = make_policy(name, ENV, seed=2).double()
    ep = _episodes_2d(2, 4, seed=11)
    r = rollout(pol, ENV, ep, max_steps=300, action_bounds="clip", record_V=True)
    bound = torch.as_tensor(r.action_bound, dtype=torch.float64)
    for i in range(4):
        obs, L = _obs_along(r, ep, i, pol.obs_keys, torch.float64)
        with torch.no_grad():
            dV, V, _ = one_step_change(pol, obs, -bound, bound, r.dt)
        np.testing.assert_allclose(V.numpy(), r.V[i, :L], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(dV.numpy(), np.diff(r.V[i, : L + 1]), rtol=1e-9, atol=1e-10)


def test_one_step_change_clips_the_action_as_the_env_applies_it():
    """With a tight box the prediction is V at the env's own step of the clipped action."""
    from rmp_envs.point2d import step_dynamics

    pol = make_policy("expert", ENV).double()
    ep = _episodes_2d(2, 6, seed=5)
    obs = {
        "q": torch.as_tensor(ep["q0"]),
        "qd": torch.as_tensor(ep["qd0"] + 0.5),
        "goal": torch.as_tensor(ep["goal"]),
        "obstacles": torch.as_tensor(ep["obstacles"]),
    }
    box = torch.full((2,), 0.5, dtype=torch.float64)
    with torch.no_grad():
        dV, V, _ = one_step_change(pol, obs, -box, box, 0.01)
        a = pol.evaluate(obs).qdd.numpy()
        assert (np.abs(a) > 0.5).any()  # the clip matters
        q1, qd1 = step_dynamics(obs["q"].numpy(), obs["qd"].numpy(), np.clip(a, -0.5, 0.5), 0.01)
        V1 = pol.evaluate(dict(obs, q=torch.as_tensor(q1), qd=torch.as_tensor(qd1))).V
    np.testing.assert_allclose((dV + V).numpy(), V1.numpy(), rtol=1e-12)


def test_one_step_change_is_differentiable_like_autodiff_of_a_direct_evaluation():
    pol = make_policy("rmpfusion", ENV, seed=4).double()
    env = gym.make(ENV)
    o, _ = env.reset(seed=3)
    obs = {k: torch.as_tensor(o[k], dtype=torch.float64)[None] for k in pol.obs_keys}
    bound = torch.full((2,), 100.0, dtype=torch.float64)
    dV, _, _ = one_step_change(pol, obs, -bound, bound, 0.01)
    grads = torch.autograd.grad(dV.sum(), list(pol.parameters()), allow_unused=True)

    def direct():
        out = pol.evaluate(obs)
        a = out.qdd.clamp(-100, 100)
        nxt = dict(obs, q=obs["q"] + 0.01 * obs["qd"] + 0.5e-4 * a, qd=obs["qd"] + 0.01 * a)
        return pol.evaluate(nxt).V - out.V

    ref = torch.autograd.grad(direct().sum(), list(pol.parameters()), allow_unused=True)
    assert any(g is not None and g.abs().max() > 0 for g in grads)
    for g, h in zip(grads, ref, strict=True):
        if g is None:
            assert h is None
        else:
            torch.testing.assert_close(g, h, rtol=1e-10, atol=1e-14)


def test_buffer_reference_index():
    starts = np.array([[1, 0], [0, 1], [1, 0], [0, 0]], dtype=np.float32)
    np.testing.assert_array_equal(buffer_reference_index(starts), [[0, 0], [0, 1], [2, 1], [2, 1]])


@pytest.mark.parametrize(
    ("kw", "msg"),
    [
        ({"dt": 0.0}, "LyapunovProjection: dt must be a positive number of seconds, got 0.0"),
        ({"rtol": -1.0}, "LyapunovProjection: rtol must be positive, got -1.0"),
        ({"margin": 0.0}, "LyapunovProjection: margin must be in (0, 1], got 0.0"),
        ({"margin": 1.5}, "LyapunovProjection: margin must be in (0, 1], got 1.5"),
        ({"max_steps": -1}, "LyapunovProjection: max_steps must be an int >= 0, got -1"),
        ({"memory": 0}, "LyapunovProjection: memory must be an int >= 1, got 0"),
        ({"learning_rate": 0.0}, "LyapunovProjection: learning_rate must be positive, got 0.0"),
    ],
)
def test_projection_settings_are_validated(kw, msg):
    args = {"dt": 0.01, "rtol": 0.05, **kw}
    with pytest.raises(ValueError) as e:
        LyapunovProjection(**args)
    assert str(e.value) == msg


def _model(tmp_path, lyapunov, seed=0, name="rmpfusion", n_steps=128, horizon=None):
    from stable_baselines3.common.env_util import make_vec_env

    from policies.sb3 import RMPActorCriticPolicy, base_policy_kwargs

    path = tmp_path / f"{name}.pt"
    make_policy(name, ENV, seed=seed).save(path)
    kw = {} if horizon is None else {"max_episode_steps": horizon}
    venv = make_vec_env(ENV, n_envs=4, seed=seed, env_kwargs=kw)
    return LyapunovPPO(
        RMPActorCriticPolicy,
        venv,
        n_steps=n_steps,
        batch_size=128,
        n_epochs=1,
        seed=seed,
        policy_kwargs=base_policy_kwargs(path),
        lyapunov=lyapunov,
    )


def _collect(model):
    model._setup_learn(total_timesteps=model.n_steps * model.n_envs)
    cb = model._init_callback(None)
    model.collect_rollouts(model.env, cb, model.rollout_buffer, n_rollout_steps=model.n_steps)


def test_projection_removes_the_violations_and_leaves_a_satisfied_policy_alone(tmp_path):
    # a long hold (dt 0.3 s instead of the env's 0.01 s) makes V rise on many visited states
    strict = LyapunovProjection(dt=0.3, rtol=0.05, margin=0.5, max_steps=400, memory=1)
    model = _model(tmp_path, strict)
    _collect(model)
    before = [p.detach().clone() for p in model.policy.base.parameters()]
    stats = model.project()
    assert stats["states"] == 128 * 4
    assert stats["violations_before"] > 0.01
    assert stats["violations_after"] == 0.0 and stats["max_excess_after"] <= 0
    assert 0 < stats["projection_steps"] <= 400
    assert any(
        not torch.equal(a, b) for a, b in zip(before, model.policy.base.parameters(), strict=True)
    )
    # the projected policy satisfies the bound: a second projection measures and changes nothing
    after = [p.detach().clone() for p in model.policy.base.parameters()]
    again = model.project()  # memory=1: the same buffer again
    assert again["violations_before"] == 0.0 and again["projection_steps"] == 0.0
    for a, b in zip(after, model.policy.base.parameters(), strict=True):
        assert torch.equal(a, b)


def test_projection_states_are_the_same_before_and_after_ppo_flattens_the_buffer(tmp_path):
    model = _model(
        tmp_path, LyapunovProjection(dt=0.3, rtol=0.05, max_steps=0, memory=1), horizon=50
    )
    _collect(model)
    buf = model.rollout_buffer
    assert buf.episode_starts[1:].any()  # episodes restart inside the buffer: references differ
    model._remember(model.policy.base)
    obs_a, ref_a = model._remembered(model.policy.base)
    list(buf.get(batch_size=64))  # what PPO's epochs do: swap and flatten, env-major
    assert buf.generator_ready
    model._remember(model.policy.base)  # memory=1: replaces the first
    obs_b, ref_b = model._remembered(model.policy.base)

    def pairs(obs, ref):
        return sorted(
            zip(map(tuple, obs["q"].tolist()), map(tuple, obs["q"][ref].tolist()), strict=True)
        )

    assert pairs(obs_a, ref_a) == pairs(obs_b, ref_b)
    assert not torch.equal(obs_a["q"], obs_b["q"])  # the orders do differ


def test_learn_logs_the_projection_and_saves(tmp_path):
    from stable_baselines3 import PPO

    model = _model(tmp_path, LyapunovProjection(dt=0.01, rtol=0.05, max_steps=5, memory=2))
    model.learn(total_timesteps=3 * 128 * 4)
    logged = model.logger.name_to_value
    assert {"lyapunov/violations_before", "lyapunov/projection_steps"} <= set(logged)
    assert logged["lyapunov/rejected"] == 0.0
    _, ref = model._remembered(model.policy.base)
    assert len(ref) == logged["lyapunov/states"]  # the window: the last 2 updates' states
    assert len(model._memory) == 3  # and one more, for a rejection to pop
    model.save(tmp_path / "m.zip")
    loaded = PPO.load(tmp_path / "m.zip")
    for a, b in zip(model.policy.parameters(), loaded.policy.parameters(), strict=True):
        assert torch.equal(a, b)


def test_projection_refuses_policies_without_a_lyapunov_function(tmp_path):
    model = _model(tmp_path, LyapunovProjection(dt=0.01, rtol=0.05), name="mlp")
    _collect(model)
    with pytest.raises(TypeError) as e:
        model.project()
    assert str(e.value) == (
        "LyapunovPPO's projection needs an RMPActorCriticPolicy around an RMPPolicy (a policy "
        "with a Lyapunov function), got MLPPolicy; pass lyapunov=None for other policies"
    )


def test_an_update_the_projection_cannot_repair_is_rejected(tmp_path):
    # max_steps=0: the projection only measures; with violations the PPO update is undone
    model = _model(tmp_path, LyapunovProjection(dt=0.3, rtol=0.05, max_steps=0, memory=1))
    _collect(model)
    before = [p.detach().clone() for p in model.policy.base.parameters()]
    critic = [p.detach().clone() for p in model.policy.value_net.parameters()]
    model.train()
    logged = model.logger.name_to_value
    assert logged["lyapunov/violations_before"] > 0 and logged["lyapunov/rejected"] == 1.0
    for a, b in zip(before, model.policy.base.parameters(), strict=True):
        assert torch.equal(a, b)  # the actor is the one before the update
    assert model._memory == []  # and the rejected actor's states are forgotten
    assert any(  # the critic did learn
        not torch.equal(a, b)
        for a, b in zip(critic, model.policy.value_net.parameters(), strict=True)
    )
    # the same update without the projection does change the actor
    plain = _model(tmp_path, None)
    _collect(plain)
    start = [p.detach().clone() for p in plain.policy.base.parameters()]
    plain.train()
    assert any(
        not torch.equal(a, b) for a, b in zip(start, plain.policy.base.parameters(), strict=True)
    )
    assert "lyapunov/rejected" not in plain.logger.name_to_value


def test_rollout_states_are_the_deterministic_rollouts_of_training_episodes():
    from benchmarks.algorithms.ppo_eval import RolloutStates

    pol = make_policy("rmpfusion", ENV, seed=1)
    ep = _episodes_2d(2, 5, seed=21)
    src = RolloutStates(ENV, ep, n=2, seed=0, max_steps=60)
    seen = []
    for _ in range(5):  # 5 calls x 2 episodes: every episode twice, in the seeded order
        idx = src.order[np.arange(src.pos, src.pos + 2) % 5]
        obs, ref = src(pol)
        seen += idx.tolist()
        r = rollout(
            pol, ENV, {k: v[idx] for k, v in ep.items()}, max_steps=60, action_bounds="clip"
        )
        n0, n1 = int(r.length[0]), int(r.length[1])
        assert len(ref) == n0 + n1 and set(obs) == set(pol.obs_keys)
        np.testing.assert_array_equal(obs["q"], np.concatenate([r.q[0, :n0], r.q[1, :n1]]))
        np.testing.assert_array_equal(obs["qd"], np.concatenate([r.qd[0, :n0], r.qd[1, :n1]]))
        np.testing.assert_array_equal(ref, [0] * n0 + [n0] * n1)
        np.testing.assert_array_equal(obs["q"][ref], np.repeat(ep["q0"][idx], [n0, n1], 0))
        np.testing.assert_array_equal(obs["goal"][n0:], np.repeat(ep["goal"][idx[1]][None], n1, 0))
    assert sorted(seen) == sorted(list(range(5)) * 2)
    assert RolloutStates(ENV, ep, 2, seed=0).order.tolist() == src.order.tolist()  # seeded


def test_learn_constrains_the_states_of_the_state_source(tmp_path):
    from benchmarks.algorithms.ppo_eval import RolloutStates

    model = _model(tmp_path, LyapunovProjection(dt=0.3, rtol=0.05, max_steps=3, memory=2))
    ep = _episodes_2d(2, 4, seed=8)
    model.lyapunov_states = RolloutStates(ENV, ep, n=2, seed=1, max_steps=40)
    model.learn(total_timesteps=128 * 4)
    obs, ref = model._remembered(model.policy.base)
    n = model.logger.name_to_value["lyapunov/states"]
    assert n == len(ref) <= 2 * 40 and obs["q"].shape == (n, 2)
    # states from the training episodes, not the rollout buffer's
    assert {tuple(x) for x in obs["q"][ref].tolist()} <= {
        tuple(x) for x in ep["q0"].astype(np.float32).tolist()
    }

    def bad(actor):
        return {k: np.zeros((3, 2)) for k in actor.obs_keys}, np.zeros(2, dtype=np.int64)

    model.lyapunov_states = bad
    with pytest.raises(
        ValueError,
        match=r"^LyapunovPPO: lyapunov_states must return \(obs, ref\) with one row per state",
    ):
        model._remember(model.policy.base)


def test_box_excess_and_the_projection_keeps_actions_inside_the_box(tmp_path):
    from benchmarks.algorithms.lyapunov_ppo import box_excess

    low, high = torch.tensor([-1.0, -2.0]), torch.tensor([1.0, 2.0])
    a = torch.tensor([[0.5, 0.0], [1.5, 0.0], [0.0, -3.0], [-1.0, 2.0]])
    torch.testing.assert_close(box_excess(a, low, high), torch.tensor([-0.25, 0.25, 0.25, 0.0]))
    # a box at 60 % of the largest action the untrained learner takes on its visited states
    model = _model(tmp_path, LyapunovProjection(dt=0.01, rtol=0.05, max_steps=300, memory=1))
    _collect(model)
    model._remember(model.policy.base)
    obs, _ = model._remembered(model.policy.base)
    with torch.no_grad():
        lim = 0.6 * float(model.policy.base.act(obs).abs().max())
    model.action_space.low[:], model.action_space.high[:] = -lim, lim
    stats = model.project()
    assert stats["box_violations_before"] > 0
    assert stats["violations_after"] == 0.0  # V bound and box, on every state
    with torch.no_grad():
        assert float(model.policy.base.act(obs).abs().max()) <= lim


def test_a_rejected_update_leaves_the_window_of_accepted_states_whole(tmp_path):
    import dataclasses

    # memory=1: accept an update (a hold so short nothing violates), then reject one (dt 0.3 on
    # the same buffer's states); before, the rejection emptied the window
    model = _model(tmp_path, LyapunovProjection(dt=1e-4, rtol=0.05, max_steps=0, memory=1))
    _collect(model)
    model.train()
    assert model.logger.name_to_value["lyapunov/rejected"] == 0.0
    accepted, _ = model._remembered(model.policy.base)
    model.lyapunov = dataclasses.replace(model.lyapunov, dt=0.3)
    model.train()
    assert model.logger.name_to_value["lyapunov/rejected"] == 1.0
    kept, _ = model._remembered(model.policy.base)
    assert torch.equal(kept["q"], accepted["q"])  # not emptied by the rejected update's eviction
