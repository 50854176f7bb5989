"""``rmp_envs/FrankaObstacle-v0``: a torque-controlled Franka Panda reaching around cylinders in MuJoCo."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from policies.robots import panda
from rmp_envs.franka import model as franka_model

try:
    import mujoco
except ImportError as exc:  # pragma: no cover - depends on the environment
    raise ImportError(
        'The Franka environment needs MuJoCo: pip install "rmp-envs[mujoco]"'
    ) from exc

__all__ = [
    "BASE_CLEARANCE",
    "GOAL_REGION",
    "LAYOUTS",
    "MAX_REACH",
    "SUCCESS_DISTANCE",
    "FrankaObstacleEnv",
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
_QD_BOUND = 100.0
_OPTION_KEYS = frozenset({"q", "qd", "goal", "obstacles"})

_LOWER = np.array(panda.JOINT_LOWER)
_UPPER = np.array(panda.JOINT_UPPER)
_HOME = np.array(panda.HOME_Q)
_SHOULDER = np.array(panda.SHOULDER)
_CP_LINKS = np.array(panda.CONTROL_POINT_LINKS)
_CP_OFFSETS = np.array(panda.CONTROL_POINT_OFFSETS)
_CP_RADII = np.array(panda.CONTROL_POINT_RADII)


# --------------------------------------------------------------------------------------------------
# Task helpers (numpy; shared with the dataset generator)
# --------------------------------------------------------------------------------------------------


def cylinder_clearance(points: np.ndarray, radii: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """Signed clearance between spheres and upright cylinders standing on the floor.

    Args:
        points: ``(K, 3)`` sphere centres, m.
        radii: ``(K,)`` sphere radii, m.
        obstacles: ``(n, 4)`` rows ``(x, y, radius, height)``, m.

    Returns:
        ``(K, n)`` signed distance from each sphere surface to each cylinder (negative: overlap), m.
    """
    points = np.asarray(points, dtype=np.float64)
    obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, 4)
    e = points[:, None, :2] - obstacles[None, :, :2]
    # what np.linalg.norm(e, axis=-1) computes for real input, without its wrapper
    rho = np.sqrt(np.add.reduce(e * e, axis=-1)) - obstacles[None, :, 2]
    half = 0.5 * obstacles[None, :, 3]
    vert = np.abs(points[:, None, 2] - half) - half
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


# --------------------------------------------------------------------------------------------------
# The environment
# --------------------------------------------------------------------------------------------------


def _as_index(addresses: np.ndarray) -> slice | np.ndarray:
    """``addresses`` as a basic slice when they are consecutive and increasing, else as they are."""
    a = np.asarray(addresses)
    if a.size and np.array_equal(a, np.arange(a[0], a[0] + a.size)):
        return slice(int(a[0]), int(a[0]) + a.size)
    return a


class FrankaObstacleEnv(gym.Env):
    """Franka Panda reaching a goal around cylinder obstacles, acceleration-controlled.

    ## Description
    A 7-DOF Franka Emika Panda (MuJoCo model assembled from the Franka assets of
    gymnasium-robotics, see :mod:`rmp_envs.franka.model`) must bring its end effector (the point
    between the finger pads, site ``ee``) within 0.05 m of a goal while avoiding ``n_obstacles``
    vertical cylinders standing on the floor. This is the Franka task of RMPfusion (Li et al.,
    CoRL 2019, Sec. 4.2): the obstacle sits near the robot and the goal is sampled in a region
    behind it, so the arm has to move around it. The fingers are welded shut; there is no gripper
    action.

    The robot is feedback-linearised: the action is a joint acceleration, realised by inverse
    dynamics. Every 2 ms physics substep sets ``qacc`` to the (held) action, calls ``mj_inverse``
    (with ``mjENBL_INVDISCRETE``, so the Euler integrator applies it exactly), clips the joint
    torques to the actuator range and calls ``mj_step``. Without clipping (and without contact) the
    velocity changes by exactly ``control_period * action`` per step.

    ## Action Space
    ``Box(-ACCELERATION_LIMITS, ACCELERATION_LIMITS, (7,), float32)``: joint accelerations.

    | Num | Action                      | Control Min | Control Max | Unit   |
    |-----|-----------------------------|-------------|-------------|--------|
    | 0   | acceleration of joint 1     | -15         | 15          | rad/s² |
    | 1   | acceleration of joint 2     | -7.5        | 7.5         | rad/s² |
    | 2   | acceleration of joint 3     | -10         | 10          | rad/s² |
    | 3   | acceleration of joint 4     | -12.5       | 12.5        | rad/s² |
    | 4   | acceleration of joint 5     | -15         | 15          | rad/s² |
    | 5   | acceleration of joint 6     | -20         | 20          | rad/s² |
    | 6   | acceleration of joint 7     | -20         | 20          | rad/s² |

    The bounds are Franka's published acceleration limits. Actions are checked, not clipped: a wrong
    shape, a non-float dtype, NaN/inf or a value outside the bounds raises ``ValueError``.

    ## Observation Space
    A flat ``Dict`` of float64 ``Box`` es (frames: world, base at the origin, z up):

    | Key               | Index | Observation                                             | Unit |
    |-------------------|-------|---------------------------------------------------------|------|
    | `q`               | 0-6   | joint angles 1-7 (joint 6 is Franka's DH angle - pi/2)  | rad  |
    | `qd`              | 0-6   | joint velocities 1-7                                    | rad/s|
    | `goal`            | 0-2   | goal position x, y, z                                   | m    |
    | `obstacles`       | i, 0  | obstacle i centre x                                     | m    |
    | `obstacles`       | i, 1  | obstacle i centre y                                     | m    |
    | `obstacles`       | i, 2  | obstacle i radius                                       | m    |
    | `obstacles`       | i, 3  | obstacle i height (it spans z = 0 .. height)            | m    |
    | `ee`              | 0-2   | end-effector position x, y, z (MuJoCo site ``ee``)      | m    |
    | `goal_distance`   | 0     | distance from end effector to goal                      | m    |
    | `obstacle_distance` | 0   | min clearance between the control-point spheres         | m    |
    |                   |       | (:data:`policies.robots.panda.CONTROL_POINT_RADII`) and the    |      |
    |                   |       | cylinders (negative: overlap)                           |      |

    ``obstacles`` has shape ``(n_obstacles, 4)`` (stable-baselines3's env checker notes that this
    is not a 1-D vector; its ``MultiInputPolicy`` flattens it). The space bounds of ``q`` (+-2 pi)
    and ``qd`` (+-100 rad/s) are numerical, not the robot's limits: the joint limits
    :data:`policies.robots.panda.JOINT_LOWER` / ``JOINT_UPPER`` are soft MuJoCo limits whose constraint
    force inverse dynamics cancels unless the torques saturate, so a policy must respect them
    itself (the expert has joint-limit RMPs); Franka's velocity limits are
    :data:`policies.robots.panda.VELOCITY_LIMITS`. Obstacles must satisfy ``|x|, |y| <= 1.5`` m,
    ``0 < radius <= 0.5`` m, ``0 < height <= 1.5`` m and stay ``0.15 m + radius`` away from the
    base axis; goals ``z >= 0`` and within 0.85 m of the shoulder.

    ## Rewards
    ``reward = (d_prev - d) - 10 * collision + 1 * is_success``, with ``d`` the end-effector to goal
    distance after the step (m) and ``d_prev`` before it: dense progress, a collision penalty, and a
    success bonus on every step that ends within ``SUCCESS_DISTANCE`` of the goal.

    ## Starting State
    Drawn from ``self.np_random`` by :func:`sample_task`: obstacles from the layout (``"train"``
    and ``"test"`` are fixed placements, :data:`LAYOUTS`; ``"random"`` samples them), a start
    configuration ``HOME_Q + U(-START_NOISE, START_NOISE)`` inside the joint limits with control-point
    clearance >= 0.03 m, zero velocity, and a goal from :data:`GOAL_REGION` behind the first obstacle.
    ``reset(options=...)`` can fix any of ``q`` (7,), ``qd`` (7,), ``goal`` (3,) and ``obstacles``
    (n_obstacles, 4) to replay a task exactly; the others are sampled (goal and start consistent with
    the given obstacles; a ``None`` value means "sample it"). Fixed values are validated and raise
    ``ValueError`` saying what is wrong and how to fix it: shapes, finite values, joint limits,
    obstacle and goal bounds, a goal inside an obstacle, and a start configuration in collision
    (any MuJoCo contact between the arm and an obstacle or the floor). Other keys raise
    ``ValueError``. Reset restores the whole integration state
    (``mj_resetData``, then ``qpos``/``qvel``, ``mj_forward``).

    ## Episode End
    * Termination: a contact between a robot geom and an obstacle or the floor
      (``info["collision"]``; robot self-collision is disabled in the model), or success
      (``info["is_success"]``, end effector within 0.05 m of the goal) when
      ``terminate_on_success`` is true.
    * Truncation: by ``max_episode_steps`` at registration, 10 s = 500 steps at the default
      ``control_period``.

    ``info`` (fresh objects every call, same keys at reset and step): ``is_success`` (bool),
    ``collision`` (bool), ``goal_distance`` (float, m), ``min_clearance`` (float, m, same as the
    ``obstacle_distance`` observation), ``torque_clipped`` (bool, any substep's torque was clipped),
    ``max_torque_ratio`` (float, max over substeps and joints of ``|tau| / tau_max`` before clipping;
    0 at reset).

    ## Arguments
    * ``n_obstacles`` (int, default 1): 1, 2 or 3 cylinders.
    * ``layout`` (str, default ``"train"``): ``"train"``, ``"test"`` or ``"random"``.
    * ``obstacles`` (array (n_obstacles, 4) or None): fixed obstacles, overriding ``layout``.
    * ``control_period`` (float, default 0.02 s): a multiple of the 2 ms timestep.
    * ``terminate_on_success`` (bool, default True): set False to keep running after success (the
      paper's metrics run 10 s episodes).
    * ``joint_damping`` (float or None, default 1.0 Ns/rad): joint damping of the model
      (None: the asset's heavy damping).
    * ``render_mode`` (None or ``"rgb_array"``), ``width``/``height`` (px, default 480).

    ## Version History
    * v0: initial version.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
        n_obstacles: int = 1,
        layout: str = "train",
        obstacles: Sequence[Sequence[float]] | np.ndarray | None = None,
        control_period: float = 0.02,
        terminate_on_success: bool = True,
        joint_damping: float | None = franka_model.DEFAULT_JOINT_DAMPING,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 480,
    ):
        if isinstance(n_obstacles, bool) or n_obstacles not in (1, 2, 3):
            raise ValueError(f"n_obstacles must be 1, 2 or 3, got {n_obstacles!r}")
        if layout not in ("train", "test", "random"):
            raise ValueError(f"layout must be 'train', 'test' or 'random', got {layout!r}")
        substeps = control_period / franka_model.TIMESTEP
        if (
            not (control_period > 0)
            or abs(substeps - round(substeps)) > 1e-9
            or round(substeps) < 1
        ):
            raise ValueError(
                f"control_period must be a positive multiple of the {franka_model.TIMESTEP} s "
                f"timestep, got {control_period!r}"
            )
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.n_obstacles = int(n_obstacles)
        self.layout = layout
        self.fixed_obstacles = (
            None if obstacles is None else validate_obstacles(obstacles, self.n_obstacles)
        )
        self.control_period = float(control_period)
        self.n_substeps = round(substeps)
        self.terminate_on_success = bool(terminate_on_success)
        self.render_mode = render_mode
        self.width, self.height = int(width), int(height)
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.control_period)}

        self.model = franka_model.get_model(self.n_obstacles, joint_damping)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._qpos_adr = np.array(
            [m.jnt_qposadr[m.joint(n).id] for n in franka_model.ARM_JOINT_NAMES], dtype=np.int64
        )
        self._dof_adr = np.array(
            [m.jnt_dofadr[m.joint(n).id] for n in franka_model.ARM_JOINT_NAMES], dtype=np.int64
        )
        act_joint = m.actuator_trnid[:, 0]
        order = [
            int(np.flatnonzero(act_joint == m.joint(n).id)[0]) for n in franka_model.ARM_JOINT_NAMES
        ]
        self._act_ids = np.array(order, dtype=np.int64)
        self._gear = m.actuator_gear[self._act_ids, 0].copy()
        self._ctrl_lo = m.actuator_ctrlrange[self._act_ids, 0].copy()
        self._ctrl_hi = m.actuator_ctrlrange[self._act_ids, 1].copy()
        self._tau_max = np.minimum(np.abs(self._ctrl_lo), np.abs(self._ctrl_hi)) * np.abs(
            self._gear
        )
        # the same addresses as basic slices where they are contiguous (the shipped model): the
        # substep loop then indexes without fancy-index copies (same elements, same values)
        self._dof_ix, self._qpos_ix, self._act_ix = (
            _as_index(a) for a in (self._dof_adr, self._qpos_adr, self._act_ids)
        )
        # per-step buffers of the substep loop: the commanded qacc, the torque of each substep
        self._qacc_cmd = np.zeros(m.nv)
        self._taus = np.empty((self.n_substeps, len(self._gear)))
        self._is_robot_geom = np.zeros(m.ngeom, dtype=bool)
        self._is_robot_geom[franka_model.robot_geom_ids(m)] = True
        self._ee_site = m.site("ee").id
        link_body = np.array([m.body(f"panda0_link{i}").id for i in range(8)])
        self._cp_body = link_body[_CP_LINKS]

        acc = np.array(panda.ACCELERATION_LIMITS, dtype=np.float32)
        self.action_space = spaces.Box(-acc, acc, dtype=np.float32)
        self._act_low = self.action_space.low.astype(np.float64)
        self._act_high = self.action_space.high.astype(np.float64)
        n = self.n_obstacles
        obstacle_low = np.tile([-_WORKSPACE_XY, -_WORKSPACE_XY, 0.0, 0.0], (n, 1))
        obstacle_high = np.tile([_WORKSPACE_XY, _WORKSPACE_XY, _MAX_RADIUS, _MAX_HEIGHT], (n, 1))
        self.observation_space = spaces.Dict(
            {
                "q": spaces.Box(-2 * np.pi, 2 * np.pi, (7,), np.float64),
                "qd": spaces.Box(-_QD_BOUND, _QD_BOUND, (7,), np.float64),
                "goal": spaces.Box(
                    np.array([-MAX_REACH, -MAX_REACH, 0.0]),
                    np.array([MAX_REACH, MAX_REACH, panda.SHOULDER[2] + MAX_REACH]),
                    dtype=np.float64,
                ),
                "obstacles": spaces.Box(obstacle_low, obstacle_high, dtype=np.float64),
                "ee": spaces.Box(
                    np.array([-1.0, -1.0, -0.7]), np.array([1.0, 1.0, 1.3]), dtype=np.float64
                ),
                "goal_distance": spaces.Box(0.0, 2.5, (1,), np.float64),
                "obstacle_distance": spaces.Box(-1.0, 4.0, (1,), np.float64),
            }
        )
        self.goal = np.zeros(3)
        self.obstacles = np.zeros((self.n_obstacles, 4))
        self._goal_distance = 0.0
        self._renderer = None

    # ---------------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: Mapping[str, Any] | None = None):
        super().reset(seed=seed)
        if options is not None and not isinstance(options, Mapping):
            raise ValueError(
                f"options must be a dict with keys among {sorted(_OPTION_KEYS)} or None, "
                f"got {type(options).__name__}"
            )
        # a None value means "sample it", as for the 2-D envs
        options = {} if options is None else {k: v for k, v in options.items() if v is not None}
        unknown = set(options) - _OPTION_KEYS
        if unknown:
            raise ValueError(
                f"unknown reset option(s) {sorted(unknown, key=str)}; valid keys are "
                f"{sorted(_OPTION_KEYS)}"
            )
        obstacles = options.get("obstacles", self.fixed_obstacles)
        if obstacles is None:
            obstacles = sample_obstacles(self.np_random, self.n_obstacles, self.layout)
        obstacles = validate_obstacles(obstacles, self.n_obstacles)
        if "goal" in options:
            goal = validate_goal(options["goal"])
            _check_goal_outside(goal, obstacles)
        if "q" in options:
            q = _validate_joint_vector(options["q"], "options['q']", within_limits=True)
        else:
            q = sample_start(self.np_random, obstacles)
        qd = (
            _validate_joint_vector(options["qd"], "options['qd']", within_limits=False)
            if "qd" in options
            else np.zeros(7)
        )
        if "goal" not in options:
            goal = sample_goal(self.np_random, obstacles, start_q=q)

        self.obstacles = obstacles.copy()
        self.goal = goal.copy()
        franka_model.set_obstacles(self.model, self.obstacles)
        franka_model.set_goal(self.model, self.goal)
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self._qpos_adr] = q
        self.data.qvel[self._dof_adr] = qd
        mujoco.mj_forward(self.model, self.data)
        contacts = self._collision_pairs()
        if contacts:
            given = "options['q']" if "q" in options else "the sampled start"
            raise ValueError(
                f"the initial configuration ({given}) {np.round(q, 4).tolist()} is in collision: "
                f"{'; '.join(contacts[:3])}; choose a q whose arm clears every obstacle and the "
                f"floor (sampled starts keep {START_CLEARANCE} m between the control-point spheres "
                "and the obstacles), or move the obstacles. Reset again before stepping."
            )
        self._goal_distance = self._ee_goal_distance()
        obs, clearance = self._obs()
        info = self._info(clearance, collision=False, clipped=False, ratio=0.0)
        return obs, info

    def step(self, action):
        accel = self._check_action(action)
        d, m = self.data, self.model
        collision = False
        # MjData's arrays fetched once (views of fixed buffers); per substep only what MuJoCo
        # needs (the commanded qacc in, the clipped torque out), the torque ratios of all
        # substeps at the end in one go: the same operations on the same values
        qacc, qfrc, ctrl = d.qacc, d.qfrc_inverse, d.ctrl
        dof, act = self._dof_ix, self._act_ix
        gear, lo, hi, taus = self._gear, self._ctrl_lo, self._ctrl_hi, self._taus
        cmd = self._qacc_cmd
        cmd[dof] = accel  # zero elsewhere
        ctrl_act = ctrl[act] if isinstance(act, slice) else None  # a view: clip writes into it
        for i in range(self.n_substeps):
            qacc[:] = cmd
            mujoco.mj_inverse(m, d)
            if not collision and d.ncon:
                collision = self._in_collision()
            tau = taus[i]
            np.divide(qfrc[dof], gear, out=tau)
            # clip(tau, lo, hi) as its ufunc computes it, min(max(tau, lo), hi), without the
            # Python wrapper of ndarray.clip
            if ctrl_act is None:
                ctrl[act] = np.minimum(np.maximum(tau, lo), hi)
            else:
                np.minimum(np.maximum(tau, lo), hi, out=ctrl_act)
            mujoco.mj_step(m, d)
        ratios = (np.abs(taus) / self._tau_max).max(axis=1)
        # fmax with 0 first: the running Python max over substeps (a NaN ratio never wins)
        max_ratio = float(np.fmax.reduce(ratios, initial=0.0))
        clipped = bool((ratios > 1.0).any())
        mujoco.mj_forward(m, d)
        collision = collision or self._in_collision()
        prev = self._goal_distance
        self._goal_distance = self._ee_goal_distance()
        obs, clearance = self._obs()
        info = self._info(clearance, collision=collision, clipped=clipped, ratio=max_ratio)
        reward = (prev - self._goal_distance) - 10.0 * collision + 1.0 * info["is_success"]
        terminated = collision or (self.terminate_on_success and info["is_success"])
        return obs, float(reward), bool(terminated), False, info

    # ---------------------------------------------------------------------------------------------
    def _check_action(self, action) -> np.ndarray:
        arr = np.asarray(action)
        if arr.shape != (7,):
            raise ValueError(
                f"action must have shape (7,) (joint accelerations in rad/s^2), got shape {arr.shape}; "
                "for a batch from a policy take one row, e.g. action[0]"
            )
        if arr.dtype.kind != "f":  # np.issubdtype(arr.dtype, np.floating)
            raise ValueError(
                f"action must be a float array (joint accelerations in rad/s^2), got dtype {arr.dtype}; "
                "convert it with np.asarray(action, dtype=np.float32)"
            )
        arr = arr.astype(np.float64)
        if ((arr >= self._act_low) & (arr <= self._act_high)).all():  # finite and in bounds
            return arr
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"action contains NaN or inf: {arr.tolist()}; check the policy output")
        bad = np.flatnonzero((arr < self._act_low) | (arr > self._act_high))
        if bad.size:
            raise ValueError(
                f"action out of bounds at joints {bad.tolist()}: {arr[bad].tolist()} rad/s^2; "
                f"the bounds are +-{list(panda.ACCELERATION_LIMITS)} (env.action_space); "
                "clip the action with np.clip(action, env.action_space.low, env.action_space.high) "
                "(a package policy's predict() returns it clipped so, as stable-baselines3 does)"
            )
        return arr

    def _ee_goal_distance(self) -> float:
        v = self.data.site_xpos[self._ee_site] - self.goal
        return math.sqrt(v.dot(v))  # np.linalg.norm of a vector: sqrt(x.dot(x)), the same bits

    def _control_points(self) -> np.ndarray:
        d = self.data
        rot = d.xmat[self._cp_body].reshape(-1, 3, 3)
        return d.xpos[self._cp_body] + np.einsum("kij,kj->ki", rot, _CP_OFFSETS)

    def _in_collision(self) -> bool:
        ncon = self.data.ncon
        if ncon == 0:
            return False
        geoms = self.data.contact.geom[:ncon]
        robot = self._is_robot_geom[geoms]
        return bool(np.any(robot[:, 0] ^ robot[:, 1]))

    def _collision_pairs(self) -> list[str]:
        """``"<robot body> touches <obstacle i | the floor>"`` for every robot/world contact."""
        m, d = self.model, self.data
        deepest: dict[tuple[str, str], float] = {}
        for c in d.contact[: d.ncon]:
            g0, g1 = int(c.geom[0]), int(c.geom[1])
            if self._is_robot_geom[g0] == self._is_robot_geom[g1]:
                continue
            robot, other = (g0, g1) if self._is_robot_geom[g0] else (g1, g0)
            name = m.geom(other).name
            if name.startswith("obstacle"):
                i = int(name.removeprefix("obstacle"))
                what = f"obstacle {i} {np.round(self.obstacles[i], 4).tolist()}"
            else:
                what = "the floor" if name == "ground" else f"geom {name or other}"
            key = (m.body(int(m.geom_bodyid[robot])).name, what)
            deepest[key] = max(deepest.get(key, 0.0), -float(c.dist))
        return [f"{b} touches {w} (penetration {p:.4g} m)" for (b, w), p in deepest.items()]

    def _obs(self) -> tuple[dict[str, np.ndarray], float]:
        d = self.data
        clearance = float(
            cylinder_clearance(self._control_points(), _CP_RADII, self.obstacles).min()
        )
        obs = {
            "q": d.qpos[self._qpos_ix].copy(),
            "qd": d.qvel[self._dof_ix].copy(),
            "goal": self.goal.copy(),
            "obstacles": self.obstacles.copy(),
            "ee": d.site_xpos[self._ee_site].copy(),
            "goal_distance": np.array([self._goal_distance]),
            "obstacle_distance": np.array([clearance]),
        }
        return obs, clearance

    def _info(
        self, clearance: float, collision: bool, clipped: bool, ratio: float
    ) -> dict[str, Any]:
        return {
            "is_success": bool(self._goal_distance < SUCCESS_DISTANCE),
            "collision": bool(collision),
            "goal_distance": float(self._goal_distance),
            "min_clearance": float(clearance),
            "torque_clipped": bool(clipped),
            "max_torque_ratio": float(ratio),
        }

    # ---------------------------------------------------------------------------------------------
    def render(self):
        if self.render_mode is None:
            gym.logger.warn(
                "render() called without a render_mode; create the env with render_mode='rgb_array'"
            )
            return None
        from rmp_envs.franka.render import configure_scene, default_camera

        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.height, self.width)
            self._camera = default_camera()
        self._renderer.update_scene(self.data, camera=self._camera)
        configure_scene(self._renderer.scene)
        return self._renderer.render().copy()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    @property
    def dt(self) -> float:
        """Control period (s): ``control_period`` (gymnasium's MuJoCo envs call it ``dt``)."""
        return self.control_period

    def expert(self):
        """The shipped RMP-tree* expert for this task (``policies.make_policy("expert", ...)``)."""
        from policies import make_policy

        return make_policy("expert", "rmp_envs/FrankaObstacle-v0", n_obstacles=self.n_obstacles)
