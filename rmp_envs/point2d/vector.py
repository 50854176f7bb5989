"""Native vector envs of the 2-D tasks: ``gym.make_vec(id, num_envs=N)`` on ``(N, ...)`` numpy arrays."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from gymnasium.vector import AutoresetMode

from rmp_envs import render2d
from rmp_envs.point2d.dynamics import DT, status, transition
from rmp_envs.point2d.env import MAX_EPISODE_STEPS, Point2DEnv
from rmp_envs.point2d.scenes import reset_task
from rmp_envs.point2d.validation import check_reset_options, validate_action
from rmp_envs.vector import BatchedVectorEnv

__all__ = [
    "Point2D1LevelVectorEnv",
    "Point2D2LevelVectorEnv",
    "Point2DVectorEnv",
    "rollout_backend",
]


class Point2DVectorEnv(BatchedVectorEnv):
    """``num_envs`` point-robot envs (:class:`~rmp_envs.point2d.env.Point2DEnv`) as one numpy batch.

    ## Description
    The same task, dynamics, checks, rewards and infos as the single env, computed for all envs at
    once by the same function, :func:`rmp_envs.point2d.dynamics.transition` (exact zero-order-hold double
    integrator, collision / goal / out-of-bounds checks, reward): env ``i`` of a vector env reset
    with ``seed=s`` steps bit for bit as ``gym.make(id)`` reset with ``seed=s + i`` under the same
    actions (a test). Made by ``gym.make_vec("rmp_envs/2d2level-v0", num_envs=N,
    vectorization_mode="vector_entry_point")`` (the default mode for these ids).

    ## Action Space
    ``Box(-100, 100, (N, 2), float32)``: row ``i`` is env ``i``'s acceleration (m/s^2). Checked,
    never clipped: a wrong shape, non-finite values or a value outside the bound raise
    ``ValueError`` (every row is checked, also those an autoreset ignores).

    ## Observation Space
    The single env's ``Dict`` batched: ``q (N, 2)``, ``qd (N, 2)``, ``goal (N, 2)``,
    ``obstacles (N, K, 3)``, float64, units as in :class:`~rmp_envs.point2d.env.Point2DEnv`.

    ## Rewards
    Per env, the single env's ``(d_prev - d) - 10 * collision + 1 * success``; ``(N,)`` float64.

    ## Starting State
    Per env, the single env's: ``reset(seed=s)`` seeds env ``i``'s own generator with ``s + i``
    (a list gives one seed per env; ``None`` keeps the generators, unseeded ones from OS entropy);
    autoresets draw from the same generator. ``reset(options=...)`` takes the single env's keys
    ``goal (N, 2)``, ``obstacles (N, K, 3)``, ``q (N, 2)``, ``qd (N, 2)`` (row ``i`` for env ``i``;
    a key left out or ``None`` is sampled), validated per env as the single env validates them,
    and ``reset_mask (N,)`` bool to reset only some envs. :meth:`episode_options` returns the
    options that replay the current episodes.

    ## Episode End
    Termination per env as the single env (collision, success, out of bounds); truncation after
    ``max_episode_steps`` steps (the registered 4000 through ``make_vec``), with ``truncated``
    also true where the last step terminates, as ``TimeLimit`` does. Autoreset: see
    :class:`~rmp_envs.vector.BatchedVectorEnv` (``NEXT_STEP`` default, ``SAME_STEP``,
    ``DISABLED``; ``metadata["autoreset_mode"]`` says which).

    ## Info
    The single env's keys as ``(N,)`` arrays with their ``_key`` masks: ``is_success``,
    ``collision``, ``out_of_bounds`` (bool), ``goal_distance``, ``min_clearance`` (float64, m).

    ## Arguments
    ```python
    import gymnasium as gym
    envs = gym.make_vec("rmp_envs/2d2level-v0", num_envs=1024, autoreset_mode="SameStep")
    ```

    | Parameter           | Type                     | Default     | Description                              |
    |---------------------|--------------------------|-------------|------------------------------------------|
    | `num_envs`          | **int**                  | `1`         | N                                        |
    | `num_obstacles`     | **int**                  | `1`         | K in ``[1, 3]`` (base class only)        |
    | `max_episode_steps` | **int**                  | `4000`      | truncation horizon (steps)               |
    | `autoreset_mode`    | **AutoresetMode \\| str** | `NEXT_STEP` | see Episode End                          |
    | `render_mode`       | **str \\| None**          | `None`      | `"rgb_array"`: a grid of env frames      |
    | `render_envs`       | **int**                  | `16`        | the first envs drawn by ``render``       |
    | `goal`, `obstacles` | **array \\| None**        | `None`      | fix every env's goal / obstacles         |

    ## Version History
    * v0: Initial version.
    """

    ENV_ID: ClassVar[str | None] = None

    def __init__(
        self,
        num_envs: int = 1,
        num_obstacles: int = 1,
        max_episode_steps: int = MAX_EPISODE_STEPS,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        render_mode: str | None = None,
        render_envs: int = 16,
        goal: np.ndarray | None = None,
        obstacles: np.ndarray | None = None,
    ) -> None:
        single = Point2DEnv(
            num_obstacles=num_obstacles, render_mode=render_mode, goal=goal, obstacles=obstacles
        )
        super().__init__(
            num_envs,
            single,
            max_episode_steps=max_episode_steps,
            autoreset_mode=autoreset_mode,
            render_mode=render_mode,
            render_envs=render_envs,
        )
        self.num_obstacles = single.num_obstacles
        self._fixed_goal, self._fixed_obstacles = single._fixed_goal, single._fixed_obstacles
        n, k = self.num_envs, self.num_obstacles
        self.q = np.zeros((n, 2))
        self.qd = np.zeros((n, 2))
        self.goal = np.zeros((n, 2))
        self.obstacles = np.zeros((n, k, 3))
        self._q0 = np.zeros((n, 2))
        self._qd0 = np.zeros((n, 2))
        self._goal_distance = np.zeros(n)
        self._trails: list[list[np.ndarray]] = [[] for _ in range(n)]
        self._viewport = single._viewport

    @property
    def dt(self) -> float:
        """Control period (s)."""
        return DT

    def expert(self) -> Any:
        """The shipped RMP-tree* expert (batched: ``expert.predict(obs)`` takes the vector obs)."""
        if self.ENV_ID is None:
            raise RuntimeError(
                f"{type(self).__name__}(num_obstacles={self.num_obstacles}) has no registered id "
                "and no shipped expert; use Point2D1LevelVectorEnv or Point2D2LevelVectorEnv"
            )
        from policies import make_policy

        return make_policy("expert", self.ENV_ID)

    def episode_options(self) -> dict[str, np.ndarray]:
        """``reset`` options ``(N, ...)`` (fresh copies) that replay the current episodes exactly."""
        return dict(
            goal=self.goal.copy(),
            obstacles=self.obstacles.copy(),
            q=self._q0.copy(),
            qd=self._qd0.copy(),
        )

    # -- hooks -----------------------------------------------------------------------------------
    def _reset_env(
        self, i: int, rng: np.random.Generator, options: dict[str, Any]
    ) -> dict[str, Any]:
        opts = check_reset_options(options, self.num_obstacles)
        goal, obstacles, q0, qd0 = reset_task(
            rng, self.num_obstacles, opts, self._fixed_goal, self._fixed_obstacles
        )
        self.goal[i], self.obstacles[i] = goal, obstacles
        self.q[i], self.qd[i] = q0, qd0
        self._q0[i], self._qd0[i] = q0, qd0
        st = status(q0, qd0, goal, obstacles)
        self._goal_distance[i] = st["goal_distance"]
        if self.render_mode is not None:
            self._trails[i] = [q0.copy()]
        return Point2DEnv._info(st)

    def _check_actions(self, actions: Any) -> np.ndarray:
        return validate_action(actions, (self.num_envs, 2))

    def _step_envs(
        self, actions: np.ndarray, active: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        if active.all():
            q, qd, reward, terminated, st = transition(
                self.q, self.qd, actions, self.goal, self.obstacles, self._goal_distance
            )
        elif not active.any():
            q, qd = self.q, self.qd
            st = status(q, qd, self.goal, self.obstacles)
            reward, terminated = np.zeros(self.num_envs), np.zeros(self.num_envs, dtype=bool)
        else:
            q, qd, reward, terminated, _ = transition(
                self.q, self.qd, actions, self.goal, self.obstacles, self._goal_distance
            )
            q = np.where(active[:, None], q, self.q)
            qd = np.where(active[:, None], qd, self.qd)
            st = status(q, qd, self.goal, self.obstacles)
        self.q, self.qd = q, qd
        self._goal_distance = st["goal_distance"]
        if self.render_mode is not None:
            for i in np.flatnonzero(active):
                self._trails[i].append(q[i].copy())
        return reward, terminated & active, st

    def _observe(self) -> dict[str, np.ndarray]:
        return {
            "q": self.q.copy(),
            "qd": self.qd.copy(),
            "goal": self.goal.copy(),
            "obstacles": self.obstacles.copy(),
        }

    def _frame(self, i: int) -> np.ndarray:
        return render2d.draw_scene(
            self._viewport, self.goal[i], self.obstacles[i], self.q[i], np.asarray(self._trails[i])
        )


class Point2D1LevelVectorEnv(Point2DVectorEnv):
    """Vector env of ``rmp_envs/2d1level-v0`` (K = 1); the manual of :class:`Point2DVectorEnv`
    applies (its ``num_obstacles`` argument does not exist here)."""

    ENV_ID: ClassVar[str | None] = "rmp_envs/2d1level-v0"

    def __init__(self, num_envs: int = 1, **kwargs: Any) -> None:
        super().__init__(num_envs, num_obstacles=1, **kwargs)


class Point2D2LevelVectorEnv(Point2DVectorEnv):
    """Vector env of ``rmp_envs/2d2level-v0`` (K = 2); the manual of :class:`Point2DVectorEnv`
    applies (its ``num_obstacles`` argument does not exist here)."""

    ENV_ID: ClassVar[str | None] = "rmp_envs/2d2level-v0"

    def __init__(self, num_envs: int = 1, **kwargs: Any) -> None:
        super().__init__(num_envs, num_obstacles=2, **kwargs)


def _rollout_extras(obs: dict, info: dict, dt: float) -> dict[str, np.ndarray]:
    """``Rollout.extras`` of the 2-D envs: the two reasons behind ``collision``."""
    return {
        "out_of_bounds": info["out_of_bounds"][:, 1:].any(1),
        "hit_obstacle": info["collision"][:, 1:].any(1),
    }


def rollout_backend(policy, episodes, *, max_steps, action_bounds, record_V, env_kwargs, env_id):
    """Backend of :func:`rmp_envs.rollout.rollout` for the 2-D envs: their vector env, the policy
    in float64."""
    import gymnasium as gym
    import torch

    from rmp_envs import rollout as R

    venv = gym.make_vec(
        env_id,
        num_envs=len(episodes["q0"]),
        vectorization_mode="vector_entry_point",
        max_episode_steps=max_steps,
        autoreset_mode=AutoresetMode.DISABLED,
        **env_kwargs,
    )
    return R.vector_rollout(
        policy,
        venv,
        episodes,
        max_steps=max_steps,
        action_bounds=action_bounds,
        record_V=record_V,
        dtype=torch.float64,
        extras=_rollout_extras,
    )
