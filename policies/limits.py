"""A leaf RMP that keeps a robot inside its speed and acceleration limits.

It is a geometric dynamical system (:class:`~policies.rmp.GDSLeaf`) with a diagonal metric
and closed forms for ``Xi``, ``xi`` and ``grad Phi`` (tested against the generic autodiff leaf), so
an RMP-tree* that uses it keeps its Lyapunov function and energy identity.

* :class:`JointSpeedLimit`: a joint-space inertia and damping that grow with the joint speed
  relative to the velocity limits. The metric ``g_j = m_j + k_m s_j^2`` (``s_j = qd_j / vmax_j``)
  makes a fast joint heavy, so every other RMP's force moves it less (the resolved acceleration
  is ``M^-1 f`` with ``M >= diag(m_j + 2 k_m s_j^2)``), and the damping ``b_j = c + k_b s_j^2``
  brakes it, ``-b_j qd_j`` growing like ``s^3`` while the inertia grows like ``s^2``. With
  ``m_j`` proportional to ``1 / amax_j`` the joints with the lowest acceleration limit are the
  heaviest at rest as well.

Torch only; imports nothing of the package but :mod:`policies.rmp`.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from policies.rmp import GainError, GDSLeaf, NaturalRMP, ShapeError
from policies.rmp.algebra import cached, scalar

__all__ = ["JointSpeedLimit"]


def _vector(owner: str, name: str, value: float | Sequence[float], dim: int, strict: bool):
    vals = [float(value)] * dim if isinstance(value, int | float) else [float(v) for v in value]
    if len(vals) != dim:
        raise ShapeError(f"{owner}: {name} needs {dim} values (one per dimension), got {len(vals)}")
    for v in vals:
        ok = v > 0 if strict else v >= 0
        if not ok or v != v or v == float("inf"):
            raise GainError(
                f"{owner}: every {name} must be finite and {'> 0' if strict else '>= 0'}, "
                f"got {vals}"
            )
    return tuple(vals)


def _diag(v: Tensor) -> Tensor:
    """``diag(v)`` per sample, dims-first: ``(n, B) -> (n, n, B)``."""
    return torch.diag_embed(v.t(), dim1=0, dim2=1)


class JointSpeedLimit(GDSLeaf):
    """Joint-space inertia and damping growing with speed (no potential).

    With ``s = xdot / velocity_limits`` (elementwise)::

        G = diag(metric + metric_gain * s^2),   B = diag(damping + damping_gain * s^2)
        Xi = diag(metric_gain * s^2),           xi = 0,   Phi = 0
        M = G + Xi = diag(metric + 2 metric_gain s^2),    f = -B xdot

    Evaluated dims-first, as every leaf of :mod:`policies.rmp`: ``x, xdot (n, B)``, ``G, B, M
    (n, n, B)``, ``f (n, B)``, ``L, V, Phi (B,)``.

    Args:
        dim: Number of joints ``n``.
        velocity_limits: ``vmax`` per joint (rad/s), > 0.
        metric: Inertia at rest ``m_j`` (one value or one per joint), >= 0.
        metric_gain: Inertia growth ``k_m`` at ``s = 1``, >= 0.
        damping: Damping at rest ``c`` (1/s per unit metric of the parent; one value or per joint),
            >= 0.
        damping_gain: Damping growth ``k_b`` at ``s = 1``, >= 0.
    """

    def __init__(
        self,
        dim: int,
        *,
        velocity_limits: Sequence[float],
        metric: float | Sequence[float] = 0.0,
        metric_gain: float = 0.0,
        damping: float | Sequence[float] = 0.0,
        damping_gain: float = 0.0,
    ):
        name = "JointSpeedLimit"
        if not isinstance(dim, int) or dim < 1:
            raise ShapeError(f"{name}: dim must be a positive int, got {dim!r}")
        self.dim = dim
        self.velocity_limits = _vector(name, "velocity_limits", velocity_limits, dim, True)
        self.metric0 = _vector(name, "metric", metric, dim, False)
        self.metric_gain = _vector(name, "metric_gain", metric_gain, 1, False)[0]
        self.damping0 = _vector(name, "damping", damping, dim, False)
        self.damping_gain = _vector(name, "damping_gain", damping_gain, 1, False)[0]

    def _constants(self, xd: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``1 / velocity_limits``, ``metric``, ``damping`` as ``(n, 1)`` columns of ``xd``'s
        dtype/device (they broadcast over the batch of ``xd (n, B)``), made once per dtype/device
        and values (no host-to-tensor copies on the hot path)."""

        def make() -> tuple[Tensor, Tensor, Tensor]:
            t = dict(dtype=xd.dtype, device=xd.device)
            return (
                1.0 / torch.tensor(self.velocity_limits, **t).unsqueeze(-1),
                torch.tensor(self.metric0, **t).unsqueeze(-1),
                torch.tensor(self.damping0, **t).unsqueeze(-1),
            )

        key = (xd.dtype, xd.device, self.velocity_limits, self.metric0, self.damping0)
        return cached(self.__dict__.setdefault("_cache", {}), key, make)

    def _terms(self, xd: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        inv_v, metric0, damping0 = self._constants(xd)
        s2 = (xd * inv_v) ** 2
        mg = scalar(self.metric_gain, xd) * s2
        g = metric0 + mg
        b = damping0 + scalar(self.damping_gain, xd) * s2
        return s2, g, b, mg

    def metric(self, x, xd, aux):
        return _diag(self._terms(xd)[1])

    def damping(self, x, xd, aux):
        return _diag(self._terms(xd)[2])

    def potential(self, x, aux):
        return x.new_zeros(x.shape[1:])

    def potential_gradient(self, x, aux):
        return torch.zeros_like(x)

    def curvature(self, x, xd, aux):
        return _diag(self._terms(xd)[3]), torch.zeros_like(xd)

    def evaluate(self, x, xd, aux):
        _, g, b, xi_diag = self._terms(xd)
        ke = scalar(0.5, xd) * (g * xd * xd).sum(0)
        Phi = x.new_zeros(x.shape[1:])
        G = _diag(g)
        return NaturalRMP(f=-b * xd, M=_diag(g + xi_diag), G=G, B=_diag(b), L=ke, V=ke, Phi=Phi)

    def __repr__(self) -> str:
        return (
            f"JointSpeedLimit(dim={self.dim}, metric_gain={self.metric_gain}, "
            f"damping_gain={self.damping_gain})"
        )
