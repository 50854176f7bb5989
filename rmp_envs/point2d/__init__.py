"""The paper's two 2-D problems (RMPfusion, CoRL 2019, Sec. 4.1 and Appendix D.1) as gymnasium envs.

A point robot (a feedback-linearised double integrator in the plane) must reach a goal while
avoiding circular obstacles: one obstacle in ``rmp_envs/2d1level-v0`` (:class:`Point2D1LevelEnv`)
and two in ``rmp_envs/2d2level-v0`` (:class:`Point2D2LevelEnv`); both share :class:`Point2DEnv`.

The dynamics, the geometric checks, the reward and the task samplers are pure, vectorised numpy
functions (any leading batch shape). The single env and the native vector env
(:mod:`rmp_envs.point2d.vector`, ``gym.make_vec``) call the same ones, :func:`transition` for a
step, :func:`check_reset_options` and :func:`reset_task` for a reset, so there is one
implementation of the task; each function documents the float64 expressions it evaluates:

* :mod:`~rmp_envs.point2d.dynamics` -- :func:`transition` (one step: dynamics, :func:`status` of
  the new state, reward, termination), :func:`step_dynamics` (exact zero-order-hold double
  integrator), :func:`clearances` and :func:`goal_distance` (signed distances), :func:`collided`,
  :func:`reached_goal` and :func:`out_of_bounds` (termination predicates), :func:`compute_reward`;
* :mod:`~rmp_envs.point2d.scenes` -- :func:`sample_scene`, :func:`sample_initial_state` (the task
  and start-state distributions), :func:`reset_task`, :func:`sample_tasks`;
* :mod:`~rmp_envs.point2d.validation` -- :func:`check_reset_options`, :func:`validate_action`;
* :mod:`~rmp_envs.point2d.env` -- the gymnasium envs; :mod:`~rmp_envs.point2d.vector` -- their
  native vector envs.

An *environment* in the paper's protocol (20 training / 5 test environments) is one scene
(goal + obstacles, see :func:`sample_scene`); the several trajectories recorded in it start from
unique initial states drawn with :func:`sample_initial_state`. Both can be fixed through
``reset(options=...)``, so a recorded episode replays exactly.
"""

from __future__ import annotations

from rmp_envs.point2d.dynamics import (
    ACTION_BOUND,
    ARENA,
    COLLISION_PENALTY,
    DT,
    GOAL_TOLERANCE,
    POSITION_BOUND,
    POSITION_LIMIT,
    SUCCESS_BONUS,
    VELOCITY_BOUND,
    VELOCITY_LIMIT,
    clearances,
    collided,
    compute_reward,
    goal_distance,
    out_of_bounds,
    reached_goal,
    status,
    step_dynamics,
    transition,
)
from rmp_envs.point2d.env import MAX_EPISODE_STEPS, Point2D1LevelEnv, Point2D2LevelEnv, Point2DEnv
from rmp_envs.point2d.scenes import (
    GOAL_CLEARANCE,
    INITIAL_SPEED,
    MIN_OBSTACLE_GAP,
    OBSTACLE_RADIUS_RANGE,
    PATH_LENGTH_RANGE,
    START_CLEARANCE,
    START_RADIUS,
    reset_task,
    sample_initial_state,
    sample_scene,
    sample_tasks,
)
from rmp_envs.point2d.validation import (
    MAX_OBSTACLES,
    RESET_OPTION_KEYS,
    check_reset_options,
    validate_action,
)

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
