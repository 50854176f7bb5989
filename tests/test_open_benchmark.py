"""Outside code extends the benchmark: a method by one registration (or ``module:function``), an env
by one registration per layer; both are trained, evaluated and land in the leaderboard."""

from __future__ import annotations

import dataclasses
import math
import textwrap

import gymnasium as gym
import numpy as np
import pytest
import torch

import rmp_envs  # noqa: F401
from benchmarks.cli import main
from benchmarks.protocol import methods as M
from benchmarks.protocol import tasks as T
from benchmarks.protocol.datasets import load_dataset
from benchmarks.protocol.evaluate import batch_loss
from benchmarks.protocol.methods.registry import _METHODS
from benchmarks.protocol.tasks.registry import _PROTOCOLS
from benchmarks.report.leaderboard import read_leaderboard

torch.set_num_threads(1)

TOY = textwrap.dedent(
    '''
    """A toy outside method: a linear map of the flattened observation."""
    import torch
    from torch import nn


    class Toy(nn.Module):
        def __init__(self, n_in, n_out, seed):
            super().__init__()
            torch.manual_seed(seed)
            self.lin = nn.Linear(n_in, n_out)

        def forward(self, obs):
            x = torch.cat([obs["q"], obs["qd"], obs["goal"], obs["obstacles"].flatten(1)], -1)
            return self.lin(x)


    def make(env_id, seed=0):
        return Toy(2 + 2 + 2 + 3, 2, seed)


    def not_a_module(env_id, seed=0):
        return "nope"


    class Wrong(nn.Module):
        def forward(self, obs):
            return obs["q"][:, :1]


    def wrong_shape(env_id, seed=0):
        return Wrong()
    '''
)


@pytest.fixture
def toy_mod(tmp_path, monkeypatch):
    (tmp_path / "toy_mod.py").write_text(TOY)
    monkeypatch.syspath_prepend(str(tmp_path))
    saved = dict(_METHODS)
    yield tmp_path
    _METHODS.clear()
    _METHODS.update(saved)


def _run(out, env: str, *methods: str, workers: int = 1) -> int:
    args = ["run", "--suite", "quick", "--env", env, "--method", *methods, "--seeds", "0"]
    return main([*args, "--out", str(out), "--no-plots", "--workers", str(workers)])


def test_outside_method_module_function_end_to_end(toy_mod):
    out = toy_mod / "results"
    assert _run(out, "2d1level", "toy_mod:make") == 0
    rows = read_leaderboard(out / "leaderboard.csv")
    assert [(r["env"], r["method"]) for r in rows] == [("2d1level", "toy_mod:make")]
    row = rows[0]
    assert row["n_params"] == 9 * 2 + 2
    assert row["episodes"] == 8 and row["checkpoint_rule"] == "last iteration (300)"
    assert 0 <= row["success_ci_low"] <= row["success_rate"] <= row["success_ci_high"] <= 1
    assert math.isfinite(row["online_loss"]) and math.isnan(row["lyapunov_monotone"])  # not an RMP
    # it was trained by BC with the task's protocol: better than its own initialisation
    test = load_dataset("2d1level", "test", out / "data")
    untrained = M.build_policy("toy_mod:make", "rmp_envs/2d1level-v0", seed=0)
    assert row["batch_loss"] < 0.9 * batch_loss(untrained, test)
    # the checkpoint loads without pickle, through the method's factory
    (ckpt,) = (out / "cells").glob("2d1level__toy_mod-make__s0__*/policy.pt")
    policy = M.load_checkpoint(ckpt)
    assert batch_loss(policy, test) == pytest.approx(row["batch_loss"], rel=1e-6)
    obs = gym.make("rmp_envs/2d1level-v0").reset(seed=0)[0]
    action, _ = policy.predict(obs)
    assert action.shape == (2,) and action.dtype == np.float32


def test_registered_method_runs_in_spawned_workers(toy_mod):
    import toy_mod as tm

    M.register_method("toy-linear", tm.make, lr=3e-3)
    out = toy_mod / "results"
    assert _run(out, "2d1level", "toy-linear", "expert", workers=2) == 0
    rows = read_leaderboard(out / "leaderboard.csv")
    assert sorted(r["method"] for r in rows) == ["expert", "toy-linear"]
    (cell,) = (out / "cells").glob("2d1level__toy-linear__s0__*")
    assert '"lr": 0.003' in (cell / "config.json").read_text()


def test_method_errors_are_clear(toy_mod):
    with pytest.raises(M.MethodError, match="'expert' is already registered"):
        M.register_method("expert", lambda env_id, seed=0: None)
    with pytest.raises(M.MethodError, match=r"returned str, expected a torch.nn.Module"):
        M.build_policy("toy_mod:not_a_module", "2d1level")
    bad = M.build_policy("toy_mod:wrong_shape", "2d1level")
    with pytest.raises(
        M.MethodError, match=r"expected a tensor of shape \(B, action_dim\) = \(1, 2\)"
    ):
        bad.predict(gym.make("rmp_envs/2d1level-v0").reset(seed=0)[0])
    with pytest.raises(M.MethodError, match="has no attribute 'missing'"):
        M.get_method("toy_mod:missing")


ENV3 = "rmp_envs_test/2d3level-v0"


@pytest.fixture
def env3():
    """A 2-D task with 3 obstacles, registered from outside: one call per layer."""
    from policies import registry as R
    from policies.tasks.point2d import point2d_policy

    gym.register(
        ENV3,
        entry_point="rmp_envs.point2d:Point2DEnv",
        kwargs={"num_obstacles": 3},
        max_episode_steps=4000,
    )
    R.register_task(
        ENV3,
        lambda: R.TaskInfo(
            ENV3,
            lambda name, seed=0: point2d_policy(name, ENV3, 3, seed=seed),
            {"q": (2,), "qd": (2,), "goal": (2,), "obstacles": (3, 3)},
            2,
        ),
    )
    base = T.get_protocol("2d2level")
    small = {"paper": base.data.sizes["paper"], "quick": {"train": (2, 3), "test": (1, 3)}}
    T.register_protocol(base.replace(env_id=ENV3, data=dataclasses.replace(base.data, sizes=small)))
    yield ENV3
    gym.registry.pop(ENV3)
    R._TASKS.pop(ENV3)
    R._SHORT.pop("2d3level")
    _PROTOCOLS.pop(ENV3)


def test_outside_env_is_benchmarked(env3, tmp_path):
    # no batched rollout backend is registered for it: the generic gym.make lockstep one runs
    assert _run(tmp_path, "2d3level", "expert", "mlp") == 0
    rows = read_leaderboard(tmp_path / "leaderboard.csv")
    assert {(r["env"], r["method"]) for r in rows} == {("2d3level", "expert"), ("2d3level", "mlp")}
    by = {r["method"]: r for r in rows}
    assert by["expert"]["success_rate"] == 1.0 and by["expert"]["episodes"] == 3
    assert by["expert"]["lyapunov_monotone"] == 1.0
    ds = load_dataset("2d3level", "train", tmp_path / "data")
    assert ds.arrays["obstacles"].shape[1:] == (3, 3) and len(ds.episodes()["q0"]) == 6
