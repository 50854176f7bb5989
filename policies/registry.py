"""``make_policy(name, env_id, *, seed)``: the one factory of the benchmark's policies."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from policies.base import BasePolicy

__all__ = [
    "ENV_IDS",
    "POINT2D_ACTION_BOUND",
    "POLICY_NAMES",
    "action_bounds",
    "canonical_env_id",
    "make_policy",
]

POLICY_NAMES = ("expert", "rmpfusion", "mlp", "mlp-large")

POINT2D_ACTION_BOUND = 100.0
"""Per-axis acceleration bound (m/s^2) of the 2-D tasks' action box; the same number as
``rmp_envs.point2d.ACTION_BOUND`` (policies does not import rmp_envs; a test checks they agree)."""


@dataclass(frozen=True)
class _Task:
    env_id: str
    build_rmp: Callable[..., BasePolicy]
    obs_dims: dict[str, tuple[int, ...]]
    action_dim: int
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]


def _point2d(k: int, env_id: str) -> _Task:
    def build(name, seed=0, **kw):
        from policies.point2d import point2d_policy

        if kw:
            raise TypeError(f"unexpected arguments {sorted(kw)} for {env_id}")
        return point2d_policy(name, env_id, k, seed=seed)

    b = POINT2D_ACTION_BOUND
    obs_dims = {"q": (2,), "qd": (2,), "goal": (2,), "obstacles": (k, 3)}
    return _Task(env_id, build, obs_dims, 2, (-b, -b), (b, b))


def _franka(env_id: str) -> _Task:
    def build(name, seed=0, n_obstacles=1, **kw):
        from policies.franka import franka_policy

        return franka_policy(name, env_id, seed=seed, n_obstacles=n_obstacles, **kw)

    from policies.franka import OBS_DIMS
    from policies.panda import ACCELERATION_LIMITS

    limits = tuple(float(a) for a in ACCELERATION_LIMITS)
    return _Task(env_id, build, OBS_DIMS, 7, tuple(-a for a in limits), limits)


_TASKS: dict[str, Callable[[], _Task]] = {
    "rmp_envs/2d1level-v0": lambda: _point2d(1, "rmp_envs/2d1level-v0"),
    "rmp_envs/2d2level-v0": lambda: _point2d(2, "rmp_envs/2d2level-v0"),
    "rmp_envs/FrankaObstacle-v0": lambda: _franka("rmp_envs/FrankaObstacle-v0"),
}
ENV_IDS = tuple(_TASKS)
_SHORT = {e.split("/")[1].rsplit("-v", 1)[0]: e for e in ENV_IDS}


def canonical_env_id(env_id: str) -> str:
    """``"2d2level"`` / ``"rmp_envs/2d2level"`` / ``"rmp_envs/2d2level-v0"`` -> the full id."""
    if env_id in _TASKS:
        return env_id
    short = env_id.split("/")[-1].rsplit("-v", 1)[0]
    if short in _SHORT:
        return _SHORT[short]
    raise ValueError(f"unknown env id {env_id!r}; valid ids: {list(ENV_IDS)}")


def action_bounds(env_id: str) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
    """The action box ``(low, high)`` of a task (its env's ``action_space``), from the task spec.

    Args:
        env_id: A registered id or short name.

    Returns:
        ``(low, high)`` tuples of length ``action_dim`` (m/s^2 or rad/s^2), or ``None`` for an env
        id the package does not know (outside code's own tasks).
    """
    try:
        task = _TASKS[canonical_env_id(env_id)]()
    except ValueError:
        return None
    return task.action_low, task.action_high


def make_policy(name: str, env_id: str, *, seed: int = 0, **kwargs) -> BasePolicy:
    """Build a policy of the benchmark.

    Args:
        name: One of ``"expert"``, ``"rmpfusion"``, ``"mlp"``, ``"mlp-large"``.
        env_id: A registered id (``"rmp_envs/2d2level-v0"``) or its short name (``"2d2level"``).
        seed: Seed of the random initialisation of learnable parameters.
        **kwargs: Task options (e.g. ``n_obstacles`` for FrankaObstacle).

    Returns:
        A :class:`~policies.base.BasePolicy` (float32; ``.double()`` for float64).
    """
    if name not in POLICY_NAMES:
        raise ValueError(f"unknown policy name {name!r}; valid names: {list(POLICY_NAMES)}")
    task = _TASKS[canonical_env_id(env_id)]()
    if name in ("expert", "rmpfusion"):
        return task.build_rmp(name, seed=seed, **kwargs)
    from policies.mlp import MLPPolicy, matched_hidden

    return MLPPolicy(
        name,
        task.env_id,
        task.obs_dims,
        task.action_dim,
        hidden=matched_hidden(name, task, seed=seed, **kwargs),
        seed=seed,
        config={"seed": seed, **kwargs},
    )
