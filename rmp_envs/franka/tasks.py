"""FrankaObstacle tasks: the constants, validation and sampling of obstacles, goals and starts.

Numpy (and torch kinematics for the start check), no MuJoCo: the env's ``reset`` and the dataset
generator draw and check their tasks with these functions.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from policies.robots import panda

__all__ = [
    "BASE_CLEARANCE",
    "GOAL_REGION",
    "LAYOUTS",
    "MAX_REACH",
    "RANDOM_LAYOUT",
    "START_CLEARANCE",
    "START_NOISE",
    "SUCCESS_DISTANCE",
    "cylinder_clearance",
    "sample_goal",
    "sample_obstacles",
    "sample_start",
    "sample_task",
    "tasks_for_protocol",
    "validate_goal",
    "validate_obstacles",
]

#: Success threshold on the end-effector to goal distance, m.
SUCCESS_DISTANCE = 0.05
#: Obstacles must keep their surface this far from the robot base axis (x = y = 0), m.
BASE_CLEARANCE = 0.15
#: Goals must lie within this distance of the shoulder (joint 2 origin, (0, 0, 0.333)), m.
MAX_REACH = 0.85
#: Fixed obstacle layouts, rows ``(x, y, radius, height)`` in m; ``n_obstacles`` takes the first rows.
LAYOUTS: dict[str, tuple[tuple[float, float, float, float], ...]] = {
    "train": ((0.50, 0.00, 0.06, 0.45), (0.40, -0.35, 0.05, 0.35), (0.40, 0.35, 0.05, 0.35)),
    "test": ((0.45, 0.20, 0.07, 0.40), (0.55, -0.25, 0.05, 0.30), (0.25, 0.45, 0.05, 0.35)),
}
#: Goal region, relative to the first obstacle in polar coordinates about the base axis: radial
#: distance ``rho_obstacle + radius + rho_offset`` (the goal is behind the obstacle as seen from the
#: robot), azimuth ``phi_obstacle + phi_offset`` (rad), height ``z`` (m). Goals closer than
#: ``min_obstacle_clearance`` to any obstacle, farther than ``max_reach`` from the shoulder or
#: closer than ``min_start_distance`` to the start end effector are resampled.
GOAL_REGION: dict[str, tuple[float, float] | float] = {
    "rho_offset": (0.08, 0.20),
    "phi_offset": (-0.45, 0.45),
    "z": (0.15, 0.50),
    "min_obstacle_clearance": 0.08,
    "max_reach": 0.80,
    "min_start_distance": 0.20,
}
#: Random layout ("random"): first obstacle at rho in [0.40, 0.55] m, phi in [-0.5, 0.5] rad; the
#: others at rho in [0.30, 0.60], phi in [-1.3, 1.3], at least 0.15 m apart (surface to surface).
RANDOM_LAYOUT: dict[str, tuple[float, float]] = {
    "rho_first": (0.40, 0.55),
    "phi_first": (-0.5, 0.5),
    "rho_other": (0.30, 0.60),
    "phi_other": (-1.3, 1.3),
    "radius": (0.04, 0.07),
    "height": (0.30, 0.50),
}
#: Start configuration: HOME_Q plus uniform noise of these half-widths (rad), rejection-sampled to be
#: 0.05 rad inside the joint limits and collision free with a clearance >= 0.03 m.
START_NOISE = (0.5, 0.15, 0.15, 0.15, 0.15, 0.15, 0.15)
START_CLEARANCE = 0.03
#: Numerical bounds of the observation space (validated for obstacles; q and qd are not limits).
_WORKSPACE_XY = 1.5
_MAX_RADIUS = 0.5
_MAX_HEIGHT = 1.5

_LOWER = np.array(panda.JOINT_LOWER)
_UPPER = np.array(panda.JOINT_UPPER)
_HOME = np.array(panda.HOME_Q)
_SHOULDER = np.array(panda.SHOULDER)
_CP_LINKS = np.array(panda.CONTROL_POINT_LINKS)
_CP_OFFSETS = np.array(panda.CONTROL_POINT_OFFSETS)
_CP_RADII = np.array(panda.CONTROL_POINT_RADII)


def cylinder_clearance(points: np.ndarray, radii: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """Signed clearance between spheres and upright cylinders standing on the floor.

    Leading batch dimensions ``B`` (none, or e.g. one per env) broadcast between the arguments.

    Args:
        points: ``(B, K, 3)`` sphere centres, m.
        radii: ``(K,)`` sphere radii, m.
        obstacles: ``(B, n, 4)`` rows ``(x, y, radius, height)``, m (one obstacle: ``(4,)``).

    Returns:
        ``(B, K, n)`` signed distance from each sphere surface to each cylinder (negative: overlap), m.
    """
    points = np.asarray(points, dtype=np.float64)
    obstacles = np.asarray(obstacles, dtype=np.float64)
    if obstacles.ndim == 1:
        obstacles = obstacles[None]
    obstacles = obstacles[..., None, :, :]
    e = points[..., :, None, :2] - obstacles[..., :2]
    # what np.linalg.norm(e, axis=-1) computes for real input, without its wrapper
    rho = np.sqrt(np.add.reduce(e * e, axis=-1)) - obstacles[..., 2]
    half = 0.5 * obstacles[..., 3]
    vert = np.abs(points[..., :, None, 2] - half) - half
    outside = np.hypot(np.maximum(rho, 0.0), np.maximum(vert, 0.0))
    inside = np.minimum(np.maximum(rho, vert), 0.0)
    return outside + inside - np.asarray(radii, dtype=np.float64)[:, None]


def _control_points_numpy(q: np.ndarray) -> np.ndarray:
    import torch

    with torch.no_grad():
        fk = panda.panda_fk(torch.as_tensor(np.asarray(q, dtype=np.float64)))
    return fk.points.numpy()


def validate_obstacles(obstacles: Any, n_obstacles: int | None = None) -> np.ndarray:
    """Check an obstacle array and return it as a float64 ``(n, 4)`` array.

    Raises:
        ValueError: wrong shape, non-finite values, non-positive radius/height, or an obstacle
            closer than ``BASE_CLEARANCE + radius`` to the robot base axis.
    """
    arr = np.array(obstacles, dtype=np.float64)
    if arr.ndim == 1 and arr.shape == (4,):
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(
            f"obstacles must have shape (n_obstacles, 4) with rows (x, y, radius, height) in m, "
            f"got shape {arr.shape}"
        )
    if n_obstacles is not None and arr.shape[0] != n_obstacles:
        raise ValueError(
            f"expected {n_obstacles} obstacles (n_obstacles={n_obstacles}), got {arr.shape[0]}; "
            "pass one row (x, y, radius, height) per obstacle or change n_obstacles"
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"obstacles must be finite, got {arr.tolist()}")
    for i, (x, y, radius, height) in enumerate(arr):
        if radius <= 0.0 or height <= 0.0:
            raise ValueError(
                f"obstacle {i}: radius and height must be > 0 m, got radius={radius}, height={height}"
            )
        if not (0.0 < radius <= _MAX_RADIUS and 0.0 < height <= _MAX_HEIGHT):
            raise ValueError(
                f"obstacle {i}: radius must be in (0, {_MAX_RADIUS}] m and height in "
                f"(0, {_MAX_HEIGHT}] m, got radius={radius}, height={height}"
            )
        if max(abs(x), abs(y)) > _WORKSPACE_XY:
            raise ValueError(
                f"obstacle {i} at (x={x}, y={y}) is outside the workspace |x|, |y| <= {_WORKSPACE_XY} m"
            )
        if math.hypot(x, y) < BASE_CLEARANCE + radius:
            raise ValueError(
                f"obstacle {i} at (x={x:.3f}, y={y:.3f}) with radius {radius:.3f} m goes through the "
                f"robot base: its centre must be at least {BASE_CLEARANCE} m + radius "
                f"= {BASE_CLEARANCE + radius:.3f} m from the base axis (x = y = 0)"
            )
    return arr


def validate_goal(goal: Any) -> np.ndarray:
    """Check a goal position and return it as float64 ``(3,)``.

    Raises:
        ValueError: wrong shape, non-finite, below the floor or farther than ``MAX_REACH`` from the
            shoulder.
    """
    arr = np.array(goal, dtype=np.float64)
    if arr.shape != (3,):
        raise ValueError(
            f"goal must be a position (x, y, z) in m of shape (3,), got shape {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"goal must be finite, got {arr.tolist()}")
    if arr[2] < 0.0:
        raise ValueError(f"goal z = {arr[2]:.3f} m is below the floor (z = 0); use z >= 0")
    reach = float(np.linalg.norm(arr - _SHOULDER))
    if reach > MAX_REACH:
        raise ValueError(
            f"goal {arr.tolist()} is out of reach: {reach:.3f} m from the shoulder (0, 0, 0.333), "
            f"the limit is {MAX_REACH} m"
        )
    return arr


def _check_goal_outside(goal: np.ndarray, obstacles: np.ndarray) -> None:
    clear = cylinder_clearance(goal[None], np.zeros(1), obstacles)[0]
    bad = np.flatnonzero(clear <= 0.0)
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"goal {goal.tolist()} lies inside obstacle {i} {obstacles[i].tolist()} (rows x, y, "
            f"radius, height; clearance {clear[i]:.4g} m <= 0): the end effector cannot reach it "
            "without a collision; move options['goal'] out of the cylinder (sampled goals keep "
            f"{GOAL_REGION['min_obstacle_clearance']} m) or move the obstacle"
        )


def _validate_joint_vector(value: Any, name: str, within_limits: bool) -> np.ndarray:
    arr = np.array(value, dtype=np.float64)
    if arr.shape != (7,):
        raise ValueError(f"{name} must have shape (7,) (one value per arm joint), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    if within_limits and (np.any(arr < _LOWER) or np.any(arr > _UPPER)):
        bad = np.flatnonzero((arr < _LOWER) | (arr > _UPPER)).tolist()
        raise ValueError(
            f"{name} is outside the joint limits at joints {bad}: limits are "
            f"JOINT_LOWER={panda.JOINT_LOWER}, JOINT_UPPER={panda.JOINT_UPPER} (rad)"
        )
    return arr


def sample_obstacles(
    np_random: np.random.Generator, n_obstacles: int, obstacle_layout: str = "train"
) -> np.ndarray:
    """Obstacles ``(n_obstacles, 4)`` for a layout: ``"train"``/``"test"`` fixed, ``"random"`` sampled."""
    if obstacle_layout in LAYOUTS:
        return np.array(LAYOUTS[obstacle_layout][:n_obstacles], dtype=np.float64)
    if obstacle_layout != "random":
        raise ValueError(
            f"unknown obstacle layout {obstacle_layout!r}; use one of 'train', 'test', 'random'"
        )
    cfg = RANDOM_LAYOUT
    rows: list[tuple[float, float, float, float]] = []
    while len(rows) < n_obstacles:
        first = not rows
        rho = np_random.uniform(*(cfg["rho_first"] if first else cfg["rho_other"]))
        phi = np_random.uniform(*(cfg["phi_first"] if first else cfg["phi_other"]))
        radius = np_random.uniform(*cfg["radius"])
        height = np_random.uniform(*cfg["height"])
        x, y = rho * math.cos(phi), rho * math.sin(phi)
        if math.hypot(x, y) < BASE_CLEARANCE + radius + 0.05:
            continue
        if any(math.hypot(x - ox, y - oy) < radius + orad + 0.15 for ox, oy, orad, _ in rows):
            continue
        rows.append((x, y, radius, height))
    return np.array(rows, dtype=np.float64)


def sample_start(
    np_random: np.random.Generator, obstacles: np.ndarray, max_tries: int = 1000
) -> np.ndarray:
    """A collision-free start configuration near :data:`policies.robots.panda.HOME_Q` (rad, ``(7,)``)."""
    obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, 4)
    noise = np.array(START_NOISE)
    for _ in range(max_tries):
        q = np.clip(_HOME + np_random.uniform(-noise, noise), _LOWER + 0.05, _UPPER - 0.05)
        points = _control_points_numpy(q)[1:]
        if np.min(points[:, 2] - _CP_RADII) < START_CLEARANCE:
            continue
        if (
            obstacles.size
            and cylinder_clearance(points, _CP_RADII, obstacles).min() < START_CLEARANCE
        ):
            continue
        return q
    raise RuntimeError(
        f"no collision-free start configuration found in {max_tries} tries; move the obstacles "
        "away from the home pose"
    )


def sample_goal(
    np_random: np.random.Generator,
    obstacles: np.ndarray,
    start_q: np.ndarray | None = None,
    max_tries: int = 1000,
) -> np.ndarray:
    """A goal ``(3,)`` (m) in :data:`GOAL_REGION` behind the first obstacle."""
    obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, 4)
    cfg = GOAL_REGION
    x0, y0, r0, _ = obstacles[0]
    rho0, phi0 = math.hypot(x0, y0), math.atan2(y0, x0)
    start_ee = None if start_q is None else _control_points_numpy(start_q)[0]
    for _ in range(max_tries):
        rho = rho0 + r0 + np_random.uniform(*cfg["rho_offset"])
        phi = phi0 + np_random.uniform(*cfg["phi_offset"])
        goal = np.array([rho * math.cos(phi), rho * math.sin(phi), np_random.uniform(*cfg["z"])])
        if np.linalg.norm(goal - _SHOULDER) > cfg["max_reach"]:
            continue
        clearance = cylinder_clearance(goal[None], np.zeros(1), obstacles).min()
        if clearance < cfg["min_obstacle_clearance"]:
            continue
        if start_ee is not None and np.linalg.norm(goal - start_ee) < cfg["min_start_distance"]:
            continue
        return goal
    raise RuntimeError(
        f"no goal found in GOAL_REGION in {max_tries} tries for obstacles {obstacles.tolist()}"
    )


def sample_task(
    np_random: np.random.Generator,
    n_obstacles: int = 1,
    obstacle_layout: str = "train",
    obstacles: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Sample a task: start state, goal and obstacles, drawing only from ``np_random``.

    Args:
        np_random: the generator (the env passes ``self.np_random``).
        n_obstacles: 1, 2 or 3.
        obstacle_layout: ``"train"``, ``"test"`` (fixed placements, :data:`LAYOUTS`) or ``"random"``.
        obstacles: fixed ``(n_obstacles, 4)`` obstacles; overrides the layout.

    Returns:
        ``dict(q=(7,), qd=(7,), goal=(3,), obstacles=(n_obstacles, 4))``, float64 arrays; ``qd`` is 0.
    """
    if obstacles is None:
        obstacles = sample_obstacles(np_random, n_obstacles, obstacle_layout)
    obstacles = validate_obstacles(obstacles, n_obstacles)
    q = sample_start(np_random, obstacles)
    goal = sample_goal(np_random, obstacles, start_q=q)
    return {"q": q, "qd": np.zeros(7), "goal": goal, "obstacles": obstacles}


def tasks_for_protocol(
    seed: int, n: int, layout: str = "train", n_obstacles: int = 1
) -> list[dict[str, np.ndarray]]:
    """``n`` tasks from :func:`sample_task`, deterministic in ``seed``.

    Args:
        seed: Seed of ``np.random.default_rng(seed)``, the only source of randomness.
        n: Number of tasks.
        layout: ``"train"``, ``"test"`` or ``"random"`` obstacle layout.
        n_obstacles: Cylinders per task.

    Returns:
        A list of ``dict(q (7,), qd (7,), goal (3,), obstacles (n_obstacles, 4))``, usable as
        ``env.reset(options=task)``.
    """
    rng = np.random.default_rng(seed)
    return [sample_task(rng, n_obstacles, layout) for _ in range(n)]
