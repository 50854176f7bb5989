"""The 2-D task distribution: scenes (goal + obstacles), initial states, and the task of a reset.

An *environment* in the paper's protocol (20 training / 5 test environments) is one scene
(goal + obstacles, :func:`sample_scene`); the several trajectories recorded in it start from
unique initial states drawn with :func:`sample_initial_state`. :func:`reset_task` is what a reset
of the single and of the vector env draws; every random choice comes from the env's generator.
"""

from __future__ import annotations

import numpy as np

from rmp_envs.point2d.dynamics import ARENA, POSITION_LIMIT, clearances
from rmp_envs.point2d.validation import check_num_obstacles, check_outside

__all__ = [
    "GOAL_CLEARANCE",
    "INITIAL_SPEED",
    "MIDPOINT_JITTER",
    "MIN_OBSTACLE_GAP",
    "OBSTACLE_OFFSET_FRACTION",
    "OBSTACLE_RADIUS_RANGE",
    "OBSTACLE_SPAN",
    "PATH_LENGTH_RANGE",
    "START_CLEARANCE",
    "START_RADIUS",
    "reset_task",
    "sample_initial_state",
    "sample_scene",
    "sample_tasks",
]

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

_MAX_SCENE_TRIES = 10_000
_MAX_START_TRIES = 1_000


def _obstacle_slots(num_obstacles: int) -> np.ndarray:
    """(K, 2) fraction intervals: OBSTACLE_SPAN split into K equal consecutive slots."""
    edges = np.linspace(OBSTACLE_SPAN[0], OBSTACLE_SPAN[1], num_obstacles + 1)
    return np.stack([edges[:-1], edges[1:]], axis=-1)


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
    k = check_num_obstacles(num_obstacles)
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
        check_outside(goal, obstacles, "goal", "move the goal or the obstacle")
    if opts["q"] is not None and obstacles is not None:
        check_outside(
            opts["q"], obstacles, "initial position q", "choose a q outside every obstacle"
        )
    scene = sample_scene(
        np_random, num_obstacles, goal=goal, obstacles=obstacles, start_center=opts["q"]
    )
    q0, qd0 = sample_initial_state(np_random, scene, q=opts["q"], qd=opts["qd"])
    return scene["goal"], scene["obstacles"], q0, qd0
