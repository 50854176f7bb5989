"""Speed of the Franka task: ``python -m benchmarks.bench_franka``.

Prints env steps per second through :class:`FrankaObstacleEnv` (random actions within the bounds),
the expert RMP-tree*'s latency for one state and its throughput (states/s) at batch 100 and 10,000
(float32, eager, ``no_grad``, one torch thread unless ``--threads``), and the wall time of lockstep
expert rollouts (:func:`rmp_envs.franka.rollout.rollout`, 10 s episodes).
"""

from __future__ import annotations

import argparse
import statistics
import time


def bench_env_steps(
    n_steps: int = 1000, repeats: int = 5, n_obstacles: int = 1, seed: int = 0
) -> dict[str, float]:
    """Env steps/s of ``FrankaObstacleEnv`` under uniform random actions within the bounds.

    Args:
        n_steps: steps per repeat (the env is reset whenever an episode ends; resets are timed too).
        repeats: number of timed repeats; the median is reported.
        n_obstacles: obstacles in the task.
        seed: seed of the env and of the action sampler.

    Returns:
        ``{"steps_per_s": median, "min": ..., "max": ..., "sim_seconds_per_s": ...}``.
    """
    import numpy as np

    from rmp_envs.franka.env import FrankaObstacleEnv

    env = FrankaObstacleEnv(n_obstacles=n_obstacles, layout="random")
    env.action_space.seed(seed)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    # a fixed pool of random actions (scaled so that episodes are not all collisions at once)
    actions = (
        rng.uniform(-1.0, 1.0, (n_steps, 7)) * 0.3 * env.action_space.high.astype(np.float64)
    ).astype(np.float32)
    rates = []
    for _ in range(repeats):
        env.reset()
        start = time.perf_counter()
        for a in actions:
            _, _, terminated, _, _ = env.step(a)
            if terminated:
                env.reset()
        rates.append(n_steps / (time.perf_counter() - start))
    env.close()
    median = statistics.median(rates)
    return {
        "steps_per_s": median,
        "min": min(rates),
        "max": max(rates),
        "sim_seconds_per_s": median * env.control_period,
    }


def _states(batch: int, seed: int = 0):
    import numpy as np

    from rmp_envs.franka.rollout import tasks_for_protocol

    tasks = tasks_for_protocol(seed, min(batch, 50), "train")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(tasks), batch)
    return {
        "q": np.stack([tasks[i]["q"] for i in idx]),
        "qd": 0.3 * rng.standard_normal((batch, 7)),
        "goal": np.stack([tasks[i]["goal"] for i in idx]),
        "obstacles": np.stack([tasks[i]["obstacles"] for i in idx]),
    }


def bench_policy(name: str = "expert", batches=(1, 100, 10_000), repeats: int = 5) -> dict:
    """Latency (s) and states/s of a Franka RMP policy's ``act`` per batch size (float32).

    Returns:
        ``{batch: {"seconds": median per call, "states_per_s": batch / seconds}}``.
    """
    import torch

    from policies.franka import franka_policy

    policy = franka_policy(name, "rmp_envs/FrankaObstacle-v0")
    out = {}
    for b in batches:
        obs, _ = policy.as_tensors(_states(b))
        reps = repeats if b > 100 else 20 * repeats
        with torch.no_grad():
            policy.act(obs)  # warm-up
            times = []
            for _ in range(reps):
                t0 = time.perf_counter()
                policy.act(obs)
                times.append(time.perf_counter() - t0)
        s = statistics.median(times)
        out[b] = {"seconds": s, "states_per_s": b / s}
    return out


def bench_rollout(n_train: int = 110, n_test: int = 20) -> dict[str, float]:
    """Wall time of lockstep expert rollouts (10 s episodes) on the protocol's task counts."""
    from policies.franka import franka_policy
    from rmp_envs.franka.rollout import rollout, tasks_for_protocol

    tasks = tasks_for_protocol(0, n_train, "train") + tasks_for_protocol(1, n_test, "test")
    policy = franka_policy("expert", "rmp_envs/FrankaObstacle-v0")
    t0 = time.perf_counter()
    r = rollout(
        policy, tasks, action_bounds="clip"
    )  # the expert leaves the bounds on a few % of tasks
    wall = time.perf_counter() - t0
    return {
        "trajectories": len(tasks),
        "seconds": wall,
        "env_steps": int(r["length"].sum()),
        "success": float(r["success"].mean()),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--n-obstacles", type=int, default=1)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--skip-rollout", action="store_true")
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    res = bench_env_steps(args.steps, args.repeats, args.n_obstacles)
    print(
        f"FrankaObstacleEnv (n_obstacles={args.n_obstacles}): "
        f"{res['steps_per_s']:.0f} steps/s median of {args.repeats} "
        f"(min {res['min']:.0f}, max {res['max']:.0f}); "
        f"{res['sim_seconds_per_s']:.1f} simulated s per wall s"
    )
    for name in ("expert", "rmpfusion"):
        pol = bench_policy(name, repeats=args.repeats)
        print(
            f"{name} (float32, {args.threads} thread(s)): one state {pol[1]['seconds'] * 1e3:.2f} ms; "
            f"batch 100 {pol[100]['states_per_s']:.0f} states/s; "
            f"batch 10,000 {pol[10_000]['states_per_s']:.0f} states/s"
        )
    if not args.skip_rollout:
        ro = bench_rollout()
        print(
            f"lockstep expert rollouts: {ro['trajectories']} trajectories of up to 10 s in "
            f"{ro['seconds']:.1f} s wall ({ro['env_steps']} env steps, success {ro['success']:.3f})"
        )


if __name__ == "__main__":
    main()
