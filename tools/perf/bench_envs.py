"""Speed of the 2-D envs (a script, not a test): ``python -m tools.perf.bench_envs``.

Prints, as medians over repeats: env steps/s through ``gym.make`` with random actions and with the
expert in the loop, batched-rollout states/s of :func:`rmp_envs.rollout2d.rollout_point2d`
(1,000 trajectories, the paper's training set size), and the wall time of generating both 2-D
paper datasets (train + test) into a temporary directory.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import gymnasium as gym
import numpy as np
import torch

import rmp_envs  # noqa: F401
from policies import make_policy
from policies.registry import task_info
from rmp_envs import point2d as P
from rmp_envs.rollout2d import rollout_point2d


def _median(fn, repeats: int) -> float:
    return statistics.median(fn() for _ in range(repeats))


def env_steps_per_s(env_id: str, steps: int, expert: bool) -> float:
    env = gym.make(env_id)
    pol = make_policy("expert", env_id) if expert else None
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(steps):
        a = pol.predict(obs)[0] if pol is not None else rng.uniform(-1, 1, 2).astype(np.float32)
        obs, _, term, trunc, _ = env.step(a)
        if term or trunc:
            obs, _ = env.reset()
    return steps / (time.perf_counter() - t0)


def rollout_states_per_s(env_id: str, n: int) -> float:
    k = task_info(env_id).obs_dims["obstacles"][0]  # the task's number of obstacles
    rng = np.random.default_rng(0)
    scenes = [P.sample_scene(rng, k) for _ in range(n)]
    st = [P.sample_initial_state(rng, s) for s in scenes]
    args = (
        [s["goal"] for s in scenes],
        [s["obstacles"] for s in scenes],
        [a for a, _ in st],
        [b for _, b in st],
    )
    t0 = time.perf_counter()
    r = rollout_point2d(make_policy("expert", env_id), *map(np.array, args))
    return float(r.length.sum()) / (time.perf_counter() - t0)


def dataset_seconds() -> float:
    from benchmarks.protocol.datasets import generate_dataset

    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        for env in ("2d1level", "2d2level"):
            for split in ("train", "test"):
                generate_dataset(env, split, d)
        return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"torch threads: {args.threads}; medians of {args.repeats} repeats")
    for env_id in ("rmp_envs/2d1level-v0", "rmp_envs/2d2level-v0"):
        r = _median(lambda e=env_id: env_steps_per_s(e, 2000, False), args.repeats)
        x = _median(lambda e=env_id: env_steps_per_s(e, 500, True), args.repeats)
        b = _median(lambda e=env_id: rollout_states_per_s(e, 1000), max(1, args.repeats // 2))
        print(
            f"{env_id}: gym.make random actions {r:,.0f} steps/s | expert in the loop {x:,.0f} steps/s | "
            f"batched rollout (1,000 trajectories) {b:,.0f} states/s = {b / x:.0f}x the gym loop"
        )
    print(f"both 2-D paper datasets (train + test): {dataset_seconds():.1f} s (target < 30 s)")


if __name__ == "__main__":
    main()
