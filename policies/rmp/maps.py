"""Task maps: the edges' transformations ``y = psi(x)`` of an RMP-tree*.

A task map returns, for a batch of parent states ``x (n, B)`` (dims-first, the batch axis last),
the child coordinate ``y`` ``(m, B)``, the Jacobian ``J = dpsi/dx`` ``(m, n, B)`` and the
curvature term ``Jdot xdot`` ``(m, B)``. The
common maps have closed forms; :class:`AutodiffMap` derives both derivatives of any
differentiable callable with :mod:`torch.func`. Maps hold no learnable parameters; their
constants follow the dtype and device of the input.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from policies.rmp.algebra import (
    _identity_jacobian,
    _zero_curvature,
    constant_like,
    dot,
    norm,
    scalar,
)
from policies.rmp.errors import GainError, ShapeError

__all__ = [
    "AffineMap",
    "AutodiffMap",
    "IdentityMap",
    "JointLimitMap",
    "SphereDistanceMap",
    "TaskMap",
    "TranslationMap",
]

Aux = dict[str, Tensor]


class TaskMap(ABC):
    """Base class of task maps.

    Subclasses set ``in_dim`` and ``out_dim`` (``None`` for "any", checked when the tree is
    built), list the auxiliary keys they read in ``aux_keys`` and implement :meth:`forward`.
    """

    in_dim: int | None = None
    out_dim: int | None = None
    aux_keys: tuple[str, ...] = ()

    @abstractmethod
    def forward(self, x: Tensor, xd: Tensor, aux: Aux) -> tuple[Tensor, Tensor, Tensor]:
        """Evaluate the map.

        Args:
            x: Parent configuration ``(n, B)``.
            xd: Parent velocity ``(n, B)``.
            aux: Auxiliary task state (values ``(..., B)``).

        Returns:
            ``(y (m, B), J (m, n, B), Jdot_xdot (m, B))``.
        """

    def __call__(self, x: Tensor, xd: Tensor, aux: Aux) -> tuple[Tensor, Tensor, Tensor]:
        return self.forward(x, xd, aux)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(in_dim={self.in_dim}, out_dim={self.out_dim})"


def _positive_dim(name: str, value: int) -> int:
    if not isinstance(value, int) or value < 1:
        raise ShapeError(f"{name} must be a positive int, got {value!r}")
    return value


class IdentityMap(TaskMap):
    """``y = x``. Used for root-native RMPs (damper, identity metric)."""

    def __init__(self, dim: int):
        self.in_dim = self.out_dim = _positive_dim("dim", dim)

    def forward(self, x, xd, aux):
        return x, _identity_jacobian(x), _zero_curvature(x)


class AffineMap(TaskMap):
    """``y = A x + b - aux[offset_key]`` with constant ``A (m, n)`` and ``b (m,)``.

    Args:
        A: The linear part, ``(m, n)``.
        b: Constant offset ``(m,)``; default zero.
        offset_key: Optional auxiliary key whose value ``(m, B)`` is subtracted (e.g. ``"goal"``
            to put the goal at the origin of the attractor space).
    """

    def __init__(
        self, A: Tensor | Sequence[Sequence[float]], b=None, offset_key: str | None = None
    ):
        A = torch.as_tensor(A, dtype=torch.float64)
        if A.ndim != 2:
            raise ShapeError(f"AffineMap: A must be a (m, n) matrix, got shape {tuple(A.shape)}")
        self.A = A
        self.out_dim, self.in_dim = A.shape
        self.b = None if b is None else torch.as_tensor(b, dtype=torch.float64)
        if self.b is not None and self.b.shape != (self.out_dim,):
            raise ShapeError(
                f"AffineMap: b must have shape ({self.out_dim},), got {tuple(self.b.shape)}"
            )
        self.offset_key = offset_key
        self.aux_keys = () if offset_key is None else (offset_key,)

    def forward(self, x, xd, aux):
        A = constant_like(self, "A", self.A, x)
        y = A @ x
        if self.b is not None:
            y = y + constant_like(self, "b", self.b, x).unsqueeze(-1)
        if self.offset_key is not None:
            y = y - aux[self.offset_key]
        J = A.unsqueeze(-1).expand(*A.shape, x.shape[-1])
        return y, J, _zero_curvature(y)


class TranslationMap(TaskMap):
    """``y = x - aux[offset_key]``: moves e.g. the goal to the origin (attractor space)."""

    def __init__(self, dim: int, offset_key: str):
        self.in_dim = self.out_dim = _positive_dim("dim", dim)
        self.offset_key = offset_key
        self.aux_keys = (offset_key,)

    def forward(self, x, xd, aux):
        return x - aux[self.offset_key], _identity_jacobian(x), _zero_curvature(x)


class SphereDistanceMap(TaskMap):
    """Distance from a point to a sphere (circle, or cylinder with ``axes``), RMPflow style.

    ``e = P (x - c)`` where ``P`` keeps the coordinates in ``axes`` (all by default; ``(0, 1)``
    gives the distance to an infinite vertical cylinder). With ``s = r + margin``::

        normalize=True:   y = |e| / s - 1     (RMPflow's normalised distance; 0 on the surface)
        normalize=False:  y = |e| - s

    The centre and radius are constants or read from the auxiliary state.

    Args:
        dim: Dimension of the parent space.
        center: Constant centre ``(dim,)``; exclusive with ``center_key``.
        radius: Constant radius (> 0); exclusive with ``radius_key``.
        center_key: Auxiliary key of the centre, value ``(dim, B)`` (or ``(len(axes), B)``).
        radius_key: Auxiliary key of the radius, value ``(B,)`` or ``(1, B)``.
        margin: Added to the radius, e.g. the radius of a control-point sphere (m, >= 0).
        axes: Coordinates that count; ``None`` for all.
        normalize: Whether to divide by ``r + margin``.
    """

    out_dim = 1

    def __init__(
        self,
        dim: int,
        *,
        center: Sequence[float] | None = None,
        radius: float | None = None,
        center_key: str | None = None,
        radius_key: str | None = None,
        margin: float = 0.0,
        axes: Sequence[int] | None = None,
        normalize: bool = True,
    ):
        self.in_dim = _positive_dim("dim", dim)
        if (center is None) == (center_key is None):
            raise ShapeError("SphereDistanceMap: give exactly one of center= or center_key=")
        if (radius is None) == (radius_key is None):
            raise ShapeError("SphereDistanceMap: give exactly one of radius= or radius_key=")
        if radius is not None and not radius > 0:
            raise GainError(f"SphereDistanceMap: radius must be > 0, got {radius!r}")
        if not margin >= 0:
            raise GainError(f"SphereDistanceMap: margin must be >= 0, got {margin!r}")
        self.axes = tuple(range(dim)) if axes is None else tuple(int(a) for a in axes)
        if not self.axes or any(a < 0 or a >= dim for a in self.axes):
            raise ShapeError(f"SphereDistanceMap: axes must lie in [0, {dim}), got {self.axes}")
        self.center = None if center is None else torch.as_tensor(center, dtype=torch.float64)
        if self.center is not None and self.center.shape[-1] not in (dim, len(self.axes)):
            raise ShapeError(
                f"SphereDistanceMap: center must have {dim} (or {len(self.axes)}) entries, "
                f"got {tuple(self.center.shape)}"
            )
        self.radius = radius
        self.center_key, self.radius_key = center_key, radius_key
        self.margin = float(margin)
        self.normalize = normalize
        self.aux_keys = tuple(k for k in (center_key, radius_key) if k is not None)
        self._full = self.axes == tuple(range(dim))

    def _center(self, x: Tensor, aux: Aux) -> Tensor:
        if self.center is not None:
            c = constant_like(self, "center", self.center, x).unsqueeze(-1)
        else:
            c = aux[self.center_key]
        if c.shape[0] != len(self.axes) and not self._full:
            c = c[list(self.axes)]
        return c

    def forward(self, x, xd, aux):
        s = None
        if self.radius is None:
            r = aux[self.radius_key]
            s = r if r.ndim == 1 else r.reshape(-1)
            s = s + scalar(self.margin, x) if self.margin else s
        if self._full:
            xa, va = x, xd
        else:
            idx = list(self.axes)
            xa, va = x[idx], xd[idx]
        e = xa - self._center(x, aux)
        n = norm(e)
        inv_n = scalar(1.0, x) / n
        uv = dot(e, va) * inv_n  # u . va with u = e / |e|
        curv = (dot(va, va) - uv * uv) * inv_n
        if not self.normalize:
            y = n - (self.radius + self.margin if s is None else s)
            inv = inv_n
        elif s is None:
            c = scalar(1.0 / (self.radius + self.margin), x)
            y = n * c - scalar(1.0, x)
            inv, curv = inv_n * c, curv * c
        else:
            y = n / s - scalar(1.0, x)
            inv = inv_n / s
            curv = curv / s
        ua = e * inv  # the gradient of y: e / (|e| s), or e / |e| without normalising
        if self._full:
            J = ua.unsqueeze(0)
        else:
            J = x.new_zeros(1, *x.shape)
            J[0, list(self.axes)] = ua
        return y.unsqueeze(0), J, curv.unsqueeze(0)


class JointLimitMap(TaskMap):
    """1-D distance of one coordinate to a joint limit.

    ``side="upper"``: ``y = limit - x_j`` (positive below the upper limit);
    ``side="lower"``: ``y = x_j - limit`` (positive above the lower limit).

    Args:
        dim: Dimension of the parent configuration space.
        index: Coordinate ``j``.
        limit: The limit value (rad or m).
        side: ``"upper"`` or ``"lower"``.
    """

    out_dim = 1

    def __init__(self, dim: int, index: int, limit: float, side: str):
        self.in_dim = _positive_dim("dim", dim)
        if not 0 <= index < dim:
            raise ShapeError(f"JointLimitMap: index must lie in [0, {dim}), got {index}")
        if side not in ("upper", "lower"):
            raise ShapeError(f"JointLimitMap: side must be 'upper' or 'lower', got {side!r}")
        self.index, self.limit, self.side = index, float(limit), side
        self._sign = -1.0 if side == "upper" else 1.0

    def forward(self, x, xd, aux):
        y = self._sign * (x[self.index : self.index + 1] - self.limit)
        J = x.new_zeros(1, x.shape[0], 1)
        J[0, self.index] = self._sign
        return y, J.expand(1, x.shape[0], x.shape[1]), _zero_curvature(y)


class AutodiffMap(TaskMap):
    """A task map from any differentiable callable, derivatives by :mod:`torch.func`.

    ``J`` comes from ``jacfwd`` and ``Jdot xdot`` is the second directional derivative
    ``d^2 psi(x)[xdot, xdot]`` (a jvp of a jvp), both vmapped over the batch (the last axis).

    Args:
        fn: ``fn(x, aux) -> y`` for ONE state: ``x (n,)``, aux values without the batch axis,
            ``y (m,)``. Must be differentiable twice.
        in_dim: ``n``.
        out_dim: ``m``.
        aux_keys: The auxiliary keys ``fn`` reads.
    """

    def __init__(
        self,
        fn: Callable[[Tensor, Aux], Tensor],
        in_dim: int,
        out_dim: int,
        aux_keys: Sequence[str] = (),
    ):
        self.fn = fn
        self.in_dim = _positive_dim("in_dim", in_dim)
        self.out_dim = _positive_dim("out_dim", out_dim)
        self.aux_keys = tuple(aux_keys)

    def _single(self, x: Tensor, xd: Tensor, aux: Aux):
        def f(z):
            return self.fn(z, aux)

        def vel(z):
            return torch.func.jvp(f, (z,), (xd,))[1]

        y = f(x)
        J = torch.func.jacfwd(f)(x)
        curv = torch.func.jvp(vel, (x,), (xd,))[1]
        return y, J, curv

    def forward(self, x, xd, aux):
        sub = {k: aux[k] for k in self.aux_keys}
        y, J, curv = torch.func.vmap(self._single, in_dims=-1, out_dims=-1)(x, xd, sub)
        # torch.func can return float64 derivatives for float32 input (e.g. a 0-d ``z.sum() + 0.3``
        # under jacfwd, torch 2.13); the dtype must follow the input.
        return y, J.to(x.dtype), curv.to(x.dtype)
