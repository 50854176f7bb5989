"""Lockstep batched rollouts of a policy on many :class:`FrankaObstacleEnv` tasks.

``rollout(policy, tasks)`` runs one env per task side by side: every control step the policy is
evaluated ONCE on the stacked observations of all running envs (torch, ``no_grad``), then each env is
stepped with its own row of the action. An env that terminates (success or collision) keeps its last
state; the returned arrays are padded with it. Used to generate the Franka dataset with the expert
and to evaluate learners (online loss, path metrics).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from policies.robots.panda import ACCELERATION_LIMITS
from rmp_envs.franka.env import _OPTION_KEYS, SUCCESS_DISTANCE, FrankaObstacleEnv, sample_task
from rmp_envs.rollout import rmp_output_fn

__all__ = ["rollout", "tasks_for_protocol"]

_STACK_KEYS = ("q", "qd", "goal", "obstacles", "ee", "goal_distance", "obstacle_distance")


def tasks_for_protocol(
    seed: int, n: int, layout: str = "train", n_obstacles: int = 1
) -> list[dict[str, np.ndarray]]:
    """``n`` tasks from :func:`~rmp_envs.franka.env.sample_task`, deterministic in ``seed``.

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


def _stack(obs_list: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.stack([o[k] for o in obs_list]) for k in _STACK_KEYS}


def rollout(
    policy: Any,
    tasks: Sequence[dict[str, Any]],
    *,
    n_obstacles: int = 1,
    max_steps: int = 500,
    stop_on_done: bool = True,
    terminate_on_success: bool = True,
    env_kwargs: dict[str, Any] | None = None,
    action_bounds: str = "raise",
) -> dict[str, np.ndarray]:
    """Run ``policy`` on every task in lockstep.

    The envs of a finished rollout are kept for the next one with the same arguments
    (:data:`_POOL`), for tasks that give every reset option: each is reset to its task, which
    sets its whole state, so the results are those of new envs (a test).

    Args:
        policy: A :class:`~policies.base.BasePolicy` (batched torch dicts in, ``(B, 7)`` out). If it
            has ``evaluate`` (an RMP policy), the Lyapunov value ``V`` is recorded as well.
        tasks: Task dicts for ``env.reset(options=task)`` (e.g. from :func:`tasks_for_protocol`).
        n_obstacles: Cylinders per task (must match the tasks).
        max_steps: Step limit (500 = 10 s at the default 0.02 s control period).
        stop_on_done: Stop as soon as every env has terminated (otherwise run ``max_steps``; the
            padding is then the frozen last state).
        terminate_on_success: Passed to the envs (False: keep running after reaching the goal).
        env_kwargs: Further :class:`FrankaObstacleEnv` arguments.
        action_bounds: ``"raise"`` (the env refuses an out-of-bound action: experts, datasets) or
            ``"clip"`` (learner evaluation: clipped to the action space as stable-baselines3 does;
            the number of clipped steps per trajectory is returned as ``clipped``).

    Returns:
        Arrays padded to the longest episode ``T`` (frozen last state; ``action`` padded with 0),
        ``N = len(tasks)``:

        * ``q``, ``qd`` ``(N, T+1, 7)``; ``ee`` ``(N, T+1, 3)``; ``goal_distance``,
          ``min_clearance`` ``(N, T+1)`` (m); ``action`` ``(N, T, 7)`` (rad/s^2);
        * ``V`` ``(N, T+1)`` if the policy has ``evaluate``;
        * ``length`` ``(N,)`` steps taken; ``success``, ``collision``, ``torque_clipped_any`` ``(N,)``
          bool; ``time_to_goal`` ``(N,)`` s (first time within the success distance, ``inf`` if
          never); ``max_torque_ratio`` ``(N,)``; ``goal``, ``obstacles`` of the tasks; ``dt`` the
          control period (s); ``raw_action`` ``(N, T, 7)`` the policy's output before bound
          handling and ``clipped`` ``(N,)`` the count of clipped steps.
    """
    if action_bounds not in ("raise", "clip"):
        raise ValueError(f"action_bounds must be 'raise' or 'clip', got {action_bounds!r}")
    n = len(tasks)
    if n == 0:
        raise ValueError("rollout needs at least one task")

    def make() -> FrankaObstacleEnv:
        return FrankaObstacleEnv(
            n_obstacles=n_obstacles, terminate_on_success=terminate_on_success, **(env_kwargs or {})
        )

    key = _pool_key(
        {
            **(env_kwargs or {}),
            "n_obstacles": n_obstacles,
            "terminate_on_success": terminate_on_success,
        },
        tasks,
    )
    envs = _take_envs(key, n, make)
    try:
        return _rollout(policy, tasks, envs, max_steps, stop_on_done, action_bounds)
    finally:
        _give_back(key, envs)


#: Envs of finished rollouts, by their arguments, for the next rollout (creating one costs a
#: private MjModel copy, ~25 ms here: 0.2-0.3 s per evaluation of 8-20 tasks). Reused only for
#: tasks that give every reset option: reset then sets the whole state (obstacles and goal in the
#: model, ``mj_resetData``, q, qd), so a reused env steps exactly as a new one.
_POOL: dict[tuple, list[FrankaObstacleEnv]] = {}
_POOL_MAX = 24  # envs kept per key (a few MB each)


def _pool_key(kwargs: dict[str, Any], tasks: Sequence[dict[str, Any]]) -> tuple | None:
    """The pool key of envs made with ``kwargs``; ``None`` (new envs) where a task leaves a
    reset option to the env's random sampling or an argument is unhashable."""
    if not all(t.get(k) is not None for t in tasks for k in _OPTION_KEYS):
        return None
    try:
        key = tuple(sorted(kwargs.items()))
        hash(key)
    except TypeError:  # an unhashable argument (an array): new envs
        return None
    return key


def _take_envs(key: tuple | None, n: int, make) -> list[FrankaObstacleEnv]:
    free = _POOL.get(key, []) if key is not None else []
    envs = [free.pop() for _ in range(min(n, len(free)))]
    return envs + [make() for _ in range(n - len(envs))]


def _give_back(key: tuple | None, envs: list[FrankaObstacleEnv]) -> None:
    for env in envs:
        env.close()
    if key is not None:
        free = _POOL.setdefault(key, [])
        free.extend(envs[: max(0, _POOL_MAX - len(free))])


def _rollout(policy, tasks, envs, max_steps, stop_on_done, action_bounds) -> dict[str, np.ndarray]:
    """:func:`rollout` on the given envs (one per task)."""
    n = len(tasks)
    dt = envs[0].control_period
    # eager evaluate, not the lean path (rmp_envs.rollout.qdd_and_v_fn): the batch shrinks as
    # episodes end, and a recording per batch size costs more than the few steps it serves
    # (Franka evaluation: 5.1 s eager, 9.2 s recording 31 batch sizes)
    has_v = rmp_output_fn(policy) is not None
    obs = [env.reset(options=dict(task))[0] for env, task in zip(envs, tasks, strict=True)]

    T = max_steps
    q = np.zeros((n, T + 1, 7))
    qd = np.zeros((n, T + 1, 7))
    ee = np.zeros((n, T + 1, 3))
    gd = np.zeros((n, T + 1))
    mc = np.zeros((n, T + 1))
    act = np.zeros((n, T, 7))
    raw = np.zeros((n, T, 7))
    n_clipped = np.zeros(n, dtype=np.int64)
    limits = np.asarray(ACCELERATION_LIMITS, dtype=np.float64)
    V = np.zeros((n, T + 1))
    length = np.zeros(n, dtype=np.int64)
    success = np.zeros(n, dtype=bool)
    collision = np.zeros(n, dtype=bool)
    clipped = np.zeros(n, dtype=bool)
    ratio = np.zeros(n)
    returns = np.zeros(n)
    ttg = np.full(n, np.inf)
    alive = np.ones(n, dtype=bool)

    def record(t: int, idx: np.ndarray) -> None:
        for i in idx:
            o = obs[i]
            q[i, t], qd[i, t], ee[i, t] = o["q"], o["qd"], o["ee"]
            gd[i, t], mc[i, t] = o["goal_distance"][0], o["obstacle_distance"][0]
            if o["goal_distance"][0] < SUCCESS_DISTANCE and ttg[i] == np.inf:
                ttg[i] = t * dt

    record(0, np.arange(n))
    t_end = 0
    for t in range(T):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        batch = _stack([obs[i] for i in idx])
        with torch.inference_mode():
            if has_v:
                out = policy.evaluate(batch)
                a, v = out.qdd, out.V
                V[idx, t] = v.detach().cpu().double().numpy()
            else:
                a = policy(batch)
        a = a.detach().cpu().double().numpy()
        raw[idx, t] = a
        if action_bounds == "clip":
            if not np.isfinite(a).all():
                raise ValueError(
                    f"policy produced a non-finite action at step {t}: {a[~np.isfinite(a).all(-1)][0]}"
                )
            out_of = (np.abs(a) > limits).any(-1)
            n_clipped[idx] += out_of
            a = np.clip(a, -limits, limits)
        for row, i in enumerate(idx):
            o, reward, terminated, _, info = envs[i].step(a[row])
            obs[i] = o
            returns[i] += float(reward)
            act[i, t] = a[row]
            length[i] = t + 1
            success[i] |= info["is_success"]
            collision[i] |= info["collision"]
            clipped[i] |= info["torque_clipped"]
            ratio[i] = max(ratio[i], info["max_torque_ratio"])
            if terminated:
                alive[i] = False
        record(t + 1, idx)
        t_end = t + 1
        if stop_on_done and not alive.any():
            break
    # the final states' V (and padding with the frozen last state)
    if has_v:
        batch = _stack(obs)
        with torch.inference_mode():
            v_last = policy.evaluate(batch).V.detach().cpu().double().numpy()
        V[np.arange(n), length] = v_last
    T_out = t_end
    for i in range(n):
        L = length[i]
        for arr in (q, qd, ee, gd, mc, V):
            arr[i, L + 1 : T_out + 1] = arr[i, L]
    res = {
        "q": q[:, : T_out + 1],
        "qd": qd[:, : T_out + 1],
        "ee": ee[:, : T_out + 1],
        "goal_distance": gd[:, : T_out + 1],
        "min_clearance": mc[:, : T_out + 1],
        "action": act[:, :T_out],
        "raw_action": raw[:, :T_out],
        "clipped": n_clipped,
        "length": length,
        "success": success,
        "collision": collision,
        "time_to_goal": ttg,
        "torque_clipped_any": clipped,
        "max_torque_ratio": ratio,
        "returns": returns,
        "goal": np.stack([np.asarray(t["goal"], dtype=np.float64) for t in tasks]),
        "obstacles": np.stack(
            [np.asarray(t["obstacles"], dtype=np.float64).reshape(-1, 4) for t in tasks]
        ),
        "dt": np.float64(dt),
    }
    if has_v:
        res["V"] = V[:, : T_out + 1]
    return res


def batched_backend(policy, episodes, *, max_steps, action_bounds, record_V, env_kwargs, env_id):
    """Backend of :func:`rmp_envs.rollout.rollout` for FrankaObstacle (MuJoCo envs in lockstep)."""
    from rmp_envs.rollout import Rollout, episode_options

    kw = dict(env_kwargs)
    n_obstacles = kw.pop("n_obstacles", np.shape(episodes["obstacles"])[1])
    tasks = [episode_options(episodes, i) for i in range(len(episodes["q0"]))]
    if not record_V:
        policy = _NoEvaluate(policy)
    r = rollout(
        policy,
        tasks,
        n_obstacles=n_obstacles,
        max_steps=max_steps,
        env_kwargs=kw,
        action_bounds=action_bounds,
    )
    extras = {
        k: r[k]
        for k in ("ee", "goal_distance", "min_clearance", "time_to_goal", "max_torque_ratio")
    }
    extras["torque_clipped_any"] = r["torque_clipped_any"]
    return Rollout(
        q=r["q"],
        qd=r["qd"],
        action=r["action"],
        raw_action=r["raw_action"],
        V=r.get("V"),
        length=r["length"],
        success=r["success"],
        collision=r["collision"],
        clipped=r["clipped"],
        returns=r["returns"],
        action_bound=np.asarray(ACCELERATION_LIMITS, dtype=np.float64),
        dt=float(r["dt"]),
        extras=extras,
    )


class _NoEvaluate:
    """Hides ``evaluate`` (no ``V`` recorded): the policy is called as a plain module."""

    def __init__(self, policy):
        self._policy = policy

    def __call__(self, obs):
        return self._policy(obs)
