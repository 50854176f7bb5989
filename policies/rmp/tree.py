"""RMP-tree*: nodes, edges and the two-pass evaluation (pushforward, then pullback*).

Build a tree from :class:`Node` objects: a leaf node holds a :class:`~policies.rmp.leaves.Leaf`;
an internal node holds edges to its children, each with a task map and an optional weight
function of the parent configuration and the auxiliary task state::

    root = Node("root", dim=2)
    root.add(Node("attractor", dim=2, leaf=GoalAttractor(2)), TranslationMap(2, "goal"), weight=w_a)
    tree = RMPTree(root, aux_spec={"goal": (2,)})
    out = tree(q, qd, {"goal": goal})            # out.qdd, out.f, out.M, out.G, out.B, out.L, out.V

N structurally identical children are declared as ONE stacked group with :meth:`Node.add_group`
(see :mod:`policies.rmp.groups`: evaluated once on ``B*N`` rows, pulled back in one contraction).

The tree checks at construction that names are unique, dimensions chain and every auxiliary key a
component reads is declared; at evaluation that the auxiliary state has exactly the declared keys
and shapes. Errors name the node and the fix.
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields

import torch
from torch import Tensor, nn

from policies.rmp.algebra import NaturalRMP, PullbackTerm, add_rmps, pullback, pushforward
from policies.rmp.errors import MissingAuxError, ShapeError, TreeStructureError, UnknownAuxError
from policies.rmp.group_pullback import pullback_group
from policies.rmp.group_weights import as_group_weight
from policies.rmp.groups import Group, GroupMap
from policies.rmp.leaves import Leaf
from policies.rmp.maps import TaskMap
from policies.rmp.resolve import resolve
from policies.rmp.weights import Weight, as_weight

__all__ = ["Edge", "Node", "NodeOutput", "RMPOutput", "RMPTree"]


@dataclass
class Edge:
    """An edge from a parent node to ``child`` through ``task_map``, weighted by ``weight``.

    ``weight=None`` is the constant 1 (RMPflow's pullback).
    """

    child: Node
    task_map: TaskMap
    weight: Weight | None = None


class Node:
    """A node of an RMP-tree*.

    Args:
        name: Unique name (used in errors and in ``evaluate(..., nodes=True)``).
        dim: Dimension of the node's space.
        leaf: The leaf RMP, for a leaf node. A node has either a leaf or children.
    """

    def __init__(self, name: str, dim: int, leaf: Leaf | None = None):
        if not isinstance(name, str) or not name:
            raise TreeStructureError(f"node name must be a non-empty str, got {name!r}")
        if not isinstance(dim, int) or dim < 1:
            raise ShapeError(f"node {name!r}: dim must be a positive int, got {dim!r}")
        if leaf is not None and leaf.dim is not None and leaf.dim != dim:
            raise ShapeError(
                f"node {name!r}: leaf {leaf!r} has dim {leaf.dim} but the node has dim {dim}"
            )
        self.name, self.dim, self.leaf = name, dim, leaf
        self.edges: list[Edge] = []
        self.groups: list[Group] = []

    def add(self, child: Node, task_map: TaskMap, weight=None) -> Node:
        """Attach ``child`` through ``task_map`` with an optional weight; returns ``child``.

        Args:
            child: The child node.
            task_map: Map from this node's space to the child's.
            weight: ``None`` (constant 1), a number, a callable ``(x, aux) -> (B,)`` or a
                :class:`~policies.rmp.weights.Weight`.
        """
        self._check_parent()
        w = as_weight(weight)
        self._check_dims(f"edge {self.name!r} -> {child.name!r}", child, task_map, w)
        self.edges.append(Edge(child, task_map, w))
        return child

    def _check_parent(self) -> None:
        if self.leaf is not None:
            raise TreeStructureError(
                f"node {self.name!r} is a leaf node; put its RMP on a child with IdentityMap instead"
            )

    def _check_dims(self, edge: str, child: Node, task_map, weight) -> None:
        """Map and weight dimensions that fit this node and ``child`` (``edge`` names the edge or
        group in the messages)."""
        if task_map.in_dim is not None and task_map.in_dim != self.dim:
            raise ShapeError(
                f"{edge}: {task_map!r} takes dim {task_map.in_dim} but node {self.name!r} has "
                f"dim {self.dim}"
            )
        if task_map.out_dim is not None and task_map.out_dim != child.dim:
            raise ShapeError(
                f"{edge}: {task_map!r} gives dim {task_map.out_dim} but node {child.name!r} has "
                f"dim {child.dim}"
            )
        if weight is not None and weight.in_dim is not None and weight.in_dim != self.dim:
            raise ShapeError(
                f"{edge}: the weight takes dim {weight.in_dim} but node {self.name!r} has dim "
                f"{self.dim}"
            )

    def add_group(
        self,
        child: Node,
        group_map: GroupMap,
        *,
        weight=None,
        per_copy_aux: Mapping | None = None,
        copy_names: str | Sequence[str] | None = None,
    ) -> Node:
        """Attach ``group_map.n`` copies of the subtree ``child`` as ONE stacked group; returns
        ``child`` (the template: add its own edges and groups to it).

        See :mod:`policies.rmp.groups` for the semantics (row layout ``i * B + b``, per-copy
        auxiliary entries, recorded nodes).

        Args:
            child: The copy template.
            group_map: A :class:`~policies.rmp.GroupMap` from this node's space to the N copies.
            weight: ``None`` (constant 1), a number, a :class:`~policies.rmp.GroupWeight`, a
                :class:`~policies.rmp.Weight` or callable (one core shared by the copies, on the
                rows) or a sequence of N weights.
            per_copy_aux: Local key -> source: a parent aux key of a stacked ``(B, N, ...)``
                value, a sequence of N parent aux keys (each ``(B, ...)``) or an ``(N, ...)``
                constant tensor.
            copy_names: Also record each copy of ``child`` under its own name in
                ``evaluate(..., nodes=True)``: a ``str.format`` pattern over the copy indices of
                the enclosing groups and this one (e.g. ``"obstacle{}"``), or N names.
        """
        self._check_parent()
        edge = f"group {self.name!r} -> {child.name!r}"
        if not isinstance(group_map, GroupMap):
            raise TreeStructureError(
                f"{edge}: group_map must be a GroupMap (e.g. PerCopyMap(task_map, n)), got "
                f"{type(group_map).__name__}"
            )
        n = group_map.n
        w = as_group_weight(weight, n)
        if w is not None and w.n != n:
            raise ShapeError(f"{edge}: the weight has {w.n} copies but the map has {n}")
        self._check_dims(edge, child, group_map, w)
        per_copy = dict(per_copy_aux or {})
        for comp in (group_map, w):
            if comp is not None and getattr(comp, "per_copy_keys", None) is None:
                comp.per_copy_keys = frozenset(per_copy)
        if copy_names is not None and not isinstance(copy_names, str):
            copy_names = tuple(copy_names)
            if len(copy_names) != n:
                raise ShapeError(f"{edge}: give {n} copy names, got {len(copy_names)}")
        self.groups.append(Group(child, group_map, n, w, per_copy, copy_names=copy_names))
        return child

    def __repr__(self) -> str:
        return (
            f"Node({self.name!r}, dim={self.dim}, leaf={self.leaf!r}, children={len(self.edges)}, "
            f"groups={[g.n for g in self.groups]})"
        )


@dataclass(frozen=True)
class NodeOutput:
    """A node's state and RMP, recorded by ``evaluate(..., nodes=True)``.

    Attributes: ``x, xd`` ``(B, m)``, ``f`` ``(B, m)``, ``M, G, B`` ``(B, m, m)``, ``L, V, Phi``
    ``(B,)``. A node inside stacked groups has the group axes after the batch axis:
    ``x (B, N, m)``, ``M (B, N, m, m)``, ``L (B, N)`` (nested: ``(B, N, K, ...)``).
    """

    x: Tensor
    xd: Tensor
    f: Tensor
    M: Tensor
    G: Tensor
    B: Tensor
    L: Tensor
    V: Tensor
    Phi: Tensor


@dataclass(frozen=True)
class RMPOutput:
    """The root RMP and the resolved policy.

    Attributes:
        qdd: The resolved acceleration ``M^+ f``, ``(B, n)``.
        f: Root force ``(B, n)``.
        M: Root inertia ``(B, n, n)``.
        G: Root metric ``(B, n, n)``; ``None`` from ``forward(metrics=False)``.
        B: Root (pulled-back, weighted) damping ``(B, n, n)``; ``None`` as ``G``.
        L: Root Lagrangian value ``(B,)``.
        V: Root Lyapunov value (Theorem 2) ``(B,)``.
        Phi: Root potential ``(B,)``.
        nodes: Per-node :class:`NodeOutput`, when requested.
    """

    qdd: Tensor
    f: Tensor
    M: Tensor
    G: Tensor | None
    B: Tensor | None
    L: Tensor
    V: Tensor
    Phi: Tensor
    nodes: dict[str, NodeOutput] | None = None

    def node(self, name: str, *index: int) -> NodeOutput:
        """One node's output; for a node inside groups, one copy: ``out.node("obstacle", 1)`` or
        ``out.node("obstacle[1]")`` (nested: ``out.node("cp_obstacle", 3, 0)`` or
        ``"cp_obstacle[3,0]"``), fields ``(B, ...)``."""
        if self.nodes is None:
            raise KeyError("no node outputs recorded; evaluate with nodes=True")
        mt = re.fullmatch(r"(.+)\[(\d+(?:\s*,\s*\d+)*)\]", name)
        if mt and mt.group(1) in self.nodes:
            name = mt.group(1)
            index = tuple(int(i) for i in mt.group(2).split(",")) + tuple(index)
        if name not in self.nodes:
            raise KeyError(f"no node {name!r}; recorded nodes: {sorted(self.nodes)}")
        rec = self.nodes[name]
        return _copy(rec, index) if index else rec


_LEAD = {"x": 1, "xd": 1, "f": 1, "M": 2, "G": 2, "B": 2, "L": 0, "V": 0, "Phi": 0}
"""Leading (per-node) axes of each recorded field in the core's dims-first layout."""


def _map_record(rec: NodeOutput, fn) -> NodeOutput:
    """``fn(name, value)`` applied to every field of a record."""
    return NodeOutput(**{fl.name: fn(fl.name, getattr(rec, fl.name)) for fl in fields(rec)})


def _copy(rec: NodeOutput, index: tuple[int, ...]) -> NodeOutput:
    """One copy of a record of a node inside groups (batch-first fields ``(B, N_1, ..., ...)``)."""
    return _map_record(rec, lambda _, v: v[(slice(None), *index)])


def _batch_first(t: Tensor, lead: int) -> Tensor:
    """A core value ``(*lead axes, N_k, ..., N_1, B)`` as ``(B, N_1, ..., N_k, *lead axes)`` (a
    view; the group axes of nested groups, innermost first in the rows, come out outermost first)."""
    return t.permute(t.dim() - 1, *range(t.dim() - 2, lead - 1, -1), *range(lead))


def _to_batch_last(v: Tensor) -> Tensor:
    """A batch-first input ``(B, *s)`` in the core's layout ``(*s, B)`` (one copy; a view for
    ``B = 1``)."""
    B, s = v.shape[0], v.shape[1:]
    if B == 1 or not s:
        return v.reshape(*s, B)
    if v.dim() == 2 and s[0] <= 8:  # a stack of the columns: ~3x faster than a strided copy
        return torch.stack(v.unbind(1))
    return v.reshape(B, -1).t().contiguous().view(*s, B)


def _component_keys(node: Node) -> list[str]:
    """Aux keys read by the components of ``node``'s subtree, in the subtree's own scope."""
    keys: list[str] = []
    if node.leaf is not None:
        keys += list(getattr(node.leaf, "aux_keys", ()))
    for e in node.edges:
        keys += list(getattr(e.task_map, "aux_keys", ()))
        if e.weight is not None:
            keys += list(e.weight.aux_keys)
        keys += _component_keys(e.child)
    for g in node.groups:
        local = set(g.per_copy_aux)
        inner = list(g.group_map.aux_keys)
        if g.weight is not None:
            inner += list(g.weight.aux_keys)
        inner += _component_keys(g.child)
        keys += [k for k in inner if k not in local]
        keys += list(g.source_keys())
    return list(dict.fromkeys(keys))


class RMPTree(nn.Module):
    """An RMP-tree* as a torch module (its learnable weights are its parameters).

    Args:
        root: The root node (configuration space).
        aux_spec: The auxiliary task state: key -> per-sample shape (``()`` for a scalar per
            sample). Every key a map, leaf or weight reads must be declared here.
    """

    def __init__(self, root: Node, aux_spec: Mapping[str, tuple[int, ...]] | None = None):
        super().__init__()
        self.root = root
        self.aux_spec = {k: tuple(v) for k, v in (aux_spec or {}).items()}
        self.weights = nn.ModuleDict()
        names: set[str] = set()
        self._copy_names: dict[str, list[tuple[str, tuple[int, ...]]]] = {}
        self._check(root, None, None, set(self.aux_spec), dict(self.aux_spec), names, ())
        for lst in self._copy_names.values():
            for name, _ in lst:
                if name in names:
                    raise TreeStructureError(
                        f"copy name {name!r} is used twice; names must be unique"
                    )
                names.add(name)
        self.node_names = tuple(names)

    def _check(
        self,
        node,
        parent,
        edge,
        available: set[str],
        shapes: dict,
        names: set[str],
        path: tuple[int, ...],
    ):
        """Validate ``node``'s subtree (names, aux keys, structure) and register its weights."""
        if node.name in names:
            raise TreeStructureError(f"node name {node.name!r} is used twice; names must be unique")
        names.add(node.name)
        if node.leaf is None and not node.edges and not node.groups:
            raise TreeStructureError(
                f"node {node.name!r} has neither a leaf RMP nor children; give it one or remove it"
            )
        parts = [] if node.leaf is None else [("leaf", node.leaf)]
        if isinstance(edge, Edge):
            parts.append(("task map", edge.task_map))
            if edge.weight is not None:
                parts.append(("weight", edge.weight))
                self.weights[f"{parent.name}->{node.name}".replace(".", "_")] = edge.weight
        for what, comp in parts:
            for k in getattr(comp, "aux_keys", ()):
                if k not in available:
                    raise MissingAuxError(
                        f"node {node.name!r}: its {what} reads aux key {k!r}, which the tree does "
                        f"not declare; add it to aux_spec (declared: {sorted(available)})"
                    )
        for e in node.edges:
            self._check(e.child, node, e, available, shapes, names, path)
        for g in node.groups:
            owner = f"group {node.name!r} -> {g.child.name!r}"
            g.check_sources(owner, available, shapes)
            local = set(g.per_copy_aux)
            scope = available | local
            for what, comp in (("group map", g.group_map), ("group weight", g.weight)):
                for k in getattr(comp, "aux_keys", ()) if comp is not None else ():
                    if k not in scope:
                        raise MissingAuxError(
                            f"{owner}: its {what} reads aux key {k!r}, which is neither declared "
                            f"nor a per-copy entry of the group (available: {sorted(scope)})"
                        )
            if g.weight is not None:
                self.weights[f"{node.name}->{g.child.name}[{g.n}]".replace(".", "_")] = g.weight
            inner = _component_keys(g.child)
            g.shared_keys = tuple(k for k in inner if k not in local and k in available)
            sub_shapes = {k: shapes.get(k) for k in g.shared_keys}
            for k in local:
                sub_shapes[k] = None
            sub_path = (*path, g.n)
            if g.copy_names is not None:
                idx = list(itertools.product(*(range(k) for k in sub_path)))
                if isinstance(g.copy_names, str):
                    cn = [g.copy_names.format(*i) for i in idx]
                elif len(sub_path) == 1:
                    cn = list(g.copy_names)
                else:
                    raise TreeStructureError(
                        f"{owner}: inside other groups give copy_names as a str.format pattern "
                        f"over {len(sub_path)} indices, not a list"
                    )
                self._copy_names[g.child.name] = list(zip(cn, idx, strict=True))
            self._check(g.child, node, g, scope, sub_shapes, names, sub_path)

    @property
    def dim(self) -> int:
        return self.root.dim

    def check_inputs(self, q: Tensor, qd: Tensor, aux: Mapping[str, Tensor]) -> None:
        """Raise :class:`ShapeError` / :class:`MissingAuxError` / :class:`UnknownAuxError` on bad input."""
        n = self.root.dim
        if q.ndim != 2 or q.shape[1] != n:
            raise ShapeError(f"q must have shape (B, {n}), got {tuple(q.shape)}")
        if qd.shape != q.shape:
            raise ShapeError(f"qd must have the shape of q {tuple(q.shape)}, got {tuple(qd.shape)}")
        if aux.keys() != self.aux_spec.keys():
            missing = sorted(set(self.aux_spec) - set(aux))
            if missing:
                raise MissingAuxError(
                    f"aux is missing keys {missing}; the tree needs {sorted(self.aux_spec)}"
                )
            unknown = sorted(set(aux) - set(self.aux_spec))
            raise UnknownAuxError(
                f"aux has unknown keys {unknown}; the tree takes {sorted(self.aux_spec)}"
            )
        B = q.shape[0]
        for k, shape in self.aux_spec.items():
            got, want = aux[k].shape, (B, *shape)
            if got != want:
                raise ShapeError(f"aux[{k!r}] must have shape {want}, got {tuple(got)}")

    def _eval(self, node: Node, x: Tensor, xd: Tensor, aux, record, metrics=True) -> NaturalRMP:
        if node.leaf is not None:
            out = node.leaf.evaluate(x, xd, aux)
        else:
            out = None
            if node.edges:
                terms = []
                for e in node.edges:
                    y, yd, J, Jdxd = pushforward(e.task_map, x, xd, aux)
                    child = self._eval(e.child, y, yd, aux, record)
                    if e.weight is None:
                        terms.append(PullbackTerm(child, J, Jdxd))
                    else:
                        w, gw = e.weight.value_and_grad(x, aux)
                        terms.append(PullbackTerm(child, J, Jdxd, w, gw))
                out = pullback(terms, xd, metrics=metrics)
            for g in node.groups:
                part = self._eval_group(g, x, xd, aux, record, metrics)
                out = part if out is None else add_rmps(out, part)
        if record is not None:
            record[node.name] = NodeOutput(x=x, xd=xd, **out.as_dict())
        return out

    def _eval_group(self, g: Group, x: Tensor, xd: Tensor, aux, record, metrics=True) -> NaturalRMP:
        """One stacked group: map, evaluate the copy subtree once on ``N*B`` rows, pull back."""
        Bsz, N = x.shape[-1], g.n
        stacked = g.stacked_aux(x, aux)
        y, J, Jdxd = g.group_map(x, xd, stacked)
        m = y.shape[0]
        yd = (J * xd.view(1, -1, 1, Bsz)).sum(1)  # (m, N, B)
        sub = {} if record is not None else None
        child = self._eval(
            g.child, y.reshape(m, N * Bsz), yd.reshape(m, N * Bsz), g.row_aux(stacked), sub
        )
        for name, rec in (sub or {}).items():  # rows (..., N*B) -> (..., N, B)
            record[name] = _map_record(rec, lambda _, v: v.unflatten(-1, (N, Bsz)))
        w, gw = (None, None) if g.weight is None else g.weight.value_and_grad(x, stacked)
        return pullback_group(child, J, Jdxd, yd, xd, w, gw, metrics=metrics)

    def forward(
        self,
        q: Tensor,
        qd: Tensor,
        aux: Mapping[str, Tensor] | None = None,
        *,
        nodes: bool = False,
        metrics: bool = True,
    ) -> RMPOutput:
        """Evaluate the tree and resolve the root.

        Args:
            q: Configuration ``(B, n)``.
            qd: Velocity ``(B, n)``.
            aux: Auxiliary task state, ``aux[k]`` of shape ``(B, *aux_spec[k])``.
            nodes: Also return every node's state and RMP.
            metrics: Form the root's ``G`` and ``B`` (``(B, n, n)`` sums over every child that
                feed neither ``qdd`` nor ``V``); ``False``, what an action takes, leaves them
                ``None`` (with ``nodes``, they are formed).

        Returns:
            :class:`RMPOutput`.
        """
        aux = dict(aux or {})
        self.check_inputs(q, qd, aux)
        record: dict[str, NodeOutput] | None = {} if nodes else None
        aux = {k: _to_batch_last(v) for k, v in aux.items()}
        r = self._eval(
            self.root, _to_batch_last(q), _to_batch_last(qd), aux, record, metrics or nodes
        )
        qdd = resolve(r.f, r.M).t()
        if record is None:
            rmp = {
                k: None if v is None else _batch_first(v, _LEAD[k]) for k, v in r.as_dict().items()
            }
            return RMPOutput(qdd=qdd, **rmp)
        record = {
            name: _map_record(rec, lambda k, v: _batch_first(v, _LEAD[k]))
            for name, rec in record.items()
        }
        for tmpl, lst in self._copy_names.items():
            for name, idx in lst:
                record[name] = _copy(record[tmpl], idx)
        root = record[self.root.name]  # the root's tensors, batch-first
        return RMPOutput(qdd=qdd, nodes=record, **{k: getattr(root, k) for k in r.as_dict()})

    evaluate = forward
