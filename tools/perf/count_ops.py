"""What one eager call of the 2d2level trees does at batch 10,000: ``python -m tools.perf.count_ops``.

For the expert's ``act`` and ``evaluate``, the hand-fused expert and the plain RMPflow tree (the
variants of :mod:`tools.perf.bench_rmp`) it prints the aten operations of one call (views apart)
and the values they write per sample: at a large batch the eager time follows the values written,
at one state the number of operations (``docs/design/core-layout.md``). Counted by a
``TorchDispatchMode``, so every operation torch runs is seen, whichever module issues it.

Usage::

    python -m tools.perf.count_ops [--batch 10000]
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves

from tests.point2d_reference import fused_expert, plain_tree
from tools.perf.bench_rmp import ENV_ID, make_obs


class _Count(TorchDispatchMode):
    """Counts aten operations and the elements of their outputs (views apart)."""

    def __init__(self) -> None:
        super().__init__()
        self.ops = self.views = self.written = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        if func.is_view:
            self.views += 1
        else:
            self.ops += 1
            self.written += sum(t.numel() for t in tree_leaves(out) if isinstance(t, torch.Tensor))
        return out


def count(fn: Callable[[], object]) -> _Count:
    """The operations of one call of ``fn`` (after one uncounted call)."""
    fn()
    with _Count() as c:
        fn()
    return c


def main(argv: list[str] | None = None) -> None:
    from policies import make_policy

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=10_000)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    expert, plain, fused = make_policy("expert", ENV_ID), plain_tree(), fused_expert()
    obs = make_obs(args.batch)
    variants = {
        "expert act": lambda: expert.act(obs),
        "expert evaluate": lambda: expert.evaluate(obs),
        "hand-fused expert": lambda: fused(obs),
        "plain tree": lambda: plain(obs),
    }
    print(
        f"{'2d2level, batch ' + format(args.batch, ','):<28} {'ops':>5} {'views':>6} {'values/sample':>14}"
    )
    with torch.inference_mode():
        for name, fn in variants.items():
            c = count(fn)
            print(f"{name:<28} {c.ops:5d} {c.views:6d} {c.written / args.batch:14.0f}")


if __name__ == "__main__":
    main()
