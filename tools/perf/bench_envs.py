"""Speed of the native vector envs against gymnasium / SB3 stepping single envs (a script, not a test).

``python tools/perf/bench_envs.py`` prints the vector-env targets as ratios, every pair timed in
turns (interleaved repeats, medians) in this one process, torch on one thread:

1. ``rmp_envs/2d2level-v0`` vector env, N = 1,024, zero actions, against gymnasium's
   ``SyncVectorEnv`` of the same N (target >= 100x);
2. the same with the expert in the loop: one batched ``expert.predict`` per step against the sync
   vector env with a ``predict`` per env (target >= 20x);
3. ``FrankaObstacle-v0`` vector env, N = 64, against 64 ``gym.make`` envs stepped in a Python loop
   (target >= 1.5x); beside it two threads of 32 envs each, and the bare MuJoCo calls of a step
   (per substep ``mj_step1``, ``mj_inverseSkip``, ``mj_step2``, as
   :class:`rmp_envs.franka.sim.FrankaSim` calls them, nothing else), the floor of this scheme;
4. SB3 PPO (``MultiInputPolicy``) env steps/s on 2d2level, N = 64, through
   :class:`rmp_envs.sb3.SB3VecEnv` against SB3's ``DummyVecEnv`` of 64 envs (target >= 5x), episode
   statistics on both sides (``VecMonitor`` / ``make_vec_env``'s ``Monitor``): the whole ``learn``
   (4 rollouts of 64 steps per env, one epoch of updates each) and its rollout
   collection alone; SB3's update is the same work on both sides and bounds the first ratio.
"""

from __future__ import annotations

import argparse
import gc
import statistics
import threading
import time

import gymnasium as gym
import numpy as np
import torch

import rmp_envs  # noqa: F401

ID2 = "rmp_envs/2d2level-v0"
IDF = "rmp_envs/FrankaObstacle-v0"


def _turns(fns: dict, repeats: int) -> dict[str, float]:
    """Median rate of each ``fn() -> (units, seconds)``, the fns timed in turns."""
    out: dict[str, list[float]] = {k: [] for k in fns}
    gc.collect()
    gc.freeze()  # the contenders' long-lived objects: never rescanned by a collection in a timing
    for _ in range(repeats):
        for k, fn in fns.items():
            gc.collect()  # no collection of the other contender's garbage inside a timing
            units, secs = fn()
            out[k].append(units / secs)
    return {k: statistics.median(v) for k, v in out.items()}


def _timed_steps(env, actions_fn, steps: int) -> tuple[int, float]:
    obs, _ = env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(steps):
        obs, *_ = env.step(actions_fn(obs))
    return steps * env.num_envs, time.perf_counter() - t0


def point2d(n: int, repeats: int) -> None:
    native = gym.make_vec(ID2, num_envs=n, vectorization_mode="vector_entry_point")
    sync = gym.make_vec(ID2, num_envs=n, vectorization_mode="sync")
    zeros = np.zeros((n, 2), np.float32)
    r = _turns(
        {
            "native": lambda: _timed_steps(native, lambda o: zeros, 200),
            "sync": lambda: _timed_steps(sync, lambda o: zeros, 4),
        },
        repeats,
    )
    print(
        f"2d2level N={n} zero actions: vector env {r['native']:,.0f} steps/s | gymnasium sync "
        f"{r['sync']:,.0f} steps/s | ratio {r['native'] / r['sync']:.0f}x (target >= 100x)"
    )
    expert = native.unwrapped.expert()

    def per_env(o):
        return np.stack([expert.predict({k: v[i] for k, v in o.items()})[0] for i in range(n)])

    r = _turns(
        {
            "native": lambda: _timed_steps(native, lambda o: expert.predict(o)[0], 20),
            "sync": lambda: _timed_steps(sync, per_env, 1),
        },
        repeats,
    )
    print(
        f"2d2level N={n} expert in the loop: vector env + batched predict {r['native']:,.0f} "
        f"steps/s | sync + per-env predict {r['sync']:,.0f} steps/s | ratio "
        f"{r['native'] / r['sync']:.0f}x (target >= 20x)"
    )


def franka(n: int, repeats: int, steps: int) -> None:
    import mujoco

    from rmp_envs.franka.vector import FrankaObstacleVectorEnv

    native = FrankaObstacleVectorEnv(n, max_episode_steps=10_000)
    halves = [FrankaObstacleVectorEnv(n // 2, max_episode_steps=10_000) for _ in range(2)]
    singles = [gym.make(IDF, max_episode_steps=10_000) for _ in range(n)]
    rng = np.random.default_rng(0)
    acts = (
        0.2
        * rng.uniform(-1, 1, (steps, n, 7))
        * np.asarray(native.single_action_space.high, np.float64)
    )
    acts = acts.astype(np.float32)

    def run_native():
        native.reset(seed=0)
        t0 = time.perf_counter()
        for t in range(steps):
            native.step(acts[t])
        return steps * n, time.perf_counter() - t0

    def run_singles():
        for i, e in enumerate(singles):
            e.reset(seed=i)
        t0 = time.perf_counter()
        for t in range(steps):
            for i, e in enumerate(singles):
                e.step(acts[t, i])
        return steps * n, time.perf_counter() - t0

    def run_threads():
        for h in halves:
            h.reset(seed=0)

        def work(j):
            for t in range(steps):
                halves[j].step(acts[t, j * (n // 2) : (j + 1) * (n // 2)])

        ts = [threading.Thread(target=work, args=(j,)) for j in range(2)]
        t0 = time.perf_counter()
        for th in ts:
            th.start()
        for th in ts:
            th.join()
        return steps * n, time.perf_counter() - t0

    def run_bare():
        native.reset(seed=0)
        m, sub, vel = native.model, native.sim.n_substeps, mujoco.mjtStage.mjSTAGE_VEL
        t0 = time.perf_counter()
        for _ in range(steps):
            for d in native.datas:
                for _ in range(sub):
                    mujoco.mj_step1(m, d)
                    mujoco.mj_inverseSkip(m, d, vel, 1)
                    mujoco.mj_step2(m, d)
                mujoco.mj_step1(m, d)
        return steps * n, time.perf_counter() - t0

    r = _turns(
        {"native": run_native, "singles": run_singles, "threads": run_threads, "bare": run_bare},
        repeats,
    )
    print(
        f"FrankaObstacle N={n}: vector env {r['native']:,.0f} steps/s | {n} gym.make envs in a "
        f"loop {r['singles']:,.0f} steps/s | ratio {r['native'] / r['singles']:.2f}x (target >= "
        f"1.5x) | 2 threads x {n // 2} envs {r['threads']:,.0f} steps/s "
        f"({r['threads'] / r['native']:.2f}x the vector env) | bare MuJoCo calls "
        f"{r['bare']:,.0f} steps/s (the vector env spends {r['native'] / r['bare']:.0%} of its "
        "time in them)"
    )


def ppo(n: int, repeats: int, steps_per_env: int, rollouts: int) -> None:
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecMonitor

    from rmp_envs.sb3 import make_sb3_vec_env

    total = n * steps_per_env * rollouts

    def learn(env) -> tuple[float, float]:
        """``learn(total)`` seconds, and of them the seconds in ``collect_rollouts``."""
        model = PPO("MultiInputPolicy", env, n_steps=steps_per_env, batch_size=256, n_epochs=1,
                    seed=0, device="cpu")  # fmt: skip
        collect, spent = model.collect_rollouts, [0.0]

        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            out = collect(*args, **kwargs)
            spent[0] += time.perf_counter() - t0
            return out

        model.collect_rollouts = timed
        t0 = time.perf_counter()
        model.learn(total)
        return time.perf_counter() - t0, spent[0]

    # episode statistics on both sides: make_vec_env wraps each env in a Monitor
    envs = {
        "native": VecMonitor(make_sb3_vec_env(ID2, n, seed=0)),
        "dummy": make_vec_env(ID2, n_envs=n, seed=0),
    }
    runs: dict[str, list[tuple[float, float]]] = {k: [] for k in envs}
    gc.collect()
    for _ in range(repeats):
        for k, env in envs.items():
            gc.collect()
            runs[k].append(learn(env))
    rate = {k: statistics.median(total / s for s, _ in v) for k, v in runs.items()}
    collect = {k: statistics.median(total / c for _, c in v) for k, v in runs.items()}
    rest = statistics.median(s - c for s, c in runs["native"])
    share = rest / statistics.median(s for s, _ in runs["native"])
    print(
        f"SB3 PPO 2d2level N={n} (MultiInputPolicy, n_steps={steps_per_env}, {rollouts} rollouts = "
        f"{total:,} env steps, batch 256, 1 epoch, cpu): learn() with VecMonitor(SB3VecEnv) "
        f"{rate['native']:,.0f} env steps/s | with make_vec_env's DummyVecEnv of {n} Monitor envs "
        f"{rate['dummy']:,.0f} env steps/s | ratio {rate['native'] / rate['dummy']:.1f}x (target >= "
        f"5x) | collect_rollouts alone (policy forward + env + buffer) {collect['native']:,.0f} vs "
        f"{collect['dummy']:,.0f} env steps/s, ratio {collect['native'] / collect['dummy']:.1f}x | "
        f"SB3's update and setup (train, first reset: the same work on both sides) are "
        f"{share:.0%} of the SB3VecEnv run"
    )


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--skip-franka", action="store_true")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    print(f"torch threads: 1; medians of {args.repeats} interleaved repeats")
    point2d(1024, args.repeats)
    if not args.skip_franka:
        franka(64, args.repeats, steps=10)
    ppo(64, args.repeats, steps_per_env=64, rollouts=4)


if __name__ == "__main__":
    main()
