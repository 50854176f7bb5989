"""Group weights: the weights ``w (N, B)`` of a group edge's N copies and their gradients.

A :class:`GroupWeight` maps the PARENT configuration ``x (n, B)`` and the group's stacked aux
(see :mod:`policies.rmp.groups`) to ``(w (N, B), grad_x w (n, N, B) | None)``, dims-first with
the batch last as the rest of the core.
:class:`SharedWeight` evaluates one core :class:`~policies.rmp.Weight` once on the flattened
rows; :class:`CopyWeights` holds N distinct weights (a loop, the reference);
:class:`ConstantGroupWeight` is a constant per copy; :class:`StackedMLPWeight` holds per-copy MLP
parameters ``(N, ...)`` applied with batched matmuls and a closed-form gradient.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence

import torch
from torch import Tensor, nn
from torch.nn.functional import softplus

from policies.rmp.algebra import constant_like
from policies.rmp.errors import GainError, ShapeError, WeightTypeError
from policies.rmp.groups import _positive_n, expand_rows, split_rows
from policies.rmp.weights import Features, MLPWeight, Weight, _tanh_backward, as_weight

__all__ = [
    "ConstantGroupWeight",
    "CopyWeights",
    "GroupWeight",
    "SharedWeight",
    "StackedMLPWeight",
    "as_group_weight",
    "stacked_mlp",
]

Aux = dict[str, Tensor]


class GroupWeight(nn.Module, ABC):
    """Base class of a group edge's weights: ``(w (N, B), grad_x w (n, N, B))`` for all copies.

    ``x`` is the PARENT configuration ``(n, B)``; ``aux`` the parent's auxiliary state ``(*s, B)``
    plus the group's per-copy keys stacked ``(*s, N, B)``. Subclasses set ``n``, ``aux_keys``,
    ``in_dim``.
    """

    n: int
    aux_keys: tuple[str, ...] = ()
    in_dim: int | None = None
    per_copy_keys: frozenset[str] | None = None

    @abstractmethod
    def value_and_grad(self, x: Tensor, aux: Aux) -> tuple[Tensor, Tensor | None]:
        """Return ``(w (N, B), grad_x w (n, N, B))``; the gradient may be ``None`` (constants)."""

    def forward(self, x: Tensor, aux: Aux) -> Tensor:
        """The weights ``(N, B)``."""
        return self.value_and_grad(x, aux)[0]


class ConstantGroupWeight(GroupWeight):
    """Constant per-copy weights ``c_i >= 0`` (a number for all copies, or ``(N,)`` values)."""

    def __init__(self, values: float | Sequence[float] | Tensor, n: int):
        super().__init__()
        self.n = _positive_n("ConstantGroupWeight", n)
        v = torch.as_tensor(values, dtype=torch.float64).reshape(-1)
        if v.numel() == 1:
            v = v.expand(n).clone()
        if v.shape != (n,):
            raise ShapeError(f"ConstantGroupWeight: give 1 or {n} values, got {v.numel()}")
        if not bool(torch.isfinite(v).all() & (v >= 0).all()):
            raise GainError(
                f"ConstantGroupWeight: values must be finite and >= 0, got {v.tolist()}"
            )
        self.register_buffer("values", v, persistent=False)

    def value_and_grad(self, x, aux):
        c = constant_like(self, "values", self.values, x)  # (N,)
        return c.unsqueeze(-1).expand(self.n, x.shape[-1]), None


class SharedWeight(GroupWeight):
    """One core :class:`~policies.rmp.Weight` (one set of parameters) for every copy.

    The core runs once on the flattened rows: ``x`` repeated to ``(n, N*B)``, local per-copy keys
    split to rows, other keys repeated (copy-major, ``row = i * B + b``); copy ``i`` thus sees its
    own per-copy entries under their local names, and the rows' values view back as ``(N, B)``.
    Its gradient is with respect to the repeated parent configuration, i.e. exactly
    ``grad_x w_i``.

    Args:
        core: The per-copy weight (any :class:`Weight`, number or callable).
        n: Number of copies.
    """

    def __init__(self, core: Weight, n: int):
        super().__init__()
        self.core = as_weight(core)
        if self.core is None:
            raise WeightTypeError("SharedWeight: core must be a weight, not None")
        self.n = _positive_n("SharedWeight", n)
        self.aux_keys = tuple(self.core.aux_keys)
        self.in_dim = self.core.in_dim

    def value_and_grad(self, x, aux):
        B, N = x.shape[-1], self.n
        local = self.per_copy_keys or frozenset()
        sub = {
            k: split_rows(aux[k]) if k in local else expand_rows(aux[k], N) for k in self.aux_keys
        }
        w, g = self.core.value_and_grad(expand_rows(x, N), sub)  # (N*B,), (n, N*B)
        return w.reshape(N, B), None if g is None else g.reshape(x.shape[0], N, B)


class CopyWeights(GroupWeight):
    """N distinct weights, one per copy, evaluated one by one (the reference; a loop).

    Copy ``i``'s weight sees the local per-copy keys sliced to copy ``i``, ``(*s, B)``.
    """

    def __init__(self, weights: Sequence[Weight | float | None]):
        super().__init__()
        ws = []
        for w in weights:
            w = as_weight(1.0 if w is None else w)
            ws.append(w)
        if not ws:
            raise ShapeError("CopyWeights: give at least one weight")
        self.copies = nn.ModuleList(ws)
        self.n = len(ws)
        self.aux_keys = tuple(dict.fromkeys(k for w in ws for k in w.aux_keys))
        dims = {w.in_dim for w in ws} - {None}
        if len(dims) > 1:
            raise ShapeError(f"CopyWeights: the weights take different dims {sorted(dims)}")
        self.in_dim = dims.pop() if dims else None

    def value_and_grad(self, x, aux):
        local = self.per_copy_keys or frozenset()
        vals, grads = [], []
        for i, w in enumerate(self.copies):
            sub = {k: aux[k][..., i, :] if k in local else aux[k] for k in w.aux_keys}
            v, g = w.value_and_grad(x, sub)
            vals.append(v)
            grads.append(torch.zeros_like(x) if g is None else g)
        return torch.stack(vals, 0), torch.stack(grads, -2)


def stacked_mlp(
    weights: Sequence[Tensor], biases: Sequence[Tensor], zT: Tensor, floor: float
) -> tuple[Tensor, Tensor]:
    """P independent tanh MLPs with a softplus-plus-floor output, and their input gradients.

    Args:
        weights: Per layer ``(P, out, in)``; the last layer has ``out = 1``.
        biases: Per layer ``(P, out)``.
        zT: Inputs, feature-major: ``(P, k, R)`` (or ``(k, R)``, shared by the P networks).
        floor: Lower bound of the output (> 0).

    Returns:
        ``w (P, R) = floor + softplus(MLP_p(z))`` and ``dw/dz (P, k, R)`` (a closed-form backward
        pass through the layers, differentiable for training).
    """
    P = weights[0].shape[0]
    h = zT if zT.ndim == 3 else zT.unsqueeze(0).expand(P, *zT.shape)
    acts = []
    for W, b in zip(weights[:-1], biases[:-1], strict=True):
        h = torch.tanh(torch.baddbmm(b.unsqueeze(-1), W, h))
        acts.append(h)
    raw = torch.baddbmm(biases[-1].unsqueeze(-1), weights[-1], h)[:, 0]  # (P, R)
    w = floor + softplus(raw)
    delta = weights[-1].transpose(1, 2) * torch.sigmoid(raw).unsqueeze(1)  # (P, h, R)
    for W, a in zip(reversed(weights[:-1]), reversed(acts), strict=True):
        delta = torch.bmm(W.transpose(1, 2), _tanh_backward(delta, a))
    return w, delta


class StackedMLPWeight(GroupWeight):
    """N per-copy :class:`~policies.rmp.MLPWeight` networks with their parameters stacked.

    Parameters ``weight{l} (N, out, in)`` and ``bias{l} (N, out)`` per layer, applied to all
    copies with batched matmuls (:func:`stacked_mlp`), gradient in closed form. Exactly N
    independent MLP weights (same parameter count, same values: :meth:`from_weights`).

    Features that read no per-copy key are computed once on the parent rows and shared by the N
    networks; otherwise they are computed on the flattened rows (copy ``i`` sees its own
    entries under the local names).

    Args:
        features: The :class:`~policies.rmp.Features` every copy sees (plain ``Features``:
            ``x``, aux entries, distances; the closed-form gradient needs them).
        n: Number of copies.
        hidden: Hidden widths.
        floor: Lower bound of the weights (> 0).
        generator: Source of the initialisation: copy ``i`` is initialised as the ``i``-th of N
            :class:`~policies.rmp.MLPWeight` built one after another from ``generator``.
        init_bias: As in :class:`~policies.rmp.MLPWeight`.
    """

    def __init__(
        self,
        features: Features,
        n: int,
        hidden: Sequence[int] = (16, 16),
        *,
        floor: float = 1e-2,
        generator: torch.Generator | None = None,
        init_bias: float = 0.5413,
    ):
        super().__init__()
        n = _positive_n("StackedMLPWeight", n)
        copies = [
            MLPWeight(features, hidden, floor=floor, generator=generator, init_bias=init_bias)
            for _ in range(n)
        ]
        self._init_from(copies)

    @classmethod
    def from_weights(cls, weights: Sequence[MLPWeight]) -> StackedMLPWeight:
        """Stack N existing :class:`~policies.rmp.MLPWeight` (same features, widths and floor);
        the parameters are copied."""
        self = cls.__new__(cls)
        GroupWeight.__init__(self)
        self._init_from(list(weights))
        return self

    def _init_from(self, copies: list[MLPWeight]) -> None:
        if not copies or not all(isinstance(w, MLPWeight) for w in copies):
            raise WeightTypeError("StackedMLPWeight: give one or more MLPWeight objects")
        first = copies[0]
        if type(first.features).__call__ is not Features.__call__:
            raise WeightTypeError(
                "StackedMLPWeight: the features must be plain Features (closed-form gradient); "
                "use CopyWeights for custom feature classes"
            )
        shapes = [tuple(p.shape for p in w.parameters()) for w in copies]
        if len(set(shapes)) != 1 or len({w.floor for w in copies}) != 1:
            raise ShapeError(
                "StackedMLPWeight: the MLP weights must have the same widths and floor"
            )
        self.features = first.features
        self.floor = first.floor
        self.n = len(copies)
        self.aux_keys = first.aux_keys
        self.in_dim = first.in_dim
        self.n_layers = len(first.layers)
        for i in range(self.n_layers):
            W = torch.stack([w.layers[i].weight.detach() for w in copies]).clone()
            b = torch.stack([w.layers[i].bias.detach() for w in copies]).clone()
            self.register_parameter(f"weight{i}", nn.Parameter(W))
            self.register_parameter(f"bias{i}", nn.Parameter(b))

    def layer_params(self) -> tuple[list[Tensor], list[Tensor]]:
        """``([W_l (N, out, in)], [b_l (N, out)])``."""
        Ws = [getattr(self, f"weight{i}") for i in range(self.n_layers)]
        bs = [getattr(self, f"bias{i}") for i in range(self.n_layers)]
        return Ws, bs

    def value_and_grad(self, x, aux):
        n, B, N = x.shape[0], x.shape[-1], self.n
        local = self.per_copy_keys or frozenset()
        per_copy = any(k in local for k in self.features.aux_keys)
        if per_copy:
            sub = {
                k: split_rows(aux[k]) if k in local else expand_rows(aux[k], N)
                for k in self.features.aux_keys
            }
            z, dists = self.features._rows(expand_rows(x, N), sub)  # (k, N*B)
            z = z.view(z.shape[0], N, B).transpose(0, 1)  # (N, k, B), a view of the rows
        else:
            z, dists = self.features._rows(x, aux)  # (k, B), shared by the copies
        Ws, bs = self.layer_params()
        w, delta = stacked_mlp(Ws, bs, z, self.floor)  # (N, B), (N, k, B)
        rows = delta.unbind(1)  # one backward node for every row read (as in MLPWeight)
        g = list(rows[:n]) if self.features.include_x else [None] * n
        for row, axes, es, nrm in dists:
            if per_copy:  # rows (N*B,) -> (N, B), views
                es = [e.view(N, B) for e in es]
                nrm = nrm.view(N, B)
            coef = rows[row] / nrm
            for a, e in zip(axes, es, strict=True):
                g[a] = coef * e if g[a] is None else torch.addcmul(g[a], coef, e)
        zero = None
        for j in range(n):
            if g[j] is None:
                if zero is None:
                    zero = x.new_zeros(N, B)
                g[j] = zero
        return w, torch.stack(g, 0)  # (N, B), (n, N, B)


def as_group_weight(weight, n: int) -> GroupWeight | None:
    """Coerce a group edge's ``weight`` argument: ``None`` (constant 1), a number (constant for
    every copy), a :class:`GroupWeight`, a :class:`~policies.rmp.Weight` or callable (one
    :class:`SharedWeight` core) or a sequence of N weights (:class:`CopyWeights`)."""
    if weight is None or isinstance(weight, GroupWeight):
        return weight
    if isinstance(weight, int | float) and not isinstance(weight, bool):
        return ConstantGroupWeight(float(weight), n)
    if isinstance(weight, Weight) or (callable(weight) and not isinstance(weight, nn.Module)):
        return SharedWeight(weight, n)
    if isinstance(weight, Sequence):
        return CopyWeights(weight)
    raise WeightTypeError(
        "group weight must be None, a number, a GroupWeight, a Weight or callable (shared by the "
        f"copies) or a sequence of N weights, got {type(weight).__name__}"
    )
