"""resolve: the acceleration ``a = M^+ f`` of a natural-form RMP (paper Sec. 2.2, with the
Moore-Penrose inverse of ``shared/paper/ERRATA.md``), batched and without host syncs.

The method is chosen by the size ``n`` of ``M`` (a shape, never the data): a quotient for
``n = 1``, the closed-form 2x2 inverse for ``n = 2``, a batched LU with iterated Tikhonov for
singular entries from ``n = 3`` (details in :func:`resolve`).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from policies.rmp.algebra import _eye, scalar

__all__ = ["resolve"]


def _solve_2x2(M: Tensor, f: Tensor) -> Tensor:
    """``M^+ f`` for ``(2, 2, B)``: ``adj(M) f / det M``, or ``M^T f / |M|_F^2`` where ``M`` is
    numerically singular (the exact pseudo-inverse of a rank <= 1 matrix; 0 for ``M = 0``).
    Elementwise on the four ``(B,)`` entries."""
    a, b, c, d = M[0, 0], M[0, 1], M[1, 0], M[1, 1]
    f0, f1 = f[0], f[1]
    ad, bc = a * d, b * c
    det = ad - bc
    tiny = torch.finfo(M.dtype).tiny
    scale = torch.maximum(ad.abs(), bc.abs()).clamp_min(tiny)
    ok = det.abs() > scalar(_rcond(M), M) * scale
    nrm2 = (M * M).sum((0, 1))  # a * a + b * b + c * c + d * d
    # one denominator per entry: det where regular, |M|_F^2 (or 1 for M = 0) where singular
    den = torch.where(ok, det, torch.where(nrm2 > scalar(tiny, M), nrm2, scalar(1.0, M)))
    x0 = torch.where(ok, d * f0 - b * f1, a * f0 + c * f1) / den
    x1 = torch.where(ok, a * f1 - c * f0, b * f0 + d * f1) / den
    return torch.stack((x0, x1), 0)


_RCOND = 1e-12
_TIKHONOV_STEPS = 2


def _rcond(M: Tensor) -> float:
    """Relative pivot size below which ``M`` counts as singular: ``1e-12``, or ``10 n eps`` if larger
    (float32). Matrices flagged this way go to ``pinv``, which equals the exact solve wherever the
    singular values lie above pinv's own cut-off (``n eps``), so the flag is safe when too eager."""
    return max(_RCOND, 10 * M.shape[0] * torch.finfo(M.dtype).eps)


def _pivots_ok(diag: Tensor, rc: float) -> Tensor:
    """Reject factorizations with a pivot ``|d_i| <= rcond max_j |d_j|`` (numerically singular)."""
    d = diag.abs()
    return d.amin(-1) > scalar(rc, d) * d.amax(-1)


_FUSED_LU_SOLVE = 8  # under torch.compile, LU solves up to this size are written out


def _lu_solve_fused(LU: Tensor, piv: Tensor, b: Tensor) -> Tensor:
    """``torch.linalg.lu_solve(LU, piv, b[..., None])[..., 0]`` for small ``n`` as elementwise
    ops over the batch, which inductor fuses into one loop (``torch.compile`` only).

    ``lu_solve`` is an extern call with host-side pivot checks (``all``, ``item``, ``cumsum``):
    13-35 us for one 7x7 system on this project's CPUs, twice per Franka resolve. Here: LAPACK's
    row interchanges (``piv`` 1-based, applied in order, ``piv[i] >= i + 1``) as selects, then
    forward substitution with the unit lower factor and back substitution with the upper one.

    Args:
        LU: ``(B, n, n)`` factors of ``torch.linalg.lu_factor_ex``.
        piv: ``(B, n)`` its pivots.
        b: ``(B, n)`` right-hand sides.
    """
    n = b.shape[-1]
    cols = torch.arange(n, device=b.device)
    for i in range(n):
        p = piv[:, i : i + 1].long() - 1  # (B, 1), >= i
        bi, bp = b[:, i : i + 1], b.gather(1, p)
        b = torch.where(cols == i, bp, torch.where(cols == p, bi, b))
    y: list[Tensor] = []
    for i in range(n):
        acc = b[:, i]
        for k in range(i):
            acc = acc - LU[:, i, k] * y[k]
        y.append(acc)
    x: list[Tensor | None] = [None] * n
    for i in reversed(range(n)):
        acc = y[i]
        for k in range(i + 1, n):
            acc = acc - LU[:, i, k] * x[k]
        x[i] = acc / LU[:, i, i]
    return torch.stack(x, -1)


def resolve(f: Tensor, M: Tensor) -> Tensor:
    """resolve: the acceleration ``a = M^+ f`` of a natural-form RMP, without host syncs.

    Every batch entry takes the same ops (no data-dependent Python branch, no ``bool(tensor)``),
    so the function is cheap for one state, traceable by ``torch.compile`` and never waits for a
    device. Flags are per entry and select with ``torch.where``:

    * ``n = 1``: ``f / m``; ``0`` where ``m`` is (numerically) zero (the pseudo-inverse).
    * ``n = 2``: closed form ``adj(M) f / det M``; where the determinant is below ``rcond``
      relative to ``max(|ad|, |bc|)``, the pseudo-inverse of the rank-one matrix,
      ``M^T f / |M|_F^2`` (``0`` for ``M = 0``), which is ``pinv(M) f`` exactly for rank <= 1.
    * ``n >= 3``: LU with partial pivoting (faster than Cholesky for batched small matrices on
      CPU, and exact for the non-symmetric ``M`` that velocity-dependent metrics produce). Where a
      pivot is below ``rcond`` relative to the largest, the entry is solved instead by iterated
      Tikhonov (damped least squares ``(M^T M + mu I)^{-1} M^T``, two steps),
      ``mu = sqrt(rcond) |M|_max^2``, in one second batched LU whose systems are chosen
      entry-wise (regular entries: ``M`` itself, i.e. one step of iterative refinement). It agrees
      with ``pinv(M) f`` to ``O((mu / s^2)^2 + s_0 / mu)`` for non-zero singular values ``s`` and
      numerically-zero ones ``s_0``.

    ``rcond`` is ``1e-12``, or ``10 n eps`` if larger (float32). Theorem 2 excludes a singular
    ``M`` for a well-formed tree; the fallbacks only keep degenerate trees finite (their
    gradients too: the unselected branches use safe denominators).

    Args:
        f: Force, ``(n, B)``.
        M: Inertia, ``(n, n, B)``.

    Returns:
        The acceleration ``(n, B)``.
    """
    n = M.shape[0]
    if n == 1:
        m = M[0, 0]
        ok = m.abs() > torch.finfo(M.dtype).tiny
        return torch.where(ok, f / torch.where(ok, m, 1.0), 0.0)
    if n == 2:
        return _solve_2x2(M, f)
    return _solve_lu(f.t().contiguous(), M.permute(2, 0, 1).contiguous(), _rcond(M)).t()


def _mv(A: Tensor, v: Tensor) -> Tensor:
    """``A v`` for ``(B, n, n), (B, n)``."""
    return torch.bmm(A, v.unsqueeze(-1)).squeeze(-1)


def _solve_lu(f: Tensor, M: Tensor, rc: float) -> Tensor:
    """The ``n >= 3`` branch of :func:`resolve`, batch-first (the layout of batched LU):
    ``f (B, n)``, ``M (B, n, n)``."""
    n = M.shape[-1]
    LU, _, info = torch.linalg.lu_factor_ex(M)
    ok = (info == scalar(0, info)) & _pivots_ok(LU.diagonal(dim1=-2, dim2=-1), rc)
    MT = M.transpose(-1, -2)
    scale = M.abs().amax((-1, -2))
    mu = (scalar(math.sqrt(rc), M) * scale * scale).clamp_min(torch.finfo(M.dtype).tiny)
    eye = _eye(n, M)
    okm, okv = ok.view(-1, 1, 1), ok.unsqueeze(-1)
    LU2, piv2, _ = torch.linalg.lu_factor_ex(
        torch.where(okm, M, torch.bmm(MT, M) + mu.view(-1, 1, 1) * eye)
    )

    def step(r: Tensor) -> Tensor:
        rhs = torch.where(okv, r, _mv(MT, r))
        if n <= _FUSED_LU_SOLVE and torch.compiler.is_compiling():
            return _lu_solve_fused(LU2, piv2, rhs)
        return torch.linalg.lu_solve(LU2, piv2, rhs.unsqueeze(-1)).squeeze(-1)

    # iterated Tikhonov (iterative refinement on the regular entries)
    a = step(f)
    for _ in range(_TIKHONOV_STEPS - 1):
        a = a + step(f - _mv(M, a))
    return a
