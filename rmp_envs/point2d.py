"""The paper's two 2-D problems (RMPfusion, CoRL 2019, Sec. 4.1 and Appendix D.1) as gymnasium envs.

A point robot (a feedback-linearised double integrator in the plane) must reach a goal while
avoiding circular obstacles: one obstacle in ``rmp_envs/2d1level-v0`` (:class:`Point2D1LevelEnv`)
and two in ``rmp_envs/2d2level-v0`` (:class:`Point2D2LevelEnv`); both share :class:`Point2DEnv`.

The dynamics, the geometric checks, the reward and the task samplers are module-level, pure,
vectorised numpy functions (any leading batch shape). The single env and the native vector env
(:mod:`rmp_envs.point2d_vector`, ``gym.make_vec``) call the same ones, :func:`transition` for a
step, :func:`check_reset_options` and :func:`reset_task` for a reset, so there is one
implementation of the task; each function documents the float64 expressions it evaluates:

* :func:`transition` -- one step: dynamics, :func:`status` of the new state, reward, termination,
* :func:`step_dynamics` -- exact zero-order-hold double integrator,
* :func:`clearances`, :func:`goal_distance` -- signed distances,
* :func:`collided`, :func:`reached_goal`, :func:`out_of_bounds` -- termination predicates,
* :func:`compute_reward` -- the reward,
* :func:`sample_scene`, :func:`sample_initial_state` -- the task and start-state distributions.

An *environment* in the paper's protocol (20 training / 5 test environments) is one scene
(goal + obstacles, see :func:`sample_scene`); the several trajectories recorded in it start from
unique initial states drawn with :func:`sample_initial_state`. Both can be fixed through
``reset(options=...)``, so a recorded episode replays exactly.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from rmp_envs import render2d

__all__ = [
    "ACTION_BOUND",
    "ARENA",
    "COLLISION_PENALTY",
    "DT",
    "GOAL_CLEARANCE",
    "GOAL_TOLERANCE",
    "INITIAL_SPEED",
    "MAX_EPISODE_STEPS",
    "MAX_OBSTACLES",
    "MIN_OBSTACLE_GAP",
    "OBSTACLE_RADIUS_RANGE",
    "PATH_LENGTH_RANGE",
    "POSITION_BOUND",
    "POSITION_LIMIT",
    "RESET_OPTION_KEYS",
    "START_CLEARANCE",
    "START_RADIUS",
    "SUCCESS_BONUS",
    "VELOCITY_BOUND",
    "VELOCITY_LIMIT",
    "Point2D1LevelEnv",
    "Point2D2LevelEnv",
    "Point2DEnv",
    "check_reset_options",
    "clearances",
    "collided",
    "compute_reward",
    "goal_distance",
    "out_of_bounds",
    "reached_goal",
    "reset_task",
    "sample_initial_state",
    "sample_scene",
    "sample_tasks",
    "status",
    "step_dynamics",
    "transition",
    "validate_action",
]

# --------------------------------------------------------------------------------------------------
# Constants (SI units)
# --------------------------------------------------------------------------------------------------

DT: float = 0.01
"""Control period (s); the action is held constant over it (zero-order hold)."""

MAX_EPISODE_STEPS: int = 4000
"""Episode length used at registration (``max_episode_steps``): 4000 * DT = 40 s (the expert's slowest of 3,000 sampled tasks took 32.5 s; the median is ~11 s)."""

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

# Task distribution parameters (see sample_scene / sample_initial_state).
PATH_LENGTH_RANGE: tuple[float, float] = (5.5, 7.5)
"""Distance (m) from the start-region centre to the goal, uniform."""
MIDPOINT_JITTER: float = 0.5
"""Each coordinate of the start-goal midpoint is uniform in ``[-MIDPOINT_JITTER, MIDPOINT_JITTER]`` (m)."""
OBSTACLE_RADIUS_RANGE: tuple[float, float] = (0.5, 1.2)
"""Obstacle radius (m), uniform."""
OBSTACLE_SPAN: tuple[float, float] = (0.15, 0.85)
"""Obstacle centres project onto this fraction range of the start->goal segment (split into K slots)."""
OBSTACLE_OFFSET_FRACTION: float = 0.5
"""Perpendicular offset of an obstacle centre from the segment, uniform in ``+-0.5 r``."""
MIN_OBSTACLE_GAP: float = 0.4
"""Minimal surface-to-surface gap (m) between two sampled obstacles (they never overlap)."""
GOAL_CLEARANCE: float = 0.3
"""Minimal clearance (m) of a sampled goal from every obstacle surface."""
START_RADIUS: float = 0.5
"""Initial positions are uniform in the disc of this radius (m) around ``start_center``."""
START_CLEARANCE: float = 0.3
"""Minimal clearance (m) of every sampled initial position from every obstacle surface."""
INITIAL_SPEED: float = 1.0
"""Each initial velocity component is uniform in ``[-INITIAL_SPEED, INITIAL_SPEED]`` (m/s)."""
MAX_OBSTACLES: int = 3
"""Largest ``num_obstacles`` the base class accepts (K = 3 rejects ~99 % of draws: ~25 ms a reset)."""

RESET_OPTION_KEYS: tuple[str, ...] = ("goal", "obstacles", "q", "qd")
"""Keys ``reset(options=...)`` accepts; each fixes that part of the task / initial state."""

_MAX_SCENE_TRIES = 10_000
_MAX_START_TRIES = 1_000


# --------------------------------------------------------------------------------------------------
# Pure, vectorised functions (the env calls exactly these)
# --------------------------------------------------------------------------------------------------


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


def _obstacle_slots(num_obstacles: int) -> np.ndarray:
    """(K, 2) fraction intervals: OBSTACLE_SPAN split into K equal consecutive slots."""
    edges = np.linspace(OBSTACLE_SPAN[0], OBSTACLE_SPAN[1], num_obstacles + 1)
    return np.stack([edges[:-1], edges[1:]], axis=-1)


def _check_num_obstacles(num_obstacles: Any) -> int:
    if (
        isinstance(num_obstacles, bool)
        or not isinstance(num_obstacles, (int, np.integer))
        or not 1 <= int(num_obstacles) <= MAX_OBSTACLES
    ):
        raise ValueError(
            f"num_obstacles must be an int in [1, {MAX_OBSTACLES}], got {num_obstacles!r}"
        )
    return int(num_obstacles)


def sample_scene(
    np_random: np.random.Generator,
    num_obstacles: int,
    *,
    goal: np.ndarray | None = None,
    obstacles: np.ndarray | None = None,
    start_center: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Sample a scene: a goal, ``num_obstacles`` circular obstacles and a start-region centre.

    Distribution (rejection sampling; every draw comes from ``np_random``):

    1. Direction ``theta ~ U(0, 2 pi)``, path length ``L ~ U(PATH_LENGTH_RANGE) = U(5.5, 7.5)`` m,
       midpoint ``m ~ U(-0.5, 0.5)^2`` m; ``start_center = m - L/2 u``, ``goal = m + L/2 u`` with
       ``u = (cos theta, sin theta)``.
    2. Obstacle ``k`` (k = 0..K-1): radius ``r_k ~ U(0.5, 1.2)`` m; centre
       ``start_center + s_k (goal - start_center) + o_k n`` where ``n`` is the unit normal of the
       segment, ``s_k`` is uniform in the k-th of K equal slots of ``[0.15, 0.85]`` (so obstacles are
       ordered from start to goal) and ``o_k ~ U(-0.5 r_k, 0.5 r_k)``. Every obstacle therefore
       crosses the straight segment from ``start_center`` to the goal.
    3. Accept iff: goal and obstacle centres inside ``[-ARENA, ARENA]^2`` and ``start_center`` inside
       ``[-(ARENA - START_RADIUS), ARENA - START_RADIUS]^2``; goal clearance
       ``>= GOAL_CLEARANCE = 0.3`` m from every obstacle; ``start_center`` clearance
       ``>= START_RADIUS + START_CLEARANCE = 0.8`` m (so the whole start disc keeps 0.3 m); obstacles
       pairwise disjoint with a surface gap ``>= MIN_OBSTACLE_GAP = 0.4`` m (two discs that touch
       would form one non-convex obstacle, which the paper's scenes do not have).

    Any of ``goal``, ``obstacles``, ``start_center`` may be fixed (already validated by the
    caller); the rest is sampled conditionally: with a fixed goal, ``start_center = goal - L u``;
    with a fixed ``start_center``, ``goal = start_center + L u``; with both fixed, the obstacles are
    placed on the segment between them. Constraints only involving fixed parts are not checked
    (a fixed start centre is treated as a point: its clearance must be ``>= START_CLEARANCE``).

    Args:
        np_random: The generator to draw from (``env.np_random``).
        num_obstacles: K, in ``[1, MAX_OBSTACLES]``.
        goal: Optional fixed goal (2,) (m).
        obstacles: Optional fixed obstacles (K, 3), rows ``(cx, cy, r)`` (m).
        start_center: Optional fixed start-region centre (2,) (m).

    Returns:
        ``dict(goal=(2,), obstacles=(K, 3), start_center=(2,))``, fresh float64 arrays.

    Raises:
        ValueError: if ``num_obstacles`` is invalid, or the fixed parts leave no admissible scene
            (e.g. a fixed goal walled in by fixed obstacles).
    """
    k = _check_num_obstacles(num_obstacles)
    fixed_goal = None if goal is None else np.asarray(goal, dtype=np.float64).copy()
    fixed_obs = None if obstacles is None else np.asarray(obstacles, dtype=np.float64).copy()
    fixed_start = (
        None if start_center is None else np.asarray(start_center, dtype=np.float64).copy()
    )
    if fixed_obs is not None and fixed_obs.shape != (k, 3):
        raise ValueError(f"obstacles must have shape ({k}, 3), got {fixed_obs.shape}")
    if fixed_goal is not None and fixed_obs is not None and fixed_start is not None:
        return dict(goal=fixed_goal, obstacles=fixed_obs, start_center=fixed_start)
    slots = _obstacle_slots(k)
    start_limit = ARENA - START_RADIUS
    for _ in range(_MAX_SCENE_TRIES):
        theta = np_random.uniform(0.0, 2.0 * np.pi)
        length = np_random.uniform(*PATH_LENGTH_RANGE)
        u = np.array([np.cos(theta), np.sin(theta)])
        if fixed_goal is None and fixed_start is None:
            mid = np_random.uniform(-MIDPOINT_JITTER, MIDPOINT_JITTER, size=2)
            g, s = mid + 0.5 * length * u, mid - 0.5 * length * u
        elif fixed_goal is None:
            s = fixed_start
            g = s + length * u
        elif fixed_start is None:
            g = fixed_goal
            s = g - length * u
        else:
            g, s = fixed_goal, fixed_start
        if fixed_obs is None:
            d = g - s
            norm = float(np.sqrt(d @ d))
            along = d / norm if norm > 1e-9 else u
            normal = np.array([-along[1], along[0]])
            radii = np_random.uniform(*OBSTACLE_RADIUS_RANGE, size=k)
            frac = np_random.uniform(slots[:, 0], slots[:, 1])
            offset = np_random.uniform(-1.0, 1.0, size=k) * OBSTACLE_OFFSET_FRACTION * radii
            centres = s + frac[:, None] * d + offset[:, None] * normal
            obs = np.concatenate([centres, radii[:, None]], axis=1)
        else:
            obs = fixed_obs
        if fixed_goal is None and np.any(np.abs(g) > ARENA):
            continue
        if fixed_start is None and np.any(np.abs(s) > start_limit):
            continue
        if fixed_obs is None:
            if np.any(np.abs(obs[:, :2]) > ARENA):
                continue
            if k > 1:
                diff = obs[:, None, :2] - obs[None, :, :2]
                dist = np.sqrt(np.sum(diff * diff, axis=-1))
                gap = dist - obs[:, None, 2] - obs[None, :, 2]
                if np.any(gap[np.triu_indices(k, 1)] < MIN_OBSTACLE_GAP):
                    continue
        if (fixed_goal is None or fixed_obs is None) and np.min(
            clearances(g, obs)
        ) < GOAL_CLEARANCE:
            continue
        start_margin = START_CLEARANCE + (START_RADIUS if fixed_start is None else 0.0)
        if (fixed_start is None or fixed_obs is None) and np.min(clearances(s, obs)) < start_margin:
            continue
        return dict(goal=np.array(g), obstacles=np.array(obs), start_center=np.array(s))
    fixed = [
        n
        for n, v in (("goal", fixed_goal), ("obstacles", fixed_obs), ("q", fixed_start))
        if v is not None
    ]
    raise ValueError(
        f"could not sample an admissible scene around the fixed {fixed} in {_MAX_SCENE_TRIES} "
        f"tries (sampled goals need {GOAL_CLEARANCE} m clearance, start regions "
        f"{START_RADIUS + START_CLEARANCE} m, all inside the +-{ARENA} m arena); "
        "fix more of the task or move the fixed parts apart"
    )


def sample_initial_state(
    np_random: np.random.Generator,
    scene: dict[str, np.ndarray],
    *,
    q: np.ndarray | None = None,
    qd: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Sample an initial state ``(q0, qd0)`` in a scene.

    ``q0`` is uniform (by area) in the disc of radius ``START_RADIUS = 0.5`` m around
    ``scene["start_center"]`` (radius ``START_RADIUS * sqrt(U)``, angle ``U(0, 2 pi)``), redrawn
    until its clearance from every obstacle is ``>= START_CLEARANCE = 0.3`` m (always true at the
    first draw for scenes from :func:`sample_scene`). Then each component of ``qd0`` is
    ``U(-INITIAL_SPEED, INITIAL_SPEED) = U(-1, 1)`` m/s. A fixed ``q`` or ``qd`` (validated by the
    caller) is returned as given and draws nothing.

    Args:
        np_random: The generator to draw from.
        scene: A dict with ``start_center`` (2,) and ``obstacles`` (K, 3).
        q: Optional fixed initial position (2,) (m).
        qd: Optional fixed initial velocity (2,) (m/s).

    Returns:
        ``(q0, qd0)``, fresh float64 arrays of shape (2,).

    Raises:
        ValueError: if no admissible position exists in the start disc.
    """
    obstacles = np.asarray(scene["obstacles"], dtype=np.float64)
    if q is None:
        center = np.asarray(scene["start_center"], dtype=np.float64)
        for _ in range(_MAX_START_TRIES):
            rho = START_RADIUS * np.sqrt(np_random.uniform(0.0, 1.0))
            phi = np_random.uniform(0.0, 2.0 * np.pi)
            q0 = center + rho * np.array([np.cos(phi), np.sin(phi)])
            if np.min(clearances(q0, obstacles)) >= START_CLEARANCE and not np.any(
                np.abs(q0) > POSITION_LIMIT
            ):
                break
        else:
            raise ValueError(
                f"no initial position with {START_CLEARANCE} m obstacle clearance found in the "
                f"{START_RADIUS} m disc around start_center {center.tolist()}; pass options['q'] "
                "explicitly or move the obstacles"
            )
    else:
        q0 = np.array(q, dtype=np.float64)
    if qd is None:
        qd0 = np_random.uniform(-INITIAL_SPEED, INITIAL_SPEED, size=2)
    else:
        qd0 = np.array(qd, dtype=np.float64)
    return q0, qd0


def sample_tasks(
    np_random: np.random.Generator, num_obstacles: int, n_scenes: int, per_scene: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``n_scenes`` scenes (:func:`sample_scene`) with ``per_scene`` start states each
    (:func:`sample_initial_state`), drawn in that order from ``np_random``.

    Returns:
        ``goal (N, 2)``, ``obstacles (N, K, 3)``, ``q0 (N, 2)``, ``qd0 (N, 2)`` with
        ``N = n_scenes * per_scene`` (the arguments of the batched 2-D rollout).
    """
    g, o, q, qd = [], [], [], []
    for _ in range(n_scenes):
        scene = sample_scene(np_random, num_obstacles)
        for _ in range(per_scene):
            a, b = sample_initial_state(np_random, scene)
            g.append(scene["goal"])
            o.append(scene["obstacles"])
            q.append(a)
            qd.append(b)
    return np.array(g), np.array(o), np.array(q), np.array(qd)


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


def check_reset_options(options: Any, num_obstacles: int) -> dict[str, np.ndarray | None]:
    """Validate one env's ``reset`` options (keys :data:`RESET_OPTION_KEYS`, ``None`` = sample).

    Returns:
        The four keys, each a validated float64 array or ``None``.

    Raises:
        ValueError: not a dict, an unknown key, or a value of the wrong shape / out of range.
    """
    if options is None:
        options = {}
    if not isinstance(options, dict):
        raise ValueError(
            f"options must be a dict with keys among {list(RESET_OPTION_KEYS)} or None, "
            f"got {type(options).__name__}"
        )
    unknown = sorted(set(options) - set(RESET_OPTION_KEYS), key=str)
    if unknown:
        raise ValueError(
            f"unknown reset option(s) {unknown}; valid keys are {list(RESET_OPTION_KEYS)}"
        )
    out: dict[str, np.ndarray | None] = dict.fromkeys(RESET_OPTION_KEYS)
    if options.get("goal") is not None:
        out["goal"] = _validate_point(options["goal"], "options['goal']", POSITION_LIMIT, "m")
    if options.get("obstacles") is not None:
        out["obstacles"] = _validate_obstacles(
            options["obstacles"], "options['obstacles']", num_obstacles
        )
    if options.get("q") is not None:
        out["q"] = _validate_point(options["q"], "options['q']", POSITION_LIMIT, "m")
    if options.get("qd") is not None:
        out["qd"] = _validate_point(options["qd"], "options['qd']", VELOCITY_LIMIT, "m/s")
    return out


def reset_task(
    np_random: np.random.Generator,
    num_obstacles: int,
    opts: dict[str, np.ndarray | None],
    fixed_goal: np.ndarray | None = None,
    fixed_obstacles: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One env's task and initial state at reset (the single and the vector env call this).

    Args:
        np_random: The env's generator.
        num_obstacles: K.
        opts: Validated options (:func:`check_reset_options`); they override ``fixed_*``.
        fixed_goal, fixed_obstacles: The env's constructor arguments (validated).

    Returns:
        ``(goal (2,), obstacles (K, 3), q0 (2,), qd0 (2,))``, fresh float64 arrays.
    """
    goal = opts["goal"] if opts["goal"] is not None else fixed_goal
    obstacles = opts["obstacles"] if opts["obstacles"] is not None else fixed_obstacles
    if goal is not None and obstacles is not None:
        _check_outside(goal, obstacles, "goal", "move the goal or the obstacle")
    if opts["q"] is not None and obstacles is not None:
        _check_outside(
            opts["q"], obstacles, "initial position q", "choose a q outside every obstacle"
        )
    scene = sample_scene(
        np_random, num_obstacles, goal=goal, obstacles=obstacles, start_center=opts["q"]
    )
    q0, qd0 = sample_initial_state(np_random, scene, q=opts["q"], qd=opts["qd"])
    return scene["goal"], scene["obstacles"], q0, qd0


def validate_action(action: Any, shape: tuple[int, ...]) -> np.ndarray:
    """The action as float64 of ``shape`` (``(2,)`` or ``(N, 2)``), checked, never clipped.

    Raises:
        ValueError: not numeric, wrong shape, non-finite or outside ``+-ACTION_BOUND``.
    """
    try:
        raw = np.asarray(action)
    except (TypeError, ValueError) as e:
        raise ValueError(f"action must be a numeric array of shape {shape}, got {action!r}") from e
    if raw.dtype.kind not in "iuf":
        raise ValueError(
            f"action must be a numeric (float32/float64) array of shape {shape}, got dtype {raw.dtype}"
        )
    if raw.shape != shape:
        raise ValueError(f"action must have shape {shape}, got {raw.shape}")
    a = raw.astype(np.float64)
    if not np.all(np.isfinite(a)):
        bad = a if a.ndim == 1 else a[~np.isfinite(a).all(-1)][0]
        raise ValueError(f"action must be finite, got {bad.tolist()}")
    if np.any(np.abs(a) > ACTION_BOUND):
        bad = a if a.ndim == 1 else a[(np.abs(a) > ACTION_BOUND).any(-1)][0]
        raise ValueError(
            f"action must lie within [-{ACTION_BOUND}, {ACTION_BOUND}] m/s^2 per axis, got "
            f"{bad.tolist()}; nothing is clipped, so scale or clip it before step()"
        )
    return a


# --------------------------------------------------------------------------------------------------
# Validation helpers
# --------------------------------------------------------------------------------------------------


def _as_float_array(value: Any, name: str, shape: tuple[int, ...], hint: str) -> np.ndarray:
    """Convert to a float64 array of ``shape``; ValueError naming ``name`` otherwise."""
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError) as e:
        raise ValueError(
            f"{name} must be a numeric array of shape {shape} ({hint}), got {value!r}"
        ) from e
    if raw.dtype.kind not in "iuf":
        raise ValueError(
            f"{name} must be a numeric array of shape {shape} ({hint}), got dtype {raw.dtype}"
        )
    if raw.shape != shape:
        raise ValueError(f"{name} must have shape {shape} ({hint}), got {raw.shape}")
    arr = raw.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def _validate_point(value: Any, name: str, limit: float, unit: str) -> np.ndarray:
    arr = _as_float_array(value, name, (2,), f"x, y in {unit}")
    if np.any(np.abs(arr) > limit):
        raise ValueError(f"{name} must lie within +-{limit} {unit} per axis, got {arr.tolist()}")
    return arr


def _validate_obstacles(value: Any, name: str, k: int) -> np.ndarray:
    arr = _as_float_array(value, name, (k, 3), f"one row (cx, cy, r) in m per obstacle, K={k}")
    if np.any(arr[:, 2] <= 0.0):
        raise ValueError(
            f"{name} radius must be positive, got radii {arr[:, 2].tolist()}; "
            "put a radius > 0 m in column 2 of every row"
        )
    if np.any(arr[:, 2] > POSITION_LIMIT) or np.any(np.abs(arr[:, :2]) > POSITION_LIMIT):
        raise ValueError(
            f"{name} centres and radii must lie within +-{POSITION_LIMIT} m, got {arr.tolist()}"
        )
    return arr


def _check_outside(point: np.ndarray, obstacles: np.ndarray, what: str, fix: str) -> None:
    c = clearances(point, obstacles)
    bad = np.flatnonzero(c <= 0.0)
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"{what} {point.tolist()} lies inside obstacle {i} {obstacles[i].tolist()} "
            f"(clearance {c[i]:.4g} m <= 0); {fix}"
        )


# --------------------------------------------------------------------------------------------------
# Environments
# --------------------------------------------------------------------------------------------------


class Point2DEnv(gym.Env):
    r"""Point robot reaching a goal among ``num_obstacles`` circular obstacles (shared base).

    ## Description
    A point robot in the plane, feedback linearised into a double integrator ``qdd = a``, must
    reach a goal (square marker) without touching any circular obstacle. This is the 2-D robot
    of RMPfusion (Mukadam et al., CoRL 2019, Sec. 4.1 and Appendix D.1). Every ``reset`` draws a
    new scene (goal + obstacles placed so that they block the straight path from the start region
    to the goal) and a new initial state, unless ``options`` fixes them. The action is integrated
    *exactly* under zero-order hold over ``dt = 0.01`` s (100 Hz) by :func:`step_dynamics`.

    Use :class:`Point2D1LevelEnv` (K = 1) or :class:`Point2D2LevelEnv` (K = 2); this base class
    also accepts ``num_obstacles`` in ``[1, 3]`` but has no registered id or shipped expert.

    ## Action Space
    ``Box(-100.0, 100.0, (2,), float32)`` (bound :data:`ACTION_BOUND`): the acceleration of the
    point. The shipped expert stays inside the bound. ``step`` never clips: an action of the wrong
    shape or dtype, non-finite, or outside the bound raises ``ValueError``. float32 / float64 arrays,
    integer arrays and Python lists of the right shape are accepted (converted to float64).

    | Num | Action                       | Control Min | Control Max | Unit          |
    |-----|------------------------------|-------------|-------------|---------------|
    | 0   | acceleration along x (`qdd_x`) | -100      | 100         | m/s^2         |
    | 1   | acceleration along y (`qdd_y`) | -100      | 100         | m/s^2         |

    ## Observation Space
    A flat ``Dict`` of float64 ``Box`` spaces (K = ``num_obstacles``); ``goal`` and ``obstacles``
    are the paper's auxiliary state and are constant within an episode:

    | Key         | Index    | Observation                         | Min     | Max     | Unit         |
    |-------------|----------|-------------------------------------|---------|---------|--------------|
    | `q`         | 0, 1     | robot position x, y                 | -11.505 | 11.505  | position (m) |
    | `qd`        | 0, 1     | robot velocity x, y                 | -52     | 52      | velocity (m/s) |
    | `goal`      | 0, 1     | goal position x, y                  | -11.505 | 11.505  | position (m) |
    | `obstacles` | [k, 0]   | centre x of obstacle k              | -11.505 | 11.505  | position (m) |
    | `obstacles` | [k, 1]   | centre y of obstacle k              | -11.505 | 11.505  | position (m) |
    | `obstacles` | [k, 2]   | radius of obstacle k                | 0       | 11.505  | length (m)   |

    (Numbers for the default :data:`ACTION_BOUND`.) The bounds (:data:`POSITION_BOUND`,
    :data:`VELOCITY_BOUND`) are finite and never reached:
    the episode terminates as soon as the robot leaves ``|q_i| <= 10`` m or ``|qd_i| <= 50`` m/s
    (:func:`out_of_bounds`), and one admissible step from inside those limits stays inside the
    bounds. Nothing is clipped.

    ## Rewards
    ``reward = (d_prev - d) - 10 * collision + 1 * success`` (:func:`compute_reward`), where
    ``d = |q - goal|`` after the step and ``d_prev`` before it (dense progress toward the goal),
    ``collision`` / ``success`` are this step's termination flags (:data:`COLLISION_PENALTY`,
    :data:`SUCCESS_BONUS`). Leaving the bounds carries no extra penalty. The benchmark of the
    paper is imitation learning and does not use the reward; it is provided for RL.

    ## Starting State
    Scene (:func:`sample_scene`): direction ``U(0, 2 pi)``, start-goal distance ``U(5.5, 7.5)`` m,
    midpoint ``U(-0.5, 0.5)^2`` m; obstacle radii ``U(0.5, 1.2)`` m, centres in consecutive slots
    of ``[0.15, 0.85]`` of the start->goal segment, offset perpendicular by ``U(-0.5 r, 0.5 r)``
    (so each obstacle crosses the segment); rejection keeps the goal 0.3 m clear of obstacles, the
    start disc 0.3 m clear, obstacles disjoint with a 0.4 m gap, everything in ``[-5, 5]^2`` m.
    Initial state (:func:`sample_initial_state`): ``q0`` uniform in the 0.5 m disc around the start
    centre (0.3 m clear of obstacles), ``qd0 ~ U(-1, 1)^2`` m/s.

    ``reset(options=...)`` may fix any subset of ``goal`` (2,), ``obstacles`` (K, 3), ``q`` (2,),
    ``qd`` (2,) (a ``None`` value means "sample it"); the rest is sampled conditionally. Fixed
    values are validated (shape, finite, positive radii, goal and ``q`` outside every obstacle,
    ``|goal_i|, |q_i|, |c_i|, r <= 10`` m, ``|qd_i| <= 50`` m/s) and raise ``ValueError`` with the
    fix; unknown keys raise ``ValueError`` naming the valid keys. A ``q`` within the goal tolerance
    is allowed (``info["is_success"]`` is then already true at reset).
    :meth:`episode_options` returns the options that replay the current episode exactly.

    ## Episode End
    ### Termination
    Checked at the post-step state only (not along the path between steps; at the expert's speeds
    a step moves far less than the smallest obstacle radius, 0.5 m, but a state moving faster
    than ``2 * 0.5 / 0.01 = 100`` m/s can tunnel through an obstacle between two checks):

    1. collision: ``clearances(q, obstacles) <= 0`` for any obstacle (``info["collision"]``);
    2. success: ``|q - goal| < GOAL_TOLERANCE = 0.1`` m (``info["is_success"]``);
    3. out of bounds: any ``|q_i| > 10`` m or ``|qd_i| > 50`` m/s (``info["out_of_bounds"]``).

    ### Truncation
    ``step`` always returns ``truncated=False``; the registered ids wrap the env in a
    ``TimeLimit`` of ``max_episode_steps = 4000`` steps (40 s).

    ## Info
    The same keys at ``reset`` and ``step``, new objects every call: ``is_success`` (bool),
    ``collision`` (bool), ``out_of_bounds`` (bool), ``goal_distance`` (float, m),
    ``min_clearance`` (float, m; smallest signed obstacle clearance).

    ## Arguments
    ```python
    import gymnasium as gym
    env = gym.make("rmp_envs/2d2level-v0", render_mode="rgb_array")
    ```

    | Parameter       | Type                  | Default | Description                                          |
    |-----------------|-----------------------|---------|------------------------------------------------------|
    | `num_obstacles` | **int**               | `1`     | K in ``[1, 3]`` (base class only)                    |
    | `render_mode`   | **str \| None**       | `None`  | `None` or `"rgb_array"` (400x400x3 uint8, numpy only) |
    | `goal`          | **array (2,) \| None** | `None` | fix the goal of every episode (options override)     |
    | `obstacles`     | **array (K, 3) \| None** | `None` | fix the obstacles of every episode (options override) |

    ## Version History
    * v0: Initial version.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 20}
    ENV_ID: ClassVar[str | None] = None

    def __init__(
        self,
        num_obstacles: int = 1,
        render_mode: str | None = None,
        goal: np.ndarray | None = None,
        obstacles: np.ndarray | None = None,
    ) -> None:
        self.num_obstacles = _check_num_obstacles(num_obstacles)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        self.render_mode = render_mode
        k = self.num_obstacles
        self._fixed_goal = (
            None if goal is None else _validate_point(goal, "goal", POSITION_LIMIT, "m")
        )
        self._fixed_obstacles = (
            None if obstacles is None else _validate_obstacles(obstacles, "obstacles", k)
        )
        if self._fixed_goal is not None and self._fixed_obstacles is not None:
            _check_outside(
                self._fixed_goal, self._fixed_obstacles, "goal", "move the goal or the obstacle"
            )

        pb, vb = POSITION_BOUND, VELOCITY_BOUND
        obs_low = np.tile(np.array([-pb, -pb, 0.0]), (k, 1))
        obs_high = np.full((k, 3), pb)
        self.observation_space = spaces.Dict(
            {
                "q": spaces.Box(-pb, pb, shape=(2,), dtype=np.float64),
                "qd": spaces.Box(-vb, vb, shape=(2,), dtype=np.float64),
                "goal": spaces.Box(-pb, pb, shape=(2,), dtype=np.float64),
                "obstacles": spaces.Box(obs_low, obs_high, dtype=np.float64),
            }
        )
        self.action_space = spaces.Box(-ACTION_BOUND, ACTION_BOUND, shape=(2,), dtype=np.float32)

        self._goal: np.ndarray | None = None
        self._obstacles: np.ndarray | None = None
        self._q: np.ndarray | None = None
        self._qd: np.ndarray | None = None
        self._q0: np.ndarray | None = None
        self._qd0: np.ndarray | None = None
        self._trail: list[np.ndarray] = []
        self._viewport = render2d.Viewport(400, 400, 1.1 * ARENA)

    # ----------------------------------------------------------------------------------------------
    @property
    def dt(self) -> float:
        """Control period (s)."""
        return DT

    def expert(self) -> Any:
        """The shipped RMP-tree* expert of this task: ``policies.make_policy("expert", ENV_ID)``."""
        if self.ENV_ID is None:
            raise RuntimeError(
                f"{type(self).__name__}(num_obstacles={self.num_obstacles}) has no registered id "
                "and no shipped expert; use Point2D1LevelEnv or Point2D2LevelEnv"
            )
        from policies import make_policy

        return make_policy("expert", self.ENV_ID)

    def episode_options(self) -> dict[str, np.ndarray]:
        """``reset`` options (fresh copies) that replay the current episode's task and start exactly."""
        if self._goal is None:
            raise RuntimeError("call reset() before episode_options()")
        return dict(
            goal=self._goal.copy(),
            obstacles=self._obstacles.copy(),
            q=self._q0.copy(),
            qd=self._qd0.copy(),
        )

    # ----------------------------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode; see the class docstring for ``options``."""
        super().reset(seed=seed)
        opts = check_reset_options(options, self.num_obstacles)
        goal, obstacles, q0, qd0 = reset_task(
            self.np_random, self.num_obstacles, opts, self._fixed_goal, self._fixed_obstacles
        )
        self._goal, self._obstacles = goal, obstacles
        self._q, self._qd = q0, qd0
        self._q0, self._qd0 = q0.copy(), qd0.copy()
        self._trail = [q0.copy()]
        st = status(q0, qd0, goal, obstacles)
        self._goal_distance = st["goal_distance"]
        return self._obs(), self._info(st)

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Apply the acceleration ``action`` (2,) (m/s^2) for ``dt`` s; see the class docstring."""
        if self._q is None:
            raise RuntimeError("call reset() before step()")
        a = validate_action(action, (2,))
        q, qd, reward, terminated, st = transition(
            self._q, self._qd, a, self._goal, self._obstacles, self._goal_distance
        )
        self._q, self._qd = q, qd
        self._goal_distance = st["goal_distance"]
        self._trail.append(q.copy())
        return self._obs(), float(reward), bool(terminated), False, self._info(st)

    def _obs(self) -> dict[str, np.ndarray]:
        return {
            "q": self._q.copy(),
            "qd": self._qd.copy(),
            "goal": self._goal.copy(),
            "obstacles": self._obstacles.copy(),
        }

    @staticmethod
    def _info(st: dict[str, np.ndarray]) -> dict[str, Any]:
        return {
            "is_success": bool(st["is_success"]),
            "collision": bool(st["collision"]),
            "out_of_bounds": bool(st["out_of_bounds"]),
            "goal_distance": float(st["goal_distance"]),
            "min_clearance": float(st["min_clearance"]),
        }

    # ----------------------------------------------------------------------------------------------
    def render(self) -> np.ndarray | None:
        """``rgb_array``: a (400, 400, 3) uint8 top view of ``[-5.5, 5.5]^2`` m; ``None`` otherwise.

        Obstacles are filled discs (red, blue, ...), the goal an orange square, the trail of past
        positions since reset a blue polyline and the robot a black dot; +y points up.
        """
        if self.render_mode != "rgb_array":
            return None
        if self._q is None:
            raise RuntimeError("call reset() before render()")
        return render2d.draw_scene(
            self._viewport, self._goal, self._obstacles, self._q, np.asarray(self._trail)
        )


class Point2D1LevelEnv(Point2DEnv):
    __doc__ = """``rmp_envs/2d1level-v0``: reach a goal around **one** circular obstacle.

    The paper's ``2d1level`` problem (depth-1 RMP-tree*: goal attractor + one obstacle RMP). It is
    :class:`Point2DEnv` with ``num_obstacles = 1``: observation ``obstacles`` has shape (1, 3);
    the obstacle's centre projects onto ``U(0.15, 0.85)`` of the start->goal segment. The manual
    of the base class follows (its ``num_obstacles`` argument does not exist here).

    """ + (Point2DEnv.__doc__ or "")

    ENV_ID: ClassVar[str | None] = "rmp_envs/2d1level-v0"

    def __init__(
        self,
        render_mode: str | None = None,
        goal: np.ndarray | None = None,
        obstacles: np.ndarray | None = None,
    ) -> None:
        super().__init__(num_obstacles=1, render_mode=render_mode, goal=goal, obstacles=obstacles)


class Point2D2LevelEnv(Point2DEnv):
    __doc__ = """``rmp_envs/2d2level-v0``: reach a goal around **two** circular obstacles.

    The paper's ``2d2level`` problem (depth-2 RMP-tree*: goal attractor + an all-obstacle node over
    two obstacle RMPs). It is :class:`Point2DEnv` with ``num_obstacles = 2``: observation
    ``obstacles`` has shape (2, 3), row 0 the obstacle nearer the start (its centre projects onto
    ``U(0.15, 0.5)`` of the start->goal segment), row 1 the one nearer the goal (``U(0.5, 0.85)``).
    The manual of the base class follows (its ``num_obstacles`` argument does not exist here).

    """ + (Point2DEnv.__doc__ or "")

    ENV_ID: ClassVar[str | None] = "rmp_envs/2d2level-v0"

    def __init__(
        self,
        render_mode: str | None = None,
        goal: np.ndarray | None = None,
        obstacles: np.ndarray | None = None,
    ) -> None:
        super().__init__(num_obstacles=2, render_mode=render_mode, goal=goal, obstacles=obstacles)
