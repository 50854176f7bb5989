"""RMP-algebra*: ``pushforward``, ``pullback`` (pullback* of RMPfusion) and ``resolve``.

All functions are pure and batch-first: a state is ``(B, n)``, a matrix ``(B, n, n)``, a scalar
``(B,)``. They follow the dtype and device of their inputs and are differentiable end to end.

The notation follows the RMPfusion paper (Mukadam et al., CoRL 2019, Eq. 5, with the errata in
``shared/paper/ERRATA.md``): a child ``i`` with coordinate ``y_i = psi_i(x)``, Jacobian ``J_i``,
curvature ``Jdot_i xdot``, natural-form RMP ``[f_i, M_i]`` and stored ``G_i, B_i, L_i, V_i`` is
pulled back with the weight ``w_i(x)`` and its gradient ``grad w_i`` as::

    f = sum_i w_i J_i^T (f_i - M_i Jdot_i xdot) + h_i
    h_i = L_i grad w_i - (xdot^T grad w_i) J_i^T G_i J_i xdot
    M = sum_i w_i J_i^T M_i J_i,   G = sum_i w_i J_i^T G_i J_i,   B = sum_i w_i J_i^T B_i J_i
    L = sum_i w_i L_i,   V = sum_i w_i V_i,   Phi = sum_i w_i Phi_i

With every ``w_i = 1`` (and ``grad w_i = 0``) this is RMPflow's pullback.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import torch
from torch import Tensor

__all__ = ["NaturalRMP", "PullbackTerm", "pullback", "pushforward", "resolve"]


@dataclass(frozen=True)
class NaturalRMP:
    """An RMP in natural form with the extra node values that RMP-tree* stores.

    Attributes:
        f: Force map, ``(B, n)``.
        M: Inertia matrix, ``(B, n, n)``.
        G: Metric of the (pulled-back) GDS, ``(B, n, n)``.
        B: Damping matrix of the (pulled-back) GDS, ``(B, n, n)``.
        L: Lagrangian-like value ``1/2 xdot^T G xdot - Phi`` (weighted sums above leaves), ``(B,)``.
        V: Lyapunov value ``1/2 xdot^T G xdot + Phi`` (weighted sums above leaves), ``(B,)``.
        Phi: Potential (weighted sums above leaves), ``(B,)``.
    """

    f: Tensor
    M: Tensor
    G: Tensor
    B: Tensor
    L: Tensor
    V: Tensor
    Phi: Tensor

    def as_dict(self) -> dict[str, Tensor]:
        """Return the fields as a plain dict (shallow)."""
        return {fl.name: getattr(self, fl.name) for fl in fields(self)}


@dataclass(frozen=True)
class PullbackTerm:
    """One child's contribution to a pullback*.

    Attributes:
        rmp: The child's natural-form RMP and node values.
        J: Jacobian of the task map at the parent state, ``(B, m, n)``.
        Jdot_xdot: Curvature term ``Jdot xdot``, ``(B, m)``.
        w: Edge weight ``w(x, aux)``, ``(B,)``; ``None`` means the constant 1 (RMPflow).
        grad_w: Gradient of the weight with respect to the parent configuration, ``(B, n)``;
            ``None`` means zero (a constant weight).
    """

    rmp: NaturalRMP
    J: Tensor
    Jdot_xdot: Tensor
    w: Tensor | None = None
    grad_w: Tensor | None = None


def _mv(A: Tensor, v: Tensor) -> Tensor:
    """Batched matrix-vector product ``(B, m, n) x (B, n) -> (B, m)``."""
    return (A @ v.unsqueeze(-1)).squeeze(-1)


def pushforward(
    task_map, x: Tensor, xd: Tensor, aux: dict[str, Tensor]
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Push a parent state through a task map.

    Args:
        task_map: A :class:`policies.rmp.maps.TaskMap`.
        x: Parent configuration, ``(B, n)``.
        xd: Parent velocity, ``(B, n)``.
        aux: Auxiliary task state, each value ``(B, ...)``.

    Returns:
        ``(y, yd, J, Jdot_xdot)``: child configuration ``(B, m)``, child velocity ``J xdot``
        ``(B, m)``, Jacobian ``(B, m, n)`` and curvature term ``(B, m)``.
    """
    y, J, Jdot_xdot = task_map(x, xd, aux)
    return y, _mv(J, xd), J, Jdot_xdot


def pullback(terms: Sequence[PullbackTerm], xd: Tensor) -> NaturalRMP:
    """pullback* (paper Eq. 5): combine the children of one node into the node's RMP.

    Args:
        terms: One :class:`PullbackTerm` per child (at least one).
        xd: The parent velocity, ``(B, n)``; needed by the correction ``h_i``.

    Returns:
        The parent's :class:`NaturalRMP`.
    """
    if not terms:
        raise ValueError("pullback needs at least one child term")
    f = M = G = Bm = L = V = Phi = None
    for t in terms:
        r = t.rmp
        JT = t.J.transpose(-1, -2)
        f_i = _mv(JT, r.f - _mv(r.M, t.Jdot_xdot))
        M_i = JT @ r.M @ t.J
        G_i = JT @ r.G @ t.J
        B_i = JT @ r.B @ t.J
        L_i, V_i, Phi_i = r.L, r.V, r.Phi
        if t.w is not None:
            w = t.w
            wm = w[:, None, None]
            f_i = w[:, None] * f_i
            if t.grad_w is not None:
                gw = t.grad_w
                h = L_i[:, None] * gw - (xd * gw).sum(-1, keepdim=True) * _mv(G_i, xd)
                f_i = f_i + h
            M_i, G_i, B_i = wm * M_i, wm * G_i, wm * B_i
            L_i, V_i, Phi_i = w * L_i, w * V_i, w * Phi_i
        if f is None:
            f, M, G, Bm, L, V, Phi = f_i, M_i, G_i, B_i, L_i, V_i, Phi_i
        else:
            f, M, G, Bm = f + f_i, M + M_i, G + G_i, Bm + B_i
            L, V, Phi = L + L_i, V + V_i, Phi + Phi_i
    return NaturalRMP(f=f, M=M, G=G, B=Bm, L=L, V=V, Phi=Phi)


def _solve_2x2(M: Tensor, f: Tensor) -> tuple[Tensor, Tensor]:
    a, b, c, d = M[:, 0, 0], M[:, 0, 1], M[:, 1, 0], M[:, 1, 1]
    det = a * d - b * c
    scale = torch.maximum((a * d).abs(), (b * c).abs()).clamp_min(torch.finfo(M.dtype).tiny)
    ok = det.abs() > _rcond(M) * scale
    safe = torch.where(ok, det, torch.ones_like(det))
    x0 = (d * f[:, 0] - b * f[:, 1]) / safe
    x1 = (a * f[:, 1] - c * f[:, 0]) / safe
    return torch.stack((x0, x1), -1), ok


_RCOND = 1e-12


def _rcond(M: Tensor) -> float:
    """Relative pivot size below which ``M`` counts as singular: ``1e-12``, or ``10 n eps`` if larger
    (float32). Matrices flagged this way go to ``pinv``, which equals the exact solve wherever the
    singular values lie above pinv's own cut-off (``n eps``), so the flag is safe when too eager."""
    return max(_RCOND, 10 * M.shape[-1] * torch.finfo(M.dtype).eps)


def _pivots_ok(diag: Tensor, M: Tensor) -> Tensor:
    """Reject factorizations with a pivot ``|d_i| <= rcond max_j |d_j|`` (numerically singular)."""
    d = diag.abs()
    return d.amin(-1) > _rcond(M) * d.amax(-1)


def resolve(f: Tensor, M: Tensor) -> Tensor:
    """resolve: the acceleration ``a = M^+ f`` of a natural-form RMP.

    Where ``M`` is invertible the system is solved exactly: by Cholesky where ``M`` is symmetric
    positive definite (the usual case), by LU where it is invertible but not symmetric (a
    velocity-dependent metric makes ``Xi_G``, hence ``M``, non-symmetric), and in closed form for
    ``n <= 2``. Where ``M`` is singular (which Theorem 2 excludes but a degenerate tree can
    produce) the documented fallback is the Moore-Penrose pseudo-inverse, computed only for those
    batch entries. "Singular" means numerically: a factorization pivot (Cholesky, LU) or the 2x2
    determinant below ``rcond`` (``1e-12``, or ``10 n eps`` in float32) relative to the largest;
    a rank-deficient ``M`` rarely has an exactly zero pivot.

    Args:
        f: Force, ``(B, n)``.
        M: Inertia, ``(B, n, n)``.

    Returns:
        The acceleration ``(B, n)``.
    """
    n = M.shape[-1]
    if n == 1:
        m = M[:, 0, 0]
        ok = m != 0
        a = f / torch.where(ok, m, torch.ones_like(m))[:, None]
    elif n == 2:
        a, ok = _solve_2x2(M, f)
    else:
        asym = (M - M.transpose(-1, -2)).abs().amax((-1, -2))
        sym = asym <= 1e-10 * M.abs().amax((-1, -2))
        if bool(sym.all()):
            Lc, info = torch.linalg.cholesky_ex(M)
            # squared pivots: cond(M) >= (max L_ii / min L_ii)^2
            ok = (info == 0) & _pivots_ok(Lc.diagonal(dim1=-2, dim2=-1) ** 2, M)
            if bool(ok.all()):
                return torch.cholesky_solve(f.unsqueeze(-1), Lc).squeeze(-1)
        LU, piv, info = torch.linalg.lu_factor_ex(M)
        ok = (info == 0) & _pivots_ok(LU.diagonal(dim1=-2, dim2=-1), M)
        a = torch.linalg.lu_solve(LU, piv, f.unsqueeze(-1)).squeeze(-1)
    if not bool(ok.all()):
        bad = ~ok
        a = a.clone()
        a[bad] = _mv(torch.linalg.pinv(M[bad]), f[bad])
    return a
