"""The 2-D point-robot gymnasium envs: :class:`Point2DEnv` and its two registered tasks.

Their class docstrings are the env manuals (the documentation pages render them).
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from rmp_envs import render2d
from rmp_envs.point2d.dynamics import (
    ACTION_BOUND,
    ARENA,
    DT,
    POSITION_BOUND,
    POSITION_LIMIT,
    VELOCITY_BOUND,
    status,
    transition,
)
from rmp_envs.point2d.scenes import reset_task
from rmp_envs.point2d.validation import (
    check_num_obstacles,
    check_outside,
    check_reset_options,
    validate_action,
    validate_obstacles,
    validate_point,
)

__all__ = ["MAX_EPISODE_STEPS", "Point2D1LevelEnv", "Point2D2LevelEnv", "Point2DEnv"]

MAX_EPISODE_STEPS: int = 4000
"""Episode length used at registration (``max_episode_steps``): 4000 * DT = 40 s (the expert's slowest of 3,000 sampled tasks took 32.5 s; the median is ~11 s)."""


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
        self.num_obstacles = check_num_obstacles(num_obstacles)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        self.render_mode = render_mode
        k = self.num_obstacles
        self._fixed_goal = (
            None if goal is None else validate_point(goal, "goal", POSITION_LIMIT, "m")
        )
        self._fixed_obstacles = (
            None if obstacles is None else validate_obstacles(obstacles, "obstacles", k)
        )
        if self._fixed_goal is not None and self._fixed_obstacles is not None:
            check_outside(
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
