"""GDS leaf RMPs.

A leaf is a geometric dynamical system (GDS) given by a metric ``G(x, xdot)``, a damping
``B(x, xdot)`` and a potential ``Phi(x)``. The algebra is written once in :class:`GDSLeaf`::

    M = G + Xi_G,                 f = -grad Phi - B xdot - xi_G
    Xi_G = 1/2 sum_i xdot_i d(g_i)/d(xdot)          (g_i the i-th column of G)
    xi_G = Gbar xdot - 1/2 grad_x(xdot^T G xdot),   Gbar = [d(g_i)/dx xdot]_i
    L = 1/2 xdot^T G xdot - Phi,  V = 1/2 xdot^T G xdot + Phi

The base class derives ``grad Phi``, ``Xi`` and ``xi`` by autodiff (:mod:`torch.func`); the
standard RMPflow leaves override them with closed forms (tested against the base class).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence

import torch
from torch import Tensor
from torch.nn.functional import softplus

from policies.rmp.algebra import (
    NaturalRMP,
    _zero_curvature,
    batch_first_aux,
    dot,
    mv,
    scalar,
    scaled_metric,
)
from policies.rmp.algebra import _eye as _eye_n
from policies.rmp.errors import GainError, ShapeError

__all__ = [
    "CollisionAvoidance",
    "Damper",
    "FunctionalGDSLeaf",
    "GDSLeaf",
    "GoalAttractor",
    "IdentityMetric",
    "JointLimit",
    "Leaf",
]

Aux = dict[str, Tensor]


def _check_gain(owner: str, name: str, value: float, *, strict: bool = False) -> float:
    value = float(value)
    ok = value > 0 if strict else value >= 0
    if not ok or value != value or value == float("inf"):
        bound = "> 0" if strict else ">= 0"
        raise GainError(f"{owner}: {name} must be finite and {bound}, got {value!r}")
    return value


def _quad(A: Tensor, v: Tensor) -> Tensor:
    """``v^T A v`` batched: ``(n, n, B), (n, B) -> (B,)``."""
    return dot(v, mv(A, v))


class Leaf(ABC):
    """Base of leaf RMPs: ``evaluate(x, xd, aux) -> NaturalRMP``, dims-first (``x (m, B)``).

    ``dim`` is the leaf's task-space dimension (``None`` for any), ``aux_keys`` the auxiliary
    keys it reads.
    """

    dim: int | None = None
    aux_keys: tuple[str, ...] = ()

    @abstractmethod
    def evaluate(self, x: Tensor, xd: Tensor, aux: Aux) -> NaturalRMP:
        """Evaluate the leaf at ``x, xd`` ``(m, B)``."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(dim={self.dim})"


class GDSLeaf(Leaf):
    """A GDS leaf: subclasses give ``metric``, ``damping`` and ``potential``.

    :meth:`potential_gradient` and :meth:`curvature` default to autodiff; override them with
    closed forms where known.
    """

    @abstractmethod
    def metric(self, x: Tensor, xd: Tensor, aux: Aux) -> Tensor:
        """``G(x, xdot)``, symmetric positive semi-definite, ``(m, m, B)``."""

    @abstractmethod
    def damping(self, x: Tensor, xd: Tensor, aux: Aux) -> Tensor:
        """``B(x, xdot)``, positive semi-definite, ``(m, m, B)``."""

    @abstractmethod
    def potential(self, x: Tensor, aux: Aux) -> Tensor:
        """``Phi(x)``, ``(B,)``."""

    def potential_gradient(self, x: Tensor, aux: Aux) -> Tensor:
        """``grad Phi(x)``, ``(m, B)``; autodiff by default."""
        return torch.func.grad(lambda z: self.potential(z, aux).sum())(x)

    def curvature(self, x: Tensor, xd: Tensor, aux: Aux) -> tuple[Tensor, Tensor]:
        """``(Xi_G (m, m, B), xi_G (m, B))``; autodiff by default."""

        def Gv(v: Tensor) -> Tensor:
            return mv(self.metric(x, v, aux), xd).sum(-1)

        Xi = 0.5 * torch.func.jacrev(Gv)(xd)  # (m, m, B): d(sum_b G(x, v) xd)_j / dv_kb
        Gbar = torch.func.jvp(lambda z: self.metric(z, xd, aux), (x,), (xd,))[1]
        grad_e = torch.func.grad(lambda z: _quad(self.metric(z, xd, aux), xd).sum())(x)
        xi = mv(Gbar, xd) - 0.5 * grad_e
        return Xi, xi

    def evaluate(self, x: Tensor, xd: Tensor, aux: Aux) -> NaturalRMP:
        G = self.metric(x, xd, aux)
        Bd = self.damping(x, xd, aux)
        Phi = self.potential(x, aux)
        Xi, xi = self.curvature(x, xd, aux)
        gPhi = self.potential_gradient(x, aux)
        f = -gPhi - mv(Bd, xd) - xi
        ke = 0.5 * _quad(G, xd)
        return NaturalRMP(f=f, M=G + Xi, G=G, B=Bd, L=ke - Phi, V=ke + Phi, Phi=Phi)


class FunctionalGDSLeaf(GDSLeaf):
    """The generic leaf: a GDS from three batched callables; Xi, xi and grad Phi by autodiff.

    The callables are batch-first, torch's usual convention (the leaf transposes to and from the
    core's dims-first layout): ``x, xd (B, m)``, aux values ``(B, ...)``.

    Args:
        dim: Task-space dimension ``m``.
        metric: ``G(x, xd, aux) -> (B, m, m)``.
        damping: ``B(x, xd, aux) -> (B, m, m)``.
        potential: ``Phi(x, aux) -> (B,)``.
        aux_keys: The auxiliary keys the callables read.
    """

    def __init__(
        self,
        dim: int,
        metric: Callable[[Tensor, Tensor, Aux], Tensor],
        damping: Callable[[Tensor, Tensor, Aux], Tensor],
        potential: Callable[[Tensor, Aux], Tensor],
        aux_keys: Sequence[str] = (),
    ):
        if not isinstance(dim, int) or dim < 1:
            raise ShapeError(f"FunctionalGDSLeaf: dim must be a positive int, got {dim!r}")
        self.dim = dim
        self._metric, self._damping, self._potential = metric, damping, potential
        self.aux_keys = tuple(aux_keys)

    def metric(self, x, xd, aux):
        return self._metric(x.t(), xd.t(), batch_first_aux(aux)).permute(1, 2, 0)

    def damping(self, x, xd, aux):
        return self._damping(x.t(), xd.t(), batch_first_aux(aux)).permute(1, 2, 0)

    def potential(self, x, aux):
        return self._potential(x.t(), batch_first_aux(aux))


def _eye(x: Tensor) -> Tensor:
    """``I`` expanded to ``(m, m, B)`` for ``x (m, B)``."""
    n, B = x.shape
    return _eye_n(n, x).unsqueeze(-1).expand(n, n, B)


class GoalAttractor(GDSLeaf):
    """RMPflow's goal attractor on the attractor space (goal at the origin).

    Potential with a soft-normalised gradient (a true potential, so Theorem 2 applies)::

        r = sqrt(|x|^2 + eps^2),   Phi = gain / alpha * log cosh(alpha r)
        grad Phi = gain * tanh(alpha r) / r * x

    i.e. a spring ``gain * alpha * x`` near the goal that saturates at ``gain`` far away.
    Metric ``G = w(x) I`` with ``w = (w_u - w_l) exp(-|x|^2 / 2 sigma^2) + w_l`` (heavier near the
    goal), damping ``B = eta w(x) I`` (proportional to the metric), so ``Xi = 0`` and
    ``xi = (xdot^T grad w) xdot - 1/2 |xdot|^2 grad w``.

    Args:
        dim: Dimension of the attractor space.
        gain: Potential gain (m/s^2 per unit metric far from the goal), > 0. Default 10.
        alpha: Softness of the normalisation (1/m), > 0. Default 1.
        eta: Damping per unit metric (1/s), >= 0. Default 2.
        w_u: Metric scale at the goal, >= w_l. Default 10.
        w_l: Metric scale far from the goal, > 0. Default 1.
        sigma: Width of the metric bump (m), > 0. Default 1.
        eps: Smoothing length of ``r`` at the goal (m), > 0. Default 1e-6.
    """

    def __init__(
        self,
        dim: int,
        *,
        gain: float = 10.0,
        alpha: float = 1.0,
        eta: float = 2.0,
        w_u: float = 10.0,
        w_l: float = 1.0,
        sigma: float = 1.0,
        eps: float = 1e-6,
    ):
        name = "GoalAttractor"
        if not isinstance(dim, int) or dim < 1:
            raise ShapeError(f"{name}: dim must be a positive int, got {dim!r}")
        self.dim = dim
        self.gain = _check_gain(name, "gain", gain, strict=True)
        self.alpha = _check_gain(name, "alpha", alpha, strict=True)
        self.eta = _check_gain(name, "eta", eta)
        self.w_l = _check_gain(name, "w_l", w_l, strict=True)
        self.w_u = _check_gain(name, "w_u", w_u, strict=True)
        if self.w_u < self.w_l:
            raise GainError(f"{name}: w_u must be >= w_l, got w_u={w_u!r} < w_l={w_l!r}")
        self.sigma = _check_gain(name, "sigma", sigma, strict=True)
        self.eps = _check_gain(name, "eps", eps, strict=True)

    def _w(self, x: Tensor) -> tuple[Tensor, Tensor]:
        beta = torch.exp(-(x * x).sum(0) / (2 * self.sigma**2))
        w = (self.w_u - self.w_l) * beta + self.w_l
        gw = (-(self.w_u - self.w_l) / self.sigma**2) * beta * x
        return w, gw

    def metric(self, x, xd, aux):
        return self._w(x)[0] * _eye(x)

    def damping(self, x, xd, aux):
        return (self.eta * self._w(x)[0]) * _eye(x)

    def potential(self, x, aux):
        z = self.alpha * torch.sqrt((x * x).sum(0) + self.eps**2)
        logcosh = z + softplus(-2 * z) - torch.log(torch.tensor(2.0, dtype=x.dtype))
        return self.gain / self.alpha * logcosh

    def potential_gradient(self, x, aux):
        r = torch.sqrt((x * x).sum(0) + self.eps**2)
        return (self.gain * torch.tanh(self.alpha * r) / r) * x

    def curvature(self, x, xd, aux):
        _, gw = self._w(x)
        xi = (xd * gw).sum(0) * xd - 0.5 * (xd * xd).sum(0) * gw
        return torch.zeros_like(_eye(x)), xi

    def evaluate(self, x, xd, aux):
        k = scalar  # the numbers as cached 0-d tensors (bitwise the same arithmetic)
        x2 = dot(x, x)
        beta = torch.exp(x2 * k(-0.5 / self.sigma**2, x))
        dwu = self.w_u - self.w_l
        w = beta * k(dwu, x) + k(self.w_l, x)
        r = torch.sqrt(x2 + k(self.eps**2, x))
        z = k(self.alpha, x) * r
        Phi = (z + softplus(k(-2.0, x) * z) - k(0.6931471805599453, x)) * k(
            self.gain / self.alpha, x
        )
        v2 = dot(xd, xd)
        # xi = (xd . gw) xd - 1/2 |xd|^2 gw with gw = -(dwu / sigma^2) beta x
        cb = beta * k(-dwu / self.sigma**2, x)
        xdx = dot(xd, x)
        # f = -grad Phi - eta w xd - xi = cx x + cv xd, grouped per vector (x, xd)
        cx = (k(0.5, x) * cb) * v2 - k(self.gain, x) * torch.tanh(z) / r
        cv = k(-self.eta, x) * w - cb * xdx
        f = torch.addcmul(cx * x, cv, xd)
        G = _eye_n(x.shape[0], x).unsqueeze(-1) * w  # w I, (m, m, B)
        ke = k(0.5, x) * w * v2
        Bd = scaled_metric(self.eta, G)
        return NaturalRMP(f=f, M=G, G=G, B=Bd, L=ke - Phi, V=ke + Phi, Phi=Phi)


class _Barrier1D(GDSLeaf):
    """1-D barrier GDS on a distance ``x > 0`` (RMPflow's collision-avoidance form).

    ``w = x^-p``, ``u = eps + min(0, xdot) xdot``, metric ``g = w u`` (large when approaching,
    small when moving away), potential ``Phi = alpha w^2 / 2``, damping ``b = eta g``::

        Xi = 1/2 xdot w du/dxdot = xdot w min(0, xdot),   xi = 1/2 xdot^2 u dw/dx

    Defined for ``x > 0``. With ``d_min > 0`` the barrier is *saturated* below ``d_min``: every
    term is evaluated at ``max(x, d_min)`` (a documented modelling choice, not a silent clip), so
    the RMP stays finite, positive and pushing back towards ``x > d_min`` at and beyond contact
    (``x <= 0``) and ``w = x^-p`` cannot overflow float32 near contact (``x = 4e-4`` gives
    ``w = 4e13`` for ``p = 4`` and forces around 1e40: inf). Below ``d_min`` the potential is
    constant while the force is not, so the energy identity holds only for ``x >= d_min``.
    ``d_min = 0`` (default) keeps the exact barrier.
    """

    dim = 1
    _name = "Barrier1D"

    def __init__(
        self, *, power: float, epsilon: float, alpha: float, eta: float, d_min: float = 0.0
    ):
        self.power = _check_gain(self._name, "power", power, strict=True)
        self.epsilon = _check_gain(self._name, "epsilon", epsilon, strict=True)
        self.alpha = _check_gain(self._name, "alpha", alpha)
        self.eta = _check_gain(self._name, "eta", eta)
        self.d_min = _check_gain(self._name, "d_min", d_min)

    def _d(self, x: Tensor) -> Tensor:
        """The distance the barrier is evaluated at, ``(B,)``: ``max(x, d_min)``."""
        d = x[0]
        return d if self.d_min == 0.0 else torch.clamp(d, min=self.d_min)

    def _damping(self, G: Tensor) -> Tensor:
        """``eta G``; for ``eta = 0`` a zero matrix tagged as such (pullback* skips it)."""
        return scaled_metric(self.eta, G) if self.eta != 0.0 else _zero_curvature(G)

    def _wu(self, x: Tensor, xd: Tensor):
        d, v = self._d(x), xd[0]
        w = d ** (-self.power)
        dw = -self.power * w / d
        vm = torch.clamp(v, max=0.0)  # min(0, v): part of the metric's definition, not a clip
        u = self.epsilon + vm * v
        return d, v, w, dw, vm, u

    def metric(self, x, xd, aux):
        _, _, w, _, _, u = self._wu(x, xd)
        return (w * u).view(1, 1, -1)

    def damping(self, x, xd, aux):
        _, _, w, _, _, u = self._wu(x, xd)
        return (self.eta * w * u).view(1, 1, -1)

    def potential(self, x, aux):
        w = self._d(x) ** (-self.power)
        return 0.5 * self.alpha * w * w

    def potential_gradient(self, x, aux):
        d = self._d(x)
        w = d ** (-self.power)
        return (self.alpha * w * (-self.power * w / d)).unsqueeze(0)

    def curvature(self, x, xd, aux):
        _, v, w, dw, vm, u = self._wu(x, xd)
        return (v * w * vm).view(1, 1, -1), (0.5 * v * v * u * dw).unsqueeze(0)

    def evaluate(self, x, xd, aux):
        d, v = self._d(x), xd[0]
        w = (d ** (-0.5 * self.power)).square()  # d^-p: pow is slow for p = 4, fast for p = 2
        vm = torch.clamp(v, max=0.0)  # min(0, v): part of the metric's definition, not a clip
        k = scalar  # the numbers as cached 0-d tensors (bitwise the same arithmetic)
        vmv = vm * v
        u = vmv + k(self.epsilon, d)
        g = w * u
        Phi = k(0.5 * self.alpha, d) * w * w
        vv = v * v
        # f = -alpha w dw - eta g v - 1/2 v^2 u dw,  dw = -power w / d
        f = (k(self.power, d) * w / d) * torch.addcmul(k(self.alpha, d) * w, vv, u, value=0.5)
        if self.eta != 0.0:
            f = f - k(self.eta, d) * g * v
        ke = k(0.5, d) * g * vv
        G = g.view(1, 1, -1)
        # M = G + Xi = w (u + v min(0, v))
        M = (w * (u + vmv)).view(1, 1, -1)
        return NaturalRMP(
            f=f.unsqueeze(0), M=M, G=G, B=self._damping(G), L=ke - Phi, V=ke + Phi, Phi=Phi
        )


class CollisionAvoidance(_Barrier1D):
    """RMPflow's collision-avoidance leaf on the (normalised) distance to an obstacle.

    Metric ``g = w(d) u(ddot)`` with ``w = d^-4`` and ``u = eps + min(0, ddot) ddot``; potential
    ``alpha w^2 / 2``; damping ``eta g``. See :class:`_Barrier1D` for Xi and xi.

    Args:
        epsilon: Metric floor when moving away from the obstacle, > 0. Default 0.2.
        alpha: Potential gain (repulsion at rest), >= 0. Default 1e-5.
        eta: Damping per unit metric, >= 0. Default 0.
        d_min: Saturation distance, >= 0 (see :class:`_Barrier1D`). Default 0 (exact barrier).
    """

    _name = "CollisionAvoidance"

    def __init__(
        self, *, epsilon: float = 0.2, alpha: float = 1e-5, eta: float = 0.0, d_min: float = 0.0
    ):
        super().__init__(power=4.0, epsilon=epsilon, alpha=alpha, eta=eta, d_min=d_min)


class JointLimit(_Barrier1D):
    """Joint-limit avoidance on a 1-D distance to a limit (``JointLimitMap``).

    Same barrier form as :class:`CollisionAvoidance` with ``w = d^-2`` (rad^-2): a softer wall.

    Args:
        epsilon: Metric floor when moving away from the limit, > 0. Default 0.05.
        alpha: Potential gain, >= 0. Default 1e-4.
        eta: Damping per unit metric, >= 0. Default 0.
        d_min: Saturation distance (rad), >= 0 (see :class:`_Barrier1D`). Default 0.
    """

    _name = "JointLimit"

    def __init__(
        self, *, epsilon: float = 0.05, alpha: float = 1e-4, eta: float = 0.0, d_min: float = 0.0
    ):
        super().__init__(power=2.0, epsilon=epsilon, alpha=alpha, eta=eta, d_min=d_min)


class Damper(GDSLeaf):
    """Constant damper ``B = gain I`` with a constant metric ``G = metric I`` and no potential.

    Args:
        dim: Dimension.
        gain: Damping (1/s per unit metric of the parent), >= 0. Default 1.
        metric: Metric scale, >= 0. Default 0 (a pure damping force).
    """

    def __init__(self, dim: int, *, gain: float = 1.0, metric: float = 0.0):
        if not isinstance(dim, int) or dim < 1:
            raise ShapeError(f"Damper: dim must be a positive int, got {dim!r}")
        self.dim = dim
        self.gain = _check_gain("Damper", "gain", gain)
        self.scale = _check_gain("Damper", "metric", metric)

    def metric(self, x, xd, aux):
        return self.scale * _eye(x)

    def damping(self, x, xd, aux):
        return self.gain * _eye(x)

    def potential(self, x, aux):
        return x.new_zeros(x.shape[-1])

    def potential_gradient(self, x, aux):
        return torch.zeros_like(x)

    def curvature(self, x, xd, aux):
        return torch.zeros_like(_eye(x)), torch.zeros_like(x)

    def evaluate(self, x, xd, aux):
        eye = _eye(x)
        ke = scalar(0.5 * self.scale, x) * dot(xd, xd)
        Phi = x.new_zeros(x.shape[-1])
        G = scalar(self.scale, x) * eye  # M is G (the same tensor): pullback* reuses its products
        f = scalar(-self.gain, x) * xd
        return NaturalRMP(f=f, M=G, G=G, B=scalar(self.gain, x) * eye, L=ke, V=ke, Phi=Phi)


class IdentityMetric(Damper):
    """A pure metric ``G = M = scale I`` with no force: keeps ``resolve`` well conditioned.

    Args:
        dim: Dimension.
        scale: Metric scale, > 0. Default 1e-2.
    """

    def __init__(self, dim: int, *, scale: float = 1e-2):
        super().__init__(
            dim, gain=0.0, metric=_check_gain("IdentityMetric", "scale", scale, strict=True)
        )
