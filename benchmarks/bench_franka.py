"""Speed of the Franka obstacle env: ``python -m benchmarks.bench_franka``.

Prints env steps per second (median of 5 repeats) through :class:`FrankaObstacleEnv` with random
actions within the bounds. Later: expert/learner policy evaluation speed goes next to
:func:`bench_env_steps` (see :func:`main`).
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


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--n-obstacles", type=int, default=1)
    args = parser.parse_args(argv)
    res = bench_env_steps(args.steps, args.repeats, args.n_obstacles)
    print(
        f"FrankaObstacleEnv (n_obstacles={args.n_obstacles}): "
        f"{res['steps_per_s']:.0f} steps/s median of {args.repeats} "
        f"(min {res['min']:.0f}, max {res['max']:.0f}); "
        f"{res['sim_seconds_per_s']:.1f} simulated s per wall s"
    )


if __name__ == "__main__":
    main()
