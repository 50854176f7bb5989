"""Franka task sets of the expert checks (tests/test_franka_expert.py, tools/studies).

* ``protocol``: the dataset protocol, ``tasks_for_protocol(1000, 110, "train")`` and
  ``tasks_for_protocol(2000, 20, "test")``.
* ``fresh``: ``n_fresh`` tasks drawn by ``FrankaObstacleEnv().reset(seed=s)`` with seeds
  ``fresh_seed + i`` (by default 90000.., seeds the protocol never uses), train layout.
* ``gen2`` / ``gen3``: the generalisation stage's tasks, ``tasks_for_protocol(3000 + n, 20, "test",
  n_obstacles=n)``.
* ``fresh2`` / ``fresh3``: ``n_fresh_multi`` tasks per layout (train, test, random) from
  ``reset(seed=s)`` with n cylinders.
"""

from __future__ import annotations

__all__ = ["SETS", "fresh_tasks", "task_sets"]

SETS = ("protocol", "fresh", "gen2", "gen3", "fresh2", "fresh3")


def fresh_tasks(seed: int, n: int, n_obstacles: int = 1, layout: str = "train") -> list[dict]:
    """``n`` tasks as ``FrankaObstacleEnv(n_obstacles, layout).reset(seed=seed + i)`` draws them."""
    from rmp_envs.franka.env import FrankaObstacleEnv

    env = FrankaObstacleEnv(n_obstacles=n_obstacles, layout=layout)
    tasks = []
    for i in range(n):
        obs, _ = env.reset(seed=seed + i)
        tasks.append({k: obs[k].copy() for k in ("q", "qd", "goal", "obstacles")})
    env.close()
    return tasks


def task_sets(
    names: list[str], n_fresh: int = 200, n_fresh_multi: int = 20, fresh_seed: int = 90_000
) -> dict[str, tuple[int, list[dict]]]:
    """Name -> ``(n_obstacles, tasks)`` for the sets of the module docstring."""
    from rmp_envs.franka.tasks import tasks_for_protocol

    out: dict[str, tuple[int, list[dict]]] = {}
    for name in names:
        if name == "protocol":
            tasks = tasks_for_protocol(1000, 110, "train") + tasks_for_protocol(2000, 20, "test")
            out[name] = (1, tasks)
        elif name == "fresh":
            out[name] = (1, fresh_tasks(fresh_seed, n_fresh))
        elif name in ("gen2", "gen3"):
            n = int(name[-1])
            out[name] = (n, tasks_for_protocol(3000 + n, 20, "test", n_obstacles=n))
        elif name in ("fresh2", "fresh3"):
            n = int(name[-1])
            tasks = []
            for j, layout in enumerate(("train", "test", "random")):
                tasks += fresh_tasks(fresh_seed + 1000 * (n + 3 * j), n_fresh_multi, n, layout)
            out[name] = (n, tasks)
        else:
            raise ValueError(f"unknown task set {name!r}; choose from {SETS}")
    return out
