"""Speed of the benchmark pipeline's inner loops: ``python -m tools.perf.bench_pipeline``.

Prints, one torch thread, the median of ``--repeats`` repeats timed in turns
(:func:`tools.perf.bench_rmp.interleaved_medians`: each repeat times every variant once, so a
machine whose speed drifts slows them alike):

* BC training, ms per iteration of :class:`benchmarks.algorithms.bc.Fitter` (minibatch 200, the task's
  optimizer, the committed datasets in ``--data-dir``), as the pipeline trains (RMP policies:
  through ``dataset_act``, :class:`policies.tracing.DatasetAct`, the parameter-independent part
  computed once for the dataset; the optimizer on one flat parameter buffer,
  :class:`benchmarks.algorithms.bc.BCOptimizer`), without ``dataset_act``, and with ``torch.optim`` on the
  separate parameter tensors instead of the flat buffer, and the ratios;
* evaluation, seconds of one :func:`benchmarks.protocol.evaluate.evaluate` of an (untrained) ``rmpfusion``
  learner on a 2-D test set (batch loss, the rollouts that record ``V``, online loss): the lean path
  on (``RMPPolicy.act_and_lyapunov`` replayed from a recording, as the pipeline evaluates) against
  off (plain eager), and the ratio.

Usage::

    python -m tools.perf.bench_pipeline [--repeats 5] [--iterations 200] [--data-dir data]
"""

from __future__ import annotations

import argparse

import torch

from tools.perf.bench_rmp import interleaved_medians

FIT_CASES = (
    ("rmp_envs/2d1level-v0", "mlp", "rmsprop"),
    ("rmp_envs/2d2level-v0", "mlp-large", "rmsprop"),
    ("rmp_envs/2d2level-v0", "rmpfusion", "rmsprop"),
    ("rmp_envs/FrankaObstacle-v0", "rmpfusion", "adam"),
)
EVAL_ENVS = ("rmp_envs/2d1level-v0", "rmp_envs/2d2level-v0")


class _Head:
    """The first ``n`` samples of a dataset, read as :class:`benchmarks.algorithms.bc.Fitter` reads its
    test set: each timed chunk ends with one test-curve point, which on the whole training set
    would be timed with the iterations."""

    def __init__(self, ds, n: int):
        self._obs = ds.observations(slice(0, n))
        self.actions = ds.actions[:n]

    def observations(self):
        return self._obs


def bench_fitter(env: str, method: str, optimizer: str, data_dir: str, repeats: int, chunk: int):
    """``{"pipeline": s, "flat": s, "per-parameter": s}`` per BC iteration (``pipeline`` only
    for a policy with a ``dataset_act`` that splits)."""
    from benchmarks.algorithms.bc import Fitter, TrainConfig
    from benchmarks.protocol.datasets import load_dataset
    from benchmarks.protocol.methods import build_policy

    ds = load_dataset(env, "train", data_dir)
    cfg = TrainConfig(method, env, 0, 10**6, optimizer=optimizer, eval_every=10**9)
    fits = {}
    variants = (("pipeline", True, True), ("flat", True, False), ("per-parameter", False, False))
    for name, flat, rows in variants:
        fit = Fitter(cfg, build_policy(method, env, seed=0), ds, _Head(ds, cfg.batch_size))
        fit.optim.use_flat = flat  # before the first step, which makes the optimizer
        fit.use_dataset_act = rows
        fits[name] = fit
    fits["pipeline"].run(1)  # makes its dataset_act (once per data), untimed
    if fits["pipeline"]._dataset_act() is None:  # none, or it cannot split: as "flat" trains
        del fits["pipeline"]

    def chunk_of(fit):
        return lambda: fit.run(fit.it + chunk)

    t = interleaved_medians({k: chunk_of(f) for k, f in fits.items()}, repeats, warmup=1)
    return {k: v / chunk for k, v in t.items()}


def bench_evaluate(env: str, data_dir: str, repeats: int):
    """``{"lean": s, "off": s}`` per :func:`benchmarks.protocol.evaluate.evaluate` of rmpfusion."""
    from benchmarks.protocol.datasets import load_dataset
    from benchmarks.protocol.evaluate import evaluate
    from benchmarks.protocol.methods import build_policy

    test = load_dataset(env, "test", data_dir)
    expert = build_policy("expert", env).double()
    pols = {
        "lean": build_policy("rmpfusion", env, seed=0),
        "off": build_policy("rmpfusion", env, seed=0).set_tracing(False),
    }
    fns = {k: (lambda p=p: evaluate(p, expert, test)) for k, p in pols.items()}
    return interleaved_medians(fns, repeats, warmup=0)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--iterations", type=int, default=200, help="BC iterations per repeat")
    parser.add_argument("--data-dir", default="data")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, 1 thread, median of {args.repeats} repeats timed in turns")
    for env, method, opt in FIT_CASES:
        t = bench_fitter(env, method, opt, args.data_dir, args.repeats, args.iterations)
        rows = (
            f"with dataset_act {t['pipeline'] * 1e3:.3f} ms "
            f"({t['flat'] / t['pipeline']:.2f}x faster than without), "
            if "pipeline" in t
            else ""
        )
        print(
            f"BC iteration {env} {method} ({opt}): {rows}flat buffer {t['flat'] * 1e3:.3f} ms, "
            f"per-parameter {t['per-parameter'] * 1e3:.3f} ms "
            f"(flat {t['per-parameter'] / t['flat']:.2f}x faster)"
        )
    for env in EVAL_ENVS:
        t = bench_evaluate(env, args.data_dir, max(3, args.repeats // 2))
        print(
            f"evaluate {env} rmpfusion: lean path {t['lean']:.2f} s, off {t['off']:.2f} s "
            f"(lean {t['off'] / t['lean']:.2f}x faster)"
        )


if __name__ == "__main__":
    main()
