"""Evaluation protocol (paper Sec. 4.1-4.2): batch loss, online loss, rates, Lyapunov, path metrics.

Every metric is computed from rollouts of the one engine (:func:`rmp_envs.rollout.rollout`) on the
test episodes; which metrics apply is the task's :class:`~benchmarks.protocol.tasks.EvalProtocol`.

- ``batch_loss``: mean squared error on the whole test dataset.
- ``online_loss``: the learner runs from every test initial state in its test environment; every
  :data:`ONLINE_PERIOD_S` (1 s) of its rollout, the action it EXECUTED (its output clipped to the
  action space) is compared with the action the expert would execute at the learner's own state
  (the expert's output clipped the same way): the mean over action dims of the squared difference,
  averaged over those states. Only states before contact are sampled (``t < length``: the state a
  collision or success ends on is never one of them), so the figure is bounded by the action box,
  ``mean_j (2 * bound_j)^2`` (4e4 on the 2-D envs); ``online_loss_median`` is its median over the
  same states and ``online_loss_raw`` the unclipped mean (learner's raw output vs the expert's
  barrier acceleration, which diverges near contact: not comparable across methods).
- ``collision_rate`` / ``success_rate`` over those rollouts, with 95 % Wilson intervals.
- ``lyapunov_monotone``: share of RMP-policy rollouts whose ``V`` never rises by more than the
  env's allowance :func:`lyapunov_rtol` (the task protocol's ``EvalProtocol.lyapunov_rtol``) (a fraction of ``|V0|``) between two control steps, and
  ``lyapunov_max_increase``, the largest such rise (relative to ``|V0|``) over the row's rollouts.
  The allowance is what the zero-order hold explains. Theorem 2 makes ``V`` non-increasing in
  continuous time; with the action held for a control period, the sampled ``V`` can rise by an
  integration error that shrinks with the period. ``python -m tools.studies.lyapunov_zoh`` measures
  it: on 3,000 fresh tasks at 10 ms the 2d1level expert rises by at most 0.20 % of ``|V0|``, the
  2d2level expert by 3.2 % (1.9 % of its rollouts rise by more than 1 %: fast passes by its stiff
  barriers), and both fall 5-10 times per halving of the period (2d2level's worst eight: 2.3-3.2 %
  -> 0.45-0.58 % -> 0.02-0.11 % -> 0 at 10, 5, 2.5, 1.25 ms); the Franka expert at 20 ms by at most
  1.8 % (40 train-layout tasks) and 3.5 % (40 test-layout tasks), the worst of each 6 and 150 times
  less at 10 ms. Hence 1 % for 2d1level, 5 % for 2d2level and the Franka (``EvalProtocol.lyapunov_rtol`` of
  each task; :data:`LYAPUNOV_RTOL` = 5 % for a task that sets none). A larger rise is not the hold's: a kink of
  the potential, a collision, a learner's own error. (Some Franka rises do not fall with the period:
  a train-layout task rises 0.25 % at 20 ms but 2.2 % at 10 ms and 2.8 % at 4 ms, likely at the
  rim of the cylinder, where the finite-cylinder distance is only C1. They stay inside 5 % and show in
  ``lyapunov_max_increase``; re-measure when the Franka tree changes.)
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

from benchmarks.protocol.datasets import Dataset
from benchmarks.protocol.stats import wilson_interval
from benchmarks.protocol.tasks import EvalProtocol
from policies.base import BasePolicy

__all__ = [
    "LYAPUNOV_RTOL",
    "ONLINE_PERIOD_S",
    "batch_loss",
    "dataset_tensors",
    "evaluate",
    "evaluate_policy",
    "lyapunov_rtol",
    "lyapunov_stats",
    "online_loss",
    "online_sample_indices",
    "path_metrics",
    "rate_metrics",
    "rollout_metrics",
]


def dataset_tensors(
    ds: Dataset, dtype: torch.dtype
) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """A dataset's observations (key -> ``(N, ...)``) and actions ``(N, n)`` as tensors."""
    obs = {k: torch.as_tensor(v, dtype=dtype) for k, v in ds.observations().items()}
    return obs, torch.as_tensor(ds.actions, dtype=dtype)


def batch_loss(policy: BasePolicy, ds: Dataset, chunk: int = 4096) -> float:
    """Mean squared error (over samples and action dims) on a whole dataset.

    Evaluated eagerly (``act_eager`` where the policy has one): the chunks' sizes vary, and a
    compiled graph per size would cost more than it saves."""
    obs, act = dataset_tensors(ds, policy.dtype)
    n = act.shape[0]
    total = 0.0
    act_fn = getattr(policy, "act_eager", policy.act)
    with torch.inference_mode():
        for s in range(0, n, chunk):
            o = {k: v[s : s + chunk] for k, v in obs.items()}
            total += float(((act_fn(o) - act[s : s + chunk]) ** 2).sum())
    return total / (n * act.shape[1])


LYAPUNOV_RTOL = 0.05
"""Default allowed rise of ``V`` per control step, relative to ``|V0|`` (``EvalProtocol``)."""

ONLINE_PERIOD_S = 1.0
"""Seconds between the online-loss states along a rollout (the paper: \"1 second interval\")."""


def lyapunov_rtol(env_id: str) -> float:
    """The zero-order-hold allowance of a task (its protocol's ``EvalProtocol.lyapunov_rtol``;
    :data:`LYAPUNOV_RTOL` for an env without a registered protocol)."""
    from benchmarks.protocol.tasks import get_protocol

    try:
        return get_protocol(env_id).eval.lyapunov_rtol
    except ValueError:
        return LYAPUNOV_RTOL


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


def online_sample_indices(length: np.ndarray, every: int) -> tuple[np.ndarray, np.ndarray]:
    """Online-loss states of a padded rollout: ``t = 0, every, 2 every, ... < length[i]``.

    Args:
        length: ``(N,)`` steps taken per trajectory (its states are ``0 .. length[i]``).
        every: Control steps between two samples (``round(ONLINE_PERIOD_S / dt)``).

    Returns:
        ``(traj, step)`` index arrays of equal length. The terminal state ``length[i]`` (a
        collision, success or the horizon) is never sampled: every state has an action.
    """
    if every < 1:
        raise ValueError(f"online_sample_indices: every must be >= 1 control step, got {every}")
    pairs = [(i, t) for i in range(len(length)) for t in range(0, int(length[i]), every)]
    ii = np.array([i for i, _ in pairs], dtype=np.int64)
    tt = np.array([t for _, t in pairs], dtype=np.int64)
    return ii, tt


def online_loss(
    expert, obs_at: dict[str, np.ndarray], learner_actions: np.ndarray, bound
) -> dict[str, float]:
    """Online loss of executed actions at the sampled learner states.

    Args:
        expert: The task's expert (its ``act`` is evaluated in float64 at the states).
        obs_at: Observations ``(S, ...)`` of the ``S`` sampled learner states.
        learner_actions: ``(S, d)`` the learner's raw outputs there.
        bound: Action-space half-widths, a scalar or ``(d,)``; both actions are clipped to it.

    Returns:
        ``online_loss`` (mean over states of the mean over dims of the squared difference of the
        clipped actions, at most ``mean_j (2 bound_j)^2``), ``online_loss_median`` (median over
        states, clipped) and ``online_loss_raw`` (mean, unclipped); NaN without states.
    """
    keys = ("online_loss", "online_loss_median", "online_loss_raw")
    if not len(learner_actions):
        return dict.fromkeys(keys, float("nan"))
    with torch.inference_mode():
        ex = expert.double().act(
            {k: torch.as_tensor(v, dtype=torch.float64) for k, v in obs_at.items()}
        )
    ex = ex.numpy()
    learner_actions = np.asarray(learner_actions, dtype=np.float64)
    b = np.asarray(bound, dtype=np.float64)
    raw = np.mean((learner_actions - ex) ** 2, axis=-1)
    per_state = np.mean((np.clip(learner_actions, -b, b) - np.clip(ex, -b, b)) ** 2, axis=-1)
    return dict(
        zip(
            keys,
            (float(per_state.mean()), float(np.median(per_state)), float(raw.mean())),
            strict=True,
        )
    )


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
    ii, tt = online_sample_indices(r.length, max(1, round(protocol.online_period_s / r.dt)))
    obs_at = {
        "q": r.q[ii, tt],
        "qd": r.qd[ii, tt],
        "goal": episodes["goal"][ii],
        "obstacles": episodes["obstacles"][ii],
    }
    row: dict[str, Any] = online_loss(expert, obs_at, r.raw_action[ii, tt], r.action_bound)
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
        mono, rises = lyapunov_stats(r.V, r.length, protocol.lyapunov_rtol)
        row["lyapunov_monotone"] = float(mono.mean())
        row["lyapunov_max_increase"] = float(rises.max())
        arrays["V"] = r.V.astype(np.float32)
    return row, arrays


def evaluate_policy(policy, expert, test: Dataset, protocol: EvalProtocol | None = None, **kw):
    """:func:`evaluate` without the expert rollout: ``(metrics row, arrays for plots)``."""
    row, arrays, _ = evaluate(policy, expert, test, protocol, **kw)
    return row, arrays


def evaluate(
    policy,
    expert,
    test: Dataset,
    protocol: EvalProtocol | None = None,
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
        protocol: The evaluation protocol (default: the task's registered one).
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
    if protocol is None:
        from benchmarks.protocol.tasks import get_protocol

        protocol = get_protocol(env_id).eval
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
