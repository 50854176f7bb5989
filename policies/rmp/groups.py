"""Stacked node groups: N structurally identical children of a node evaluated as ONE batch.

A group is declared on a parent node with :meth:`policies.rmp.Node.add_group`::

    obs = root.add(Node("obstacles", 2), IdentityMap(2))
    obs.add_group(
        Node("obstacle", 1, CollisionAvoidance()),              # the copy template (a subtree)
        PerCopyMap(SphereDistanceMap(2, center_key="center", radius_key="radius"), n=K),
        weight=SharedWeight(core_weight, n=K),                  # or any GroupWeight, see below
        per_copy_aux={"center": [f"obstacle{k}_center" for k in range(K)],
                      "radius": [f"obstacle{k}_radius" for k in range(K)]},
    )

Semantics (exactly the unrolled tree with K children ``obstacle[k]``, each a copy of the template):

* **Group map** (:class:`GroupMap`): maps the parent state ``x, xd (B, n)`` to all N child states
  at once: ``y (B, N, m)``, ``J (B, N, m, n)``, ``Jdot_xdot (B, N, m)``. :class:`PerCopyMap` makes
  one from any per-copy :class:`~policies.rmp.TaskMap` (closed form or :class:`AutodiffMap`), by
  evaluating it once on the flattened rows; :class:`CopyMaps` from N distinct task maps (a loop,
  the reference). Closed-form group maps (e.g. all Panda points from one FK) subclass
  :class:`GroupMap`.
* **Per-copy auxiliary entries** (``per_copy_aux``): ``local key -> source`` where the source is

  - a key of the parent's auxiliary state whose value is already stacked ``(B, N, ...)``,
  - a sequence of N keys of the parent's auxiliary state, each ``(B, ...)`` (stacked on axis 1),
  - a constant tensor ``(N, ...)`` (e.g. a per-copy margin; expanded to ``(B, N, ...)``).

  The group map and the group weight see the parent's auxiliary state plus these local keys
  STACKED, ``(B, N, ...)``. The copy subtree sees them SPLIT to its rows, ``(B*N, ...)``, plus every
  other key it reads from the parent's scope expanded to its rows (computed at construction; a
  local key shadows a parent key of the same name).
* **Row layout**: the copy subtree is evaluated once on ``B*N`` rows with the copy index
  innermost, ``row = b * N + i``, so ``t.view(B, N, ...)`` recovers the copy axis. User maps,
  leaves and weights therefore work unchanged inside a group, and groups nest: a group inside
  the template of a group of N, with K copies, runs on ``B*N*K`` rows, ``row = (b*N + i)*K + k``.
* **Group weight** (:class:`GroupWeight`): ``value_and_grad(x (B, n), aux) -> (w (B, N),
  grad_w (B, N, n) | None)`` on the PARENT configuration (aux as the group map sees it).
  :class:`SharedWeight` (one core :class:`~policies.rmp.Weight` for all copies, evaluated once on
  the flattened rows), :class:`CopyWeights` (N distinct weights, a loop; the reference),
  :class:`ConstantGroupWeight` and :class:`StackedMLPWeight` (per-copy MLP parameters ``(N, ...)``
  applied with batched matmuls, closed-form gradient; same parameter count as N
  :class:`~policies.rmp.MLPWeight`). ``weight=None`` is the constant 1 for every copy.
* **pullback***: :func:`policies.rmp.algebra.pullback_group` sums over N in one contraction with
  ``h``, ``B``, ``L``, ``V`` exactly as the unrolled tree (up to summation order).
* **Recorded nodes**: ``evaluate(..., nodes=True)`` records a node inside a group under its
  template name with the group axes after the batch axis: ``out.nodes["obstacle"].x`` is
  ``(B, N, m)``, ``.M`` ``(B, N, m, m)``, ``.L`` ``(B, N)``; nested groups give ``(B, N, K, ...)``.
  ``out.node("obstacle", 1)`` or ``out.node("obstacle[1]")`` returns copy 1 as a plain
  :class:`~policies.rmp.NodeOutput` ``(B, ...)``. With ``add_group(..., copy_names="obstacle{}")``
  the template's copies are ALSO recorded under their own names (``out.nodes["obstacle1"]``,
  ``(B, ...)`` views; nested: ``"cp{}_obstacle{}"`` formatted with the outer and inner index),
  the names the unrolled tree would give them.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn
from torch.nn.functional import softplus

from policies.rmp.algebra import constant_like
from policies.rmp.errors import GainError, ShapeError, TreeStructureError, WeightTypeError
from policies.rmp.maps import TaskMap
from policies.rmp.weights import Features, MLPWeight, Weight, _tanh_backward, as_weight

__all__ = [
    "ConstantGroupWeight",
    "CopyMaps",
    "CopyWeights",
    "Group",
    "GroupMap",
    "GroupWeight",
    "PerCopyMap",
    "SharedWeight",
    "StackedMLPWeight",
    "as_group_weight",
    "expand_rows",
    "split_rows",
    "stacked_mlp",
]

Aux = dict[str, Tensor]
AuxSource = str | Sequence[str] | Tensor


def _positive_n(owner: str, n) -> int:
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ShapeError(f"{owner}: the number of copies n must be a positive int, got {n!r}")
    return n


def expand_rows(v: Tensor, n: int) -> Tensor:
    """A parent-level value ``(B, ...)`` repeated for the ``n`` copies: ``(B*n, ...)``,
    ``row = b * n + i``."""
    if n == 1:
        return v
    B, rest = v.shape[0], v.shape[1:]
    if v.dim() > 1 and B >= 64:
        # rows of vectors in a large batch: one stack kernel (the strided expand + reshape copy
        # is ~10 % slower on CPU)
        return torch.stack([v] * n, 1).reshape(B * n, *rest)
    # scalars per row, or a few rows: the expand + reshape copy (stacking n 1-D tensors is ~12x
    # slower at batch 10,000; for one state stack's n unsqueezes cost 3-4x the copy)
    return v.unsqueeze(1).expand(B, n, *rest).reshape(B * n, *rest)


def split_rows(v: Tensor) -> Tensor:
    """A stacked per-copy value ``(B, N, ...)`` as rows ``(B*N, ...)``, ``row = b * N + i``."""
    return v.reshape(v.shape[0] * v.shape[1], *v.shape[2:])


# --------------------------------------------------------------------------------------------------
# Group maps
# --------------------------------------------------------------------------------------------------


class GroupMap(ABC):
    """Base class of group maps: the parent state to all N copies' states at once.

    Subclasses set ``n`` (copies), ``in_dim``, ``out_dim`` (``None`` for any) and ``aux_keys`` (the
    keys read; local per-copy keys arrive stacked ``(B, N, ...)``) and implement :meth:`forward`.
    """

    n: int
    in_dim: int | None = None
    out_dim: int | None = None
    aux_keys: tuple[str, ...] = ()

    @abstractmethod
    def forward(self, x: Tensor, xd: Tensor, aux: Aux) -> tuple[Tensor, Tensor, Tensor]:
        """Evaluate the map.

        Args:
            x: Parent configuration ``(B, n_in)``.
            xd: Parent velocity ``(B, n_in)``.
            aux: The parent's auxiliary state plus the group's per-copy keys ``(B, N, ...)``.

        Returns:
            ``(y (B, N, m), J (B, N, m, n_in), Jdot_xdot (B, N, m))``.
        """

    def __call__(self, x: Tensor, xd: Tensor, aux: Aux) -> tuple[Tensor, Tensor, Tensor]:
        return self.forward(x, xd, aux)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n={self.n}, in_dim={self.in_dim}, out_dim={self.out_dim})"


class PerCopyMap(GroupMap):
    """One per-copy :class:`~policies.rmp.TaskMap` for all N copies, evaluated once on the rows.

    The parent state is repeated to ``(B*N, n_in)`` rows (``row = b * N + i``), the stacked
    per-copy keys the map reads are split to rows and its other keys repeated; the result is
    viewed back as ``(B, N, ...)``. Works for every task map, the autodiff fallback included
    (batched over ``B*N``).

    Args:
        task_map: The per-copy map (reads local per-copy keys by their local names).
        n: Number of copies.
        per_copy_keys: The keys of ``task_map.aux_keys`` that are per-copy (stacked); default:
            filled in by :meth:`~policies.rmp.Node.add_group` from the group's ``per_copy_aux``.
    """

    def __init__(self, task_map: TaskMap, n: int, per_copy_keys: Sequence[str] | None = None):
        if not isinstance(task_map, TaskMap):
            raise TreeStructureError(f"PerCopyMap: expected a TaskMap, got {task_map!r}")
        self.task_map = task_map
        self.n = _positive_n("PerCopyMap", n)
        self.in_dim, self.out_dim = task_map.in_dim, task_map.out_dim
        self.aux_keys = tuple(task_map.aux_keys)
        self.per_copy_keys = None if per_copy_keys is None else frozenset(per_copy_keys)

    def forward(self, x, xd, aux):
        B, N = x.shape[0], self.n
        local = self.per_copy_keys or frozenset()
        sub = {
            k: split_rows(aux[k]) if k in local else expand_rows(aux[k], N) for k in self.aux_keys
        }
        y, J, c = self.task_map(expand_rows(x, N), expand_rows(xd, N), sub)
        m = y.shape[-1]
        return y.view(B, N, m), J.reshape(B, N, m, x.shape[1]), c.reshape(B, N, m)

    def __repr__(self) -> str:
        return f"PerCopyMap({self.task_map!r}, n={self.n})"


class CopyMaps(GroupMap):
    """N distinct per-copy task maps, evaluated one by one and stacked (the reference).

    Copy ``i``'s map sees the parent's auxiliary state with each local per-copy key sliced to copy
    ``i``, ``(B, ...)``.

    Args:
        maps: One task map per copy (same ``out_dim``).
        per_copy_keys: As in :class:`PerCopyMap`.
    """

    def __init__(self, maps: Sequence[TaskMap], per_copy_keys: Sequence[str] | None = None):
        maps = list(maps)
        if not maps:
            raise ShapeError("CopyMaps: give at least one task map")
        outs = {m.out_dim for m in maps}
        ins = {m.in_dim for m in maps}
        if len(outs) != 1 or len(ins) != 1:
            raise ShapeError(
                f"CopyMaps: the maps must share in_dim and out_dim, got in {ins} and out {outs}"
            )
        self.maps = maps
        self.n = len(maps)
        self.in_dim, self.out_dim = ins.pop(), outs.pop()
        self.aux_keys = tuple(dict.fromkeys(k for m in maps for k in m.aux_keys))
        self.per_copy_keys = None if per_copy_keys is None else frozenset(per_copy_keys)

    def forward(self, x, xd, aux):
        local = self.per_copy_keys or frozenset()
        ys, Js, cs = [], [], []
        for i, m in enumerate(self.maps):
            sub = {k: aux[k][:, i] if k in local else aux[k] for k in m.aux_keys}
            y, J, c = m(x, xd, sub)
            ys.append(y)
            Js.append(J)
            cs.append(c)
        return torch.stack(ys, 1), torch.stack(Js, 1), torch.stack(cs, 1)


# --------------------------------------------------------------------------------------------------
# Group weights
# --------------------------------------------------------------------------------------------------


class GroupWeight(nn.Module, ABC):
    """Base class of a group edge's weights: ``(w (B, N), grad_x w (B, N, n))`` for all copies.

    ``x`` is the PARENT configuration ``(B, n)``; ``aux`` the parent's auxiliary state plus the
    group's per-copy keys stacked ``(B, N, ...)``. Subclasses set ``n``, ``aux_keys``, ``in_dim``.
    """

    n: int
    aux_keys: tuple[str, ...] = ()
    in_dim: int | None = None
    per_copy_keys: frozenset[str] | None = None

    @abstractmethod
    def value_and_grad(self, x: Tensor, aux: Aux) -> tuple[Tensor, Tensor | None]:
        """Return ``(w (B, N), grad_x w (B, N, n))``; the gradient may be ``None`` (constants)."""

    def forward(self, x: Tensor, aux: Aux) -> Tensor:
        """The weights ``(B, N)``."""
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
        return constant_like(self, "values", self.values, x).expand(x.shape[0], self.n), None


class SharedWeight(GroupWeight):
    """One core :class:`~policies.rmp.Weight` (one set of parameters) for every copy.

    The core runs once on the flattened rows: ``x`` repeated to ``(B*N, n)``, local per-copy keys
    split to rows, other keys repeated (``row = b * N + i``); copy ``i`` thus sees its own
    per-copy entries under their local names. Its gradient is with respect to the repeated parent
    configuration, i.e. exactly ``grad_x w_i``.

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
        B, N = x.shape[0], self.n
        local = self.per_copy_keys or frozenset()
        sub = {
            k: split_rows(aux[k]) if k in local else expand_rows(aux[k], N) for k in self.aux_keys
        }
        w, g = self.core.value_and_grad(expand_rows(x, N), sub)
        return w.view(B, N), None if g is None else g.view(B, N, x.shape[1])


class CopyWeights(GroupWeight):
    """N distinct weights, one per copy, evaluated one by one (the reference; a loop).

    Copy ``i``'s weight sees the local per-copy keys sliced to copy ``i``, ``(B, ...)``.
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
            sub = {k: aux[k][:, i] if k in local else aux[k] for k in w.aux_keys}
            v, g = w.value_and_grad(x, sub)
            vals.append(v)
            grads.append(torch.zeros_like(x) if g is None else g)
        return torch.stack(vals, 1), torch.stack(grads, 1)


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
        B, n, N = x.shape[0], x.shape[1], self.n
        local = self.per_copy_keys or frozenset()
        per_copy = any(k in local for k in self.features.aux_keys)
        if per_copy:
            sub = {
                k: split_rows(aux[k]) if k in local else expand_rows(aux[k], N)
                for k in self.features.aux_keys
            }
            zT, dists = self.features._rows(expand_rows(x, N), sub)  # (k, B*N)
            zT = zT.view(zT.shape[0], B, N).permute(2, 0, 1)  # (N, k, B)
        else:
            zT, dists = self.features._rows(x, aux)  # (k, B), shared by the copies
        Ws, bs = self.layer_params()
        w, delta = stacked_mlp(Ws, bs, zT, self.floor)  # (N, B), (N, k, B)
        rows = delta.unbind(1)  # one backward node for every row read (as in MLPWeight)
        g = list(rows[:n]) if self.features.include_x else [None] * n
        for row, axes, es, nrm in dists:
            if per_copy:
                es = [e.view(B, N).t() for e in es]
                nrm = nrm.view(B, N).t()
            coef = rows[row] / nrm
            for a, e in zip(axes, es, strict=True):
                g[a] = coef * e if g[a] is None else torch.addcmul(g[a], coef, e)
        zero = None
        for j in range(n):
            if g[j] is None:
                if zero is None:
                    zero = x.new_zeros(N, B)
                g[j] = zero
        return w.t(), torch.stack(g, -1).transpose(0, 1)  # (B, N), (B, N, n)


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


# --------------------------------------------------------------------------------------------------
# The group (an edge to N copies)
# --------------------------------------------------------------------------------------------------


@dataclass
class Group:
    """A group edge from a parent node to N copies of ``child`` (see the module docstring).

    Attributes:
        child: The copy template (a node, possibly with its own edges and groups).
        group_map: The :class:`GroupMap`.
        n: Number of copies.
        weight: The :class:`GroupWeight` (``None``: constant 1).
        per_copy_aux: Local key -> source (parent key of a stacked value, N parent keys, or an
            ``(N, ...)`` constant).
        shared_keys: Keys of the parent's scope the copy subtree reads (filled in by the tree).
        copy_names: Optional per-copy record names of the template node: a ``str.format``
            pattern over the copy indices of the enclosing groups and this one (``"obstacle{}"``,
            nested ``"cp{}_obstacle{}"``) or, outside other groups, a sequence of N names.
    """

    child: object
    group_map: GroupMap
    n: int
    weight: GroupWeight | None = None
    per_copy_aux: dict[str, AuxSource] = field(default_factory=dict)
    shared_keys: tuple[str, ...] = ()
    copy_names: str | Sequence[str] | None = None

    def source_keys(self) -> tuple[str, ...]:
        """The parent-scope keys the per-copy entries are read from."""
        keys: list[str] = []
        for src in self.per_copy_aux.values():
            if isinstance(src, str):
                keys.append(src)
            elif not isinstance(src, Tensor):
                keys.extend(src)
        return tuple(dict.fromkeys(keys))

    def stacked_aux(self, x: Tensor, aux: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """The parent's aux plus the local per-copy keys stacked ``(B, N, ...)``."""
        if not self.per_copy_aux:
            return dict(aux)
        out = dict(aux)
        B = x.shape[0]
        for k, src in self.per_copy_aux.items():
            if isinstance(src, str):
                out[k] = aux[src]
            elif isinstance(src, Tensor):
                c = constant_like(self, k, src, x)
                out[k] = c.expand(B, *c.shape)
            else:
                out[k] = torch.stack([aux[s] for s in src], 1)
        return out

    def row_aux(self, stacked: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """The copy subtree's aux: local keys split to rows, shared keys repeated."""
        out = {k: expand_rows(stacked[k], self.n) for k in self.shared_keys}
        for k in self.per_copy_aux:
            out[k] = split_rows(stacked[k])
        return out

    def check_sources(self, owner: str, available: set[str], shapes: Mapping) -> None:
        """Raise if a per-copy source is missing or has the wrong size (construction time)."""
        from policies.rmp.errors import MissingAuxError

        for k, src in self.per_copy_aux.items():
            if isinstance(src, Tensor):
                if src.ndim < 1 or src.shape[0] != self.n:
                    raise ShapeError(
                        f"{owner}: per-copy constant {k!r} must have shape ({self.n}, ...), "
                        f"got {tuple(src.shape)}"
                    )
                continue
            srcs = [src] if isinstance(src, str) else list(src)
            if not isinstance(src, str) and len(srcs) != self.n:
                raise ShapeError(
                    f"{owner}: per-copy entry {k!r} lists {len(srcs)} keys but the group has "
                    f"{self.n} copies; give one key per copy"
                )
            for s in srcs:
                if s not in available:
                    raise MissingAuxError(
                        f"{owner}: per-copy entry {k!r} reads aux key {s!r}, which is not "
                        f"available there; declare it in aux_spec (available: {sorted(available)})"
                    )
            if isinstance(src, str) and src in shapes:
                shp = shapes[src]
                if shp is not None and (len(shp) < 1 or shp[0] != self.n):
                    raise ShapeError(
                        f"{owner}: per-copy entry {k!r} reads {src!r} of per-sample shape {shp}, "
                        f"which must start with the number of copies {self.n}"
                    )
