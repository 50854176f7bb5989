"""The 2-D task's physics and checks: exact zero-order-hold dynamics, clearances, termination, reward.

Pure, vectorised numpy functions of any leading batch shape; the single env
(:class:`~rmp_envs.point2d.env.Point2DEnv`) and the vector env
(:class:`~rmp_envs.point2d.vector.Point2DVectorEnv`) both step through :func:`transition`, so there
is one implementation of the step. Each function documents the float64 expressions it evaluates.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "ACTION_BOUND",
    "ARENA",
    "COLLISION_PENALTY",
    "DT",
    "GOAL_TOLERANCE",
    "POSITION_BOUND",
    "POSITION_LIMIT",
    "SUCCESS_BONUS",
    "VELOCITY_BOUND",
    "VELOCITY_LIMIT",
    "clearances",
    "collided",
    "compute_reward",
    "goal_distance",
    "out_of_bounds",
    "reached_goal",
    "status",
    "step_dynamics",
    "transition",
]

DT: float = 0.01
"""Control period (s); the action is held constant over it (zero-order hold)."""

ACTION_BOUND: float = 100.0
"""Per-axis acceleration bound (m/s^2) of the action space; the shipped expert stays inside it."""

GOAL_TOLERANCE: float = 0.1
"""The goal is reached when ``|q - goal| < GOAL_TOLERANCE`` (m)."""

ARENA: float = 5.0
"""Half-width (m) of the square ``[-ARENA, ARENA]^2`` in which scenes and start states are sampled."""

POSITION_LIMIT: float = 2.0 * ARENA
"""Per-axis position limit (m): leaving ``|q_i| <= POSITION_LIMIT`` terminates (``out_of_bounds``)."""

VELOCITY_LIMIT: float = 50.0
"""Per-axis velocity limit (m/s): leaving ``|qd_i| <= VELOCITY_LIMIT`` terminates (``out_of_bounds``)."""

POSITION_BOUND: float = POSITION_LIMIT + VELOCITY_LIMIT * DT + 0.5 * ACTION_BOUND * DT**2 + 1.0
"""Observation bound (m) for positions. One step from a state inside the limits with an admissible
action moves at most ``VELOCITY_LIMIT*DT + ACTION_BOUND*DT**2/2`` per axis, so every observation,
the terminal one included, lies inside (1 m of slack for rounding). Nothing is ever clipped."""

VELOCITY_BOUND: float = VELOCITY_LIMIT + ACTION_BOUND * DT + 1.0
"""Observation bound (m/s) for velocities; same argument as :data:`POSITION_BOUND`."""

COLLISION_PENALTY: float = 10.0
"""Subtracted from the reward on the step that collides."""

SUCCESS_BONUS: float = 1.0
"""Added to the reward on the step that reaches the goal."""


def step_dynamics(
    q: np.ndarray, qd: np.ndarray, a: np.ndarray, dt: float = DT
) -> tuple[np.ndarray, np.ndarray]:
    """Exact double-integrator step under zero-order hold.

    Evaluates, in this order, ``q_next = q + dt * qd + (0.5 * dt**2) * a`` and
    ``qd_next = qd + dt * a`` (``0.5 * dt**2`` is a Python float), which is the exact solution of
    ``qdd = a`` over ``dt`` for constant ``a``.

    Args:
        q: Positions (..., 2) (m).
        qd: Velocities (..., 2) (m/s).
        a: Accelerations (..., 2) (m/s^2), broadcastable against ``q``.
        dt: Step duration (s).

    Returns:
        ``(q_next, qd_next)``, each (..., 2) float64 (new arrays).
    """
    q = np.asarray(q, dtype=np.float64)
    qd = np.asarray(qd, dtype=np.float64)
    a = np.asarray(a, dtype=np.float64)
    q_next = q + dt * qd + (0.5 * dt**2) * a
    qd_next = qd + dt * a
    return q_next, qd_next


def clearances(q: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """Signed distance from the point to each obstacle surface, ``|q - c| - r``.

    Computed as ``sqrt(dx * dx + dy * dy) - r`` with ``(dx, dy) = q - c`` (negative inside).

    Args:
        q: Positions (..., 2) (m).
        obstacles: Obstacles (..., K, 3), rows ``(cx, cy, r)`` (m); leading dims broadcast with q's.

    Returns:
        Clearances (..., K) (m), float64.
    """
    q = np.asarray(q, dtype=np.float64)
    obstacles = np.asarray(obstacles, dtype=np.float64)
    dx = q[..., None, 0] - obstacles[..., 0]
    dy = q[..., None, 1] - obstacles[..., 1]
    return np.sqrt(dx * dx + dy * dy) - obstacles[..., 2]


def goal_distance(q: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Euclidean distance ``sqrt(dx * dx + dy * dy)`` from ``q`` (..., 2) to ``goal`` (..., 2); (...,) (m)."""
    q = np.asarray(q, dtype=np.float64)
    goal = np.asarray(goal, dtype=np.float64)
    dx = q[..., 0] - goal[..., 0]
    dy = q[..., 1] - goal[..., 1]
    return np.sqrt(dx * dx + dy * dy)


def collided(q: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """``True`` where ``clearances(q, obstacles) <= 0`` for any obstacle; shape (...,), bool."""
    return np.any(clearances(q, obstacles) <= 0.0, axis=-1)


def reached_goal(q: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """``True`` where ``goal_distance(q, goal) < GOAL_TOLERANCE``; shape (...,), bool."""
    return goal_distance(q, goal) < GOAL_TOLERANCE


def out_of_bounds(q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """``True`` where any ``|q_i| > POSITION_LIMIT`` or any ``|qd_i| > VELOCITY_LIMIT``; (...,), bool."""
    q = np.asarray(q, dtype=np.float64)
    qd = np.asarray(qd, dtype=np.float64)
    return np.any(np.abs(q) > POSITION_LIMIT, axis=-1) | np.any(
        np.abs(qd) > VELOCITY_LIMIT, axis=-1
    )


def compute_reward(
    prev_goal_distance: np.ndarray,
    new_goal_distance: np.ndarray,
    collision: np.ndarray,
    success: np.ndarray,
) -> np.ndarray:
    """Reward ``(prev - new) - COLLISION_PENALTY * collision + SUCCESS_BONUS * success``.

    Evaluated as ``(prev - new) - COLLISION_PENALTY * collision + SUCCESS_BONUS * success`` with the
    booleans cast to float64; all arguments broadcast; returns float64 (...,).
    """
    prev = np.asarray(prev_goal_distance, dtype=np.float64)
    new = np.asarray(new_goal_distance, dtype=np.float64)
    col = np.asarray(collision, dtype=np.float64)
    suc = np.asarray(success, dtype=np.float64)
    return (prev - new) - COLLISION_PENALTY * col + SUCCESS_BONUS * suc


def status(
    q: np.ndarray, qd: np.ndarray, goal: np.ndarray, obstacles: np.ndarray
) -> dict[str, np.ndarray]:
    """The termination flags and diagnostics of states ``(..., 2)`` in their tasks.

    Returns:
        ``dict(is_success, collision, out_of_bounds, goal_distance, min_clearance)``, each of
        shape ``(...)`` (bool / float64 m): :func:`reached_goal`, :func:`collided`,
        :func:`out_of_bounds`, :func:`goal_distance` and the smallest :func:`clearances`,
        evaluated by the same expressions.
    """
    d = goal_distance(q, goal)
    clear = clearances(q, obstacles)
    return {
        "is_success": d < GOAL_TOLERANCE,
        "collision": np.any(clear <= 0.0, axis=-1),
        "out_of_bounds": out_of_bounds(q, qd),
        "goal_distance": d,
        "min_clearance": np.min(clear, axis=-1),
    }


def transition(
    q: np.ndarray,
    qd: np.ndarray,
    a: np.ndarray,
    goal: np.ndarray,
    obstacles: np.ndarray,
    prev_goal_distance: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """One env step of any batch shape: the single env and the vector env both call exactly this.

    Args:
        q, qd: States ``(..., 2)`` (m, m/s).
        a: Accelerations ``(..., 2)`` (m/s^2), already validated.
        goal: ``(..., 2)``; obstacles: ``(..., K, 3)`` (m).
        prev_goal_distance: ``(...)`` goal distance before the step (m).

    Returns:
        ``(q_next, qd_next, reward, terminated, status)``: :func:`step_dynamics`,
        :func:`compute_reward`, ``collision | is_success | out_of_bounds`` and :func:`status` of
        the new state.
    """
    q, qd = step_dynamics(q, qd, a)
    st = status(q, qd, goal, obstacles)
    reward = compute_reward(
        prev_goal_distance, st["goal_distance"], st["collision"], st["is_success"]
    )
    terminated = st["is_success"] | st["collision"] | st["out_of_bounds"]
    return q, qd, reward, terminated, st
