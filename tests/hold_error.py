"""The zero-order hold's rise of ``V`` on the 2-D tasks (tests/test_benchmark.py, tools/studies).

The envs hold each action for one control period, so the sampled Lyapunov value ``V(t_k)`` of an
RMP policy may rise a little between steps: an integration error of the hold that shrinks with
the period (:func:`benchmarks.protocol.evaluate.lyapunov_rtol` allows a rise of that size).
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["max_rise_2d", "tasks_2d"]


def tasks_2d(k: int, n_scenes: int, per_scene: int, seed: int):
    """``n_scenes`` fresh scenes with ``k`` obstacles, ``per_scene`` start states each (the envs'
    own samplers, :func:`rmp_envs.point2d.sample_tasks`)."""
    from rmp_envs import point2d as P

    return P.sample_tasks(np.random.default_rng(seed), k, n_scenes, per_scene)


def max_rise_2d(policy, tasks, dt: float, horizon_s: float = 40.0) -> np.ndarray:
    """Per task: ``max_k (V[k+1] - V[k]) / |V[0]|`` of the exact double integrator held at ``dt``.

    Args:
        policy: An RMP policy (``evaluate`` gives ``qdd`` and ``V``).
        tasks: ``(goal (N, 2), obstacles (N, K, 3), q0 (N, 2), qd0 (N, 2))``.
        dt: Control period (s); the env's is :data:`rmp_envs.point2d.DT`.
        horizon_s: Seconds simulated (a rollout ends at the goal, a collision or out of bounds).

    Returns:
        ``(N,)`` largest relative rise (``-inf`` for a rollout without a step).
    """
    from rmp_envs import point2d as P

    goal, obstacles, q, qd = (np.asarray(x, np.float64) for x in tasks)
    policy = policy.double()
    aux = {"goal": torch.as_tensor(goal), "obstacles": torch.as_tensor(obstacles)}
    alive = np.ones(len(q), bool)
    worst = np.full(len(q), -np.inf)
    V0 = V_prev = None
    alive_prev = alive.copy()
    with torch.no_grad():
        for _ in range(round(horizon_s / dt) + 1):
            out = policy.evaluate({"q": torch.as_tensor(q), "qd": torch.as_tensor(qd), **aux})
            V = out.V.numpy()
            if V0 is None:
                V0 = np.maximum(np.abs(V), 1e-12)
            else:
                rise = (V - V_prev) / V0
                worst = np.where(alive_prev, np.maximum(worst, rise), worst)
            if not alive.any():
                break
            a = np.clip(out.qdd.numpy(), -P.ACTION_BOUND, P.ACTION_BOUND)
            q_new, qd_new = P.step_dynamics(q, qd, a, dt)
            q = np.where(alive[:, None], q_new, q)
            qd = np.where(alive[:, None], qd_new, qd)
            V_prev, alive_prev = V, alive.copy()
            alive &= ~(P.collided(q, obstacles) | P.reached_goal(q, goal) | P.out_of_bounds(q, qd))
    return worst
