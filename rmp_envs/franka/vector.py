"""Native vector env of ``rmp_envs/FrankaObstacle-v0``: N ``MjData`` of one ``MjModel`` in lockstep."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode

from rmp_envs.franka.env import SUCCESS_DISTANCE, FrankaObstacleEnv
from rmp_envs.franka.model import set_goal, set_obstacles
from rmp_envs.vector import BatchedVectorEnv

try:
    import mujoco
except ImportError as exc:  # pragma: no cover - depends on the environment
    raise ImportError(
        'The Franka environment needs MuJoCo: pip install "rmp-envs[mujoco]"'
    ) from exc

__all__ = ["FrankaObstacleVectorEnv", "rollout_backend", "rollout_tasks"]

_INFO_KEYS = (
    ("is_success", bool),
    ("collision", bool),
    ("goal_distance", np.float64),
    ("min_clearance", np.float64),
    ("torque_clipped", bool),
    ("max_torque_ratio", np.float64),
)


class FrankaObstacleVectorEnv(BatchedVectorEnv):
    """``num_envs`` :class:`~rmp_envs.franka.env.FrankaObstacleEnv` tasks stepped in lockstep.

    ## Description
    One simulator (a :class:`~rmp_envs.franka.env.FrankaObstacleEnv`: one ``MjModel``, its
    addresses and buffers) and ``num_envs`` ``MjData`` of its model. Each step runs the single
    env's own ``step`` (inverse dynamics per 2 ms substep, torque clipping, collision check,
    observation, reward, info) on each env's ``MjData`` and task in turn, loading that env's
    obstacles into the model where they differ from the previous env's (the fixed ``"train"`` /
    ``"test"`` layouts never reload). So env ``i`` of a vector env reset with ``seed=s`` steps bit
    for bit as ``gym.make("rmp_envs/FrankaObstacle-v0")`` reset with ``seed=s + i`` (a test).
    Made by ``gym.make_vec("rmp_envs/FrankaObstacle-v0", num_envs=N,
    vectorization_mode="vector_entry_point")``.

    Stepping is one Python loop over the envs: ``mujoco.rollout`` cannot run the state-dependent
    inverse-dynamics control inside its substeps, and threads gain little where the substep's
    numpy work holds the GIL (``tools/perf/bench_envs.py`` measures the loop against single envs).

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
        sim = FrankaObstacleEnv(render_mode=render_mode, **env_kwargs)
        super().__init__(
            num_envs,
            sim,
            max_episode_steps=max_episode_steps,
            autoreset_mode=autoreset_mode,
            render_mode=render_mode,
            render_envs=render_envs,
        )
        self.sim = sim
        self.model = sim.model
        n = self.num_envs
        self.datas = [mujoco.MjData(sim.model) for _ in range(n)]
        self.goal = np.zeros((n, 3))
        self.obstacles = np.zeros((n, sim.n_obstacles, 4))
        self._goal_distance = np.zeros(n)
        self._q0 = np.zeros((n, 7))
        self._qd0 = np.zeros((n, 7))
        self._loaded: np.ndarray | None = None  # the obstacles now in the model
        self._obs: list[dict[str, np.ndarray] | None] = [None] * n
        self._info = {k: np.zeros(n, dtype=t) for k, t in _INFO_KEYS}

    @property
    def dt(self) -> float:
        """Control period (s)."""
        return self.sim.control_period

    def expert(self) -> Any:
        """The shipped RMP-tree* expert (batched: ``expert.predict(obs)`` takes the vector obs)."""
        return self.sim.expert()

    def episode_options(self) -> dict[str, np.ndarray]:
        """``reset`` options ``(N, ...)`` that replay the current episodes' tasks and starts."""
        return dict(
            q=self._q0.copy(),
            qd=self._qd0.copy(),
            goal=self.goal.copy(),
            obstacles=self.obstacles.copy(),
        )

    def _select(self, i: int) -> FrankaObstacleEnv:
        """The simulator on env ``i``: its MjData, task and goal distance; its obstacles in the model."""
        sim = self.sim
        sim.data = self.datas[i]
        sim.goal, sim.obstacles = self.goal[i], self.obstacles[i]
        sim._goal_distance = float(self._goal_distance[i])
        if self._loaded is None or not np.array_equal(self._loaded, self.obstacles[i]):
            set_obstacles(self.model, self.obstacles[i])
            self._loaded = self.obstacles[i].copy()
        return sim

    # -- hooks -----------------------------------------------------------------------------------
    def _reset_env(
        self, i: int, rng: np.random.Generator, options: dict[str, Any]
    ) -> dict[str, Any]:
        sim = self.sim
        sim.data = self.datas[i]
        sim._np_random = rng
        obs, info = sim.reset(options=options)  # loads the task's obstacles into the model
        self._loaded = sim.obstacles.copy()
        self.goal[i], self.obstacles[i] = sim.goal, sim.obstacles
        self._goal_distance[i] = sim._goal_distance
        self._q0[i], self._qd0[i] = obs["q"], obs["qd"]
        self._obs[i] = obs
        for k, _ in _INFO_KEYS:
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
        for i in np.flatnonzero(active):
            sim = self._select(int(i))
            try:
                obs, r, term, _, info = sim.step(actions[i])
            except ValueError as e:
                raise ValueError(f"env {i}: {e}") from e
            self._goal_distance[i] = sim._goal_distance
            self._obs[i] = obs
            reward[i], terminated[i] = r, term
            for k, _ in _INFO_KEYS:
                self._info[k][i] = info[k]
        return reward, terminated, {k: v.copy() for k, v in self._info.items()}

    def _observe(self) -> dict[str, np.ndarray]:
        return {k: np.stack([o[k] for o in self._obs]) for k in self._obs[0]}

    def _frame(self, i: int) -> np.ndarray:
        sim = self._select(i)
        set_goal(self.model, self.goal[i])
        return sim.render()

    def close_extras(self, **kwargs: Any) -> None:
        """Free the renderer."""
        self.sim.close()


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
    from :func:`~rmp_envs.franka.env.tasks_for_protocol`), flattened into one dict.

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
