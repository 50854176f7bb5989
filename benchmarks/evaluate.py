"""Evaluation protocol (paper Sec. 4.1-4.2): batch loss, online loss, rates, Lyapunov, Franka paths.

- ``batch_loss``: mean squared error on the whole test dataset.
- ``online_loss``: the learner runs from every test initial state in its test environment; every
  1 s its action is compared with the expert's action at the learner's own state; averaged.
- ``collision_rate`` / ``success_rate`` over those rollouts, with 95 % Wilson intervals.
- ``lyapunov_monotone``: share of RMP-policy rollouts whose ``V`` never rises by more than
  :data:`LYAPUNOV_RTOL` times its initial value between two control steps (the integration-error
  allowance of the zero-order-hold control period; the expert's largest rise is ~0.045 on
  2d2level at 100 Hz), and ``lyapunov_max_increase``, the largest such relative rise.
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

__all__ = ["LYAPUNOV_RTOL", "evaluate_policy", "franka_tasks", "lyapunov_stats"]

LYAPUNOV_RTOL = 0.1
ONLINE_PERIOD_S = 1.0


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


def _online_loss(
    expert, obs_at: dict[str, np.ndarray], learner_actions: np.ndarray
) -> dict[str, float]:
    """``online_loss`` (the paper's mean) and ``online_loss_median`` over the 1 s checkpoints.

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
    every = round(ONLINE_PERIOD_S / P.DT)
    idx = [(i, t) for i in range(len(r.length)) for t in range(0, int(r.length[i]), every)]
    ii = np.array([i for i, _ in idx])
    tt = np.array([t for _, t in idx])
    obs_at = {
        "q": r.q[ii, tt],
        "qd": r.qd[ii, tt],
        "goal": ep["goal"][ii],
        "obstacles": ep["obstacles"][ii],
    }
    row = _online_loss(expert, obs_at, r.raw_action[ii, tt])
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
        mono, rises = lyapunov_stats(r.V, r.length)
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
    from rmp_envs.franka.rollout import rollout

    ep = test.episodes()
    tasks = franka_tasks(ep)
    steps = max_steps or 500
    r = rollout(
        policy, tasks, n_obstacles=ep["obstacles"].shape[1], action_bounds="clip", max_steps=steps
    )
    every = round(ONLINE_PERIOD_S / 0.02)
    ii, tt = [], []
    for i in range(len(tasks)):
        for t in range(0, int(r["length"][i]), every):
            ii.append(i)
            tt.append(t)
    ii, tt = np.array(ii), np.array(tt)
    obs_at = {
        "q": r["q"][ii, tt],
        "qd": r["qd"][ii, tt],
        "goal": ep["goal"][ii],
        "obstacles": ep["obstacles"][ii],
    }
    row = _online_loss(expert, obs_at, r["raw_action"][ii, tt])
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
        mono, rises = lyapunov_stats(r["V"], r["length"])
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
