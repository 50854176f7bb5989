"""Why Franka PPO trains the attractor weight: ``python -m tools.studies.attractor_scale``.

Scales the goal-attractor weight ``w_a`` (its value and its gradient, so the RMP stays an RMP of
the same tree) of the Franka BC ``rmpfusion`` checkpoints by fixed factors and evaluates each
scaled policy on the whole test protocol (:func:`benchmarks.pipeline.finetune._test_evaluation`: the BC
cells' evaluation plus the time ratio to the expert). No training: it shows that a policy faster
than the expert with ``V`` monotone exists in the direction of ``w_a`` alone, which is the only
direction the Franka protocol lets PPO move (``benchmarks.protocol.tasks``, ``trainable``).

Prints one JSON line per (seed, factor): mean time ratio to the expert, success, collision and
V-monotone rates, online loss (against the expert: the scaled policy is no longer an imitation).

Example (the BC cells of ``rmp-bench run --out DIR``)::

    python -m tools.studies.attractor_scale --bc-dir DIR --seeds 0 1 2 --scales 1 1.5 2 2.5
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence

import torch

ENV_ID = "rmp_envs/FrankaObstacle-v0"
EDGE = "ee->attractor"


def scaled_attractor(policy, scale: float):
    """Multiply the attractor weight of a Franka RMP policy by ``scale`` (in place; returns it).

    Raises:
        ValueError: ``scale`` is not a finite number > 0, or the policy has no ``ee->attractor``
            weight (not a Franka RMP policy).
    """
    if not (scale > 0 and scale < float("inf")):
        raise ValueError(f"scale must be a finite number > 0, got {scale!r}")
    weights = getattr(getattr(policy, "tree", None), "weights", {})
    if EDGE not in weights:
        raise ValueError(
            f"{type(policy).__name__} has no {EDGE!r} weight; give a Franka rmpfusion policy"
        )
    w = weights[EDGE]
    inner = w.value_and_grad

    def value_and_grad(x, aux):
        v, g = inner(x, aux)
        return scale * v, None if g is None else scale * g

    w.value_and_grad = value_and_grad
    return policy


def run(bc_dir: str, seeds: Sequence[int], scales: Sequence[float], data_dir: str = "data"):
    """Yield one result dict per (seed, scale)."""
    import rmp_envs  # noqa: F401
    from benchmarks.algorithms.ppo_eval import find_bc_checkpoint
    from benchmarks.pipeline.finetune import _test_evaluation
    from benchmarks.protocol.datasets import load_dataset
    from benchmarks.protocol.methods import build_policy, load_checkpoint
    from benchmarks.protocol.tasks import get_protocol

    protocol = get_protocol(ENV_ID)
    test = load_dataset(ENV_ID, "test", data_dir)  # checksum verified
    expert = build_policy("expert", ENV_ID).double()
    expert_rollout = None
    for seed in seeds:
        path = find_bc_checkpoint(bc_dir, protocol.short, "rmpfusion", seed)
        for s in scales:
            policy = scaled_attractor(load_checkpoint(path), float(s))
            t0 = time.perf_counter()
            row, _, expert_rollout = _test_evaluation(
                policy, expert, test, protocol, expert_rollout
            )
            yield {
                "seed": seed,
                "scale": float(s),
                "time_ratio_mean": row["time_ratio_mean"],
                "success_rate": row["success_rate"],
                "collision_rate": row["collision_rate"],
                "lyapunov_monotone": row["lyapunov_monotone"],
                "online_loss": row["online_loss"],
                "seconds": time.perf_counter() - t0,
            }


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--bc-dir", default="results", help="holds cells/<env>__rmpfusion__s<seed>__*/"
    )
    parser.add_argument("--data-dir", default="data")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--scales", type=float, nargs="+", default=[1.0, 1.5, 2.0, 2.5])
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    for r in run(args.bc_dir, args.seeds, args.scales, args.data_dir):
        print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in r.items()}))


if __name__ == "__main__":
    main()
