"""Prints the training time of BC and of DAgger for one paper cell per env, in one process.

``python -m tools.perf.bench_dagger [--method mlp] [--env 2d1level 2d2level FrankaObstacle]``

DAgger takes BC's optimizer steps, so the difference is its rollouts and labelling (printed beside
it): what sizes :class:`benchmarks.protocol.tasks.DaggerProtocol` (the paper DAgger suite, 27 cells on 2
workers, should stay within ~12 min on 2 cores). Both run in the same process, one after the
other, so their ratio is meaningful on a shared machine; the absolute seconds are not.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch


def main(argv: list[str] | None = None) -> None:
    from benchmarks.algorithms.bc import get_algorithm
    from benchmarks.pipeline.cell import make_cell
    from benchmarks.pipeline.runner import ensure_data
    from benchmarks.protocol.datasets import load_dataset
    from benchmarks.protocol.methods import build_policy

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", default="mlp")
    ap.add_argument("--env", nargs="+", default=["2d1level", "2d2level", "FrankaObstacle"])
    ap.add_argument("--data-dir", default="data")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    for env in args.env:
        shas = ensure_data([env], Path(args.data_dir), "paper", log=lambda *a: None)
        times = {}
        for algo in ("bc", "dagger"):
            c = make_cell(env, args.method, args.seed, "paper", next(iter(shas.values())), algo)
            train = load_dataset(env, "train", args.data_dir)
            test = load_dataset(env, "test", args.data_dir)
            policy = build_policy(c.method, c.env_id, seed=args.seed)
            t0 = time.perf_counter()
            res = get_algorithm(algo)(c.train, policy, train, test)
            times[algo] = time.perf_counter() - t0
            rollouts = sum(r["rollout_seconds"] for r in res.tables.get("dagger", []))
            print(
                f"{c.short} {c.label} s{args.seed}: {times[algo]:.1f} s (rollouts and labelling "
                f"{rollouts:.1f} s), expert_labels {res.row['expert_labels']}",
                flush=True,
            )
        print(f"{env}: DAgger / BC training time {times['dagger'] / times['bc']:.2f}", flush=True)


if __name__ == "__main__":
    main()
