"""Contractions over the small trailing dimensions of the core, in closed form by shape.

On the CPU a reduction over a trailing dimension of 2-4 (``sum(-1)``, ``norm``, a batched
``matmul`` of ``(B, 2, 2)`` operands) runs a generic kernel whose inner loop is a handful of
numbers long: several times slower than the same arithmetic written as elementwise operations
on the ``(B,)`` slices. These functions choose the closed form from the SHAPE alone (a trailing
size up to :data:`SMALL`), never from the data, and fall back to the torch operation otherwise;
they broadcast like the torch expression they replace and are differentiable. Under
``torch.compile`` both forms fuse into the surrounding loops.
"""

from __future__ import annotations

from torch import Tensor

__all__ = ["SMALL", "dot", "mv", "norm"]

SMALL = 4
"""Largest trailing size written in closed form."""


def dot(a: Tensor, b: Tensor, keepdim: bool = False) -> Tensor:
    """``(a * b).sum(-1)``: ``(..., n), (..., n) -> (...)`` (broadcasting)."""
    n = a.shape[-1]
    if n > SMALL or b.shape[-1] != n:
        return (a * b).sum(-1, keepdim=keepdim)
    out = a[..., 0] * b[..., 0]
    for k in range(1, n):
        out = out + a[..., k] * b[..., k]
    return out.unsqueeze(-1) if keepdim else out


def norm(a: Tensor) -> Tensor:
    """``a.norm(dim=-1)``: ``(..., n) -> (...)``."""
    if a.shape[-1] > SMALL:
        return a.norm(dim=-1)
    return dot(a, a).sqrt()


def mv(A: Tensor, v: Tensor) -> Tensor:
    """``(A @ v[..., None])[..., 0]``: ``(..., m, n), (..., n) -> (..., m)`` (broadcasting)."""
    n = A.shape[-1]
    if n > SMALL:
        return (A @ v.unsqueeze(-1)).squeeze(-1)
    out = A[..., 0] * v[..., 0:1]
    for k in range(1, n):
        out = out + A[..., k] * v[..., k : k + 1]
    return out
