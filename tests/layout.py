"""The core's dims-first layout from batch-first tests (not a test module).

The RMP core keeps the batch axis last (``(n, B)`` states, ``(m, n, B)`` Jacobians); the tests'
reference formulas are batch-first. :func:`call` runs a core component on batch-first values and
returns its result batch-first.
"""

from __future__ import annotations

import torch

from policies.rmp import NaturalRMP


def df(v):
    """A batch-first value ``(B, ...)`` (or a dict of them) in the core's layout ``(..., B)``;
    other values as they are."""
    if isinstance(v, torch.Tensor):
        return v.movedim(0, -1)
    if isinstance(v, dict):
        return {k: df(t) for k, t in v.items()}
    return v


def bf(v):
    """A core value ``(..., B)`` (a tensor, an RMP or a tuple of them) batch-first."""
    if isinstance(v, torch.Tensor):
        return v.movedim(-1, 0)
    if isinstance(v, NaturalRMP):
        return NaturalRMP(**{k: bf(t) for k, t in v.as_dict().items()})
    if isinstance(v, tuple):
        return tuple(bf(t) for t in v)
    return v


def call(fn, *args):
    """``fn`` of the core on batch-first values; the result batch-first."""
    return bf(fn(*[df(a) for a in args]))


def batch_first(fn):
    """A core callable as a batch-first one (what ``FunctionalGDSLeaf`` takes)."""
    return lambda *args: call(fn, *args)
