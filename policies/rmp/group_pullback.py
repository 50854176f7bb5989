"""pullback* of a stacked group of N children (:mod:`policies.rmp.groups`) in one contraction
over N: the sums of :func:`policies.rmp.algebra.pullback` over the copies, with the copies' RMPs
evaluated on ``N*B`` rows (``row = i * B + b``, so the rows are the ``(N, B)`` axes flattened).
"""

from __future__ import annotations

import torch
from torch import Tensor

from policies.rmp.algebra import (
    _ZERO,
    NaturalRMP,
    _zero_curvature,
    dot,
    metric_scale,
    mv,
    scalar,
)

__all__ = ["pullback_group"]

_BROADCAST = 3
"""Largest parent dimension whose 1-D group contractions are broadcast products over an
``(n, n, N, B)`` temporary; above it, batched matrix products."""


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
    RMPs evaluated on ``N*B`` rows (``row = i * B + b``).

    Args:
        rmp: The copies' RMP on the rows: ``f (m, N*B)``, ``M, G, B (m, m, N*B)``,
            ``L, V, Phi (N*B,)``.
        J: Jacobians ``(m, n, N, B)``.
        Jdot_xdot: Curvature terms ``(m, N, B)``.
        yd: The copies' velocities ``J xdot``, ``(m, N, B)``.
        xd: The parent velocity ``(n, B)``.
        w: Weights ``(N, B)``; ``None`` is the constant 1.
        grad_w: Weight gradients with respect to the parent configuration ``(n, N, B)``;
            ``None`` is zero.
        metrics: Form ``G`` and ``B`` (``False``: ``None``, as in :func:`pullback`).

    Returns:
        The group's contribution to the parent's :class:`NaturalRMP` (to be added to the other
        children's).
    """
    m, n, N, B = J.shape
    same_g = rmp.G is rmp.M or not (metrics or grad_w is not None)
    same_b = rmp.B is rmp.G or not metrics
    zero_b = getattr(rmp.B, _ZERO, False)
    c_b = None if same_b or zero_b else metric_scale(rmp)  # B = c G on every row
    f = rmp.f.view(m, N, B)
    L, V, Phi = rmp.L.view(N, B), rmp.V.view(N, B), rmp.Phi.view(N, B)
    M = rmp.M.view(m, m, N, B)
    G = M if same_g else rmp.G.view(m, m, N, B)
    Bd = rmp.B.view(m, m, N, B)
    if m == 1:  # 1-D copies: scalars per copy (N, B), J_i = j_i^T
        M, G, Bd = M[0, 0], G[0, 0], Bd[0, 0]
        G = M if same_g else G
        a = f[0] if getattr(Jdot_xdot, _ZERO, False) else f[0] - M * Jdot_xdot[0]
        if w is not None:
            a = w * a
        if grad_w is not None:
            a = a - dot(grad_w, xd.unsqueeze(1)) * G * yd[0]  # (xd . grad w_i) G_i y_i
        j = J[0]  # (n, N, B)
        if j.stride(-1) == 0:
            # one Jacobian for every sample (an expanded constant, e.g. joint-limit selectors):
            # the sums over N are matrix products with the (n, N) and (n*n, N) constants
            j0 = j[..., 0]
            jj0 = (j0.unsqueeze(1) * j0.unsqueeze(0)).reshape(n * n, N)
            fp = j0 @ a

            def contract(s: Tensor) -> Tensor:
                return (jj0 @ s).view(n, n, B)

        elif n <= _BROADCAST:
            fp = (j * a).sum(1)
            jj = j.unsqueeze(1) * j.unsqueeze(0)  # (n, n, N, B)

            def contract(s: Tensor) -> Tensor:
                return (jj * s).sum(2)

        else:
            # a large parent: batched matrix products over the copies, batch-first (the layout
            # of bmm), instead of (n, n, N, B) temporaries
            jb = j.permute(2, 1, 0).contiguous()  # (B, N, n)
            fp = torch.bmm(a.t().unsqueeze(1), jb).squeeze(1).t()

            def contract(s: Tensor) -> Tensor:  # sum_i s_i j_i j_i^T
                return torch.bmm(jb.transpose(1, 2), jb * s.t().unsqueeze(-1)).permute(1, 2, 0)

    else:
        a = f if getattr(Jdot_xdot, _ZERO, False) else f - mv(M, Jdot_xdot)
        if w is not None:
            a = w * a
        if grad_w is not None:
            a = a - dot(grad_w, xd.unsqueeze(1)) * mv(G, yd)
        fp = (J * a.unsqueeze(1)).sum((0, 2))

        def contract(s: Tensor) -> Tensor:  # sum_i J_i^T s_i J_i, s (m, m, N, B)
            SJ = (s.unsqueeze(2) * J.unsqueeze(0)).sum(1)  # (m, n, N, B)
            return (J.unsqueeze(2) * SJ.unsqueeze(1)).sum((0, 3))

    wM = M if w is None else w * M
    wG = wM if G is M or not metrics else (G if w is None else w * G)
    wB = None
    if metrics and not (same_b or zero_b or c_b is not None):
        wB = Bd if w is None else w * Bd
    Mp = contract(wM)
    Gp = Mp if wG is wM else contract(wG)
    if zero_b and metrics:
        Bp = _zero_curvature(Mp)
    elif c_b is not None:
        Bp = scalar(c_b, Gp) * Gp
    else:
        Bp = Gp if wB is None else contract(wB)
    if grad_w is not None:
        fp = fp + (grad_w * L).sum(1)  # h's L grad w, with the unweighted L
    if w is not None:
        L, V, Phi = w * L, w * V, w * Phi
    if not metrics:
        Gp = Bp = None
    return NaturalRMP(f=fp, M=Mp, G=Gp, B=Bp, L=L.sum(0), V=V.sum(0), Phi=Phi.sum(0))
