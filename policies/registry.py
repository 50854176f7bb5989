"""``make_policy(name, env_id, *, seed)``: the one factory of the benchmark's policies."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from policies.base import BasePolicy

__all__ = [
    "ENV_IDS",
    "POLICY_NAMES",
    "TaskInfo",
    "action_bounds",
    "canonical_env_id",
    "make_policy",
    "register_task",
    "short_name",
    "task_info",
]

POLICY_NAMES = ("expert", "rmpfusion", "mlp", "mlp-large", "mlp-ego", "rmpflow")


@dataclass(frozen=True)
class TaskInfo:
    """What the policies layer knows of a task (one registration per env id).

    Attributes:
        env_id: The gymnasium id.
        build_rmp: ``build_rmp(name, seed=..., **kwargs)`` -> the expert (``"expert"``) or the
            RMPfusion learner (``"rmpfusion"``) with the task's tree and observation adapter.
        obs_dims: Observation key -> shape of one observation.
        action_dim: Acceleration dimension.
        action_low, action_high: The env's action box (``predict`` clips to it), or ``None``
            for a task without bounds.
    """

    env_id: str
    build_rmp: Callable[..., BasePolicy]
    obs_dims: dict[str, tuple[int, ...]]
    action_dim: int
    action_low: tuple[float, ...] | None = None
    action_high: tuple[float, ...] | None = None


def _point2d(k: int, env_id: str) -> TaskInfo:
    def build(name, seed=0, **kw):
        from policies.tasks.point2d import point2d_policy

        if kw:
            raise TypeError(f"unexpected arguments {sorted(kw)} for {env_id}")
        return point2d_policy(name, env_id, k, seed=seed)

    from policies.tasks.point2d import ACTION_BOUND as b

    obs_dims = {"q": (2,), "qd": (2,), "goal": (2,), "obstacles": (k, 3)}
    return TaskInfo(env_id, build, obs_dims, 2, (-b, -b), (b, b))


def _franka(env_id: str) -> TaskInfo:
    def build(name, seed=0, n_obstacles=1, **kw):
        from policies.tasks.franka import franka_policy

        return franka_policy(name, env_id, seed=seed, n_obstacles=n_obstacles, **kw)

    from policies.robots.panda import ACCELERATION_LIMITS
    from policies.tasks.franka import OBS_DIMS

    limits = tuple(float(a) for a in ACCELERATION_LIMITS)
    return TaskInfo(env_id, build, OBS_DIMS, 7, tuple(-a for a in limits), limits)


_TASKS: dict[str, Callable[[], TaskInfo]] = {}
_SHORT: dict[str, str] = {}


def short_name(env_id: str) -> str:
    """``"rmp_envs/2d2level-v0"`` -> ``"2d2level"`` (the leaderboard's ``env``)."""
    return env_id.split("/")[-1].rsplit("-v", 1)[0]


def register_task(env_id: str, task: Callable[[], TaskInfo], *, overwrite: bool = False) -> None:
    """Register a task of the policies layer (its trees, observation adapter, action size).

    Args:
        env_id: Full gymnasium id (``"ns/name-v0"``).
        task: A zero-argument callable returning the :class:`TaskInfo` (called lazily, so the
            tree-building module is imported only when the task is used).
        overwrite: Replace an existing registration.

    Raises:
        ValueError: ``env_id`` (or its short name) is already registered.
    """
    short = short_name(env_id)
    if not overwrite and (env_id in _TASKS or _SHORT.get(short, env_id) != env_id):
        raise ValueError(f"task {env_id!r} (short name {short!r}) is already registered")
    _TASKS[env_id] = task
    _SHORT[short] = env_id


def task_info(env_id: str) -> TaskInfo:
    """The :class:`TaskInfo` of a registered id or short name."""
    return _TASKS[canonical_env_id(env_id)]()


register_task("rmp_envs/2d1level-v0", lambda: _point2d(1, "rmp_envs/2d1level-v0"))
register_task("rmp_envs/2d2level-v0", lambda: _point2d(2, "rmp_envs/2d2level-v0"))
register_task("rmp_envs/FrankaObstacle-v0", lambda: _franka("rmp_envs/FrankaObstacle-v0"))
ENV_IDS = tuple(_TASKS)


def canonical_env_id(env_id: str) -> str:
    """``"2d2level"`` / ``"rmp_envs/2d2level"`` / ``"rmp_envs/2d2level-v0"`` -> the full id."""
    if env_id in _TASKS:
        return env_id
    short = short_name(env_id)
    if short in _SHORT:
        return _SHORT[short]
    raise ValueError(f"unknown env id {env_id!r}; valid ids: {list(_TASKS)}")


def action_bounds(env_id: str) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
    """The action box ``(low, high)`` of a task (its env's ``action_space``), from the task spec.

    Args:
        env_id: A registered id or short name.

    Returns:
        ``(low, high)`` tuples of length ``action_dim`` (m/s^2 or rad/s^2), or ``None`` for an env
        id the package does not know (outside code's own tasks).
    """
    try:
        task = task_info(env_id)
    except ValueError:
        return None
    if task.action_low is None or task.action_high is None:
        return None
    return task.action_low, task.action_high


def make_policy(
    name: str, env_id: str, *, seed: int = 0, preset: str | None = None, **kwargs
) -> BasePolicy:
    """Build a policy of the benchmark.

    Args:
        name: One of ``"expert"``, ``"rmpfusion"``, ``"rmpflow"`` (the learner's tree with every
            weight the constant 1: RMPflow; 2-D tasks), ``"mlp"``, ``"mlp-large"``, ``"mlp-ego"``
            (``mlp``'s budget in the goal-aligned frame; planar tasks).
        env_id: A registered id (``"rmp_envs/2d2level-v0"``) or its short name (``"2d2level"``).
        seed: Seed of the random initialisation of learnable parameters.
        preset: MLP baselines only: the hyper-parameter preset (:mod:`policies.mlp_presets`;
            default and only ``"v2"``, the tuned one).
        **kwargs: Task options (e.g. ``n_obstacles`` for FrankaObstacle).

    Returns:
        A :class:`~policies.base.BasePolicy` (float32; ``.double()`` for float64).
    """
    if name not in POLICY_NAMES:
        raise ValueError(f"unknown policy name {name!r}; valid names: {list(POLICY_NAMES)}")
    task = _TASKS[canonical_env_id(env_id)]()
    if name in ("expert", "rmpfusion", "rmpflow"):
        if preset is not None:
            raise ValueError(f"preset applies to the MLP baselines only, not to {name!r}")
        return task.build_rmp(name, seed=seed, **kwargs)
    from policies.mlp import build_mlp
    from policies.mlp_presets import DEFAULT_PRESET, get_preset

    preset = preset or DEFAULT_PRESET
    setting = get_preset(preset, short_name(task.env_id), name)
    policy = build_mlp(name, task, seed=seed, preset=preset, setting=setting, **kwargs)
    if task.action_low is not None and task.action_high is not None:
        policy.set_action_bounds(task.action_low, task.action_high)
    return policy
