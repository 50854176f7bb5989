"""Native vector env of ``rmp_envs/FrankaObstacle-v0``: N ``MjData`` of one ``MjModel`` in lockstep."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode

from rmp_envs.franka.env import FrankaObstacleEnv
from rmp_envs.franka.model import set_goal
from rmp_envs.franka.sim import INFO_KEYS
from rmp_envs.franka.tasks import SUCCESS_DISTANCE
from rmp_envs.vector import BatchedVectorEnv

try:
    import mujoco
except ImportError as exc:  # pragma: no cover - depends on the environment
    raise ImportError(
        'The Franka environment needs MuJoCo: pip install "rmp-envs[mujoco]"'
    ) from exc

__all__ = ["FrankaObstacleVectorEnv", "rollout_backend", "rollout_tasks"]


class FrankaObstacleVectorEnv(BatchedVectorEnv):
    """``num_envs`` :class:`~rmp_envs.franka.env.FrankaObstacleEnv` tasks stepped in lockstep.

    ## Description
    One ``MjModel`` and ``num_envs`` ``MjData`` of it, stepped by the single env's
    :class:`~rmp_envs.franka.sim.FrankaSim` as one batch: per env and 2 ms substep only MuJoCo's
    calls (``mj_step1``, inverse dynamics of the commanded acceleration, ``mj_step2``), each env's
    obstacles loaded into the model where they differ from the previous env's (the fixed
    ``"train"`` / ``"test"`` layouts never reload); observations, rewards and infos in numpy on the
    batch. Resets run the single env's ``reset`` (sampling, validation) on the env's ``MjData``. So
    env ``i`` of a vector env reset with ``seed=s`` steps bit for bit as
    ``gym.make("rmp_envs/FrankaObstacle-v0")`` reset with ``seed=s + i`` (a test). Made by
    ``gym.make_vec("rmp_envs/FrankaObstacle-v0", num_envs=N, vectorization_mode="vector_entry_point")``.

    The envs step in one loop in this thread: ``mujoco.rollout`` cannot run the state-dependent
    inverse-dynamics control inside its substeps (``tools/perf/bench_envs.py`` measures the loop
    against single envs and against two threads of half the envs).

    ## Action Space
    ``Box(-ACCELERATION_LIMITS, ACCELERATION_LIMITS, (N, 7), float32)``: row ``i`` is env ``i``'s
    joint accelerations (rad/s^2); checked per env as the single env checks them (no clipping).

    ## Observation Space
    The single env's ``Dict`` batched: ``q (N, 7)``, ``qd (N, 7)``, ``goal (N, 3)``,
    ``obstacles (N, n_obstacles, 4)``, ``ee (N, 3)``, ``goal_distance (N, 1)``,
    ``obstacle_distance (N, 1)``; units as in the single env's manual.

    ## Rewards
    Per env, the single env's ``(d_prev - d) - 10 * collision + 1 * is_success``; ``(N,)``.

    ## Starting State
    Per env, the single env's; ``reset(seed=s)`` seeds env ``i`` with ``s + i`` (or one seed per
    env from a list), autoresets draw from env ``i``'s generator. ``reset(options=...)`` takes the
    single env's keys ``q (N, 7)``, ``qd (N, 7)``, ``goal (N, 3)``, ``obstacles (N, n_obstacles,
    4)`` (row ``i`` for env ``i``; a key left out or ``None`` is sampled) and ``reset_mask (N,)``.

    ## Episode End
    Per env as the single env (collision; success when ``terminate_on_success``); truncation after
    ``max_episode_steps`` (the registered 500 through ``make_vec``). Autoreset:
    :class:`~rmp_envs.vector.BatchedVectorEnv` (``NEXT_STEP`` default, ``SAME_STEP``,
    ``DISABLED``; ``metadata["autoreset_mode"]``).

    ## Info
    The single env's keys as ``(N,)`` arrays with ``_key`` masks: ``is_success``, ``collision``,
    ``torque_clipped`` (bool), ``goal_distance``, ``min_clearance``, ``max_torque_ratio`` (float64).

    ## Arguments
    ``num_envs`` (int, default 1), ``max_episode_steps`` (int, default 500), ``autoreset_mode``
    (``AutoresetMode`` or its value, default ``NEXT_STEP``), ``render_mode`` (``None`` or
    ``"rgb_array"``: a grid of the first ``render_envs`` env frames, default 16) and every argument
    of :class:`~rmp_envs.franka.env.FrankaObstacleEnv` (``n_obstacles``, ``layout``,
    ``obstacles``, ``control_period``, ``terminate_on_success``, ``joint_damping``, ``width``,
    ``height``), shared by all envs.

    ## Version History
    * v0: Initial version.
    """

    def __init__(
        self,
        num_envs: int = 1,
        max_episode_steps: int = 500,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        render_mode: str | None = None,
        render_envs: int = 16,
        **env_kwargs: Any,
    ) -> None:
        env = FrankaObstacleEnv(render_mode=render_mode, **env_kwargs)
        super().__init__(
            num_envs,
            env,
            max_episode_steps=max_episode_steps,
            autoreset_mode=autoreset_mode,
            render_mode=render_mode,
            render_envs=render_envs,
        )
        self.env = env  # resets (task sampling, validation) and rendering, on env i's MjData
        self.sim = env.sim
        self.model = env.model
        n = self.num_envs
        self.datas = [mujoco.MjData(env.model) for _ in range(n)]
        self.goal = np.zeros((n, 3))
        self.obstacles = np.zeros((n, env.n_obstacles, 4))
        self._goal_distance = np.zeros(n)
        self._q0 = np.zeros((n, 7))
        self._qd0 = np.zeros((n, 7))
        self._obs = {
            k: np.zeros((n, *space.shape), dtype=space.dtype)
            for k, space in env.observation_space.spaces.items()
        }
        self._info = {k: np.zeros(n, dtype=t) for k, t in INFO_KEYS}

    @property
    def dt(self) -> float:
        """Control period (s)."""
        return self.env.control_period

    def expert(self) -> Any:
        """The shipped RMP-tree* expert (batched: ``expert.predict(obs)`` takes the vector obs)."""
        return self.env.expert()

    def episode_options(self) -> dict[str, np.ndarray]:
        """``reset`` options ``(N, ...)`` that replay the current episodes' tasks and starts."""
        return dict(
            q=self._q0.copy(),
            qd=self._qd0.copy(),
            goal=self.goal.copy(),
            obstacles=self.obstacles.copy(),
        )

    # -- hooks -----------------------------------------------------------------------------------
    def _reset_env(
        self, i: int, rng: np.random.Generator, options: dict[str, Any]
    ) -> dict[str, Any]:
        env = self.env
        env.data = self.datas[i]
        env._np_random = rng
        obs, info = env.reset(options=options)  # loads the task's obstacles into the model
        self.goal[i], self.obstacles[i] = env.goal, env.obstacles
        self._goal_distance[i] = env._goal_distance
        self._q0[i], self._qd0[i] = obs["q"], obs["qd"]
        for k, v in obs.items():
            self._obs[k][i] = v
        for k, _ in INFO_KEYS:
            self._info[k][i] = info[k]
        return info

    def _check_actions(self, actions: Any) -> np.ndarray:
        arr = np.asarray(actions)
        shape = (self.num_envs, 7)
        if arr.shape != shape:
            raise ValueError(
                f"actions must have shape {shape} (one row of joint accelerations in rad/s^2 per "
                f"env), got shape {arr.shape}"
            )
        return arr

    def _step_envs(
        self, actions: np.ndarray, active: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        n = self.num_envs
        reward = np.zeros(n)
        terminated = np.zeros(n, dtype=bool)
        idx = np.flatnonzero(active)
        if idx.size:
            accel = self._checked_rows(actions, idx)
            obs, reward[idx], terminated[idx], info = self.sim.step(
                [self.datas[i] for i in idx],
                accel,
                self.goal[idx],
                self.obstacles[idx],
                self._goal_distance[idx],
                self.env.terminate_on_success,
            )
            for k, v in obs.items():
                self._obs[k][idx] = v
            for k, v in info.items():
                self._info[k][idx] = v
            self._goal_distance[idx] = info["goal_distance"]
        return reward, terminated, {k: v.copy() for k, v in self._info.items()}

    def _checked_rows(self, actions: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """The float64 action rows ``idx``, checked in one go; a bad row raises the single env's
        error, prefixed by the env's index."""
        env = self.env
        rows = actions[idx]
        if rows.dtype.kind == "f":
            rows = rows.astype(np.float64)
            ok = ((rows >= env._act_low) & (rows <= env._act_high)).all(axis=1)  # finite, in bounds
            if ok.all():
                return rows
            idx = idx[~ok]
        for i in idx:
            try:
                env._check_action(actions[i])
            except ValueError as e:
                raise ValueError(f"env {i}: {e}") from e
        return rows

    def _observe(self) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self._obs.items()}

    def _frame(self, i: int) -> np.ndarray:
        env = self.env
        env.data = self.datas[i]
        self.sim.load_obstacles(self.obstacles[i])
        set_goal(self.model, self.goal[i])
        return env.render()

    def close_extras(self, **kwargs: Any) -> None:
        """Free the renderer."""
        self.env.close()


def _rollout_extras(obs: dict, info: dict, dt: float) -> dict[str, np.ndarray]:
    """``Rollout.extras`` of FrankaObstacle: end-effector path, distances, torque saturation."""
    gd = obs["goal_distance"][..., 0]
    reached = gd < SUCCESS_DISTANCE
    first = np.argmax(reached, axis=1)
    return {
        "ee": obs["ee"],
        "goal_distance": gd,
        "min_clearance": obs["obstacle_distance"][..., 0],
        "time_to_goal": np.where(reached.any(1), first * dt, np.inf),
        "max_torque_ratio": info["max_torque_ratio"].max(1),
        "torque_clipped_any": info["torque_clipped"].any(1),
    }


def rollout_backend(policy, episodes, *, max_steps, action_bounds, record_V, env_kwargs, env_id):
    """Backend of :func:`rmp_envs.rollout.rollout` for FrankaObstacle: its vector env."""
    from rmp_envs import rollout as R

    kw = dict(env_kwargs)
    kw.setdefault("n_obstacles", np.shape(episodes["obstacles"])[1])
    venv = FrankaObstacleVectorEnv(
        len(episodes["q0"]),
        max_episode_steps=max_steps,
        autoreset_mode=AutoresetMode.DISABLED,
        **kw,
    )
    return R.vector_rollout(
        policy,
        venv,
        episodes,
        max_steps=max_steps,
        action_bounds=action_bounds,
        record_V=record_V,
        extras=_rollout_extras,
    )


def rollout_tasks(
    policy: Any,
    tasks: Sequence[Mapping[str, Any]],
    *,
    n_obstacles: int = 1,
    max_steps: int = 500,
    env_kwargs: Mapping[str, Any] | None = None,
    action_bounds: str = "raise",
) -> dict[str, np.ndarray]:
    """:func:`rmp_envs.rollout.rollout` of a list of task dicts (``env.reset(options=task)``, e.g.
    from :func:`~rmp_envs.franka.tasks.tasks_for_protocol`), flattened into one dict.

    Returns:
        The :class:`~rmp_envs.rollout.Rollout` fields (``q``, ``qd``, ``action``, ``raw_action``,
        ``V``, ``length``, ``success``, ``collision``, ``clipped``, ``returns``) and extras
        (``ee``, ``goal_distance``, ``min_clearance``, ``time_to_goal``, ``max_torque_ratio``,
        ``torque_clipped_any``), plus the tasks' ``goal``, ``obstacles`` and ``dt`` (s).
    """
    from rmp_envs.rollout import rollout

    if len(tasks) == 0:
        raise ValueError("rollout_tasks needs at least one task")
    episodes = {
        "q0": np.stack([np.asarray(t["q"], np.float64) for t in tasks]),
        "qd0": np.stack([np.asarray(t["qd"], np.float64) for t in tasks]),
        "goal": np.stack([np.asarray(t["goal"], np.float64) for t in tasks]),
        "obstacles": np.stack(
            [np.asarray(t["obstacles"], np.float64).reshape(-1, 4) for t in tasks]
        ),
    }
    r = rollout(
        policy,
        "rmp_envs/FrankaObstacle-v0",
        episodes,
        max_steps=max_steps,
        action_bounds=action_bounds,
        env_kwargs={**(env_kwargs or {}), "n_obstacles": n_obstacles},
    )
    out = {
        f: getattr(r, f)
        for f in ("q", "qd", "action", "raw_action", "length", "success", "collision", "clipped")
    }
    out.update(returns=r.returns, goal=episodes["goal"], obstacles=episodes["obstacles"])
    out.update(r.extras, dt=np.float64(r.dt))
    if r.V is not None:
        out["V"] = r.V
    return out
