"""``rmp_envs/FrankaObstacle-v0``: a torque-controlled Franka Panda reaching around cylinders in MuJoCo."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from policies.robots import panda
from rmp_envs.franka import model as franka_model
from rmp_envs.franka.sim import INFO_KEYS, FrankaSim
from rmp_envs.franka.tasks import (
    _MAX_HEIGHT,
    _MAX_RADIUS,
    _WORKSPACE_XY,
    MAX_REACH,
    START_CLEARANCE,
    _check_goal_outside,
    _validate_joint_vector,
    sample_goal,
    sample_obstacles,
    sample_start,
    validate_goal,
    validate_obstacles,
)

try:
    import mujoco
except ImportError as exc:  # pragma: no cover - depends on the environment
    raise ImportError(
        'The Franka environment needs MuJoCo: pip install "rmp-envs[mujoco]"'
    ) from exc

__all__ = ["FrankaObstacleEnv"]

#: Numerical bound of the ``qd`` observation (not a limit of the robot), rad/s.
_QD_BOUND = 100.0
_OPTION_KEYS = frozenset({"q", "qd", "goal", "obstacles"})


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
    dynamics. Every 2 ms physics substep sets ``qacc`` to the (held) action, computes the joint
    torques by inverse dynamics (``mj_inverse``, with ``mjENBL_INVDISCRETE``, so the Euler
    integrator applies it exactly), clips them to the actuator range and steps (``mj_step``); the
    calls are MuJoCo's ``mj_step1`` / ``mj_step2`` control pattern of
    :class:`~rmp_envs.franka.sim.FrankaSim`, the one implementation this env and the vector env
    step. Without clipping (and without contact) the velocity changes by exactly
    ``control_period * action`` per step.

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
    Drawn from ``self.np_random`` by :func:`~rmp_envs.franka.tasks.sample_task`: obstacles from the layout (``"train"``
    and ``"test"`` are fixed placements, :data:`~rmp_envs.franka.tasks.LAYOUTS`; ``"random"`` samples them), a start
    configuration ``HOME_Q + U(-START_NOISE, START_NOISE)`` inside the joint limits with control-point
    clearance >= 0.03 m, zero velocity, and a goal from :data:`~rmp_envs.franka.tasks.GOAL_REGION` behind the first obstacle.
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
        self.sim = FrankaSim(self.model, self.n_substeps)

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
        self.sim.load_obstacles(self.obstacles)
        franka_model.set_goal(self.model, self.goal)
        self.sim.reset_data(self.data, q, qd)
        contacts = self.sim.collision_pairs(self.data, self.obstacles)
        if contacts:
            given = "options['q']" if "q" in options else "the sampled start"
            raise ValueError(
                f"the initial configuration ({given}) {np.round(q, 4).tolist()} is in collision: "
                f"{'; '.join(contacts[:3])}; choose a q whose arm clears every obstacle and the "
                f"floor (sampled starts keep {START_CLEARANCE} m between the control-point spheres "
                "and the obstacles), or move the obstacles. Reset again before stepping."
            )
        obs = self.sim.observe([self.data], self.goal[None], self.obstacles[None])
        info = self.sim.info(obs, np.zeros(1, dtype=bool), np.zeros((1, 0)))
        self._goal_distance = float(info["goal_distance"][0])
        return _row(obs), _row_info(info)

    def step(self, action):
        accel = self._check_action(action)
        obs, reward, terminated, info = self.sim.step(
            [self.data],
            accel[None],
            self.goal[None],
            self.obstacles[None],
            np.array([self._goal_distance]),
            self.terminate_on_success,
        )
        self._goal_distance = float(info["goal_distance"][0])
        return _row(obs), float(reward[0]), bool(terminated[0]), False, _row_info(info)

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


def _row(obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The single env's observation: row 0 of a batch of one."""
    return {k: v[0] for k, v in obs.items()}


def _row_info(info: dict[str, np.ndarray]) -> dict[str, Any]:
    """The single env's info: row 0 of a batch of one, as Python bools and floats."""
    return {k: info[k][0].item() for k, _ in INFO_KEYS}
