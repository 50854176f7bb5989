"""PPO fine-tuning of one cell (stable-baselines3): the model, its schedule, the test evaluation.

:func:`make_model` builds SB3's ``PPO`` for PPO from scratch (:data:`SCRATCH`) and
:class:`benchmarks.algorithms.lyapunov_ppo.LyapunovPPO` around a BC checkpoint (with the Lyapunov projection of
RMP policies); the fine-tuning stage (:mod:`benchmarks.pipeline.finetune`) runs it per cell.
``cfg`` is that stage's :class:`~benchmarks.pipeline.finetune.FinetuneConfig` (``verbose``,
``data_dir``, ``ppo_kwargs``), ``ft`` a resolved :class:`~benchmarks.protocol.tasks.FinetuneProtocol`.
"""

from __future__ import annotations

import numpy as np

from benchmarks.algorithms.ppo_eval import (
    RolloutStates,
    _critic_stats,
    episode_times,
    eval_indices,
    success_times,
)
from benchmarks.config import SCRATCH

__all__ = [
    "BEFORE_KEYS",
    "SCRATCH",
    "actor",
    "leaderboard_method",
    "make_model",
    "projection_summary",
    "schedule",
    "test_evaluation",
    "train_selection",
    "training_tasks",
]


def leaderboard_method(method: str) -> str:
    """``rmpfusion`` -> ``rmpfusion+ppo``; ``ppo`` stays ``ppo``."""
    return method if method == "ppo" else f"{method}+ppo"


class _Linear:
    """SB3 learning-rate schedule ``lr * progress_remaining`` (picklable, unlike a lambda)."""

    def __init__(self, lr: float):
        self.lr = float(lr)

    def __call__(self, progress_remaining: float) -> float:
        return self.lr * progress_remaining


def schedule(lr: float, kind: str):
    return float(lr) if kind == "constant" else _Linear(lr)


def make_model(
    cfg,
    ft,
    env_id: str,
    method: str,
    seed: int,
    bc_ckpt,
    train_env,
    horizon: int = 0,
):
    from stable_baselines3 import PPO

    from benchmarks.algorithms.lyapunov_ppo import LyapunovPPO, LyapunovProjection
    from benchmarks.protocol.evaluate import lyapunov_rtol
    from policies.rmp_policy import RMPPolicy
    from policies.sb3 import base_policy_kwargs

    hyper = dict(
        n_steps=ft.n_steps,
        batch_size=ft.batch_size,
        n_epochs=ft.n_epochs,
        learning_rate=schedule(ft.learning_rate, ft.lr_schedule),
        gamma=ft.gamma,
        gae_lambda=ft.gae_lambda,
        **cfg.ppo_kwargs,
    )
    if method == SCRATCH:
        return PPO(
            "MultiInputPolicy",
            train_env,
            seed=seed,
            verbose=cfg.verbose,
            policy_kwargs={"log_std_init": ft.log_std_init},
            **hyper,
        )
    from policies.sb3 import RMPActorCriticPolicy

    pk = base_policy_kwargs(
        bc_ckpt,
        log_std_init=ft.log_std_init,
        critic_obs_stats=_critic_stats(env_id, cfg.data_dir),
        trainable=tuple(ft.trainable),
        clip_mean=bool(ft.clip_mean),
    )
    model = LyapunovPPO(
        RMPActorCriticPolicy, train_env, seed=seed, verbose=cfg.verbose, policy_kwargs=pk, **hyper
    )
    if ft.lyapunov_margin > 0 and isinstance(model.policy.base, RMPPolicy):
        from benchmarks.protocol.datasets import load_dataset

        train = load_dataset(env_id, "train", cfg.data_dir).episodes()
        if ft.tasks:  # the training envs' distribution, a pool the size of the train split
            train = training_tasks(ft, ft.tasks_seed + 1, len(train["q0"]))
        model.lyapunov_states = RolloutStates(env_id, train, ft.n_eval_episodes, seed, horizon)
        model.lyapunov = LyapunovProjection(
            dt=float(train_env.get_attr("dt")[0]),
            rtol=lyapunov_rtol(env_id),
            margin=ft.lyapunov_margin,
            max_steps=ft.projection_steps,
        )
    return model


def actor(model):
    """The deterministic actor of a PPO model for the rollout engine (the wrapped module or SB3's)."""
    from policies.sb3 import RMPActorCriticPolicy, SB3ActAdapter

    if isinstance(model.policy, RMPActorCriticPolicy):
        return model.policy.base
    return SB3ActAdapter(model.policy)


BEFORE_KEYS = (
    "success_rate",
    "collision_rate",
    "batch_loss",
    "online_loss",
    "lyapunov_monotone",
    "time_ratio_mean",
)
"""Test-protocol figures of the initial (BC) policy kept in a row as ``<key>_before``."""


def test_evaluation(actor, expert, test, protocol, expert_rollout, max_steps: int = 0):
    """The BC cells' evaluation (:func:`benchmarks.protocol.evaluate.evaluate`) on the whole test split.

    Envs without path metrics (2-D) also get ``time_ratio_mean``: the time to success over the
    expert's on the same task (:func:`benchmarks.algorithms.ppo_eval.episode_times`; a failure counts the
    horizon). Returns ``(row, arrays, expert rollout)``.
    """
    from benchmarks.protocol.evaluate import evaluate
    from rmp_envs.rollout import rollout

    row, arrays, er = evaluate(
        actor, expert, test, protocol.eval, expert_rollout=expert_rollout, max_steps=max_steps
    )
    if er is None:
        env_id = test.manifest["env_id"]
        er = rollout(expert, env_id, test.episodes(), action_bounds="clip", max_steps=max_steps)
    if "time_ratio_mean" not in row:
        horizon = arrays["q"].shape[1] - 1
        t = success_times(arrays["success"], arrays["length"], horizon, arrays["dt"])
        row["time_ratio_mean"] = float(np.mean(t / episode_times(er)))
    return row, arrays, er


def training_tasks(ft, seed: int, n: int) -> dict[str, np.ndarray]:
    """``n`` tasks of the PPO training envs' distribution (``ft.tasks``), seeded by ``seed``."""
    from benchmarks.protocol.tasks import resolve

    return resolve(ft.tasks)(seed, n, dict(ft.env_kwargs))


def train_selection(cfg, ft, env_id: str, expert, max_steps: int):
    """The :class:`~benchmarks.algorithms.ppo_eval.TrainSelection` of a cell: ``n_select_episodes``
    training episodes evenly spread over the train split (or tasks of the training envs'
    distribution, ``ft.tasks``), with the expert's times on them."""
    from benchmarks.algorithms.ppo_eval import TrainSelection
    from benchmarks.protocol.datasets import load_dataset
    from rmp_envs.rollout import rollout

    if ft.tasks:
        sub = training_tasks(ft, ft.tasks_seed, ft.n_select_episodes)
    else:
        train = load_dataset(env_id, "train", cfg.data_dir).episodes()  # checksum verified
        idx = eval_indices(len(train["q0"]), ft.n_select_episodes)
        sub = {k: v[idx] for k, v in train.items()}
    er = rollout(expert, env_id, sub, action_bounds="clip", max_steps=max_steps)
    return TrainSelection(env_id, sub, episode_times(er), max_steps)


def projection_summary(curve: list[dict]) -> dict[str, float | None]:
    """Over the updates of a LyapunovPPO run: the largest share of states over the bound before
    and after the projection, the projection's total gradient steps and the number of rejected
    PPO updates (``None``: plain PPO)."""
    rows = [r for r in curve if not np.isnan(r.get("projection_states", float("nan")))]
    if not rows:
        return {
            "projection_violations_max": None,
            "projection_violations_after_max": None,
            "projection_steps_total": None,
            "projection_rejected_updates": None,
        }
    return {
        "projection_violations_max": max(r["projection_violations_before"] for r in rows),
        "projection_violations_after_max": max(r["projection_violations_after"] for r in rows),
        "projection_steps_total": float(sum(r["projection_projection_steps"] for r in rows)),
        "projection_rejected_updates": float(sum(r["projection_rejected"] for r in rows)),
    }
