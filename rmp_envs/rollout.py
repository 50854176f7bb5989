"""The one batched rollout engine of the package: ``rollout(policy, env_id, episodes)``.

Every consumer (dataset generation, evaluation, generalisation, fine-tuning evaluation, plots) rolls
policies out through :func:`rollout`; it returns one :class:`Rollout` type with one option name
(``action_bounds``) for every env. Per env id, a *backend* does the stepping:

- a batched backend registered with :func:`register_backend` (the package's envs: their native
  vector envs, ``autoreset_mode=DISABLED``, stepped by :func:`vector_rollout`; the 2-D envs' policy
  in float64), step for step equal to ``gym.make`` (tests check it);
- otherwise the generic backend: ``gym.make(env_id, **env_kwargs)`` envs in lockstep, the policy
  evaluated once per step on the stacked observations. Any env whose ``reset(options=...)`` takes
  ``q, qd, goal, obstacles`` works without registration.

Episodes are a dict of per-episode arrays ``q0 (N, n), qd0 (N, n), goal (N, ...), obstacles
(N, K, ...)`` (what :meth:`benchmarks.protocol.datasets.Dataset.episodes` returns).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

__all__ = [
    "Rollout",
    "episode_options",
    "qdd_and_v_fn",
    "register_backend",
    "rmp_output_fn",
    "rollout",
    "vector_rollout",
]


@dataclass(frozen=True)
class Rollout:
    """``N`` trajectories padded to ``T`` steps (after termination the last state is repeated).

    Attributes:
        q, qd: ``(N, T + 1, n)`` states.
        action: ``(N, T, n)`` applied actions (0 after termination).
        raw_action: ``(N, T, n)`` the policy's actions before bound handling.
        V: ``(N, T + 1)`` Lyapunov values of RMP policies (``record_V``), else ``None``.
        length: ``(N,)`` steps taken.
        success, collision: ``(N,)`` termination reasons; ``collision`` includes leaving the
            workspace (2-D ``out_of_bounds``).
        clipped: ``(N,)`` steps whose raw action left the action bounds.
        returns: ``(N,)`` the env reward summed over the episode.
        action_bound: ``(n,)`` half-widths of the (symmetric) action space.
        dt: Control period (s).
        extras: Env-specific arrays (FrankaObstacle: ``ee (N, T+1, 3)``, ``goal_distance``,
            ``min_clearance (N, T+1)``, ``time_to_goal (N,)``; 2-D: ``out_of_bounds (N,)``).
    """

    q: np.ndarray
    qd: np.ndarray
    action: np.ndarray
    raw_action: np.ndarray
    V: np.ndarray | None
    length: np.ndarray
    success: np.ndarray
    collision: np.ndarray
    clipped: np.ndarray
    returns: np.ndarray
    action_bound: np.ndarray
    dt: float
    extras: dict[str, np.ndarray] = field(default_factory=dict)

    def take(self, index: np.ndarray) -> Rollout:
        """The trajectories ``index`` (an integer or boolean array over ``N``)."""
        per = ("q", "qd", "action", "raw_action", "length", "success", "collision", "clipped")
        kw = {f: getattr(self, f)[index] for f in (*per, "returns")}
        return Rollout(
            **kw,
            V=None if self.V is None else self.V[index],
            action_bound=self.action_bound,
            dt=self.dt,
            extras={k: v[index] for k, v in self.extras.items()},
        )


Backend = Callable[..., Rollout]
_BACKENDS: dict[str, Backend | str] = {}


def register_backend(env_id: str, backend: Backend | str) -> None:
    """Register a batched backend for ``env_id`` (a callable or a ``"module:function"`` string).

    The backend is called as ``backend(policy, episodes, max_steps=, action_bounds=, record_V=,
    env_kwargs=)`` and returns a :class:`Rollout`.
    """
    _BACKENDS[env_id] = backend


def _backend(env_id: str) -> Backend:
    from rmp_envs import ROLLOUT_BACKENDS

    b = _BACKENDS.get(env_id) or ROLLOUT_BACKENDS.get(env_id) or _gym_lockstep
    if isinstance(b, str):
        import importlib

        mod, _, fn = b.partition(":")
        b = getattr(importlib.import_module(mod), fn)
        _BACKENDS[env_id] = b
    return b


def episode_options(episodes: Mapping[str, np.ndarray], i: int) -> dict[str, np.ndarray]:
    """``env.reset(options=...)`` replaying episode ``i``."""
    return {
        "q": episodes["q0"][i],
        "qd": episodes["qd0"][i],
        "goal": episodes["goal"][i],
        "obstacles": episodes["obstacles"][i],
    }


def _check_bounds(action_bounds: str) -> None:
    if action_bounds not in ("raise", "clip"):
        raise ValueError(f"action_bounds must be 'raise' or 'clip', got {action_bounds!r}")


def rollout(
    policy: Any,
    env_id: str,
    episodes: Mapping[str, np.ndarray],
    *,
    max_steps: int = 0,
    action_bounds: str = "raise",
    record_V: bool = True,
    env_kwargs: Mapping[str, Any] | None = None,
    backend: str | None = None,
) -> Rollout:
    """Roll ``policy`` out from every episode's task and initial state.

    Args:
        policy: A torch module mapping batched observation tensors to ``(B, n)`` (its ``act`` is
            used when it has one); with ``evaluate`` (an RMP policy) ``V`` is recorded.
        env_id: A registered gymnasium id.
        episodes: ``q0, qd0, goal, obstacles`` per episode (batch first).
        max_steps: Horizon; 0: the env's registered ``max_episode_steps``.
        action_bounds: ``"raise"`` (as the env does: experts, dataset generation) or ``"clip"``
            (learner evaluation: clipped to the action space as stable-baselines3 does; counted in
            ``clipped``).
        record_V: Record the Lyapunov value of RMP policies.
        env_kwargs: Arguments of the env (``gym.make(env_id, **env_kwargs)``).
        backend: ``None`` (the env's batched backend if one is registered) or ``"gym"`` (force the
            generic ``gym.make`` lockstep backend, e.g. to cross-check a batched one).
    """
    _check_bounds(action_bounds)
    if len(episodes["q0"]) == 0:
        raise ValueError("rollout needs at least one episode")
    if not max_steps:
        import gymnasium as gym

        max_steps = int(gym.spec(env_id).max_episode_steps or 1000)
    if not hasattr(policy, "act"):
        policy = _PlainModule(policy)
    if backend not in (None, "gym"):
        raise ValueError(f"backend must be None or 'gym', got {backend!r}")
    fn = _gym_lockstep if backend == "gym" else _backend(env_id)
    return fn(
        policy,
        episodes,
        max_steps=int(max_steps),
        action_bounds=action_bounds,
        record_V=record_V,
        env_kwargs=dict(env_kwargs or {}),
        env_id=env_id,
    )


class _PlainModule(torch.nn.Module):
    """A module without ``act`` (an outside policy): ``act`` = ``forward`` on batched tensors."""

    def __init__(self, module: torch.nn.Module):
        super().__init__()
        self.module = module
        self.name = type(module).__name__

    @property
    def dtype(self) -> torch.dtype:
        p = next(iter(self.module.parameters()), None)
        return p.dtype if p is not None else getattr(self.module, "dtype", torch.float32)

    def act(self, obs):
        return self.module(obs)

    def forward(self, obs):
        t = {k: torch.as_tensor(v, dtype=self.dtype) for k, v in obs.items()}
        return self.module(t)


def rmp_output_fn(policy, record_V: bool = True):
    """The one test for "an RMP policy": its ``evaluate(obs)`` (an output with ``.qdd`` and the
    Lyapunov value ``.V``), or ``None`` for any other policy (or when ``record_V`` is off)."""
    evaluate = getattr(policy, "evaluate", None) if record_V else None
    return evaluate if callable(evaluate) else None


def qdd_and_v_fn(policy, record_V: bool = True):
    """What a fixed-batch rollout that records ``V`` calls per step: ``obs -> (qdd, V)`` of an
    RMP policy (:func:`rmp_output_fn`; its ``act_and_lyapunov`` where it has one: ``evaluate``'s
    ``qdd`` and ``V``, compiled after ``compile()``), or ``None`` for any other policy (or when
    ``record_V`` is off)."""
    evaluate = rmp_output_fn(policy, record_V)
    if evaluate is None:
        return None
    fast = getattr(policy, "act_and_lyapunov", None)
    if callable(fast):
        return fast

    def qdd_v(obs):
        out = evaluate(obs)
        return out.qdd, out.V

    return qdd_v


def _act(policy, obs: dict[str, torch.Tensor], record_V: bool):
    qdd_v = qdd_and_v_fn(policy, record_V)
    if qdd_v is not None:
        return qdd_v(obs)
    act = getattr(policy, "act", None)
    return (act(obs) if act is not None else policy(obs)), None


def _executed(policy, raw, low, high, alive, clipped, action_bounds: str) -> np.ndarray:
    """The action the envs execute for the policy's ``raw (N, n)``: checked against the box
    (``"raise"``) or clipped into it (``"clip"``, counted in ``clipped`` in place); 0 for
    ended episodes. A non-finite action always raises."""
    a = raw.copy()
    bad = ((a < low) | (a > high) | ~np.isfinite(a)).any(-1) & alive
    if bad.any():
        if action_bounds == "raise" or not np.isfinite(a[bad]).all():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"policy {getattr(policy, 'name', type(policy).__name__)!r} produced "
                f"action {a[i]} at episode {i}, outside the action space (or "
                "non-finite); use action_bounds='clip' to evaluate a learner"
            )
        clipped += bad
        a = np.clip(a, low, high)
    a[~alive] = 0.0
    return a


def _gym_lockstep(
    policy, episodes, *, max_steps, action_bounds, record_V, env_kwargs, env_id
) -> Rollout:
    """Generic backend: ``gym.make`` envs in lockstep, one batched policy call per step."""
    import gymnasium as gym

    n = len(episodes["q0"])
    envs = [gym.make(env_id, max_episode_steps=max_steps, **env_kwargs) for _ in range(n)]
    space = envs[0].action_space
    low, high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)
    dt = float(getattr(envs[0].unwrapped, "dt", getattr(envs[0].unwrapped, "control_period", 0)))
    dtype = getattr(policy, "dtype", torch.float32)
    obs = [e.reset(options=episode_options(episodes, i))[0] for i, e in enumerate(envs)]
    alive = np.ones(n, bool)
    length = np.zeros(n, np.int64)
    success, collision = np.zeros(n, bool), np.zeros(n, bool)
    clipped = np.zeros(n, np.int64)
    returns = np.zeros(n)
    qs, qds, acts, raws, Vs = [], [], [], [], []

    def stacked():
        return {k: torch.as_tensor(np.stack([o[k] for o in obs]), dtype=dtype) for k in obs[0]}

    try:
        with torch.inference_mode():
            for _ in range(max_steps):
                qs.append(np.stack([o["q"] for o in obs]).astype(np.float64))
                qds.append(np.stack([o["qd"] for o in obs]).astype(np.float64))
                a_t, v_t = _act(policy, stacked(), record_V)
                if v_t is not None:
                    Vs.append(v_t.double().numpy())
                raws.append(a_t.double().numpy().copy())
                a = _executed(policy, raws[-1], low, high, alive, clipped, action_bounds)
                acts.append(a)
                for i in np.flatnonzero(alive):
                    o, rew, term, trunc, info = envs[i].step(a[i])
                    obs[i] = o
                    returns[i] += float(rew)
                    length[i] += 1
                    success[i] |= bool(info.get("is_success", False))
                    collision[i] |= bool(info.get("collision", False)) or bool(
                        info.get("out_of_bounds", False)
                    )
                    alive[i] = not (term or trunc)
                if not alive.any():
                    break
            qs.append(np.stack([o["q"] for o in obs]).astype(np.float64))
            qds.append(np.stack([o["qd"] for o in obs]).astype(np.float64))
            if Vs:
                Vs.append(_act(policy, stacked(), record_V)[1].double().numpy())
    finally:
        for e in envs:
            e.close()
    q, qd = np.stack(qs, 1), np.stack(qds, 1)
    idx = np.minimum(np.arange(q.shape[1])[None, :], length[:, None])
    q = np.take_along_axis(q, idx[..., None], 1)
    qd = np.take_along_axis(qd, idx[..., None], 1)
    V = np.take_along_axis(np.stack(Vs, 1), idx, 1) if Vs else None
    return Rollout(
        q=q,
        qd=qd,
        action=np.stack(acts, 1),
        raw_action=np.stack(raws, 1),
        V=V,
        length=length,
        success=success,
        collision=collision,
        clipped=clipped,
        returns=returns,
        action_bound=np.maximum(np.abs(low), np.abs(high)),
        dt=dt,
    )


def _episode_options_batch(episodes: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Vector-env ``reset`` options ``(N, ...)`` of the episodes."""
    return {
        "q": np.asarray(episodes["q0"]),
        "qd": np.asarray(episodes["qd0"]),
        "goal": np.asarray(episodes["goal"]),
        "obstacles": np.asarray(episodes["obstacles"]),
    }


def vector_rollout(
    policy,
    venv,
    episodes: Mapping[str, np.ndarray],
    *,
    max_steps: int,
    action_bounds: str = "raise",
    record_V: bool = True,
    dtype: torch.dtype | None = None,
    extras: Callable[[dict[str, np.ndarray], dict[str, np.ndarray], float], dict] | None = None,
) -> Rollout:
    """Roll ``policy`` out on a native vector env, one env per episode, one policy call per step.

    Args:
        policy: A module with ``act`` (and ``evaluate`` for ``V``), see :func:`rollout`.
        venv: A :class:`rmp_envs.vector.BatchedVectorEnv` with ``num_envs = N`` episodes,
            ``autoreset_mode=DISABLED`` (an ended env holds its last state) and
            ``max_episode_steps >= max_steps``.
        episodes: ``q0, qd0, goal, obstacles`` ``(N, ...)``.
        max_steps: Horizon.
        action_bounds: ``"raise"`` or ``"clip"`` (see :func:`rollout`).
        record_V: Record the Lyapunov value of RMP policies.
        dtype: The policy's dtype for the rollout (restored afterwards); ``None``: its own.
        extras: ``(obs_history, info_history, dt) -> Rollout.extras``; histories are
            ``(N, T + 1, ...)`` per key (step 0: the reset), frozen after each episode's end.

    Returns:
        :class:`Rollout`.
    """
    from gymnasium.vector import AutoresetMode

    if venv.metadata.get("autoreset_mode") != AutoresetMode.DISABLED:
        raise ValueError("vector_rollout needs a vector env made with autoreset_mode=DISABLED")
    n = venv.num_envs
    space = venv.single_action_space
    low, high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)
    prev_dtype = getattr(policy, "dtype", None)
    if dtype is not None:
        policy.to(dtype)
    pdtype = getattr(policy, "dtype", torch.float32)
    obs, info = venv.reset(options=_episode_options_batch(episodes))
    obs_hist = {k: [v] for k, v in obs.items()}
    info_hist = {k: [v] for k, v in info.items() if not k.startswith("_")}
    alive = np.ones(n, bool)
    length = np.zeros(n, np.int64)
    success, collision = np.zeros(n, bool), np.zeros(n, bool)
    clipped = np.zeros(n, np.int64)
    returns = np.zeros(n)
    acts, raws, Vs = [], [], []

    def tensors(o):
        return {k: torch.as_tensor(v, dtype=pdtype) for k, v in o.items()}

    try:
        with torch.inference_mode():
            for _ in range(max_steps):
                a_t, v_t = _act(policy, tensors(obs), record_V)
                if v_t is not None:
                    Vs.append(v_t.double().numpy())
                raws.append(a_t.double().numpy().copy())
                a = _executed(policy, raws[-1], low, high, alive, clipped, action_bounds)
                acts.append(a)
                obs, rew, term, trunc, info = venv.step(a)  # float64: no float32 round trip
                returns += np.where(alive, rew, 0.0)
                length += alive
                success |= info["is_success"] & alive
                collision |= (info["collision"] | info.get("out_of_bounds", False)) & alive
                alive &= ~(term | trunc)
                for k, v in obs.items():
                    obs_hist[k].append(v)
                for k in info_hist:
                    info_hist[k].append(info[k])
                if not alive.any():
                    break
            if Vs:
                Vs.append(_act(policy, tensors(obs), record_V)[1].double().numpy())
    finally:
        if dtype is not None and prev_dtype is not None:
            policy.to(prev_dtype)
        venv.close()
    obs_h = {k: np.stack(v, 1) for k, v in obs_hist.items()}
    info_h = {k: np.stack(v, 1) for k, v in info_hist.items()}
    V = None
    if Vs:
        idx = np.minimum(np.arange(len(Vs))[None, :], length[:, None])
        V = np.take_along_axis(np.stack(Vs, 1), idx, 1)
    return Rollout(
        q=obs_h["q"].astype(np.float64),
        qd=obs_h["qd"].astype(np.float64),
        action=np.stack(acts, 1),
        raw_action=np.stack(raws, 1),
        V=V,
        length=length,
        success=success,
        collision=collision,
        clipped=clipped,
        returns=returns,
        action_bound=np.maximum(np.abs(low), np.abs(high)),
        dt=float(venv.dt),
        extras={} if extras is None else extras(obs_h, info_h, float(venv.dt)),
    )
