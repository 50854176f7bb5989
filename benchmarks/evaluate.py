"""Evaluation protocol (paper Sec. 4.1-4.2): batch loss, online loss, rates, Lyapunov, Franka paths.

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
  env's allowance :func:`lyapunov_rtol` (a fraction of ``|V0|``) between two control steps, and
  ``lyapunov_max_increase``, the largest such rise (relative to ``|V0|``) over the row's rollouts.
  The allowance is what the zero-order hold explains. Theorem 2 makes ``V`` non-increasing in
  continuous time; with the action held for a control period, the sampled ``V`` can rise by an
  integration error that shrinks with the period. ``python -m benchmarks.lyapunov_zoh`` measures
  it: on 3,000 fresh tasks at 10 ms the 2d1level expert rises by at most 0.20 % of ``|V0|``, the
  2d2level expert by 3.2 % (1.9 % of its rollouts rise by more than 1 %: fast passes by its stiff
  barriers), and both fall 5-10 times per halving of the period (2d2level's worst eight: 2.3-3.2 %
  -> 0.45-0.58 % -> 0.02-0.11 % -> 0 at 10, 5, 2.5, 1.25 ms); the Franka expert at 20 ms by at most
  1.8 % (40 train-layout tasks) and 3.5 % (40 test-layout tasks), the worst of each 6 and 150 times
  less at 10 ms. Hence 1 % for 2d1level, 5 % for 2d2level and the Franka (:data:`LYAPUNOV_RTOL_PER_ENV`;
  :data:`LYAPUNOV_RTOL` = 5 % for an env not measured). A larger rise is not the hold's: a kink of
  the potential, a collision, a learner's own error. (Some Franka rises do not fall with the period:
  a train-layout task rises 0.25 % at 20 ms but 2.2 % at 10 ms and 2.8 % at 4 ms, likely at the
  rim of the cylinder, where the finite-cylinder distance is only C1. They stay inside 5 % and show in
  ``lyapunov_max_increase``; re-measure when the Franka tree changes.)
- Franka: time to reach 0.05 m (10 s timeout: never reaching counts 10 s), configuration-space
  length, end-effector path length and final goal distance, each as the ratio to the expert's on
  the same task (mean and std across trajectories).

Learner actions outside the action space are clipped to it for evaluation (as stable-baselines3
does); the share of clipped steps is reported as ``action_clip_rate``.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from benchmarks.datasets import Dataset
from benchmarks.leaderboard import wilson_interval
from benchmarks.train import batch_loss

__all__ = [
    "LYAPUNOV_RTOL",
    "LYAPUNOV_RTOL_PER_ENV",
    "ONLINE_PERIOD_S",
    "evaluate_policy",
    "franka_tasks",
    "lyapunov_rtol",
    "lyapunov_stats",
    "online_loss",
    "online_sample_indices",
]

LYAPUNOV_RTOL = 0.05
"""Default allowed rise of ``V`` per control step, relative to ``|V0|``: the largest of
:data:`LYAPUNOV_RTOL_PER_ENV` (zero-order hold; see the module docstring)."""

LYAPUNOV_RTOL_PER_ENV: dict[str, float] = {
    "rmp_envs/2d1level-v0": 0.01,  # expert: <= 0.20 % on 3,000 fresh tasks at 10 ms
    "rmp_envs/2d2level-v0": 0.05,  # expert: <= 3.2 % on 3,000 fresh tasks (stiff barriers)
    "rmp_envs/FrankaObstacle-v0": 0.05,  # expert: <= 3.5 % on 80 fresh tasks at 20 ms
}
"""Allowed rise of ``V`` per control step, relative to ``|V0|``, per env id: about 1.5 times or more
the largest rise of the env's expert at its control period, which ``benchmarks/lyapunov_zoh.py``
shows to be the hold's integration error (it falls with the period)."""


def lyapunov_rtol(env_id: str) -> float:
    """The zero-order-hold allowance of ``env_id`` (:data:`LYAPUNOV_RTOL` for an unlisted env)."""
    return LYAPUNOV_RTOL_PER_ENV.get(env_id, LYAPUNOV_RTOL)


ONLINE_PERIOD_S = 1.0
"""Seconds between the online-loss states along a rollout (the paper: \"1 second interval\")."""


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


def _rates(success: np.ndarray, collision: np.ndarray) -> dict[str, float]:
    n = len(success)
    s, c = int(success.sum()), int(collision.sum())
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
    with torch.no_grad():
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


def _evaluate_point2d(policy, expert, test: Dataset, max_steps: int = 0) -> tuple[dict, dict]:
    from rmp_envs import point2d as P
    from rmp_envs.rollout2d import rollout_point2d

    ep = test.episodes()
    is_rmp = hasattr(policy, "evaluate")
    r = rollout_point2d(
        policy,
        ep["goal"],
        ep["obstacles"],
        ep["q0"],
        ep["qd0"],
        out_of_bounds_action="clip",
        record_V=is_rmp,
        max_steps=max_steps or P.MAX_EPISODE_STEPS,
    )
    ii, tt = online_sample_indices(r.length, round(ONLINE_PERIOD_S / P.DT))
    obs_at = {
        "q": r.q[ii, tt],
        "qd": r.qd[ii, tt],
        "goal": ep["goal"][ii],
        "obstacles": ep["obstacles"][ii],
    }
    row = online_loss(expert, obs_at, r.raw_action[ii, tt], P.ACTION_BOUND)
    row.update(_rates(r.success, r.collision | r.out_of_bounds))
    row["action_clip_rate"] = float(r.clipped.sum() / max(r.length.sum(), 1))
    arrays = {
        "q": r.q.astype(np.float32),
        "qd": r.qd.astype(np.float32),
        "length": r.length,
        "env_index": ep["env"],
        "success": r.success,
        "collision": r.collision,
    }
    if is_rmp:
        mono, rises = lyapunov_stats(r.V, r.length, lyapunov_rtol(test.manifest["env_id"]))
        row["lyapunov_monotone"] = float(mono.mean())
        row["lyapunov_max_increase"] = float(rises.max())
        arrays["V"] = r.V.astype(np.float32)
    return row, arrays


def _path_metrics(
    q: np.ndarray, ee: np.ndarray, goal: np.ndarray, length: np.ndarray, ttg: np.ndarray
):
    N = len(length)
    conf = np.zeros(N)
    eel = np.zeros(N)
    final = np.zeros(N)
    for i in range(N):
        L = int(length[i])
        conf[i] = np.linalg.norm(np.diff(q[i, : L + 1], axis=0), axis=-1).sum()
        eel[i] = np.linalg.norm(np.diff(ee[i, : L + 1], axis=0), axis=-1).sum()
        final[i] = np.linalg.norm(ee[i, L] - goal[i])
    time_s = np.where(np.isfinite(ttg), ttg, 10.0)
    return {"time": time_s, "conf_length": conf, "ee_length": eel, "goal_distance": final}


def franka_tasks(episodes: dict[str, np.ndarray]) -> list[dict[str, np.ndarray]]:
    """Per-episode reset options (``q, qd, goal, obstacles``) of a Franka dataset's episodes."""
    return [
        {
            k: episodes[src][i]
            for k, src in (("q", "q0"), ("qd", "qd0"), ("goal", "goal"), ("obstacles", "obstacles"))
        }
        for i in range(len(episodes["q0"]))
    ]


def _evaluate_franka(
    policy, expert, test: Dataset, expert_rollout: dict | None, max_steps: int = 0
) -> tuple[dict, dict]:
    from policies.panda import ACCELERATION_LIMITS
    from rmp_envs.franka.rollout import rollout

    ep = test.episodes()
    tasks = franka_tasks(ep)
    steps = max_steps or 500
    r = rollout(
        policy, tasks, n_obstacles=ep["obstacles"].shape[1], action_bounds="clip", max_steps=steps
    )
    ii, tt = online_sample_indices(r["length"], round(ONLINE_PERIOD_S / float(r["dt"])))
    obs_at = {
        "q": r["q"][ii, tt],
        "qd": r["qd"][ii, tt],
        "goal": ep["goal"][ii],
        "obstacles": ep["obstacles"][ii],
    }
    row = online_loss(expert, obs_at, r["raw_action"][ii, tt], ACCELERATION_LIMITS)
    row.update(_rates(r["success"], r["collision"]))
    row["action_clip_rate"] = float(r["clipped"].sum() / max(r["length"].sum(), 1))
    m = _path_metrics(r["q"], r["ee"], ep["goal"], r["length"], r["time_to_goal"])
    if expert_rollout is not None:
        er = expert_rollout
    elif policy is expert:
        er = r
    else:
        er = rollout(expert, tasks, n_obstacles=ep["obstacles"].shape[1], max_steps=steps)
    me = _path_metrics(er["q"], er["ee"], ep["goal"], er["length"], er["time_to_goal"])
    for k in ("time", "conf_length", "ee_length", "goal_distance"):
        ratio = m[k] / np.maximum(me[k], 1e-9)
        row[f"{k}_ratio_mean"] = float(ratio.mean())
        row[f"{k}_ratio_std"] = float(ratio.std(ddof=1)) if len(ratio) > 1 else float("nan")
    row["final_goal_distance"] = float(m["goal_distance"].mean())
    arrays = {
        "q": r["q"].astype(np.float32),
        "ee": r["ee"].astype(np.float32),
        "length": r["length"],
        "env_index": ep["env"],
        "expert_ee": er["ee"].astype(np.float32),
        "expert_q": er["q"].astype(np.float32),
        "expert_length": er["length"],
    }
    if "V" in r:
        mono, rises = lyapunov_stats(r["V"], r["length"], lyapunov_rtol(test.manifest["env_id"]))
        row["lyapunov_monotone"] = float(mono.mean())
        row["lyapunov_max_increase"] = float(rises.max())
        arrays["V"] = r["V"].astype(np.float32)
    return row, arrays


def evaluate_policy(
    policy, expert, test: Dataset, *, expert_rollout: dict | None = None, max_steps: int = 0
) -> tuple[dict, dict]:
    """Evaluate ``policy`` on a test dataset; returns ``(metrics row, arrays for plots)``.

    Args:
        policy: The policy to evaluate.
        expert: The task's expert (online loss, Franka ratios).
        test: The test dataset (its episodes give the initial states and tasks).
        expert_rollout: Franka: a precomputed expert rollout on the same tasks.
        max_steps: Rollout horizon; 0 means the env's registered horizon.
    """
    t0 = time.perf_counter()
    row = {"batch_loss": batch_loss(policy, test)}
    if "Franka" in test.manifest["env_id"]:
        r, arrays = _evaluate_franka(policy, expert, test, expert_rollout, max_steps)
    else:
        r, arrays = _evaluate_point2d(policy, expert, test, max_steps)
    row.update(r)
    row["eval_seconds"] = time.perf_counter() - t0
    return row, arrays
