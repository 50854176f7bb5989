"""How much V rises between control steps under the zero-order hold, and how that shrinks with dt.

RMPfusion's Theorem 2 gives ``dV/dt = -qd^T B qd <= 0`` for the continuous closed loop. The envs
hold each action for one control period (zero-order hold), so the sampled ``V(t_k)`` may rise a
little between steps: an integration error of the hold, which must shrink as the period shrinks.
``lyapunov_monotone`` allows a rise of that size and no more, per env
(:func:`benchmarks.protocol.evaluate.lyapunov_rtol`). This script measures, for the 2-D experts, an RMPfusion tree (any weights satisfy Theorem 2;
untrained seed 0 here, or ``--checkpoint`` files) and the Franka expert, the largest rise of ``V``
per control step relative to ``|V0|`` on fresh tasks at the benchmark's control period and at
shorter ones::

    python -m tools.studies.lyapunov_zoh [--scenes 200] [--franka-tasks 40] [--skip-franka]

A rise that falls with dt (ratio ~2 per halving for a first-order error, ~4 for second order) is
the hold's; one that stays as dt falls is a property of the policy or the plant (a kink of the
potential, a collision, torque saturation), not integration error.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time

import numpy as np
import torch

from tests.hold_error import max_rise_2d, tasks_2d

__all__ = ["main", "max_rise_franka"]


def max_rise_franka(
    policy, tasks, dt: float, horizon_s: float = 10.0
) -> tuple[np.ndarray, np.ndarray]:
    """Per task: the largest relative rise of V per control step at period ``dt``, and collisions.

    The MuJoCo plant of :class:`rmp_envs.franka.env.FrankaObstacleEnv` with
    ``control_period=dt`` (a multiple of its 2 ms timestep), via
    :func:`rmp_envs.franka.vector.rollout_tasks` (actions clipped to the acceleration limits).
    """
    from benchmarks.protocol.evaluate import lyapunov_stats
    from rmp_envs.franka.vector import rollout_tasks as rollout

    r = rollout(
        policy,
        tasks,
        n_obstacles=np.asarray(tasks[0]["obstacles"]).reshape(-1, 4).shape[0],
        max_steps=round(horizon_s / dt),
        env_kwargs={"control_period": dt},
        action_bounds="clip",
    )
    _, rises = lyapunov_stats(r["V"], r["length"])
    return rises, r["collision"]


def _report(
    env: str,
    method: str,
    period: float,
    measure,
    tasks,
    select,
    allowance: float,
    shorter=(2, 4, 8),
) -> None:
    """Print the distribution at the control period, then the worst tasks at shorter periods."""
    rises = measure(tasks, period)
    pct = 100 * np.percentile(rises, [50, 99, 100])
    print(
        f"| {env} | {method} | {len(rises)} | {period * 1e3:g} | {pct[0]:.4f} | {pct[1]:.4f} | "
        f"{pct[2]:.4f} | {100 * float(np.mean(rises > allowance)):.2f} | {100 * allowance:g} |",
        flush=True,
    )
    worst = np.argsort(rises)[-8:][::-1]
    line = [f"{period * 1e3:g} ms: " + " ".join(f"{100 * x:.3f}" for x in rises[worst])]
    for k in shorter:
        sub = measure(select(tasks, worst), period / k)
        line.append(f"{period / k * 1e3:g} ms: " + " ".join(f"{100 * x:.3f}" for x in sub))
    print(f"|  | worst {len(worst)}, % at " + "; ".join(line) + " | | | | | | | |", flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.studies.lyapunov_zoh", description=__doc__)
    p.add_argument("--scenes", type=int, default=200, help="2-D scenes (15 starts each; seed 7)")
    p.add_argument(
        "--franka-tasks", type=int, default=40, help="Franka tasks per layout (train, test)"
    )
    p.add_argument("--skip-franka", action="store_true")
    p.add_argument(
        "--checkpoint", nargs="*", default=[], help="trained RMP policy files to measure as well"
    )
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    from benchmarks.protocol.evaluate import lyapunov_rtol
    from policies import make_policy
    from policies.files import load_policy
    from rmp_envs import point2d as P

    print(
        "largest rise of V per control step, % of |V0| (percentiles over tasks), share of rollouts "
        "above the env's allowance (benchmarks.protocol.evaluate.lyapunov_rtol); then the worst 8 tasks "
        "again at shorter periods, worst first (a hold error falls with the period)"
    )
    print("\n| env | method | tasks | dt ms | median % | p99 % | max % | % above | allowance % |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    t0 = time.perf_counter()
    loaded = [load_policy(c) for c in args.checkpoint]
    pick = lambda tasks, idx: tuple(x[idx] for x in tasks)  # noqa: E731
    for env, k in (("2d1level", 1), ("2d2level", 2)):
        env_id = f"rmp_envs/{env}-v0"
        tasks = tasks_2d(k, args.scenes, 15, seed=7)
        methods = [("expert", make_policy("expert", env))]
        methods.append(("rmpfusion (untrained, seed 0)", make_policy("rmpfusion", env, seed=0)))
        methods += [
            (f"{pol.name} ({c})", pol)
            for c, pol in zip(args.checkpoint, loaded, strict=True)
            if pol.env_id == env_id and hasattr(pol, "evaluate")
        ]
        for name, pol in methods:
            measure = functools.partial(_measure_2d, pol)
            _report(env, name, P.DT, measure, tasks, pick, lyapunov_rtol(env_id))
    if not args.skip_franka:
        from rmp_envs.franka.tasks import tasks_for_protocol

        expert = make_policy("expert", "FrankaObstacle")
        measure = lambda ts, dt: max_rise_franka(expert, ts, dt)[0]  # noqa: E731
        for layout, seed in (("train", 2025), ("test", 2026)):
            _report(
                f"FrankaObstacle ({layout} layout)", "expert", 0.02, measure,
                tasks_for_protocol(seed, args.franka_tasks, layout),
                lambda ts, idx: [ts[i] for i in idx], lyapunov_rtol("rmp_envs/FrankaObstacle-v0"),
                shorter=(2, 5),
            )  # fmt: skip
    print(f"\n({time.perf_counter() - t0:.0f} s)")
    return 0


def _measure_2d(policy, tasks, dt: float) -> np.ndarray:
    return max_rise_2d(policy, tasks, dt)


if __name__ == "__main__":
    sys.exit(main())
