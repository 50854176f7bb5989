"""Contractions over the small trailing dimensions of the core, in closed form by shape.

On the CPU a reduction over a trailing dimension of 2-4 (``sum(-1)``, ``norm``, a batched
``matmul`` of ``(B, 2, 2)`` operands) runs a generic kernel whose inner loop is a handful of
numbers long: several times slower than the same arithmetic written as elementwise operations
on the ``(B,)`` slices. For a few rows it is the other way round: the closed form's slices and
products are several calls where the torch operation is one or two (12 against 4 us for a dot
product of one state). These functions choose from the SHAPE alone, never from the data: the
closed form for a trailing size up to :data:`SMALL` and at least :data:`ROWS` rows (or under
``torch.compile``, where it fuses into the surrounding loops), the torch operation otherwise.
Both sum the products in index order, so they give the same numbers. They broadcast like the
torch expression they replace and are differentiable.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["ROWS", "SMALL", "dot", "mv", "norm"]

SMALL = 4
"""Largest trailing size written in closed form."""
ROWS = 512
"""Fewest rows (products of the leading sizes) written in closed form in eager."""


def _closed_form(a: Tensor, b: Tensor, n: int) -> bool:
    """Whether the contraction of ``a`` and ``b`` over a trailing size ``n`` (<= SMALL) is
    written out: many rows, or while ``torch.compile`` traces."""
    return torch.compiler.is_compiling() or max(a.numel(), b.numel()) >= ROWS * n


def dot(a: Tensor, b: Tensor, keepdim: bool = False) -> Tensor:
    """``(a * b).sum(-1)``: ``(..., n), (..., n) -> (...)`` (broadcasting)."""
    n = a.shape[-1]
    if n > SMALL or b.shape[-1] != n or not _closed_form(a, b, n):
        out = torch.linalg.vecdot(a, b)  # (a * b).sum(-1) in one call
    else:  # equal shapes: one product, its columns added (a broadcast product is slow here)
        p = a * b if a.shape == b.shape else None
        out = a[..., 0] * b[..., 0] if p is None else p[..., 0]
        for k in range(1, n):
            out = out + (a[..., k] * b[..., k] if p is None else p[..., k])
    return out.unsqueeze(-1) if keepdim else out


def norm(a: Tensor) -> Tensor:
    """``a.norm(dim=-1)``: ``(..., n) -> (...)``."""
    if a.shape[-1] > SMALL:
        return a.norm(dim=-1)
    return dot(a, a).sqrt()


def mv(A: Tensor, v: Tensor) -> Tensor:
    """``(A @ v[..., None])[..., 0]``: ``(..., m, n), (..., n) -> (..., m)`` (broadcasting)."""
    n = A.shape[-1]
    if n > SMALL or not _closed_form(A, v, A.shape[-2] * n):
        if A.dim() == 3 and v.dim() == 2 and A.shape[0] == v.shape[0]:
            return torch.bmm(A, v.unsqueeze(-1)).squeeze(-1)  # matmul without its broadcasting
        return (A @ v.unsqueeze(-1)).squeeze(-1)
    out = A[..., 0] * v[..., 0:1]
    for k in range(1, n):
        out = out + A[..., k] * v[..., k : k + 1]
    return out
