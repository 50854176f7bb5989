"""The SB3 adapter (policies.sb3) and the PPO fine-tuning cell (benchmarks.pipeline.finetune)."""

from __future__ import annotations

import csv
import dataclasses
import json

import gymnasium as gym
import numpy as np
import pytest
import torch

pytest.importorskip("stable_baselines3")

import rmp_envs  # noqa: F401
from policies import make_policy
from policies.files import load_policy

torch.set_num_threads(1)

ENV = "rmp_envs/2d1level-v0"


def _obs_batch(env, n, seed=0):
    obs = [env.reset(seed=seed + i)[0] for i in range(n)]
    return {k: np.stack([o[k] for o in obs]) for k in obs[0]}


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    d = tmp_path_factory.mktemp("bc")
    out = {}
    for name in ("rmpfusion", "mlp"):
        p = make_policy(name, ENV, seed=3)
        if name == "mlp":  # non-trivial standardisation buffers must travel too
            with torch.no_grad():
                p.in_mean.uniform_(-1, 1)
                p.in_std.uniform_(0.5, 2)
                p.out_mean.uniform_(-1, 1)
                p.out_std.uniform_(1, 3)
        path = d / "cells" / f"2d1level__{name}__s0__test" / "policy.pt"
        p.save(path)
        out[name] = path
    return out


@pytest.mark.parametrize("name", ["rmpfusion", "mlp"])
def test_bc_checkpoint_gives_identical_actions(ckpts, name):
    from policies.sb3 import RMPActorCriticPolicy, from_bc_checkpoint

    env = gym.make(ENV)
    bc = load_policy(ckpts[name])
    model = from_bc_checkpoint(ckpts[name], env, n_steps=64, batch_size=32, seed=0)
    assert isinstance(model.policy, RMPActorCriticPolicy)
    # the Gaussian mean is the policy itself: no extra action layer, only log_std + the critic
    assert model.policy.base.n_params == bc.n_params
    assert not hasattr(model.policy, "action_net")
    critic = sum(
        p.numel() for m in (model.policy.critic, model.policy.value_net) for p in m.parameters()
    )
    assert sum(p.numel() for p in model.policy.parameters()) == bc.n_params + critic + 2
    single = env.reset(seed=5)[0]
    a_sb3, _ = model.predict(single, deterministic=True)
    a_bc, _ = bc.predict(single)
    assert a_sb3.dtype == np.float32 and a_sb3.shape == (2,)
    np.testing.assert_array_equal(a_sb3, np.clip(a_bc, -100, 100))
    batch = _obs_batch(env, 7)
    a_sb3, _ = model.predict(batch, deterministic=True)
    a_bc, _ = bc.predict(batch)
    assert a_sb3.shape == (7, 2)
    np.testing.assert_array_equal(a_sb3, np.clip(a_bc, -100, 100))
    assert np.abs(a_bc).max() < 100  # the comparison is not decided by clipping
    # stochastic actions are around the mean with the initial std (log_std_init 0 -> std 1)
    dist = model.policy.get_distribution(model.policy.obs_to_tensor(batch)[0])
    np.testing.assert_allclose(dist.distribution.stddev.detach().numpy(), 1.0)


def test_wrapping_in_memory_module_and_errors():
    from stable_baselines3 import PPO

    from policies.sb3 import RMPActorCriticPolicy

    env = gym.make(ENV)
    base = make_policy("expert", ENV)
    model = PPO(
        RMPActorCriticPolicy,
        env,
        policy_kwargs={"base_policy": base, "log_std_init": -1.0},
        n_steps=64,
        batch_size=32,
    )
    obs = env.reset(seed=1)[0]
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], base.predict(obs)[0])
    np.testing.assert_allclose(model.policy.log_std.detach().numpy(), -1.0)
    with pytest.raises(ValueError, match="needs policy_kwargs base_policy"):
        PPO(RMPActorCriticPolicy, env, n_steps=64, batch_size=32)


def test_missing_sb3_is_an_actionable_import_error(monkeypatch):
    import importlib
    import sys

    monkeypatch.setitem(sys.modules, "stable_baselines3", None)
    monkeypatch.delitem(sys.modules, "policies.sb3", raising=False)
    with pytest.raises(ImportError, match=r'pip install "rmp-envs\[sb3\]"'):
        importlib.import_module("policies.sb3")


def test_ppo_learns_records_V_and_round_trips(ckpts, tmp_path):
    from stable_baselines3 import PPO

    from benchmarks.pipeline.finetune import evaluate_sb3
    from policies.sb3 import from_bc_checkpoint

    env = gym.make(ENV)
    model = from_bc_checkpoint(
        ckpts["rmpfusion"], env, n_steps=128, batch_size=64, n_epochs=2, seed=0
    )
    before = {k: v.detach().clone() for k, v in model.policy.base.state_dict().items()}
    model.learn(256)
    after = model.policy.base.state_dict()
    assert model.num_timesteps == 256
    assert any(not torch.equal(before[k], after[k]) for k in before), (
        "PPO did not update the RMP weights"
    )
    # evaluation rollouts on a few fixed tasks record V (short horizon through rmp_envs.rollout)
    batch = _obs_batch(env, 3)
    episodes = {
        "goal": batch["goal"],
        "obstacles": batch["obstacles"],
        "q0": batch["q"],
        "qd0": batch["qd"],
    }
    r = evaluate_sb3(model, "rmp_envs/2d1level-v0", episodes)
    assert 0.0 <= r["lyapunov_monotone"] <= 1.0 and np.isfinite(r["return_mean"])
    assert model.policy.base.dtype == torch.float32  # restored after the float64 rollout
    # save / load without the BC checkpoint file: re-created by name, weights from the zip
    path = tmp_path / "model.zip"
    model.save(path)
    ckpts["rmpfusion"].rename(ckpts["rmpfusion"].with_suffix(".moved"))
    try:
        loaded = PPO.load(path)
    finally:
        ckpts["rmpfusion"].with_suffix(".moved").rename(ckpts["rmpfusion"])
    a0, _ = model.predict(batch, deterministic=True)
    a1, _ = loaded.predict(batch, deterministic=True)
    np.testing.assert_array_equal(a0, a1)
    np.testing.assert_array_equal(
        loaded.policy.log_std.detach().numpy(), model.policy.log_std.detach().numpy()
    )
    v0 = model.policy.predict_values(model.policy.obs_to_tensor(batch)[0])
    v1 = loaded.policy.predict_values(loaded.policy.obs_to_tensor(batch)[0])
    torch.testing.assert_close(v0, v1, rtol=0, atol=0)


@pytest.fixture(scope="module")
def quick_data(tmp_path_factory):
    from benchmarks.pipeline.runner import ensure_data

    d = tmp_path_factory.mktemp("data")
    ensure_data([ENV], d, "quick", log=lambda *a: None)
    return d


def test_finetune_cell_writes_curve_model_row(ckpts, quick_data, tmp_path, monkeypatch):
    import benchmarks.pipeline.finetune as F
    import rmp_envs.rollout as R
    from benchmarks.protocol.methods import load_checkpoint

    real = R.vector_rollout  # 300 steps max keep the evaluations short
    monkeypatch.setattr(R, "vector_rollout", lambda *a, **k: real(*a, **{**k, "max_steps": 300}))
    bc_dir = ckpts["rmpfusion"].parents[2]
    cfg = F.FinetuneConfig(
        envs=("2d1level",),
        methods=("rmpfusion", "ppo"),
        timesteps=256,
        n_envs=2,
        n_steps=64,
        batch_size=64,
        n_epochs=2,
        eval_every=1,
        n_eval_episodes=3,
        bc_dir=str(bc_dir),
        out=str(tmp_path),
        data_dir=str(quick_data),
    )
    assert cfg.settings("2d1level").time_cost == 0.2  # unset settings are the protocol's
    rows = F.run_finetune(cfg, log=lambda *a: None)
    assert [r["method"] for r in rows] == ["rmpfusion+ppo", "ppo"]
    rmp, ppo = rows
    assert rmp["snapshot"] == rmp["timesteps"] == 256
    assert rmp["train_iterations"] == 2 and rmp["n_evaluations"] == 3
    assert 0.0 <= rmp["lyapunov_monotone_training_min"] <= 1.0
    assert 0.0 <= rmp["lyapunov_monotone"] <= 1.0  # the whole test split after training
    assert ppo["lyapunov_monotone_training_min"] is None and "lyapunov_monotone" not in ppo
    for r in rows:
        assert r["success_ci_low"] <= r["success_rate"] <= r["success_ci_high"]
        assert r["n_params"] > 0 and r["train_seconds"] > 0 and r["time_ratio_mean"] > 0
        assert {"online_loss", "batch_loss", "success_rate_before", "git_commit"} <= set(r)
        # the objective is the env return minus the time cost of the episode
        assert r["objective_before"] < r["return_before"]
    cell = tmp_path / "finetune" / "2d1level__rmpfusion+ppo__s0"
    with open(cell / "curve.csv") as fh:
        curve = list(csv.DictReader(fh))
    assert [int(c["timesteps"]) for c in curve] == [0, 128, 256]
    assert all(0.0 <= float(c["lyapunov_monotone"]) <= 1.0 for c in curve)
    assert rmp["lyapunov_monotone_training_min"] == min(
        float(c["lyapunov_monotone"]) for c in curve
    )
    assert np.isnan(float(curve[0]["approx_kl"])) and float(curve[-1]["approx_kl"]) >= 0
    # the RMP learner is trained with the Lyapunov projection (LyapunovPPO), logged per update
    assert np.isnan(float(curve[0]["projection_states"]))
    n1, n2 = (float(c["projection_states"]) for c in curve[1:])
    assert 0 < n1 < n2 <= 2 * 3 * 300  # memory grows: 3 training episodes' rollouts per update
    assert {float(c["projection_rejected"]) for c in curve[1:]} <= {0.0, 1.0}
    assert rmp["projection_violations_max"] == max(
        float(c["projection_violations_before"]) for c in curve[1:]
    )
    assert rmp["projection_steps_total"] == sum(
        float(c["projection_projection_steps"]) for c in curve[1:]
    )
    assert ppo["projection_violations_max"] is None and ppo["projection_steps_total"] is None
    assert (cell / "model.zip").is_file() and (cell / "rollouts.npz").is_file()
    # the fine-tuned module is a safe checkpoint whose actions are the PPO model's means
    from stable_baselines3 import PPO

    tuned = load_checkpoint(cell / "policy.pt")
    model = PPO.load(cell / "model.zip")
    obs = _obs_batch(gym.make(ENV), 4, seed=30)
    np.testing.assert_array_equal(
        np.clip(tuned.predict(obs)[0], -100, 100), model.predict(obs, deterministic=True)[0]
    )
    assert not (tmp_path / "finetune" / "2d1level__ppo__s0" / "policy.pt").exists()
    assert json.loads((cell / "row.json").read_text())["method"] == "rmpfusion+ppo"
    # resume: the finished cells are read back, not retrained
    again = F.run_finetune(cfg, log=lambda *a: None)
    assert [r["train_seconds"] for r in again] == [r["train_seconds"] for r in rows]
    assert len(F.collect_finetune_rows(tmp_path)) == 2
    assert (tmp_path / "finetune" / "leaderboard.csv").is_file()
    # another configuration of a finished cell is refused, not mixed in
    with pytest.raises(RuntimeError, match="was finished with another configuration"):
        F.run_finetune(dataclasses.replace(cfg, time_cost=0.5), log=lambda *a: None)


def test_finetune_settings_are_validated():
    import benchmarks.pipeline.finetune as F

    with pytest.raises(ValueError, match=r"^finetune n_envs must be > 0, got 0$"):
        F.FinetuneConfig(n_envs=0).settings("2d2level")
    with pytest.raises(ValueError, match=r"gamma and gae_lambda must be in \(0, 1\]"):
        F.FinetuneConfig(gamma=1.5).settings("2d2level")
    with pytest.raises(ValueError, match=r"^finetune lr_schedule must be 'constant' or 'linear'"):
        F.FinetuneConfig(lr_schedule="cosine").settings("2d2level")
    # the 2-D protocol decays the learning rate linearly to 0 over the budget
    from benchmarks.algorithms.ppo import schedule as _schedule

    assert _schedule(1e-2, "linear")(1.0) == 1e-2 and _schedule(1e-2, "linear")(0.25) == 2.5e-3
    assert _schedule(1e-2, "constant") == 1e-2
    with pytest.raises(ValueError, match=r"^finetune time_cost must be >= 0, got -1.0$"):
        F.FinetuneConfig(time_cost=-1.0).settings("2d2level")
    with pytest.raises(
        ValueError,
        match=r"^finetune lyapunov_margin must be in \[0, 1\] \(0: no projection\), got 2.0$",
    ):
        F.FinetuneConfig(lyapunov_margin=2.0).settings("2d2level")
    with pytest.raises(ValueError, match=r"^finetune projection_steps must be >= 0, got -1$"):
        F.FinetuneConfig(projection_steps=-1).settings("2d2level")


def test_time_cost_wrapper_subtracts_cost_times_dt():
    from rmp_envs.wrappers import TimeCost

    env, wrapped = gym.make(ENV), TimeCost(gym.make(ENV), 0.7)
    env.reset(seed=4), wrapped.reset(seed=4)
    a = np.array([3.0, -2.0], np.float32)
    o0, r0, *rest0 = env.step(a)
    o1, r1, *rest1 = wrapped.step(a)
    assert r1 == pytest.approx(r0 - 0.7 * env.unwrapped.dt, abs=1e-15) and r1 != r0
    np.testing.assert_array_equal(o0["q"], o1["q"])
    assert rest0 == rest1
    with pytest.raises(ValueError, match=r"^TimeCost: cost_per_second must be a finite number"):
        TimeCost(gym.make(ENV), -0.1)


def test_missing_bc_checkpoint_names_the_command(tmp_path):
    from benchmarks.pipeline.finetune import find_bc_checkpoint

    with pytest.raises(
        FileNotFoundError, match=r"rmp-bench run --env 2d2level --method mlp --seeds 4"
    ):
        find_bc_checkpoint(tmp_path, "2d2level", "mlp", 4)


def test_finetune_command_parses(monkeypatch, tmp_path):
    import benchmarks.pipeline.finetune as F
    from benchmarks.cli import main

    seen = {}
    monkeypatch.setattr(F, "run_finetune", lambda cfg: seen.setdefault("cfg", cfg) and [])
    argv = ["finetune", "--env", "2d2level", "--method", "rmpfusion", "ppo", "--timesteps", "100"]
    assert main([*argv, "--out", str(tmp_path)]) == 0
    cfg = seen["cfg"]
    assert (
        cfg.envs == ("2d2level",)
        and cfg.methods == ("rmpfusion", "ppo")
        and cfg.budget("2d2level") == 100
    )
    assert F.FinetuneConfig().budget("FrankaObstacle") == 200_000  # the task protocol's budget


def test_gym_and_batched_evaluators_agree():
    """The generic gym.make lockstep backend and the batched 2-D one give the same metrics."""
    from benchmarks.pipeline.finetune import evaluate_actor

    env = gym.make(ENV)
    batch = _obs_batch(env, 2, seed=20)
    episodes = {
        "goal": batch["goal"],
        "obstacles": batch["obstacles"],
        "q0": batch["q"],
        "qd0": batch["qd"],
    }
    expert = make_policy("expert", ENV).double()
    a = evaluate_actor(expert, ENV, episodes, record_V=True)
    b = evaluate_actor(expert, ENV, episodes, record_V=True, backend="gym")
    assert a["success_rate"] == b["success_rate"] == 1.0
    assert a["collision_rate"] == b["collision_rate"] == 0.0
    assert a["lyapunov_monotone"] == b["lyapunov_monotone"] == 1.0
    np.testing.assert_allclose(
        a["return_mean"], b["return_mean"], rtol=0, atol=1e-7
    )  # summed vs telescoped
    np.testing.assert_allclose(
        a["lyapunov_max_increase"], b["lyapunov_max_increase"], rtol=0, atol=1e-9
    )


# --------------------------------------------------------------------------------------------------
# SB3 predict semantics with our own policies
# --------------------------------------------------------------------------------------------------

FRANKA = "rmp_envs/FrankaObstacle-v0"
# fresh tasks (never used by the protocol); on seed 1009 the expert's raw acceleration reached
# 1.10x the limit of a joint when this test was written, which made SB3 loops fail before predict
# clipped. The expert may since stay inside the limits by design; the loop must work either way.
FRANKA_SEEDS = 1009


@pytest.mark.mujoco
def test_sb3_evaluate_policy_runs_our_franka_expert():
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    vec = DummyVecEnv([lambda: Monitor(gym.make(FRANKA))])
    expert = vec.envs[0].unwrapped.expert()
    vec.seed(FRANKA_SEEDS)
    rewards, lengths = evaluate_policy(
        expert, vec, n_eval_episodes=3, deterministic=True, return_episode_rewards=True
    )
    assert len(rewards) == 3 and np.all(np.isfinite(rewards)) and min(lengths) > 0
    # the first episode is the plain gymnasium loop with SB3's clip of the raw action
    env = gym.make(FRANKA)
    space = env.action_space
    obs, _ = env.reset(seed=FRANKA_SEEDS)
    total, steps, done = 0.0, 0, False
    while not done:
        raw = expert.forward(obs).detach().numpy()
        a, _ = expert.predict(obs)
        np.testing.assert_array_equal(a, np.clip(raw.astype(np.float32), space.low, space.high))
        obs, r, term, trunc, _ = env.step(a)
        total, steps, done = total + r, steps + 1, term or trunc
    assert steps == lengths[0]
    assert total == pytest.approx(rewards[0], abs=1e-5)


def test_sb3_actor_refuses_non_finite_observations(ckpts):
    from policies.base import ObservationError
    from policies.sb3 import from_bc_checkpoint

    env = gym.make(ENV)
    model = from_bc_checkpoint(ckpts["mlp"], env, n_steps=64, batch_size=32, seed=0)
    obs = env.reset(seed=2)[0]
    obs["goal"][1] = np.nan
    with pytest.raises(ObservationError) as info:
        model.predict(obs, deterministic=True)
    assert str(info.value).startswith(
        "mlp policy for rmp_envs/2d1level-v0 (SB3 actor): observation['goal'] has a non-finite "
        "value nan at index (0, 1) (shape (1, 2), float32; 1 non-finite entries in all)"
    )


def test_wrapped_predict_equals_our_predict_where_clipping_decides():
    """An action far out of the box: SB3's predict and BasePolicy.predict clip it identically."""
    from stable_baselines3 import PPO

    from policies.sb3 import RMPActorCriticPolicy

    env = gym.make(ENV)
    base = make_policy("mlp", ENV, seed=1)
    with torch.no_grad():
        base.out_mean.copy_(torch.tensor([500.0, -500.0]))
    model = PPO(
        RMPActorCriticPolicy, env, policy_kwargs={"base_policy": base}, n_steps=64, batch_size=32
    )
    batch = _obs_batch(env, 4)
    ours, _ = base.predict(batch)
    np.testing.assert_array_equal(ours, np.tile([100.0, -100.0], (4, 1)).astype(np.float32))
    np.testing.assert_array_equal(model.predict(batch, deterministic=True)[0], ours)
    assert np.abs(base.forward(batch).detach().numpy()).min() > 100


def test_wrapping_a_policy_of_another_task_is_refused():
    from stable_baselines3 import PPO

    from policies.sb3 import RMPActorCriticPolicy

    franka = make_policy("expert", "FrankaObstacle")  # reads q, qd, goal, obstacles like 2-D
    with pytest.raises(ValueError) as info:
        PPO(RMPActorCriticPolicy, gym.make(ENV), policy_kwargs={"base_policy": franka}, n_steps=64)
    assert str(info.value) == (
        "expert policy for rmp_envs/FrankaObstacle-v0 has the action box low=[-15.0, -7.5, -10.0, "
        "-12.5, -15.0, -20.0, -20.0], high=[15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0], but the "
        "env's action space is Box(-100.0, 100.0, (2,), float32); wrap the policy for the env it "
        "was built for"
    )


def test_finetune_failures_are_reported_together(tmp_path):
    import benchmarks.pipeline.finetune as F

    cfg = F.FinetuneConfig(
        envs=("2d1level",), methods=("mlp", "rmpfusion"), bc_dir=str(tmp_path), out=str(tmp_path)
    )
    logs: list[str] = []
    with pytest.raises(RuntimeError) as exc:
        F.run_finetune(cfg, log=logs.append)
    text = str(exc.value)
    assert text.startswith("finetune cells failed:\n2d1level/mlp/s0: FileNotFoundError: no BC")
    assert "2d1level/rmpfusion/s0: FileNotFoundError" in text
    assert isinstance(exc.value, F.FinetuneFailed) and len(exc.value.failures) == 2
    assert exc.value.failures[0].startswith("2d1level/mlp/s0: FileNotFoundError: no BC")
    assert sum(line.startswith("[finetune] FAILED") for line in logs) == 2
    with pytest.raises(ValueError, match="'expert' is not trainable"):
        F.run_cell(cfg, "2d1level", "expert", 0)


@pytest.mark.mujoco
def test_sb3_native_ppo_policy_evaluates_on_the_mujoco_backend():
    """A from-scratch PPO policy (SB3's own MultiInputPolicy) goes through the one rollout engine
    on the MuJoCo backend, which calls the actor as a module (it raised TypeError before)."""
    from stable_baselines3 import PPO

    from benchmarks.algorithms.ppo_eval import evaluate_sb3
    from benchmarks.protocol.generate import franka_tasks
    from policies.sb3 import SB3ActAdapter

    env_id = "rmp_envs/FrankaObstacle-v0"
    model = PPO("MultiInputPolicy", gym.make(env_id), n_steps=64, batch_size=32, seed=0)
    episodes = franka_tasks(7, 2)
    out = evaluate_sb3(model, env_id, episodes)
    assert out["episodes"] == 2
    obs = {k: np.stack([v, v]) for k, v in gym.make(env_id).reset(seed=3)[0].items()}
    adapter = SB3ActAdapter(model.policy)
    np.testing.assert_array_equal(adapter(obs).numpy(), adapter.act(obs).numpy())
    assert adapter(obs).shape == (2, 7)


def test_run_algo_ppo_is_one_pipeline_bc_cells_then_finetuning(tmp_path, capsys):
    """``rmp-bench run --algo ppo``: the BC cell, then <method>+ppo from it and ppo from scratch,
    all in OUT/leaderboard.csv with the BC row; train/evaluate refuse it (the ray backend:
    tests/test_backends.py)."""
    from benchmarks.cli import main
    from benchmarks.report.leaderboard import read_leaderboard

    args = ["run", "--suite", "quick", "--env", "2d1level", "--method", "mlp", "--seeds", "0"]
    assert (
        main([*args, "--algo", "ppo", "--out", str(tmp_path), "--no-plots", "--workers", "1"]) == 0
    )
    rows = read_leaderboard(tmp_path / "leaderboard.csv")
    assert sorted(r["method"] for r in rows) == ["mlp", "mlp+ppo", "ppo"]
    ft = next(r for r in rows if r["method"] == "mlp+ppo")
    bc_ckpt = next((tmp_path / "cells").glob("2d1level__mlp__s0__*/policy.pt"))
    assert ft["bc_checkpoint"] == str(bc_ckpt) and ft["timesteps"] == 256
    assert (tmp_path / "timings_ppo.json").is_file() and not (tmp_path / "timings.json").exists()
    capsys.readouterr()
    assert main(["train", "--algo", "ppo", "--out", str(tmp_path)]) == 2
    assert "--algo ppo (BC cells, then PPO fine-tuning) runs with `rmp-bench run`" in (
        capsys.readouterr().err
    )


def test_trainable_patterns_train_only_those_parameters_and_round_trip(ckpts, tmp_path):
    from stable_baselines3 import PPO

    from policies.sb3 import from_bc_checkpoint

    env = gym.make(ENV)
    pattern = "tree.weights.root->attractor.*"
    model = from_bc_checkpoint(
        ckpts["rmpfusion"],
        env,
        policy_kwargs={"trainable": (pattern,)},
        n_steps=128,
        batch_size=64,
        n_epochs=2,
        learning_rate=1e-2,
        seed=0,
    )
    base = model.policy.base
    named = dict(base.named_parameters())
    trained = {n for n in named if n.startswith("tree.weights.root->attractor.")}
    assert trained and len(trained) < len(named)
    assert {n for n, p in named.items() if p.requires_grad} == trained
    in_optimizer = {id(p) for g in model.policy.optimizer.param_groups for p in g["params"]}
    assert {n for n, p in named.items() if id(p) in in_optimizer} == trained
    assert id(model.policy.log_std) in in_optimizer
    before = {k: v.detach().clone() for k, v in base.state_dict().items()}
    model.learn(256)
    after = base.state_dict()
    for k in before:
        if k in trained:
            continue
        assert torch.equal(before[k], after[k]), f"frozen {k} changed"
    assert any(not torch.equal(before[k], after[k]) for k in trained), "nothing was trained"
    path = tmp_path / "model.zip"
    model.save(path)
    loaded = PPO.load(path)
    assert {n for n, p in loaded.policy.base.named_parameters() if p.requires_grad} == trained
    batch = _obs_batch(env, 3)
    np.testing.assert_array_equal(
        model.predict(batch, deterministic=True)[0], loaded.predict(batch, deterministic=True)[0]
    )


def test_trainable_pattern_that_matches_nothing_is_refused(ckpts):
    from policies.sb3 import from_bc_checkpoint

    names = [n for n, _ in make_policy("rmpfusion", ENV, seed=3).named_parameters()]
    with pytest.raises(ValueError) as err:
        from_bc_checkpoint(
            ckpts["rmpfusion"], gym.make(ENV), policy_kwargs={"trainable": ("tree.attractor*",)}
        )
    assert str(err.value) == (
        f"trainable pattern 'tree.attractor*' matches none of the policy's parameters {names}; "
        "give fnmatch patterns of those names (e.g. 'tree.weights.*')"
    )


def test_franka_protocol_trains_the_attractor_gain_of_the_shipped_learner():
    """The Franka protocol's ``trainable`` pattern selects exactly one scalar of the shipped
    learner: the output bias of the goal-attractor weight ``w_a = floor + softplus(raw)``, a
    gain on ``w_a``: raising it raises ``w_a`` at every state."""
    import benchmarks.pipeline.finetune as F
    from policies.sb3 import freeze_parameters

    franka = "rmp_envs/FrankaObstacle-v0"
    policy = make_policy("rmpfusion", franka, seed=0)
    ft = F.FinetuneConfig().cell_settings(franka, "rmpfusion")
    kept = freeze_parameters(policy, ft.trainable)
    assert kept == ["tree.weights.ee->attractor.layers.2.bias"]
    trainable = [p for p in policy.parameters() if p.requires_grad]
    assert len(trainable) == 1 and trainable[0].numel() == 1
    w = policy.tree.weights["ee->attractor"]
    g = torch.Generator().manual_seed(0)
    x = torch.rand(3, 64, generator=g) * 0.8 - 0.4  # dims-first: (n, B)
    aux = {"goal": torch.rand(3, 64, generator=g) * 0.8 - 0.4}
    with torch.no_grad():
        before = w.value_and_grad(x, aux)[0]
        trainable[0].add_(0.5)
        after = w.value_and_grad(x, aux)[0]
    assert bool((after > before).all())


def test_per_method_settings_resolve_into_the_cell_config_only():
    import benchmarks.pipeline.finetune as F
    import benchmarks.protocol.tasks as T
    from benchmarks.io import to_jsonable

    cfg = F.FinetuneConfig()
    franka = "rmp_envs/FrankaObstacle-v0"
    own = cfg.cell_settings(franka, "rmpfusion")
    assert own.trainable == ("tree.weights.ee->attractor.layers.2.bias",)
    assert own.methods == {} and own.clip_mean is True
    plain = cfg.settings(franka)  # the protocol without the per-method settings
    assert plain.trainable == ()
    for method in ("mlp", "ppo"):  # the per-method settings reach only their method
        ft = cfg.cell_settings(franka, method)
        assert ft == dataclasses.replace(plain, methods={})
    assert to_jsonable(own)["trainable"] == ["tree.weights.ee->attractor.layers.2.bias"]
    assert to_jsonable(own)["methods"] == {}  # resolved: the cell holds its own settings only
    # the command line wins over the per-method settings; PPO from scratch has nothing to freeze
    over = F.FinetuneConfig(trainable=("tree.*",))
    assert over.cell_settings(franka, "rmpfusion").trainable == ("tree.*",)
    assert over.cell_settings(franka, "mlp").trainable == ("tree.*",)
    assert over.cell_settings(franka, "ppo").trainable == ()
    assert cfg.cell_settings("2d2level", "rmpfusion").trainable == ()
    # a per-method entry that is not a setting is refused
    orig = T.get_protocol(franka)
    bad = dataclasses.replace(
        orig,
        finetune=dataclasses.replace(plain, methods={"rmpfusion": {"lr": 1.0}}),
    )
    T.register_protocol(bad, overwrite=True)
    try:
        with pytest.raises(ValueError) as err:
            cfg.cell_settings(franka, "rmpfusion")
    finally:
        T.register_protocol(orig, overwrite=True)
    assert str(err.value).startswith(
        f"finetune protocol of {franka}: per-method settings ['lr'] of 'rmpfusion' are not "
        "fine-tuning settings; use some of ['batch_size', "
    )


def test_clip_mean_clips_the_gaussian_mean_to_the_action_box_and_round_trips(ckpts, tmp_path):
    from stable_baselines3 import PPO

    from policies.sb3 import from_bc_checkpoint

    env = gym.make(ENV)
    raw = from_bc_checkpoint(ckpts["rmpfusion"], env, n_steps=64, batch_size=32, seed=0)
    clipped = from_bc_checkpoint(
        ckpts["rmpfusion"],
        env,
        policy_kwargs={"clip_mean": True},
        n_steps=64,
        batch_size=32,
        seed=0,
    )
    batch = _obs_batch(env, 16)
    batch["qd"] = np.linspace(-30.0, 30.0, 32).reshape(
        16, 2
    )  # fast states: some actions leave the box
    obs, _ = clipped.policy.obs_to_tensor(batch)
    a_raw = raw.policy.mean_actions(obs)
    low = torch.as_tensor(env.action_space.low)
    high = torch.as_tensor(env.action_space.high)
    outside = (a_raw < low) | (a_raw > high)
    assert outside.any() and (~outside).any()
    a = clipped.policy.mean_actions(obs)
    torch.testing.assert_close(a, torch.clamp(a_raw, low, high), rtol=0, atol=0)
    # a dimension outside the box has no gradient; inside, the mean is the raw action's
    g = torch.autograd.grad(a.sum(), list(clipped.policy.base.parameters()), allow_unused=True)
    g_in = torch.autograd.grad(
        torch.where(outside, 0.0, a_raw).sum(),
        list(raw.policy.base.parameters()),
        allow_unused=True,
    )
    for x, y in zip(g, g_in, strict=True):
        if x is not None or y is not None:
            torch.testing.assert_close(x, y)
    path = tmp_path / "model.zip"
    clipped.save(path)
    loaded = PPO.load(path)
    assert loaded.policy.clip_mean is True and raw.policy.clip_mean is False
    # the bounds are not saved: model.zip files written before clip_mean existed still load
    assert not {"action_low", "action_high"} & set(clipped.policy.state_dict())


def test_rollout_means_are_the_training_means_bitwise():
    """SB3 collects rollouts under no_grad: the actor then runs its base in inference mode (no
    autograd bookkeeping); the Gaussian mean must be the one training differentiates."""
    from stable_baselines3 import PPO

    from policies.sb3 import RMPActorCriticPolicy

    env = gym.make(ENV)
    model = PPO(
        RMPActorCriticPolicy,
        env,
        policy_kwargs={"base_name": "rmpfusion", "base_env_id": ENV, "base_config": {"seed": 1}},
        n_steps=64,
        batch_size=32,
    )
    obs = {k: torch.as_tensor(v) for k, v in _obs_batch(env, 8).items()}
    for _ in range(3):  # past the lean path's recording in both modes
        train = model.policy.mean_actions(obs)
        with torch.no_grad():
            rollout = model.policy.mean_actions(obs)
            actions, values, log_prob = model.policy(obs, deterministic=True)
    assert train.requires_grad and not rollout.requires_grad
    assert torch.equal(train.detach(), rollout)
    assert torch.equal(actions, rollout) and values.shape == (8, 1) and log_prob.shape == (8,)
    assert not rollout.is_inference() and not actions.is_inference()
    actions.add_(0.0)  # callers may update what they get in place
