"""The built-in task protocols: the paper's (DESIGN.md section 6) for the 2-D tasks and
FrankaObstacle; ``quick`` shrinks every size."""

from __future__ import annotations

import dataclasses
from typing import Any

from benchmarks.protocol.tasks.protocols import (
    SIZES,
    DaggerProtocol,
    DataProtocol,
    EvalProtocol,
    FinetuneProtocol,
    GeneralizeProtocol,
    TaskProtocol,
    TrainProtocol,
)
from benchmarks.protocol.tasks.registry import register_protocol

__all__: list[str] = []


def _point2d_train(suite: str) -> TrainProtocol:
    its = 20_000 if suite == "paper" else 300
    return TrainProtocol(
        "rmsprop",
        its,
        snapshots=(0, 2_000, its) if suite == "paper" else (0, its),
        snapshot_methods=("rmpfusion",),
        eval_every=500 if suite == "paper" else 50,
    )


# PPO settings (docs/design/finetune.md says how they were chosen):
# 2-D episodes take ~11 s = 1,100 steps at 100 Hz: gamma 0.995 (a 2 s horizon), a time cost of 0.2
# per second; the Franka's ~2 s = 100 steps at 50 Hz: gamma 0.99, 1 per second. Both: std e = 2.7
# (log_std 1) and Adam 1e-2: with std 1 and 3e-3 the Franka's time ratio did not move below 0.95.
# 2-D: 300k steps with the learning rate decaying linearly: at 1M steps and a constant 1e-2 the
# seed-0 cell improved within 50k steps and stayed (time ratio 0.98 -> 0.80-0.92), the seed-1 cell
# improved until ~200k and then diverged (V rises from 256k, 62 % collisions at 563k).
_POINT2D_FINETUNE = FinetuneProtocol(
    300_000,
    n_steps=256,
    batch_size=512,
    learning_rate=1e-2,
    lr_schedule="linear",
    gamma=0.995,
    time_cost=0.2,
    log_std_init=1.0,
)
_FRANKA_FINETUNE = FinetuneProtocol(
    200_000,
    learning_rate=1e-2,
    time_cost=1.0,
    log_std_init=1.0,
    methods={
        "rmpfusion": {
            "trainable": ("tree.weights.ee->attractor.layers.2.bias",),
            "clip_mean": True,
        }
    },
    by_default=True,
)
"""Franka PPO: the rmpfusion learner trains only the output bias of its attractor weight
``w_a(ee, goal) = 0.01 + softplus(MLP(ee, goal))`` (1 of 4,857 parameters: a gain that moves
``w_a`` up or down everywhere; the rest of the network and the 24 control-point obstacle weights
keep their BC values), with the Gaussian's mean clipped to the action box. ``w_a`` sees no
obstacle, so it cannot overfit the one training layout (what full-parameter PPO did), and
scaling it by 2 alone gives 0.82-0.86 on the test split with V monotone (``python -m
tools.studies.attractor_scale``). Test time ratio 0.935, 0.838, 0.882 (mean 0.885; BC 1.071, 1.008,
1.011). The alternatives measured and their figures: ``docs/design/finetune.md``."""


def _point2d_protocol(env_id: str, lyapunov_rtol: float, **kw: Any) -> TaskProtocol:
    return TaskProtocol(
        env_id,
        DataProtocol(
            "benchmarks.protocol.generate:generate_point2d",
            {
                "paper": {"train": (20, 50), "test": (5, 10)},
                "quick": {"train": (4, 10), "test": (2, 4)},
            },
            n_samples=60,
        ),
        {s: _point2d_train(s) for s in SIZES},
        EvalProtocol(horizon={"paper": 0, "quick": 1500}, lyapunov_rtol=lyapunov_rtol),
        **{"finetune": _POINT2D_FINETUNE, **kw},
    )


# Lyapunov allowances: the 2d1level expert rises by at most 0.20 % of |V0| on 3,000 fresh tasks at
# 10 ms, the 2d2level expert by 3.2 % (stiff barriers), the Franka expert by 3.5 % at 20 ms
# (80 tasks); see benchmarks.protocol.evaluate and tools/studies/lyapunov_zoh.py.
register_protocol(_point2d_protocol("rmp_envs/2d1level-v0", 0.01))
register_protocol(
    _point2d_protocol(
        "rmp_envs/2d2level-v0",
        0.05,
        finetune=dataclasses.replace(_POINT2D_FINETUNE, by_default=True),
    )
)
register_protocol(
    TaskProtocol(
        "rmp_envs/FrankaObstacle-v0",
        DataProtocol(
            "benchmarks.protocol.generate:generate_franka",
            {
                "paper": {"train": (1, 110), "test": (1, 20)},
                "quick": {"train": (1, 6), "test": (1, 3)},
            },
            sample_period=0.1,
            layouts={"train": "train", "test": "test"},
            max_steps={"paper": 0, "quick": 150},
            rollout_obs={
                "ee": "ee",
                "goal_distance": "goal_distance",
                "obstacle_distance": "min_clearance",
            },
        ),
        {
            "paper": TrainProtocol("adam", 1500, (0, 300, 1200), snapshot_rows=True, eval_every=50),
            "quick": TrainProtocol("adam", 30, (0, 30), snapshot_rows=True, eval_every=10),
        },
        EvalProtocol(horizon={"paper": 0, "quick": 150}, path_metrics=True, lyapunov_rtol=0.05),
        finetune=_FRANKA_FINETUNE,
        generalize=GeneralizeProtocol(
            ({"n_obstacles": 2}, {"n_obstacles": 3}), "benchmarks.protocol.generate:franka_tasks"
        ),
        plot_view="top",
        dagger={
            "paper": DaggerProtocol(rounds=3, tasks_per_round=20),
            "quick": DaggerProtocol(rounds=2, tasks_per_round=4, horizon=150),
        },
    )
)
