"""Edge weight functions ``w(x, aux) >= 0`` of an RMP-tree* and their gradients.

A weight returns ``(w (B,), grad_x w (n, B))``, where ``x (n, B)`` is the *parent* configuration
and ``aux`` the auxiliary (static task) state, each value ``(*s, B)`` (the core's dims-first layout,
batch last: ``docs/design/core-layout.md``). The gradient enters pullback*'s correction ``h``, so
it must be exact; it is also differentiable, because the learner trains through it (a second-order
path). Weights that are torch modules are registered in the tree, so ``.double()``, ``.to()`` and
``parameters()`` work as usual.

- :class:`ConstantWeight`: ``w = c``.
- :class:`FunctionWeight`: a plain batch-first callable, gradient by :mod:`torch.func`.
- :class:`MLPWeight`: ``w = floor + softplus(MLP(features(x, aux)))``, positive by construction,
  gradient in closed form (forward-mode through the layers).
- :class:`ModuleWeight`: any torch module on the features, made positive the same way, gradient
  by :mod:`torch.func`.

Features (:class:`Features`) are what a weight sees: the parent configuration, auxiliary entries
and distances computed from ``x`` (so their gradient flows into ``grad w``), feature-major
``(k, B)`` with closed-form Jacobians ``(k, n, B)``.
"""

from __future__ import annotations

import itertools
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn
from torch.nn.functional import softplus

from policies.rmp.algebra import batch_first_aux, norm
from policies.rmp.errors import GainError, ShapeError, WeightTypeError

__all__ = [
    "ConstantWeight",
    "Features",
    "FunctionWeight",
    "MLPWeight",
    "ModuleWeight",
    "Weight",
    "as_weight",
]

Aux = dict[str, Tensor]


def _sum_with_value(fn: Callable[[Tensor], Tensor]) -> Callable[[Tensor], tuple[Tensor, Tensor]]:
    """``x -> (fn(x).sum(), fn(x))``: the batch-sum trick for per-row gradients with the value."""

    def wrapped(z: Tensor) -> tuple[Tensor, Tensor]:
        v = fn(z)
        return v.sum(), v

    return wrapped


class Weight(nn.Module, ABC):
    """Base class of weight functions; subclasses implement :meth:`value_and_grad`."""

    aux_keys: tuple[str, ...] = ()
    in_dim: int | None = None

    @abstractmethod
    def value_and_grad(self, x: Tensor, aux: Aux) -> tuple[Tensor, Tensor | None]:
        """Return ``(w (B,), grad_x w (n, B))`` for ``x (n, B)`` and aux values ``(*s, B)``; the
        gradient may be ``None`` for a constant."""

    def forward(self, x: Tensor, aux: Aux) -> Tensor:
        """The weight value ``(B,)``."""
        return self.value_and_grad(x, aux)[0]


class ConstantWeight(Weight):
    """A constant weight ``c >= 0`` (RMPflow is RMPfusion with every ``c = 1``)."""

    def __init__(self, value: float):
        super().__init__()
        value = float(value)
        if not (value >= 0 and math.isfinite(value)):
            raise GainError(f"ConstantWeight: value must be finite and >= 0, got {value!r}")
        self.value = value

    def value_and_grad(self, x, aux):
        return torch.full((x.shape[-1],), self.value, dtype=x.dtype, device=x.device), None

    def extra_repr(self) -> str:
        return f"value={self.value}"


class FunctionWeight(Weight):
    """A weight from a plain batched callable ``fn(x (B, n), aux) -> (B,)``.

    The callable is batch-first, as torch code usually is: it gets ``x`` as ``(B, n)`` and each
    aux value as ``(B, *s)`` (transposed views of the core's dims-first tensors). The gradient
    comes from :func:`torch.func.grad` of the batch sum (each output depends on its own sample
    only), taken with respect to the dims-first ``x``, so it is ``(n, B)``. The callable must
    return values >= 0; a negative value raises ``GainError`` at evaluation rather than being
    clipped.

    Args:
        fn: The weight function.
        aux_keys: The auxiliary keys it reads.
        name: Used in error messages.
    """

    def __init__(
        self, fn: Callable[[Tensor, Aux], Tensor], aux_keys: Sequence[str] = (), name: str = ""
    ):
        super().__init__()
        self.fn = fn
        self.aux_keys = tuple(aux_keys)
        self.label = name or getattr(fn, "__name__", "weight")

    def value_and_grad(self, x, aux):
        aux_bf = batch_first_aux(aux)  # (B, *s) views
        grad, (_, w) = torch.func.grad_and_value(
            _sum_with_value(lambda z: self.fn(z.t(), aux_bf)), has_aux=True
        )(x)
        if bool((w < 0).any()):
            raise GainError(
                f"FunctionWeight {self.label!r}: weight must be >= 0, got min {float(w.min()):.3g}; "
                "wrap the function (e.g. softplus) so it is non-negative by construction"
            )
        return w, grad


class Features:
    """What a learnable weight sees, with the closed-form Jacobian with respect to ``x``.

    The feature vector is the concatenation, in this order, of: ``x`` itself (if
    ``include_x``), the flattened auxiliary entries ``aux_keys`` (constants w.r.t. ``x``), and for
    each ``(center_key, radius_key, axes)`` in ``distances`` the distance
    ``|P (x - c)| - r`` (``r = 0`` when ``radius_key`` is ``None``), computed from ``x``.

    Args:
        dim: Dimension ``n`` of the parent configuration.
        include_x: Whether ``x`` is part of the features.
        aux_keys: Auxiliary entries appended as they are.
        distances: Distances to auxiliary points/spheres/cylinders.
        aux_sizes: Flattened size of each auxiliary entry (from the tree's aux spec).
    """

    def __init__(
        self,
        dim: int,
        *,
        include_x: bool = True,
        aux_keys: Sequence[str] = (),
        distances: Sequence[tuple[str, str | None, Sequence[int] | None]] = (),
        aux_sizes: dict[str, int] | None = None,
    ):
        self.dim = dim
        self.include_x = include_x
        self.aux_entries = tuple(aux_keys)
        self.distances = tuple(
            (c, r, tuple(range(dim)) if a is None else tuple(a)) for c, r, a in distances
        )
        sizes = aux_sizes or {}
        missing = [k for k in self.aux_entries if k not in sizes]
        if missing:
            raise ShapeError(f"Features: give aux_sizes for {missing} (flattened sizes)")
        self.size = (
            (dim if include_x else 0)
            + sum(sizes[k] for k in self.aux_entries)
            + len(self.distances)
        )
        if self.size == 0:
            raise ShapeError("Features: no features selected")
        keys = list(self.aux_entries)
        for c, r, _ in self.distances:
            keys += [c] + ([r] if r is not None else [])
        self.aux_keys = tuple(dict.fromkeys(keys))

    def __call__(self, x: Tensor, aux: Aux) -> tuple[Tensor, Tensor]:
        """Return ``(z (k, B), dz/dx (k, n, B))`` for ``x (n, B)`` and aux values ``(*s, B)``."""
        n, B = x.shape
        zs, Js = [], []
        if self.include_x:
            zs.append(x)
            Js.append(torch.eye(n, dtype=x.dtype, device=x.device).unsqueeze(-1).expand(n, n, B))
        for k in self.aux_entries:
            v = aux[k].reshape(-1, B)
            zs.append(v)
            Js.append(x.new_zeros(v.shape[0], n, B))
        for c_key, r_key, axes in self.distances:
            c = aux[c_key].reshape(-1, B)[: len(axes)]
            xa = x if axes == tuple(range(n)) else x[list(axes)]
            e = xa - c
            nrm = norm(e)
            d = nrm - (aux[r_key].reshape(B) if r_key is not None else 0.0)
            Jd = x.new_zeros(1, n, B)
            Jd[0, list(axes)] = e / nrm
            zs.append(d.unsqueeze(0))
            Js.append(Jd)
        return torch.cat(zs, 0), torch.cat(Js, 0)

    def _rows(self, x: Tensor, aux: Aux) -> tuple[Tensor, list]:
        """Features for :class:`MLPWeight` without their Jacobian: ``z (k, B)`` and, per distance,
        what its gradient needs: ``(row, axes, [e_a (B,)], |e| (B,))``.

        Same values as :meth:`__call__` (up to rounding). The distances are written per
        coordinate on the ``(B,)`` rows of ``x`` and of the centre, which the gradient reuses.
        """
        B = x.shape[-1]
        rows: list[Tensor] = []
        if self.include_x:
            rows.append(x)
        for k in self.aux_entries:
            v = aux[k]
            rows.append(v if v.ndim == 2 else v.reshape(-1, B))
        row = int(sum(int(r.shape[0]) for r in rows))  # a Python int (also while tracing)
        dists = []
        # rows by unbind: one op per tensor instead of a select per row (the same views)
        xs = x.unbind(0) if self.distances else ()
        for c_key, r_key, axes in self.distances:
            c = aux[c_key]
            cs = (c if c.ndim == 2 else c.reshape(-1, B)).unbind(0)
            es = [xs[a] - cs[i] for i, a in enumerate(axes)]
            sq = es[0] * es[0]
            for e in es[1:]:
                sq = torch.addcmul(sq, e, e)
            nrm = sq.sqrt()
            if r_key is None:
                d = nrm
            else:
                r = aux[r_key]
                d = nrm - (r if r.ndim == 1 else r.reshape(B))
            rows.append(d.unsqueeze(0))
            dists.append((row, axes, es, nrm))
            row = row + 1
        return torch.cat(rows, 0), dists


# ``grad * (1 - y^2)`` for ``y = tanh(x)`` in one kernel (ATen's own tanh derivative, itself
# differentiable twice). Besides the op count this avoids two large temporaries per layer, which
# at big batches cost more in allocation (page faults) than in arithmetic.
_tanh_backward = torch.ops.aten.tanh_backward


def _positive(raw: Tensor, floor: float) -> tuple[Tensor, Tensor]:
    """``floor + softplus(raw)`` and its derivative ``sigmoid(raw)``."""
    return floor + softplus(raw), torch.sigmoid(raw)


class MLPWeight(Weight):
    """``w = floor + softplus(MLP(z))`` with ``z = features(x, aux)``; gradient in closed form.

    The gradient ``grad_x w = sigmoid(raw) * dMLP/dz * dz/dx`` is one closed-form backward pass
    through the layers (``tanh`` hidden activations; a feature class that overrides
    ``__call__`` gets forward-mode tangents through its Jacobian instead), so it costs a few small
    matmuls and is itself differentiable for training.

    Args:
        features: The :class:`Features` the weight sees.
        hidden: Hidden layer widths.
        floor: Lower bound of the weight (> 0 keeps the tree non-degenerate, Theorem 2).
        generator: Source of the random initialisation (seeded by the caller).
        init_bias: Initial bias of the last layer (``softplus(init_bias) + floor`` is the weight
            of an untrained network at zero input).
    """

    def __init__(
        self,
        features: Features,
        hidden: Sequence[int] = (16, 16),
        *,
        floor: float = 1e-2,
        generator: torch.Generator | None = None,
        init_bias: float = 0.5413,
    ):
        super().__init__()
        if not (floor > 0 and math.isfinite(floor)):
            raise GainError(f"MLPWeight: floor must be finite and > 0, got {floor!r}")
        self.features = features
        self.floor = float(floor)
        self.aux_keys = features.aux_keys
        self.in_dim = features.dim
        sizes = [features.size, *hidden, 1]
        self.layers = nn.ModuleList()
        for a, b in itertools.pairwise(sizes):
            lin = nn.Linear(a, b)
            bound = 1.0 / math.sqrt(a)
            with torch.no_grad():
                lin.weight.uniform_(-bound, bound, generator=generator)
                lin.bias.uniform_(-bound, bound, generator=generator)
            self.layers.append(lin)
        with torch.no_grad():
            self.layers[-1].bias.fill_(init_bias)

    def value_and_grad(self, x, aux):
        if type(self.features).__call__ is not Features.__call__:
            return self._value_and_grad_generic(x, aux)
        # Feature-major (k, B) activations: every GEMM has the batch as its long side and every
        # elementwise op runs on contiguous rows. The gradient of the scalar output is one
        # closed-form backward pass through the layers (cheaper than forward-mode tangents),
        # built from differentiable ops, so the learner can train through it.
        z, dists = self.features._rows(x, aux)
        layers = list(self.layers)
        h = z
        acts = []
        for lin in layers[:-1]:
            h = torch.tanh(torch.addmm(lin.bias.unsqueeze(1), lin.weight, h))
            acts.append(h)
        out = layers[-1]
        raw = torch.addmm(out.bias.unsqueeze(1), out.weight, h)[0]  # (B,)
        w, dw = _positive(raw, self.floor)
        delta = out.weight.t() * dw  # d raw / d h_last, (h, B)
        for lin, a in zip(reversed(layers[:-1]), reversed(acts), strict=True):
            delta = torch.mm(lin.weight.t(), _tanh_backward(delta, a))  # delta * (1 - a^2)
        # delta: d w / d z, (k, B); chain with dz/dx. Its rows by ONE unbind: one backward node
        # (a stack) instead of a select or slice backward (zeros + copy) per row read
        n = x.shape[0]
        rows = delta.unbind(0)
        g = list(rows[:n]) if self.features.include_x else [None] * n
        for row, axes, es, nrm in dists:
            coef = rows[row] / nrm
            for a, e in zip(axes, es, strict=True):
                g[a] = coef * e if g[a] is None else torch.addcmul(g[a], coef, e)
        zero = None
        for j in range(n):
            if g[j] is None:
                if zero is None:
                    zero = x.new_zeros(x.shape[-1])
                g[j] = zero
        return w, torch.stack(g, 0)

    def _value_and_grad_generic(self, x, aux):
        h, J = self.features(x, aux)  # (k, B), (k, n, B)
        # forward-mode tangents T = dh/dx, feature-major (k, n, B): each layer is then one GEMM
        # on the (k, n*B) matrix (the weight without the bias)
        n, B = J.shape[1], J.shape[2]
        T = J.reshape(J.shape[0], n * B)
        last = len(self.layers) - 1
        for i, lin in enumerate(self.layers):
            h = torch.addmm(lin.bias.unsqueeze(1), lin.weight, h)
            T = torch.mm(lin.weight, T)  # (out, n*B)
            if i < last:
                h = torch.tanh(h)
                T = ((1.0 - h * h).unsqueeze(1) * T.view(-1, n, B)).view(-1, n * B)
        raw = h[0]
        w, dw = _positive(raw, self.floor)
        return w, dw * T.view(n, B)


class ModuleWeight(Weight):
    """``w = floor + softplus(module(z))`` for any torch module; gradient by :mod:`torch.func`.

    Args:
        module: Maps features ``(B, k)`` (batch-first, as torch modules take them) to
            ``(B, 1)`` or ``(B,)``.
        features: The :class:`Features` the weight sees.
        floor: Lower bound of the weight (> 0).
    """

    def __init__(self, module: nn.Module, features: Features, *, floor: float = 1e-2):
        super().__init__()
        if not (floor > 0 and math.isfinite(floor)):
            raise GainError(f"ModuleWeight: floor must be finite and > 0, got {floor!r}")
        self.module = module
        self.features = features
        self.floor = float(floor)
        self.aux_keys = features.aux_keys
        self.in_dim = features.dim

    def _w(self, x: Tensor, aux: Aux) -> Tensor:
        z, _ = self.features(x, aux)  # (k, B)
        return self.floor + softplus(self.module(z.t()).reshape(x.shape[-1]))

    def value_and_grad(self, x, aux):
        grad, (_, w) = torch.func.grad_and_value(
            _sum_with_value(lambda z: self._w(z, aux)), has_aux=True
        )(x)
        return w, grad


def as_weight(weight: Weight | float | Callable | None) -> Weight | None:
    """Coerce ``None`` / a number / a callable / a :class:`Weight` into a :class:`Weight`."""
    if weight is None or isinstance(weight, Weight):
        return weight
    if isinstance(weight, int | float):
        return ConstantWeight(weight)
    if callable(weight):
        return FunctionWeight(weight)
    raise WeightTypeError(
        f"weight must be None, a number, a callable (x, aux) -> (B,) or a Weight, got {type(weight).__name__}"
    )
