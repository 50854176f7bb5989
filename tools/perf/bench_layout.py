"""Why the RMP core keeps the batch axis last: ``python -m tools.perf.bench_layout``.

The core stores a state as ``(n, B)``, a matrix as ``(n, n, B)`` and a stacked group's per-copy
values as ``(..., N, B)`` (:mod:`policies.rmp.algebra`, :mod:`policies.rmp.groups`): a torch
reduction or broadcast over a node's few dimensions is then one vectorised loop over the batch.
In torch's usual batch-first layout (``(B, n)``, ``(B, n, n)``, ``(B, N, ...)``) the same
operation runs an inner loop of 2-4 numbers. Each line times, in turns in one process (one torch
thread, float32, batch 10,000), one contraction of the core on batch-first and on dims-first
operands, and prints the dims-first speed as a multiple of the batch-first one.

Usage::

    python -m tools.perf.bench_layout [--repeats 9] [--batch 10000]
"""

from __future__ import annotations

import argparse

import torch

from tools.perf.timing import interleaved_medians


def cases(B: int) -> dict[str, dict[str, object]]:
    """Per contraction: ``torch`` (batch-first operands) and ``dims`` (dims-first operands), as
    calls to time."""
    g = torch.Generator().manual_seed(0)

    def r(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=g)

    a, b, s = r(B, 2), r(B, 2), r(B)
    A, Ad = r(B, 2, 2), r(2, 2, B)
    ad, bd = r(2, B), r(2, B)
    rows, rows_d = r(B, 2, 2), r(2, 2, B)  # a (B, N, 2) group value, N = 2, and (2, N, B)
    return {
        "dot (B, 2) . (B, 2)": {
            "torch": lambda: torch.linalg.vecdot(a, b),
            "dims": lambda: (ad * bd).sum(0),
        },
        "scale s (B,) * x (B, 2)": {
            "torch": lambda: s.unsqueeze(-1) * a,
            "dims": lambda: s * ad,
        },
        "outer j j^T (B, 2) -> (B, 2, 2)": {
            "torch": lambda: a.unsqueeze(-1) * a.unsqueeze(-2),
            "dims": lambda: ad.unsqueeze(1) * ad.unsqueeze(0),
        },
        "matvec (B, 2, 2) (B, 2)": {
            "torch": lambda: torch.bmm(A, a.unsqueeze(-1)).squeeze(-1),
            "dims": lambda: (Ad * ad.unsqueeze(0)).sum(1),
        },
        "sum over N = 2 copies (B, N, 2)": {
            "torch": lambda: rows.sum(1),
            "dims": lambda: rows_d.sum(1),
        },
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--batch", type=int, default=10_000)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    print(f"{'contraction':<36} dims-first speed over batch-first")
    with torch.inference_mode():
        for name, fns in cases(args.batch).items():
            t = interleaved_medians(fns, args.repeats, min_time=0.02)
            print(f"{name:<36} {t['torch'] / t['dims']:9.1f}x")


if __name__ == "__main__":
    main()
