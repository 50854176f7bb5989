"""Evaluation protocol (paper Sec. 4.1-4.2): batch loss, online loss, rates, Lyapunov, path metrics.

Every metric is computed from rollouts of the one engine (:func:`rmp_envs.rollout.rollout`) on the
test episodes; which metrics apply is the task's :class:`~benchmarks.tasks.EvalProtocol`.

- ``batch_loss``: mean squared error on the whole test dataset.
- ``online_loss``: the learner runs from every test initial state in its test environment; every
  ``online_period_s`` (1 s) its action is compared with the expert's action at the learner's own
  state; averaged (``online_loss_median``: the median).
- ``collision_rate`` / ``success_rate`` over those rollouts, with 95 % Wilson intervals.
- ``lyapunov_monotone``: share of RMP-policy rollouts whose ``V`` never rises by more than
  :data:`LYAPUNOV_RTOL` times its initial value between two control steps (the integration-error
  allowance of the zero-order-hold control period; the expert's largest rise is ~0.045 on
  2d2level at 100 Hz), and ``lyapunov_max_increase``, the largest such relative rise.
- path metrics (``EvalProtocol.path_metrics``): time to reach the goal (``timeout_s`` when never),
  configuration-space length, end-effector path length and final goal distance, each as the ratio
  to the expert's on the same task (mean and std across trajectories).

Learner actions outside the action space are clipped to it for evaluation (as stable-baselines3
does); the share of clipped steps is reported as ``action_clip_rate``.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from benchmarks.datasets import Dataset
from benchmarks.stats import wilson_interval
from benchmarks.tasks import EvalProtocol
from benchmarks.train import batch_loss

__all__ = [
    "LYAPUNOV_RTOL",
    "evaluate_policy",
    "lyapunov_stats",
    "path_metrics",
    "rate_metrics",
    "rollout_metrics",
]

LYAPUNOV_RTOL = 0.1
PATH_METRICS = ("time", "conf_length", "ee_length", "goal_distance")


def lyapunov_stats(
    V: np.ndarray, length: np.ndarray, rtol: float = LYAPUNOV_RTOL
) -> tuple[np.ndarray, np.ndarray]:
    """Per rollout: monotone flag and the largest rise ``max_t (V[t+1] - V[t]) / |V[0]|``.

    Args:
        V: ``(N, T + 1)`` Lyapunov values (frozen after termination).
        length: ``(N,)`` steps taken.
    """
    rises = np.full(V.shape[0], -np.inf)
    for i in range(V.shape[0]):
        L = int(length[i])
        if L >= 1:
            d = np.diff(V[i, : L + 1])
            rises[i] = d.max() / max(abs(V[i, 0]), 1e-12)
    return rises <= rtol, rises


def rate_metrics(success: np.ndarray, collision: np.ndarray) -> dict[str, float]:
    """Success and collision rates with 95 % Wilson intervals, and the episode count."""
    n = len(success)
    s, c = int(np.sum(success)), int(np.sum(collision))
    sl, sh = wilson_interval(s, n)
    cl, ch = wilson_interval(c, n)
    return {
        "success_rate": s / n,
        "success_ci_low": sl,
        "success_ci_high": sh,
        "collision_rate": c / n,
        "collision_ci_low": cl,
        "collision_ci_high": ch,
        "episodes": n,
    }


def _online_loss(
    expert, obs_at: dict[str, np.ndarray], learner_actions: np.ndarray
) -> dict[str, float]:
    """``online_loss`` (the paper's mean) and ``online_loss_median`` over the checkpoints.

    The median is reported too because the mean is dominated by the few states where a learner is
    about to hit an obstacle, where the expert's barrier acceleration diverges (``d^-4``).
    """
    if not len(learner_actions):
        return {"online_loss": float("nan"), "online_loss_median": float("nan")}
    with torch.no_grad():
        ex = expert.double().act(
            {k: torch.as_tensor(v, dtype=torch.float64) for k, v in obs_at.items()}
        )
    per_state = np.mean((learner_actions - ex.numpy()) ** 2, axis=-1)
    return {
        "online_loss": float(per_state.mean()),
        "online_loss_median": float(np.median(per_state)),
    }


def online_checkpoints(length: np.ndarray, every: int) -> tuple[np.ndarray, np.ndarray]:
    """``(episode, step)`` indices of the online-loss checkpoints: steps ``0, every, ...`` < length."""
    idx = [(i, t) for i in range(len(length)) for t in range(0, int(length[i]), every)]
    return np.array([i for i, _ in idx], np.int64), np.array([t for _, t in idx], np.int64)


def path_metrics(r, goal: np.ndarray, timeout_s: float) -> dict[str, np.ndarray]:
    """Per trajectory: time to goal, C-space and end-effector path lengths, final goal distance."""
    ee, ttg = r.extras["ee"], r.extras["time_to_goal"]
    N = len(r.length)
    conf, eel, final = np.zeros(N), np.zeros(N), np.zeros(N)
    for i in range(N):
        L = int(r.length[i])
        conf[i] = np.linalg.norm(np.diff(r.q[i, : L + 1], axis=0), axis=-1).sum()
        eel[i] = np.linalg.norm(np.diff(ee[i, : L + 1], axis=0), axis=-1).sum()
        final[i] = np.linalg.norm(ee[i, L] - goal[i])
    time_s = np.where(np.isfinite(ttg), ttg, timeout_s)
    return {"time": time_s, "conf_length": conf, "ee_length": eel, "goal_distance": final}


def rollout_metrics(
    r, expert, episodes: Mapping[str, np.ndarray], protocol: EvalProtocol, expert_rollout=None
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The metrics of one evaluation rollout (everything but ``batch_loss``) and its arrays."""
    every = max(1, round(protocol.online_period_s / r.dt))
    ii, tt = online_checkpoints(r.length, every)
    obs_at = {
        "q": r.q[ii, tt],
        "qd": r.qd[ii, tt],
        "goal": episodes["goal"][ii],
        "obstacles": episodes["obstacles"][ii],
    }
    row: dict[str, Any] = _online_loss(expert, obs_at, r.raw_action[ii, tt])
    row.update(rate_metrics(r.success, r.collision))
    row["action_clip_rate"] = float(r.clipped.sum() / max(r.length.sum(), 1))
    arrays = {
        "q": r.q.astype(np.float32),
        "qd": r.qd.astype(np.float32),
        "length": r.length,
        "env_index": episodes["env"],
        "success": r.success,
        "collision": r.collision,
        "dt": np.float64(r.dt),
    }
    if "ee" in r.extras:
        arrays["ee"] = r.extras["ee"].astype(np.float32)
    if protocol.path_metrics and expert_rollout is not None:
        m = path_metrics(r, episodes["goal"], protocol.timeout_s)
        me = path_metrics(expert_rollout, episodes["goal"], protocol.timeout_s)
        for k in PATH_METRICS:
            ratio = m[k] / np.maximum(me[k], 1e-9)
            row[f"{k}_ratio_mean"] = float(ratio.mean())
            row[f"{k}_ratio_std"] = float(ratio.std(ddof=1)) if len(ratio) > 1 else float("nan")
        row["final_goal_distance"] = float(m["goal_distance"].mean())
        arrays["expert_q"] = expert_rollout.q.astype(np.float32)
        arrays["expert_length"] = expert_rollout.length
        if "ee" in expert_rollout.extras:
            arrays["expert_ee"] = expert_rollout.extras["ee"].astype(np.float32)
    if r.V is not None:
        mono, rises = lyapunov_stats(r.V, r.length)
        row["lyapunov_monotone"] = float(mono.mean())
        row["lyapunov_max_increase"] = float(rises.max())
        arrays["V"] = r.V.astype(np.float32)
    return row, arrays


def evaluate_policy(
    policy,
    expert,
    test: Dataset,
    protocol: EvalProtocol,
    *,
    max_steps: int = 0,
    expert_rollout=None,
    env_kwargs: Mapping[str, Any] | None = None,
) -> tuple[dict, dict, Any]:
    """Evaluate ``policy`` on a test dataset.

    Args:
        policy: The policy to evaluate.
        expert: The task's expert (online loss, path-metric ratios).
        test: The test dataset (its episodes give the initial states and tasks).
        protocol: The task's evaluation protocol.
        max_steps: Rollout horizon; 0 means the env's registered horizon.
        expert_rollout: A precomputed expert rollout on the same episodes (path metrics); made
            here when the protocol needs one and none is given.
        env_kwargs: Env arguments (a registered variant).

    Returns:
        ``(metrics row, arrays for plots, the expert rollout or None)``.
    """
    from rmp_envs.rollout import rollout

    t0 = time.perf_counter()
    env_id = test.manifest["env_id"]
    ep = test.episodes()
    row: dict[str, Any] = {"batch_loss": batch_loss(policy, test)}
    kw = {"max_steps": max_steps, "env_kwargs": env_kwargs}
    r = rollout(policy, env_id, ep, action_bounds="clip", **kw)
    if protocol.path_metrics and expert_rollout is None:
        expert_rollout = r if policy is expert else rollout(expert, env_id, ep, **kw)
    metrics, arrays = rollout_metrics(r, expert, ep, protocol, expert_rollout)
    row.update(metrics)
    row["eval_seconds"] = time.perf_counter() - t0
    return row, arrays, expert_rollout
