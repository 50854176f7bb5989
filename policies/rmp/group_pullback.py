"""pullback* of a stacked group of N children (:mod:`policies.rmp.groups`) in one contraction
over N: the sums of :func:`policies.rmp.algebra.pullback` over the copies, with the copies' RMPs
evaluated on ``B*N`` rows (``row = b * N + i``).

The contraction is chosen by shape: a Jacobian shared by every sample (an expanded constant) as
products with constants; under ``torch.compile`` and a tiny parent, broadcast products that
inductor fuses; in eager with a small parent, few copies and a large batch, the sums written out
on the ``(B,)`` columns; otherwise batched matmuls.
"""

from __future__ import annotations

import torch
from torch import Tensor

from policies.rmp.algebra import (
    _ZERO,
    NaturalRMP,
    _fusing,
    _matmul,
    _zero_curvature,
    bdot,
    metric_scale,
    scalar,
)
from policies.rmp.small import ROWS, SMALL

__all__ = ["pullback_group"]

_ROWS = 64  # from this batch size, small group contractions are written out on columns
_SMALL = 3  # group contractions over parent dims up to this are broadcast under torch.compile


def pullback_group(
    rmp: NaturalRMP,
    J: Tensor,
    Jdot_xdot: Tensor,
    yd: Tensor,
    xd: Tensor,
    w: Tensor | None = None,
    grad_w: Tensor | None = None,
    *,
    metrics: bool = True,
) -> NaturalRMP:
    """pullback* of a stacked group of N children in one contraction over N.

    The same sums as :func:`pullback` over the N copies (``h`` included), with the copies'
    RMPs evaluated on ``B*N`` rows (``row = b * N + i``).

    Args:
        rmp: The copies' RMP on the rows: ``f (B*N, m)``, ``M, G, B (B*N, m, m)``,
            ``L, V, Phi (B*N,)``.
        J: Jacobians ``(B, N, m, n)``.
        Jdot_xdot: Curvature terms ``(B, N, m)``.
        yd: The copies' velocities ``J xdot``, ``(B, N, m)``.
        xd: The parent velocity ``(B, n)``.
        w: Weights ``(B, N)``; ``None`` is the constant 1.
        grad_w: Weight gradients with respect to the parent configuration ``(B, N, n)``;
            ``None`` is zero.
        metrics: Form ``G`` and ``B`` (``False``: ``None``, as in :func:`pullback`).

    Returns:
        The group's contribution to the parent's :class:`NaturalRMP` (to be added to the other
        children's).
    """
    Bsz, N, m, n = J.shape
    same_g = rmp.G is rmp.M
    same_b = rmp.B is rmp.G
    zero_b = getattr(rmp.B, _ZERO, False)  # a leaf without damping (tagged zeros)
    c_b = None if same_b or zero_b or not metrics else metric_scale(rmp)  # B = c G on every row
    gw_added = False  # h's L grad w already in fp
    f = rmp.f.view(Bsz, N, m)
    L, V, Phi = rmp.L.view(Bsz, N), rmp.V.view(Bsz, N), rmp.Phi.view(Bsz, N)
    if m == 1:
        # 1-D copies: scalars per copy, J_i = j_i^T
        Ms = rmp.M.view(Bsz, N)
        Gs = Ms if same_g else rmp.G.view(Bsz, N)
        Bs = Gs if same_b else rmp.B.view(Bsz, N)
        a = f[..., 0] if getattr(Jdot_xdot, _ZERO, False) else f[..., 0] - Ms * Jdot_xdot[..., 0]
        if w is not None:
            a = w * a
            wM = w * Ms
            wG = wM if same_g or not metrics else w * Gs
            wB = wG if same_b or not metrics else (Bs if zero_b or c_b is not None else w * Bs)
        else:
            wM, wG, wB = (Ms, Gs, Bs) if metrics else (Ms, Ms, Ms)
        if grad_w is not None:
            s = bdot(grad_w, xd)  # xd . grad w_i, (B, N)
            a = a - s * Gs * yd[..., 0]
        j = J.view(Bsz, N, n)
        if j.stride(0) == 0 and not _fusing():
            # one Jacobian for every sample (an expanded constant, e.g. joint-limit selectors):
            # the sums over N are plain matrix products with the (N, n) and (N, n*n) constants
            j0 = j[0]
            jj0 = (j0.unsqueeze(-1) * j0.unsqueeze(-2)).reshape(N, n * n)
            fp = a @ j0

            def contract(s: Tensor) -> Tensor:
                return (s @ jj0).view(Bsz, n, n)

        elif n <= _SMALL and _fusing():
            # tiny parent under torch.compile: broadcast products summed over N, which inductor
            # fuses (eager runs them slower than the batched matmuls below)
            fp = (j * a.unsqueeze(-1)).sum(1)
            jj = j.unsqueeze(-1) * j.unsqueeze(-2)  # (B, N, n, n)

            def contract(s: Tensor) -> Tensor:
                return (s.view(Bsz, N, 1, 1) * jj).sum(1)

        elif n <= SMALL and N <= SMALL and Bsz >= _ROWS:
            # small parent, few copies, a large batch in eager: the sums over N written out on
            # the (B,) columns (a batched matmul or a broadcast over trailing dims of 2-4 runs
            # several times slower on CPU; for a few rows the matmuls' fewer calls win);
            # matrices assembled batch-last, (B, n, n) views
            cols = [[j[:, i, p] for p in range(n)] for i in range(N)]

            def total(terms: list[Tensor]) -> Tensor:
                return sum(terms[1:], terms[0])

            fp = [total([cols[i][p] * a[:, i] for i in range(N)]) for p in range(n)]
            if grad_w is not None:  # h's L grad w, with the unweighted L
                fp = [
                    fp[p] + total([grad_w[:, i, p] * L[:, i] for i in range(N)]) for p in range(n)
                ]
                gw_added = True
            fp = torch.stack(fp, 0).t()

            def contract(s: Tensor) -> Tensor:
                sc = [[c * s[:, i] for c in cols[i]] for i in range(N)]
                ent = {
                    (p, q): total([sc[i][p] * cols[i][q] for i in range(N)])
                    for p in range(n)
                    for q in range(p, n)
                }
                rows = [ent[min(p, q), max(p, q)] for p in range(n) for q in range(n)]
                return torch.stack(rows, 0).view(n, n, -1).permute(2, 0, 1)

        else:
            jT = j.transpose(1, 2)  # (B, n, N)
            fp = _matmul(jT, a.unsqueeze(-1)).squeeze(-1)

            def contract(s: Tensor) -> Tensor:
                return _matmul(jT, s.unsqueeze(-1) * j)

        Mp = contract(wM)
        Gp = Mp if wG is wM else contract(wG)
        if zero_b and metrics:
            Bp = _zero_curvature(Mp)
        elif wB is wG or wB is wM:
            Bp = Gp if wB is wG else Mp
        elif c_b is not None:
            Bp = scalar(c_b, Gp) * Gp
        else:
            Bp = contract(wB)
    else:
        M = rmp.M.view(Bsz, N, m, m)
        G = M if same_g else rmp.G.view(Bsz, N, m, m)
        Bd = G if same_b else rmp.B.view(Bsz, N, m, m)
        a = f if getattr(Jdot_xdot, _ZERO, False) else f - (M @ Jdot_xdot.unsqueeze(-1))[..., 0]
        if w is not None:
            a = w.unsqueeze(-1) * a
            w4 = w.view(Bsz, N, 1, 1)
            wM = w4 * M
            wG = wM if same_g or not metrics else w4 * G
            wB = wG if same_b or not metrics else (Bd if zero_b else w4 * Bd)
        else:
            wM, wG, wB = (M, G, Bd) if metrics else (M, M, M)
        if grad_w is not None:
            s = bdot(grad_w, xd)
            a = a - s.unsqueeze(-1) * (G @ yd.unsqueeze(-1))[..., 0]
        J2 = J.reshape(Bsz, N * m, n)
        J2T = J2.transpose(1, 2)  # (B, n, N*m)
        fp = _matmul(J2T, a.reshape(Bsz, N * m, 1)).squeeze(-1)
        Mp = _matmul(J2T, (wM @ J).reshape(Bsz, N * m, n))
        Gp = Mp if wG is wM else _matmul(J2T, (wG @ J).reshape(Bsz, N * m, n))
        if zero_b and metrics:
            Bp = _zero_curvature(Mp)
        else:
            Bp = Gp if wB is wG else _matmul(J2T, (wB @ J).reshape(Bsz, N * m, n))
    if grad_w is not None and not gw_added:
        if _fusing():
            fp = fp + (grad_w * L.unsqueeze(-1)).sum(1)
        else:
            fp = fp + _matmul(grad_w.transpose(1, 2), L.unsqueeze(-1)).squeeze(-1)
    if w is not None:
        L, V, Phi = w * L, w * V, w * Phi
    if not metrics:
        Gp = Bp = None
    return NaturalRMP(f=fp, M=Mp, G=Gp, B=Bp, L=_sum1(L), V=_sum1(V), Phi=_sum1(Phi))


def _sum1(t: Tensor) -> Tensor:
    """``t.sum(1)`` for ``(B, N)``; a few contiguous-column adds for small N and many rows in
    eager (a reduction over a tiny axis is slow on CPU for many rows; the same sums in order)."""
    N = t.shape[1]
    if N > 4 or t.shape[0] < ROWS or _fusing():
        return t.sum(1)
    out = t[:, 0]
    for i in range(1, N):
        out = out + t[:, i]
    return out
