"""Figures of the Franka expert: ``python -m tools.studies.check_franka_expert``.

Prints, per task set, the expert's success and collision counts, the largest raw acceleration
relative to the env's bounds ``max |qdd_j| / ACCELERATION_LIMITS[j]`` per joint (over every step of
every rollout; the rollouts run with ``action_bounds="clip"`` only so that a violation is measured
instead of raised), how many tasks exceed a bound, torque saturation, the largest one-step rise of
the Lyapunov value ``V`` relative to ``V0``, and for each miss its final distance and the control
point closest to a cylinder.

Task sets (``--sets``; every rollout is one lockstep batch, :func:`rmp_envs.franka.vector.rollout_tasks`):

* ``protocol``: the dataset protocol, ``tasks_for_protocol(1000, 110, "train")`` and
  ``tasks_for_protocol(2000, 20, "test")``.
* ``fresh``: ``--n-fresh`` tasks drawn by ``FrankaObstacleEnv().reset(seed=s)`` with seeds
  ``--fresh-seed + i`` (by default 90000.., seeds the project never used), train layout.
* ``gen2`` / ``gen3``: the generalisation stage's tasks, ``tasks_for_protocol(3000 + n, 20, "test",
  n_obstacles=n)`` (:mod:`benchmarks.pipeline.generalize`).
* ``fresh2`` / ``fresh3``: ``--n-fresh-multi`` tasks per layout (train, test, random) from
  ``reset(seed=s)`` with n cylinders.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from tests.franka_tasks import SETS, task_sets

__all__ = ["main", "summarize"]


def summarize(r: dict, tasks: list[dict]) -> dict:
    """Figures of one :func:`~rmp_envs.franka.vector.rollout_tasks` result (clip mode)."""
    from policies.robots import panda
    from rmp_envs.franka.tasks import cylinder_clearance

    limits = np.asarray(panda.ACCELERATION_LIMITS)
    n = len(tasks)
    raw = r["raw_action"]
    mask = np.arange(raw.shape[1])[None, :] < r["length"][:, None]
    ratio = np.where(mask[..., None], np.abs(raw) / limits, 0.0)  # (N, T, 7)
    per_task = ratio.max(axis=(1, 2))
    V = r["V"]
    rises = np.array(
        [
            np.diff(V[i, : int(r["length"][i]) + 1]).max() / abs(V[i, 0]) if r["length"][i] else 0.0
            for i in range(n)
        ]
    )
    misses = []
    for i in np.flatnonzero(~r["success"]):
        L = int(r["length"][i])
        with torch.no_grad():
            points = panda.panda_fk(torch.as_tensor(r["q"][i, L])).points.numpy()[1:]
        clear = cylinder_clearance(points, np.asarray(panda.CONTROL_POINT_RADII), r["obstacles"][i])
        cp = int(np.argmin(clear.min(-1)))
        misses.append(
            {
                "task": int(i),
                "goal": r["goal"][i].tolist(),
                "final_distance": float(r["goal_distance"][i, L]),
                "min_clearance": float(r["min_clearance"][i].min()),
                "collision": bool(r["collision"][i]),
                "closest_point": f"cp{cp} (link {panda.CONTROL_POINT_LINKS[cp]})",
                "closest_clearance": float(clear[cp].min()),
            }
        )
    return {
        "n": n,
        "success": int(r["success"].sum()),
        "collision": int(r["collision"].sum()),
        "max_ratio_per_joint": ratio.max(axis=(0, 1)),
        "max_ratio": float(per_task.max()),
        "tasks_over_limit": int((per_task > 1.0).sum()),
        "torque_clipped": int(r["torque_clipped_any"].sum()),
        "max_torque_ratio": float(r["max_torque_ratio"].max()),
        "max_v_rise": float(rises.max()),
        "min_clearance": float(r["min_clearance"].min()),
        "misses": misses,
    }


def _print(name: str, n_obstacles: int, s: dict, seconds: float) -> None:
    joints = " ".join(f"{x:.2f}" for x in s["max_ratio_per_joint"])
    print(
        f"{name:9s} cylinders={n_obstacles} tasks={s['n']:4d} success={s['success']}/{s['n']} "
        f"({100 * s['success'] / s['n']:.1f} %) collisions={s['collision']} "
        f"max|qdd|/limit={s['max_ratio']:.3f} tasks_over_limit={s['tasks_over_limit']} "
        f"torque_clipped={s['torque_clipped']} (max tau ratio {s['max_torque_ratio']:.2f}) "
        f"max_V_rise/V0={s['max_v_rise']:.2e} min_clearance={s['min_clearance'] * 1e3:.1f} mm "
        f"[{seconds:.0f} s]"
    )
    print(f"{'':9s} per joint max|qdd_j|/limit_j: {joints}")
    for m in s["misses"]:
        goal = ", ".join(f"{v:.2f}" for v in m["goal"])
        print(
            f"{'':9s} miss task {m['task']}: goal ({goal}) m, final distance "
            f"{m['final_distance']:.3f} m, collision {m['collision']}; at the end "
            f"{m['closest_point']} is closest to a cylinder ({m['closest_clearance'] * 1e3:.1f} mm)"
        )


def main(argv: list[str] | None = None) -> dict[str, dict]:
    from policies import make_policy
    from rmp_envs.franka.vector import rollout_tasks as rollout

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sets", nargs="+", default=list(SETS), choices=SETS)
    ap.add_argument("--n-fresh", type=int, default=200)
    ap.add_argument("--n-fresh-multi", type=int, default=20, help="tasks per layout and n")
    ap.add_argument("--fresh-seed", type=int, default=90_000)
    ap.add_argument("--max-steps", type=int, default=500)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    results = {}
    sets = task_sets(args.sets, args.n_fresh, args.n_fresh_multi, args.fresh_seed)
    for name, (n_obstacles, tasks) in sets.items():
        expert = make_policy("expert", "rmp_envs/FrankaObstacle-v0", n_obstacles=n_obstacles)
        t0 = time.perf_counter()
        r = rollout(
            expert, tasks, n_obstacles=n_obstacles, max_steps=args.max_steps, action_bounds="clip"
        )
        s = summarize(r, tasks)
        _print(name, n_obstacles, s, time.perf_counter() - t0)
        results[name] = s
    return results


if __name__ == "__main__":
    main()
