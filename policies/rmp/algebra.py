"""RMP-algebra*: ``pushforward``, ``pullback`` (pullback* of RMPfusion) and ``resolve``.

All functions are pure and dims-first, with the batch axis last: a state is ``(n, B)``, a
Jacobian ``(m, n, B)``, a matrix ``(n, n, B)``, a scalar ``(B,)`` (``docs/design/core-layout.md``:
on the CPU every contraction over the small leading axes is then one vectorised loop over the
batch). They follow the dtype and device of their inputs and are differentiable end to end.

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

from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass, fields
from typing import TypeVar

import torch
from torch import Tensor

__all__ = ["NaturalRMP", "PullbackTerm", "add_rmps", "dot", "mm", "mv", "pullback", "pushforward"]


@dataclass(frozen=True)
class NaturalRMP:
    """An RMP in natural form with the extra node values that RMP-tree* stores.

    Attributes:
        f: Force map, ``(n, B)``.
        M: Inertia matrix, ``(n, n, B)``.
        G: Metric of the (pulled-back) GDS, ``(n, n, B)``; ``None`` if not formed (``metrics``).
        B: Damping matrix of the (pulled-back) GDS, ``(n, n, B)``; ``None`` as ``G``.
        L: Lagrangian-like value ``1/2 xdot^T G xdot - Phi`` (weighted sums above leaves), ``(B,)``.
        V: Lyapunov value ``1/2 xdot^T G xdot + Phi`` (weighted sums above leaves), ``(B,)``.
        Phi: Potential (weighted sums above leaves), ``(B,)``.
    """

    f: Tensor
    M: Tensor
    G: Tensor | None
    B: Tensor | None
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
        J: Jacobian of the task map at the parent state, ``(m, n, B)``.
        Jdot_xdot: Curvature term ``Jdot xdot``, ``(m, B)``.
        w: Edge weight ``w(x, aux)``, ``(B,)``; ``None`` means the constant 1 (RMPflow).
        grad_w: Gradient of the weight with respect to the parent configuration, ``(n, B)``;
            ``None`` means zero (a constant weight).
    """

    rmp: NaturalRMP
    J: Tensor
    Jdot_xdot: Tensor
    w: Tensor | None = None
    grad_w: Tensor | None = None


def dot(a: Tensor, b: Tensor) -> Tensor:
    """``sum_i a_i b_i`` over the leading axis: ``(n, ...), (n, ...) -> (...)`` (broadcasting)."""
    return (a * b).sum(0)


def norm(a: Tensor) -> Tensor:
    """``|a|`` over the leading axis: ``(n, ...) -> (...)``."""
    return dot(a, a).sqrt()


def mv(A: Tensor, v: Tensor) -> Tensor:
    """``A v``: ``(m, n, ...), (n, ...) -> (m, ...)`` (broadcasting)."""
    return (A * v.unsqueeze(0)).sum(1)


def mm(A: Tensor, C: Tensor) -> Tensor:
    """``A C``: ``(m, k, ...), (k, n, ...) -> (m, n, ...)`` (broadcasting)."""
    return (A.unsqueeze(2) * C.unsqueeze(0)).sum(1)


def batch_first_aux(aux: dict[str, Tensor]) -> dict[str, Tensor]:
    """Aux values ``(..., B)`` as ``(B, ...)`` views, for batch-first user callables."""
    return {k: v.movedim(-1, 0) for k, v in aux.items()}


def transpose(A: Tensor) -> Tensor:
    """``A^T`` of ``(m, n, ...)`` matrices: ``(n, m, ...)`` (a view)."""
    return A.transpose(0, 1)


# Fast-path markers. The closed-form maps tag the tensors they create (a Python attribute on the
# tensor object, invisible to torch) when the Jacobian is an expanded identity or the curvature
# is identically zero, and the 1-D barrier leaves tag their damping ``B = c G`` with ``(c, G)``;
# pullback* and pushforward then skip the products with them. Any other tensor (a user map, a
# test replacing the curvature by ``zeros_like``) takes the general path.
_IDENTITY = "_rmp_identity_jacobian"
_ZERO = "_rmp_zero_curvature"
_SCALED = "_rmp_scaled_metric"


def scaled_metric(c: float, G: Tensor) -> Tensor:
    """The damping ``c G`` of a leaf with metric ``G``, tagged so that a group pullback* scales
    the pulled-back metric instead of contracting ``B`` again (the tag holds ``G`` itself: it
    counts only for an RMP whose ``G`` is that tensor)."""
    Bd = scalar(c, G) * G
    setattr(Bd, _SCALED, (c, G))
    return Bd


def metric_scale(rmp: NaturalRMP) -> float | None:
    """``c`` where ``rmp.B`` is :func:`scaled_metric` of ``rmp.G``, else ``None``."""
    tag = getattr(rmp.B, _SCALED, None)
    return tag[0] if tag is not None and tag[1] is rmp.G else None


_CONSTANTS: dict[tuple, Tensor] = {}
_MAX_ENTRIES = 4096

_T = TypeVar("_T")


def cached(cache: dict, key: Hashable, make: Callable[[], _T]) -> _T:
    """``cache[key]``, made by ``make()`` on first use: the one rule of every constant cache of
    the hot path (no per-call host-to-tensor copies). ``key`` must hold everything ``make``
    reads (dtype, device and the source values), so a changed source makes a new entry instead
    of returning a stale one.

    ``make`` runs outside ``inference_mode``, so the cached tensors are plain tensors that
    autograd can save later even when the first call was under ``inference_mode``. While
    ``torch.compile`` traces, the cache is not read and ``make()`` is returned: a constant of the
    graph built from the sources, which dynamo guards like any other value the trace read (a
    cache lookup inside the graph would add guards on the whole dict to every call).
    """
    if torch.compiler.is_compiling():
        return make()
    c = cache.get(key)
    if c is not None:
        return c
    with torch.inference_mode(False):
        c = make()
    if len(cache) >= _MAX_ENTRIES:  # many distinct sources (e.g. randomised gains): start over
        cache.clear()
    cache[key] = c
    return c


def constant_like(owner: object, name: str, value: Tensor, x: Tensor) -> Tensor:
    """``value`` (a constant tensor of ``owner``: a buffer, a task map's matrix) in ``x``'s
    dtype and device.

    Returned as it is when it already has them; otherwise converted and cached on ``owner``
    under ``name``, keyed by the tensor's identity and its version counter, so assigning a new
    tensor or changing it in place takes effect at the next call.
    """
    if value.dtype == x.dtype and value.device == x.device:
        return value.detach()
    if torch.compiler.is_compiling():
        return value.detach().to(dtype=x.dtype, device=x.device)
    cache = owner.__dict__.setdefault("_rmp_constants", {})
    key = (name, x.dtype, x.device)
    hit = cache.get(key)
    if hit is not None and hit[0] is value and hit[1] == value._version:
        return hit[2]
    with torch.inference_mode(False):
        c = value.detach().to(dtype=x.dtype, device=x.device).clone()
    cache[key] = (value, value._version, c)
    return c


_SCALARS: dict[tuple, Tensor] = {}


def scalar(value: float, x: Tensor) -> Tensor | float:
    """The Python number ``value`` as a cached 0-d tensor in ``x``'s dtype and device, for
    arithmetic with ``x`` in the eager hot path (``value`` itself under ``torch.compile``).

    ``x * 2.0`` wraps the number as a float64 0-d tensor and casts it to ``x``'s dtype on every
    call (``aten::to``, ``_to_copy``, ``empty_strided``, ``copy_``: ~1.2 us per operation for one
    float32 state on this project's CPUs, a hundred times per Franka predict); ``x *
    scalar(2.0, x)`` reuses one 0-d tensor. The result is bitwise the same for ``+ - *`` and
    ``x / c``: the operation casts the number to ``x``'s dtype either way. Not for ``c / x``
    (torch computes a number over a tensor as ``x.reciprocal() * c``; only ``c = 1`` gives the
    same bits) nor for exponents (``pow`` has scalar fast paths).
    """
    if torch.compiler.is_compiling():
        return value
    k = (value, x.dtype, x.device)
    c = _SCALARS.get(k)
    if c is None:
        if len(_SCALARS) >= _MAX_ENTRIES:  # many distinct numbers: start over
            _SCALARS.clear()
        with torch.inference_mode(False):
            c = torch.tensor(value, dtype=x.dtype, device=x.device)
        _SCALARS[k] = c
    return c


def _eye(n: int, x: Tensor) -> Tensor:
    """The identity ``(n, n)`` in ``x``'s dtype/device (:func:`cached`)."""
    return cached(
        _CONSTANTS,
        ("eye", n, x.dtype, x.device),
        lambda: torch.eye(n, dtype=x.dtype, device=x.device),
    )


def _identity_jacobian(x: Tensor) -> Tensor:
    """``I`` expanded to ``(n, n, B)`` for ``x (n, B)``, tagged as an identity Jacobian."""
    n = x.shape[0]
    J = _eye(n, x).unsqueeze(-1).expand(n, n, *x.shape[1:])
    setattr(J, _IDENTITY, True)
    return J


def _zero_curvature(y: Tensor) -> Tensor:
    """Zeros of ``y``'s shape (one expanded 0-d tensor: nothing allocated per row), tagged as a
    zero term (a curvature, a damping) that pullback* skips. A new 0-d tensor per call: a shared
    one would carry an in-place write on a returned term into every later call."""
    z = y.new_zeros(()).expand(y.shape)
    setattr(z, _ZERO, True)
    return z


def pushforward(
    task_map, x: Tensor, xd: Tensor, aux: dict[str, Tensor]
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Push a parent state through a task map.

    Args:
        task_map: A :class:`policies.rmp.maps.TaskMap`.
        x: Parent configuration, ``(n, B)``.
        xd: Parent velocity, ``(n, B)``.
        aux: Auxiliary task state, each value ``(..., B)``.

    Returns:
        ``(y, yd, J, Jdot_xdot)``: child configuration ``(m, B)``, child velocity ``J xdot``
        ``(m, B)``, Jacobian ``(m, n, B)`` and curvature term ``(m, B)``.
    """
    y, J, Jdot_xdot = task_map(x, xd, aux)
    if getattr(J, _IDENTITY, False):
        return y, xd, J, Jdot_xdot
    return y, mv(J, xd), J, Jdot_xdot


def pullback(terms: Sequence[PullbackTerm], xd: Tensor, *, metrics: bool = True) -> NaturalRMP:
    """pullback* (paper Eq. 5): combine the children of one node into the node's RMP.

    Args:
        terms: One :class:`PullbackTerm` per child (at least one).
        xd: The parent velocity, ``(n, B)``; needed by the correction ``h_i``.
        metrics: Form ``G`` and ``B``. They feed neither the node's ``f``, ``M`` nor ``V``, only
            its parent's pullback*: ``False`` (the root of an action) leaves them ``None``.

    Returns:
        The parent's :class:`NaturalRMP`.
    """
    if not terms:
        raise ValueError("pullback needs at least one child term")
    f = M = G = Bm = L = V = Phi = None
    g_is_m = True  # every G_i is M_i: the sum G is the sum M (kept as one tensor)
    for t in terms:
        r, J, c, w = t.rmp, t.J, t.Jdot_xdot, t.w
        gw = None if w is None else t.grad_w
        identity = getattr(J, _IDENTITY, False)
        # without metrics, B_i is never formed, and G_i only where h reads J^T G_i J xd
        same_g = r.G is r.M or not (metrics or gw is not None)
        same_b = r.B is r.G or not metrics
        zero_b = getattr(r.B, _ZERO, False)
        c_b = None if same_b or zero_b else metric_scale(r)  # B = c G: J^T B J = c J^T G J
        a = r.f if getattr(c, _ZERO, False) else r.f - mv(r.M, c)
        if identity:  # J = I: J^T A J = A, J^T v = v
            f_i, M_i = a, r.M
            G_i = M_i if same_g else r.G
            B_i = G_i if same_b else r.B
            if w is None:
                c_b = None  # r.B is c G_i already
        else:
            JT = transpose(J)
            f_i, M_i = mv(JT, a), mm(JT, mm(r.M, J))
            G_i = M_i if same_g else mm(JT, mm(r.G, J))
            if same_b or c_b is not None:
                B_i = G_i  # c G: tagged below
            else:
                B_i = _zero_curvature(M_i) if zero_b else mm(JT, mm(r.B, J))
        Gxd = None if gw is None else mv(G_i, xd)  # J^T G_i J xd, unweighted
        if not metrics:
            G_i = B_i = M_i  # read by nothing above this node
            c_b = None
        L_i, V_i, Phi_i = r.L, r.V, r.Phi
        if w is not None:
            g_was_m, b_was_g = G_i is M_i, B_i is G_i
            f_i, M_i = w * f_i, w * M_i
            G_i = M_i if g_was_m else w * G_i
            if b_was_g:
                B_i = G_i
            elif not (zero_b or c_b is not None):
                B_i = w * B_i
            if gw is not None:
                # h = L grad w - (xd . grad w) J^T G J xd   (G unweighted)
                f_i = f_i + torch.addcmul(L_i * gw, dot(xd, gw), Gxd, value=-1)
            L_i, V_i, Phi_i = w * L_i, w * V_i, w * Phi_i
        if c_b is not None:
            B_i = scaled_metric(c_b, G_i)
        g_is_m = g_is_m and G_i is M_i
        if f is None:
            f, M, G, Bm, L, V, Phi = f_i, M_i, G_i, B_i, L_i, V_i, Phi_i
        else:
            f, M = f + f_i, M + M_i
            if metrics:
                G, Bm = (M if g_is_m else G + G_i), _add_b(Bm, B_i)
            L, V, Phi = L + L_i, V + V_i, Phi + Phi_i
    if not metrics:
        G = Bm = None
    return NaturalRMP(f=f, M=M, G=G, B=Bm, L=L, V=V, Phi=Phi)


def _add_b(a: Tensor, b: Tensor) -> Tensor:
    """``a + b`` for damping matrices, skipping tagged zeros."""
    if getattr(a, _ZERO, False):
        return b
    return a if getattr(b, _ZERO, False) else a + b


def add_rmps(a: NaturalRMP, b: NaturalRMP) -> NaturalRMP:
    """The sum of two children's pulled-back contributions (``G is M`` kept where both have it;
    without metrics, ``G`` and ``B`` are ``None`` in both and in the sum)."""
    M = a.M + b.M
    G = Bm = None
    if a.G is not None:
        G = M if (a.G is a.M and b.G is b.M) else a.G + b.G
        Bm = G if (a.B is a.G and b.B is b.G) else _add_b(a.B, b.B)
    return NaturalRMP(f=a.f + b.f, M=M, G=G, B=Bm, L=a.L + b.L, V=a.V + b.V, Phi=a.Phi + b.Phi)
