"""Model selection on training data for the PPO fine-tuning cells (benchmarks.algorithms.ppo_eval.TrainSelection,
``FinetuneProtocol.select = "train"``)."""

from __future__ import annotations

import csv
import dataclasses
import json

import numpy as np
import pytest
import torch

pytest.importorskip("stable_baselines3")

import rmp_envs  # noqa: F401
from benchmarks.algorithms import ppo_eval
from benchmarks.algorithms.ppo_eval import TrainSelection

torch.set_num_threads(1)

ENV = "rmp_envs/2d1level-v0"


def _result(n=4, collisions=0, successes=4, monotone=1.0, ratio=1.0):
    return {
        "episodes": n,
        "n_collision": collisions,
        "n_success": successes,
        "lyapunov_monotone": monotone,
        "time_ratio_mean": ratio,
        "success_rate": successes / n,
        "collision_rate": collisions / n,
    }


def test_score_ranks_collisions_then_failures_then_monotonicity_then_time():
    s = TrainSelection.score
    # one collision loses to any number of failures, non-monotone rollouts or time
    assert s(_result(collisions=0, successes=1, monotone=0.0, ratio=9.0)) < s(
        _result(collisions=1, ratio=0.1)
    )
    # a failure loses to non-monotone rollouts and time
    assert s(_result(successes=4, monotone=0.25, ratio=5.0)) < s(_result(successes=3, ratio=0.1))
    # a non-monotone rollout loses to a slower monotone policy
    assert s(_result(monotone=1.0, ratio=2.0)) < s(_result(monotone=0.75, ratio=0.5))
    assert s(_result(ratio=0.8)) < s(_result(ratio=0.9))
    # policies without V (NaN) count no non-monotone rollouts
    assert s(_result(monotone=float("nan"))) == s(_result(monotone=1.0))
    assert s(_result(monotone=0.75)) == (0, 0, 1, 1.0)


class _Model:
    """A stand-in PPO model: a policy module and the step counter."""

    def __init__(self):
        self.policy = torch.nn.Linear(2, 2)
        self.num_timesteps = 0


def test_keeps_the_best_policy_ties_keep_the_earlier_and_restore_loads_it(monkeypatch):
    scripted = iter(
        [
            _result(ratio=1.0),  # 0: the initial policy
            _result(ratio=0.7),  # 1: faster -> kept
            _result(ratio=0.5, collisions=1),  # 2: faster but collides
            _result(ratio=0.7),  # 3: a tie: the earlier stays
            _result(ratio=0.9),  # 4: the last policy
        ]
    )
    monkeypatch.setattr(ppo_eval, "_evaluate_deterministic", lambda *a, **k: next(scripted))
    episodes = {"q0": np.zeros((4, 2)), "qd0": np.zeros((4, 2))}
    sel = TrainSelection(ENV, episodes, np.ones(4))
    model = _Model()
    states, figures = [], []
    for i in range(5):
        model.num_timesteps = 100 * i
        with torch.no_grad():
            model.policy.weight.fill_(float(i))
        states.append({k: v.clone() for k, v in model.policy.state_dict().items()})
        figures.append(sel(model))
    assert [f["select_best_timesteps"] for f in figures] == [0, 100, 100, 100, 100]
    assert [f["select_time_ratio_mean"] for f in figures] == [1.0, 0.7, 0.5, 0.7, 0.9]
    assert figures[2]["select_collision_rate"] == 0.25
    # the kept state is a copy, not a reference to the live parameters
    assert sel.restore(model) == 100
    for k, v in model.policy.state_dict().items():
        torch.testing.assert_close(v, states[1][k], rtol=0, atol=0)


def test_restore_before_any_evaluation_and_mismatched_expert_times_are_refused():
    episodes = {"q0": np.zeros((3, 2)), "qd0": np.zeros((3, 2))}
    with pytest.raises(
        ValueError, match=r"^TrainSelection: 2 expert times for 3 episodes; give one per episode$"
    ):
        TrainSelection(ENV, episodes, np.ones(2))
    with pytest.raises(
        RuntimeError, match=r"^TrainSelection.restore: no policy was evaluated yet$"
    ):
        TrainSelection(ENV, episodes, np.ones(3)).restore(_Model())


def test_select_settings_are_validated():
    import benchmarks.pipeline.finetune as F

    with pytest.raises(
        ValueError, match=r"^finetune select must be 'last' or 'train', got 'best'$"
    ):
        F.FinetuneConfig(select="best").settings("2d2level")
    with pytest.raises(ValueError, match=r"^finetune n_select_episodes must be > 0, got 0$"):
        F.FinetuneConfig(n_select_episodes=0).settings("2d2level")
    assert F.FinetuneConfig().settings("FrankaObstacle").select == "last"
    ft = F.FinetuneConfig(
        select="train", env_kwargs={"layout": "random"}, tasks="m:f", tasks_seed=7
    ).settings("FrankaObstacle")
    assert (ft.select, dict(ft.env_kwargs), ft.tasks, ft.tasks_seed) == (
        "train",
        {"layout": "random"},
        "m:f",
        7,
    )


def test_a_cell_with_train_selection_keeps_the_selected_policy(tmp_path, monkeypatch):
    """End to end: the curve logs the selection on training episodes, and the cell saves, saves
    the row of and evaluates the kept policy, not the last one. The score is scripted to prefer
    the third evaluation (the real score is tested above): an untrained learner fails every
    short training rollout, so every evaluation would tie."""
    import benchmarks.pipeline.finetune as F
    import rmp_envs.rollout as R
    from benchmarks.pipeline.runner import ensure_data
    from benchmarks.protocol.methods import load_checkpoint
    from policies import make_policy

    data = tmp_path / "data"
    ensure_data([ENV], data, "quick", log=lambda *a: None)
    bc = tmp_path / "bc" / "cells" / "2d1level__mlp__s0__test" / "policy.pt"
    make_policy("mlp", ENV, seed=3).save(bc)
    real = R.vector_rollout  # 300 steps max keep the evaluations short
    monkeypatch.setattr(R, "vector_rollout", lambda *a, **k: real(*a, **{**k, "max_steps": 300}))
    calls = iter(range(100))
    monkeypatch.setattr(
        TrainSelection, "score", staticmethod(lambda r: (0,) if next(calls) == 2 else (1,))
    )
    seen: list[dict[str, torch.Tensor]] = []  # the actor's parameters at each evaluation
    offer = TrainSelection.__call__

    def recording(self, model):
        seen.append({k: v.detach().clone() for k, v in model.policy.base.state_dict().items()})
        return offer(self, model)

    monkeypatch.setattr(TrainSelection, "__call__", recording)
    cfg = F.FinetuneConfig(
        envs=("2d1level",),
        methods=("mlp",),
        timesteps=384,
        n_envs=2,
        n_steps=64,
        batch_size=64,
        n_epochs=2,
        learning_rate=3e-2,
        lr_schedule="constant",  # a linear one reaches 0 at the last update (SB3's progress)
        n_eval_episodes=2,
        select="train",
        n_select_episodes=3,
        bc_dir=str(tmp_path / "bc"),
        out=str(tmp_path / "out"),
        data_dir=str(data),
    )
    (row,) = F.run_finetune(cfg, log=lambda *a: None)
    cell = tmp_path / "out" / "finetune" / "2d1level__mlp+ppo__s0"
    with open(cell / "curve.csv") as fh:
        curve = list(csv.DictReader(fh))
    assert [int(c["timesteps"]) for c in curve] == [0, 128, 256, 384]
    assert [int(c["select_best_timesteps"]) for c in curve] == [0, 0, 256, 256]
    assert all(0.0 <= float(c["select_success_rate"]) <= 1.0 for c in curve)
    assert all(float(c["select_time_ratio_mean"]) > 0 for c in curve)
    assert row["snapshot"] == row["selected_timesteps"] == 256 and row["timesteps"] == 384
    assert "best on 3 training episodes" in row["checkpoint_rule"]
    assert row["objective_after"] == float(curve[2]["objective_mean"])
    assert json.loads((cell / "row.json").read_text())["selected_timesteps"] == 256
    # the saved policy is the kept one (the actor at the third evaluation, not the last)
    assert len(seen) == 4
    saved = load_checkpoint(cell / "policy.pt").state_dict()
    assert any(not torch.equal(seen[2][k], seen[3][k]) for k in seen[2])
    for k, v in seen[2].items():
        torch.testing.assert_close(saved[k], v, rtol=0, atol=0)


def test_franka_training_tasks_are_seeded_random_layouts_apart_from_the_splits():
    from benchmarks.algorithms.ppo import training_tasks as _training_tasks
    from benchmarks.protocol.tasks import get_protocol
    from rmp_envs.franka.tasks import LAYOUTS

    ft = dataclasses.replace(
        get_protocol("rmp_envs/FrankaObstacle-v0").finetune,
        env_kwargs={"layout": "random"},
        tasks="benchmarks.protocol.generate:franka_random_tasks",
    )
    a, b = _training_tasks(ft, ft.tasks_seed, 12), _training_tasks(ft, ft.tasks_seed, 12)
    assert set(a) == {"q0", "qd0", "goal", "obstacles", "env"}
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])  # seeded
    assert a["obstacles"].shape == (12, 1, 4)
    c = _training_tasks(ft, ft.tasks_seed + 1, 12)
    assert not np.array_equal(a["obstacles"], c["obstacles"])
    # random placements: none is the training or the test layout's cylinder
    fixed = np.array([LAYOUTS["train"][0], LAYOUTS["test"][0]])
    assert np.abs(a["obstacles"][:, 0, None, :] - fixed[None]).max(-1).min() > 1e-6
    assert len(np.unique(a["obstacles"][:, 0, 0])) == 12
