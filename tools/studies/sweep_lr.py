"""Learning-rate sweep behind the built-in methods' learning rates (:mod:`benchmarks.protocol.methods`) (a script, not a test).

``python -m tools.studies.sweep_lr --env 2d2level --method mlp --lrs 3e-4 1e-3 3e-3 1e-2``
trains for ``--iterations`` (5,000) with the paper's optimiser and minibatch on the committed
paper dataset and prints the final train and test batch loss per learning rate.
"""

from __future__ import annotations

import argparse
import time

import torch

from benchmarks.algorithms.bc import TrainConfig, train_policy
from benchmarks.protocol.datasets import load_dataset
from benchmarks.protocol.methods import build_policy


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--env", default="2d2level")
    p.add_argument("--method", default="mlp")
    p.add_argument("--lrs", nargs="+", type=float, default=[3e-4, 1e-3, 3e-3, 1e-2])
    p.add_argument("--iterations", type=int, default=5000)
    p.add_argument("--optimizer", default="rmsprop", choices=("rmsprop", "adam"))
    p.add_argument("--data-dir", default="data")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    train = load_dataset(args.env, "train", args.data_dir)
    test = load_dataset(args.env, "test", args.data_dir)
    for lr in args.lrs:
        t0 = time.perf_counter()
        policy = build_policy(args.method, args.env, seed=0)
        cfg = TrainConfig(
            args.method,
            args.env,
            0,
            args.iterations,
            optimizer=args.optimizer,
            lr=lr,
            eval_every=args.iterations,
        )
        last = train_policy(cfg, policy, train, test).curve[-1]
        print(
            f"{args.env} {args.method} lr {lr:g}: train {last['train_loss']:.4g} "
            f"test {last['test_loss']:.4g} ({time.perf_counter() - t0:.0f} s)",
            flush=True,
        )


if __name__ == "__main__":
    main()
