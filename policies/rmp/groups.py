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

* **Group map** (:class:`GroupMap`): maps the parent state ``x, xd (n, B)`` to all N child states
  at once: ``y (m, N, B)``, ``J (m, n, N, B)``, ``Jdot_xdot (m, N, B)``. :class:`PerCopyMap` makes
  one from any per-copy :class:`~policies.rmp.TaskMap` (closed form or :class:`AutodiffMap`), by
  evaluating it once on the flattened rows; :class:`CopyMaps` from N distinct task maps (a loop,
  the reference). Closed-form group maps (e.g. all Panda points from one FK) subclass
  :class:`GroupMap`.
* **Per-copy auxiliary entries** (``per_copy_aux``): ``local key -> source`` where the source is

  - a key of the parent's auxiliary state whose per-sample value is stacked ``(N, ...)``,
  - a sequence of N keys of the parent's auxiliary state, each of one copy,
  - a constant tensor ``(N, ...)`` (e.g. a per-copy margin).

  The group map and the group weight see the parent's auxiliary state plus these local keys
  STACKED, ``(..., N, B)``. The copy subtree sees them SPLIT to its rows, ``(..., N*B)``, plus
  every other key it reads from the parent's scope repeated for its rows (computed at
  construction; a local key shadows a parent key of the same name).
* **Row layout**: the copy subtree is evaluated once on ``N*B`` rows, the ``(N, B)`` axes
  flattened with the batch innermost, ``row = i * B + b``, so ``t.view(..., N, B)`` recovers the
  copy axis (a view). User maps, leaves and weights therefore work unchanged inside a group, and
  groups nest: a group inside the template of a group of N, with K copies, runs on ``K*N*B``
  rows, ``row = (k*N + i)*B + b``.
* **Group weight** (:class:`~policies.rmp.group_weights.GroupWeight`, :mod:`policies.rmp.group_weights`): ``value_and_grad(x (n, B), aux) -> (w (N, B),
  grad_w (n, N, B) | None)`` on the PARENT configuration (aux as the group map sees it).
  :class:`SharedWeight` (one core :class:`~policies.rmp.Weight` for all copies, evaluated once on
  the flattened rows), :class:`CopyWeights` (N distinct weights, a loop; the reference),
  :class:`ConstantGroupWeight` and :class:`StackedMLPWeight` (per-copy MLP parameters ``(N, ...)``
  applied with batched matmuls, closed-form gradient; same parameter count as N
  :class:`~policies.rmp.MLPWeight`). ``weight=None`` is the constant 1 for every copy.
* **pullback***: :func:`policies.rmp.group_pullback.pullback_group` sums over N in one contraction with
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

from policies.rmp.algebra import constant_like
from policies.rmp.errors import ShapeError, TreeStructureError
from policies.rmp.maps import TaskMap

__all__ = ["CopyMaps", "Group", "GroupMap", "PerCopyMap", "expand_rows", "split_rows"]

Aux = dict[str, Tensor]
AuxSource = str | Sequence[str] | Tensor


def _positive_n(owner: str, n) -> int:
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ShapeError(f"{owner}: the number of copies n must be a positive int, got {n!r}")
    return n


def expand_rows(v: Tensor, n: int) -> Tensor:
    """A parent-level value ``(..., B)`` repeated for the ``n`` copies: ``(..., n*B)``,
    ``row = i * B + b``."""
    if n == 1:
        return v
    B = v.shape[-1]
    return v.unsqueeze(-2).expand(*v.shape[:-1], n, B).reshape(*v.shape[:-1], n * B)


def split_rows(v: Tensor) -> Tensor:
    """A stacked per-copy value ``(..., N, B)`` as rows ``(..., N*B)``, ``row = i * B + b``."""
    return v.reshape(*v.shape[:-2], v.shape[-2] * v.shape[-1])


# --------------------------------------------------------------------------------------------------
# Group maps
# --------------------------------------------------------------------------------------------------


class GroupMap(ABC):
    """Base class of group maps: the parent state to all N copies' states at once.

    Subclasses set ``n`` (copies), ``in_dim``, ``out_dim`` (``None`` for any) and ``aux_keys`` (the
    keys read; local per-copy keys arrive stacked ``(..., N, B)``) and implement :meth:`forward`.
    """

    n: int
    in_dim: int | None = None
    out_dim: int | None = None
    aux_keys: tuple[str, ...] = ()

    @abstractmethod
    def forward(self, x: Tensor, xd: Tensor, aux: Aux) -> tuple[Tensor, Tensor, Tensor]:
        """Evaluate the map.

        Args:
            x: Parent configuration ``(n_in, B)``.
            xd: Parent velocity ``(n_in, B)``.
            aux: The parent's auxiliary state plus the group's per-copy keys ``(..., N, B)``.

        Returns:
            ``(y (m, N, B), J (m, n_in, N, B), Jdot_xdot (m, N, B))``.
        """

    def __call__(self, x: Tensor, xd: Tensor, aux: Aux) -> tuple[Tensor, Tensor, Tensor]:
        return self.forward(x, xd, aux)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n={self.n}, in_dim={self.in_dim}, out_dim={self.out_dim})"


class PerCopyMap(GroupMap):
    """One per-copy :class:`~policies.rmp.TaskMap` for all N copies, evaluated once on the rows.

    The parent state is repeated to ``(n_in, N*B)`` rows (``row = i * B + b``), the stacked
    per-copy keys the map reads are split to rows and its other keys repeated; the result is
    viewed back as ``(..., N, B)``. Works for every task map, the autodiff fallback included
    (batched over ``N*B``).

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
        B, N = x.shape[-1], self.n
        local = self.per_copy_keys or frozenset()
        sub = {
            k: split_rows(aux[k]) if k in local else expand_rows(aux[k], N) for k in self.aux_keys
        }
        y, J, c = self.task_map(expand_rows(x, N), expand_rows(xd, N), sub)
        m = y.shape[0]
        return y.view(m, N, B), J.reshape(m, x.shape[0], N, B), c.reshape(m, N, B)

    def __repr__(self) -> str:
        return f"PerCopyMap({self.task_map!r}, n={self.n})"


class CopyMaps(GroupMap):
    """N distinct per-copy task maps, evaluated one by one and stacked (the reference).

    Copy ``i``'s map sees the parent's auxiliary state with each local per-copy key sliced to copy
    ``i``, ``(..., B)``.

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
            sub = {k: aux[k][..., i, :] if k in local else aux[k] for k in m.aux_keys}
            y, J, c = m(x, xd, sub)
            ys.append(y)
            Js.append(J)
            cs.append(c)
        return torch.stack(ys, -2), torch.stack(Js, -2), torch.stack(cs, -2)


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
        weight: The :class:`~policies.rmp.group_weights.GroupWeight` (``None``: constant 1).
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
    weight: nn.Module | None = None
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
        """The parent's aux plus the local per-copy keys stacked ``(..., N, B)``."""
        if not self.per_copy_aux:
            return dict(aux)
        out = dict(aux)
        B = x.shape[-1]
        for k, src in self.per_copy_aux.items():
            if isinstance(src, str):
                out[k] = aux[src].movedim(0, -2)  # (N, ..., B) -> (..., N, B)
            elif isinstance(src, Tensor):
                c = constant_like(self, k, src, x).movedim(0, -1)  # (..., N)
                out[k] = c.unsqueeze(-1).expand(*c.shape, B)
            else:
                out[k] = torch.stack([aux[s] for s in src], -2)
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
