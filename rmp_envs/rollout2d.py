"""Batched rollouts of the 2-D envs: all trajectories of a dataset in one torch batch.

Step for step identical to stepping :class:`~rmp_envs.point2d.Point2DEnv` (same float64 dynamics
expression, the env's own termination predicates), so the paper's data protocol generates in
seconds and learners are evaluated on exactly the env's semantics (a test checks trajectories
against ``gym.make`` to 1e-9 in float64).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from rmp_envs import point2d as P
from rmp_envs.rollout import qdd_and_v_fn

__all__ = ["Rollout2D", "rollout_point2d"]


@dataclass(frozen=True)
class Rollout2D:
    """Result of :func:`rollout_point2d` for ``N`` trajectories padded to ``T`` steps.

    Attributes:
        q, qd: States ``(N, T + 1, 2)``; after termination the last state is repeated.
        action: Actions applied ``(N, T, 2)`` (zero after termination).
        raw_action: The policy's actions before any bound handling ``(N, T, 2)``.
        V: Lyapunov value per state ``(N, T + 1)`` when recorded (RMP policies), else ``None``.
        length: Steps taken per trajectory ``(N,)``.
        success, collision, out_of_bounds: Termination reasons ``(N,)`` bool.
        clipped: Number of steps whose raw action left the action bounds ``(N,)``.
    """

    q: np.ndarray
    qd: np.ndarray
    action: np.ndarray
    raw_action: np.ndarray
    V: np.ndarray | None
    length: np.ndarray
    success: np.ndarray
    collision: np.ndarray
    out_of_bounds: np.ndarray
    clipped: np.ndarray


def rollout_point2d(
    policy,
    goal: np.ndarray,
    obstacles: np.ndarray,
    q0: np.ndarray,
    qd0: np.ndarray,
    *,
    max_steps: int = P.MAX_EPISODE_STEPS,
    record_V: bool = True,
    out_of_bounds_action: str = "raise",
    dtype: torch.dtype = torch.float64,
) -> Rollout2D:
    """Roll a policy out from ``N`` initial states, each in its own scene.

    Args:
        policy: A :class:`~policies.base.BasePolicy` (its ``act`` is called on the batch once per
            step; it is converted to ``dtype`` for the rollout and restored afterwards).
        goal: ``(N, 2)``; obstacles: ``(N, K, 3)``; q0, qd0: ``(N, 2)``.
        max_steps: Horizon (the env's registered ``max_episode_steps`` by default).
        record_V: Record the Lyapunov value of RMP policies (one extra tree output, no extra cost).
        out_of_bounds_action: ``"raise"`` (as the env does: for experts and dataset generation) or
            ``"clip"`` (evaluation of learners: the action is clipped to the action space, as
            stable-baselines3 does, and the count is reported in ``clipped``).
        dtype: Computation dtype of the policy.

    Returns:
        :class:`Rollout2D`.
    """
    if out_of_bounds_action not in ("raise", "clip"):
        raise ValueError(
            f"out_of_bounds_action must be 'raise' or 'clip', got {out_of_bounds_action!r}"
        )
    goal = np.asarray(goal, np.float64)
    obstacles = np.asarray(obstacles, np.float64)
    q = np.asarray(q0, np.float64).copy()
    qd = np.asarray(qd0, np.float64).copy()
    N = q.shape[0]
    if goal.shape != (N, 2) or q.shape != (N, 2) or qd.shape != (N, 2) or obstacles.ndim != 3:
        raise ValueError(
            "rollout_point2d: expected goal, q0, qd0 of shape (N, 2) and obstacles (N, K, 3); got "
            f"{goal.shape}, {q.shape}, {qd.shape}, {obstacles.shape}"
        )
    prev_dtype = policy.dtype
    policy.to(dtype)
    qdd_v = qdd_and_v_fn(policy, record_V)
    tg = torch.as_tensor(goal, dtype=dtype)
    to = torch.as_tensor(obstacles, dtype=dtype)
    qs, qds, acts, raws, Vs = [q.copy()], [qd.copy()], [], [], []
    alive = np.ones(N, bool)
    length = np.zeros(N, np.int64)
    success = np.zeros(N, bool)
    collision = np.zeros(N, bool)
    oob = np.zeros(N, bool)
    clipped = np.zeros(N, np.int64)
    try:
        with torch.inference_mode():
            for _ in range(max_steps):
                obs = {
                    "q": torch.as_tensor(q, dtype=dtype),
                    "qd": torch.as_tensor(qd, dtype=dtype),
                    "goal": tg,
                    "obstacles": to,
                }
                if qdd_v is not None:
                    a_t, V_t = qdd_v(obs)
                    Vs.append(V_t.to(torch.float64).numpy().copy())
                else:
                    a_t = policy.act(obs)
                a = a_t.to(torch.float64).numpy().copy()
                raws.append(a.copy())
                bad = ~np.isfinite(a).all(-1) | (np.abs(a) > P.ACTION_BOUND).any(-1)
                bad &= alive
                if bad.any():
                    if out_of_bounds_action == "raise" or not np.isfinite(a[bad]).all():
                        i = int(np.flatnonzero(bad)[0])
                        raise ValueError(
                            f"policy {getattr(policy, 'name', policy)!r} produced action {a[i]} at "
                            f"trajectory {i}, outside the action bounds +-{P.ACTION_BOUND} m/s^2 "
                            "(or non-finite); to evaluate a learner use action_bounds='clip' "
                            "(rmp_envs.rollout.rollout) or out_of_bounds_action='clip' here"
                        )
                    clipped += bad
                    a = np.clip(a, -P.ACTION_BOUND, P.ACTION_BOUND)
                a[~alive] = 0.0
                q_new, qd_new = P.step_dynamics(q, qd, a)
                q = np.where(alive[:, None], q_new, q)
                qd = np.where(alive[:, None], qd_new, qd)
                length += alive
                col = P.collided(q, obstacles) & alive
                suc = P.reached_goal(q, goal) & alive
                ob = P.out_of_bounds(q, qd) & alive
                collision |= col
                success |= suc
                oob |= ob
                alive &= ~(col | suc | ob)
                qs.append(q.copy())
                qds.append(qd.copy())
                acts.append(a)
                if not alive.any():
                    break
            if qdd_v is not None:
                obs = {
                    "q": torch.as_tensor(q, dtype=dtype),
                    "qd": torch.as_tensor(qd, dtype=dtype),
                    "goal": tg,
                    "obstacles": to,
                }
                Vs.append(qdd_v(obs)[1].to(torch.float64).numpy().copy())
    finally:
        policy.to(prev_dtype)
    V = None
    if qdd_v is not None:
        V = np.stack(Vs, 1)
        # freeze V after termination like the states
        T1 = V.shape[1]
        idx = np.minimum(np.arange(T1)[None, :], length[:, None])
        V = np.take_along_axis(V, idx, 1)
    return Rollout2D(
        q=np.stack(qs, 1),
        qd=np.stack(qds, 1),
        action=np.stack(acts, 1),
        raw_action=np.stack(raws, 1),
        V=V,
        length=length,
        success=success,
        collision=collision,
        out_of_bounds=oob,
        clipped=clipped,
    )


def batched_backend(policy, episodes, *, max_steps, action_bounds, record_V, env_kwargs, env_id):
    """Backend of :func:`rmp_envs.rollout.rollout` for the 2-D envs (float64, one numpy batch)."""
    from rmp_envs.rollout import Rollout

    r = rollout_point2d(
        policy,
        episodes["goal"],
        episodes["obstacles"],
        episodes["q0"],
        episodes["qd0"],
        max_steps=max_steps,
        record_V=record_V,
        out_of_bounds_action=action_bounds,
    )
    return Rollout(
        q=r.q,
        qd=r.qd,
        action=r.action,
        raw_action=r.raw_action,
        V=r.V,
        length=r.length,
        success=r.success,
        collision=r.collision | r.out_of_bounds,
        clipped=r.clipped,
        returns=(
            P.goal_distance(episodes["q0"], episodes["goal"])
            - P.goal_distance(r.q[np.arange(len(r.length)), r.length], episodes["goal"])
            - P.COLLISION_PENALTY * r.collision
            + P.SUCCESS_BONUS * r.success
        ),
        action_bound=np.full(r.q.shape[-1], float(P.ACTION_BOUND)),
        dt=P.DT,
        extras={"out_of_bounds": r.out_of_bounds, "hit_obstacle": r.collision},
    )
