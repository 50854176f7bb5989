"""A structure-of-arrays replay of a recording, for wide batches without autograd.

The RMP core keeps batch-first tensors with tiny trailing dimensions: a 2-D tree's states are
``(B, 2)``, its metrics ``(B, 2, 2)``, a group's copies ``(B*N, 2)``. On a CPU, every op on such
a tensor whose inner loop runs over a trailing dimension of 2 or 4 (a broadcast over it, a sum or
norm over it, a batched 2x2 matmul, a ``stack`` into it) costs 5-60 times a contiguous op on
``(B,)`` of the same data: at batch 10,000 a ``(B, 2)`` sum takes ~100 us, a ``(B, 2, 2)`` bmm
~400 us, a ``(B,)`` add ~4 us. A hand-written batched tree avoids most of them by writing every
coordinate as its own ``(B,)`` tensor.

:class:`ColumnReplay` turns a recording (:class:`policies.tracing.TracedAct`, one signature)
into that form mechanically. Every batch-first value ``(B*k, r...)`` of the recording becomes
the ``k * prod(r)`` contiguous columns ``(B,)`` of its samples' numbers (a numpy array of column
names, one per number of a sample, during the translation), and every op becomes ops on columns:

* view ops (``select``, ``slice``, ``view``, ``reshape``, ``unsqueeze``, ``transpose``,
  ``expand``, ``stack``, ``cat``, ``unbind``, ``diag_embed``, ...) only rearrange which columns
  a value is made of: no op at run time;
* the position-invariant elementwise ops of :data:`policies.tracing.ROW_OPS` run once per output
  column, on the operands' columns (an unbatched operand, a parameter, contributes its matching
  element), so each number is computed by the same kernel from the same operands;
* ``sum`` over sample dimensions becomes the additions torch's reduction makes, in its order
  (first element, then each next one added), a ``bmm`` of small matrices (fewer than 400
  multiply-adds per sample, torch's naive kernel) the products and additions of that kernel in
  its order, and a float32 2-norm of two numbers ``sqrt(fma(b, b, a*a))`` rounded once, as
  torch's norm kernel computes it on this project's CPUs (``addcmul`` and a float64 square root);
* any other row-wise op (``softplus``, ``pow``, whose kernels can give an element other bits at
  another position; a norm of more numbers) runs on the value rebuilt in its recorded batch-first
  layout, and its result is cut into columns again.

The translation is checked before use: the replay must give outputs bitwise equal to the
recording's on the inputs it was built from, and a graph with anything it does not translate
(an op that is not row-wise, a value wider than ``max_width`` numbers per sample, an in-place op,
mixed dtypes) is refused with :class:`ColumnReplayError` saying what. The values are the
recording's up to the sign of an exact zero (``0 + (-0) = +0`` in torch's sums and matmuls, which
start from zero).

:class:`policies.tracing.TracedAct` tries it for recordings made without autograd at batch
``>= COLUMN_MIN_BATCH`` and falls back to the plain replay where it is refused
(:attr:`TracedAct.column_failures`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "COLUMN_MAX_WIDTH",
    "COLUMN_MIN_BATCH",
    "ELEMENTWISE",
    "ColumnReplay",
    "ColumnReplayError",
    "same_values",
]

#: The smallest batch for which :class:`policies.tracing.TracedAct` tries a column replay (below
#: it the extra ops cost more than the contiguous columns save).
COLUMN_MIN_BATCH = 1024

#: The most numbers per sample of any value a column replay translates (wider values would need
#: too many column ops; the Franka tree's Jacobians have hundreds).
COLUMN_MAX_WIDTH = 16

#: Elementwise ops translated column by column: the position-invariant elementwise ops of
#: ``policies.tracing.ROW_OPS`` (``tests/test_dataset_act.py`` checks each gives an element the
#: same bits anywhere in a batch, strided or not).
ELEMENTWISE = frozenset(
    "aten::" + k
    for k in [
        "abs",
        "add",
        "addcmul",
        "clamp",
        "clamp_min",
        "cos",
        "div",
        "exp",
        "gt",
        "log",
        "lt",
        "maximum",
        "minimum",
        "mul",
        "neg",
        "sin",
        "sqrt",
        "sub",
        "tanh",
        "where",
    ]
)
#: Elementwise ops (row-wise) whose kernels may give an element other bits at another position
#: (a vectorised body and a scalar tail that differ): run on the rebuilt batch-first value, where
#: every element sits where the recording had it.
_ROWWISE_FALLBACK = frozenset(("aten::softplus", "aten::sigmoid", "aten::pow"))
#: Ops the generated code calls besides the recorded ones: the columns' arithmetic (sums, bmm,
#: norm), cutting values into columns and rebuilding them, constant columns.
_EMITTED = frozenset(
    "aten::" + k
    for k in [
        "add",
        "mul",
        "addcmul",
        "sqrt",
        "to",
        "stack",
        "view",
        "reshape",
        "t",
        "contiguous",
        "unbind",
        "select",
        "full_like",
    ]
)
_NAIVE_BMM = 400  # torch's bmm runs its naive loop below this many multiply-adds per sample


def same_values(a: Tensor, b: Tensor) -> bool:
    """Same dtype, shape and values, NaN where the other has NaN (``torch.equal`` counts two
    NaNs as different)."""
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    if not a.is_floating_point():
        return torch.equal(a, b)
    na, nb = a.isnan(), b.isnan()
    return torch.equal(na, nb) and torch.equal(a.masked_fill(na, 0), b.masked_fill(nb, 0))


class ColumnReplayError(RuntimeError):
    """A recording cannot be replayed on columns; the message says why."""


@dataclass
class _Cols:
    """A batch-first value ``(B*k, r...)`` as its columns: ``arr`` is a numpy object array of
    shape ``(k, r...)`` holding column names (each a contiguous ``(B,)`` tensor at run time)."""

    arr: np.ndarray
    dtype: torch.dtype


@dataclass
class _Plain:
    """An unbatched tensor (a parameter, a constant or an op on those)."""

    name: str
    shape: tuple[int, ...]
    dtype: torch.dtype


@dataclass
class _Const:
    """A constant that is not a tensor (a number, a list of ints, a dtype, ``None``)."""

    value: object


@dataclass
class _List:
    items: list


def _literal(v) -> str:
    """TorchScript source for a constant."""
    if v is None or isinstance(v, bool):
        return repr(v)
    if isinstance(v, int):
        return repr(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return f'float("{v}")'
        return repr(v)
    if isinstance(v, torch.dtype):
        return str(v)
    if isinstance(v, torch.device):
        return f'torch.device("{v}")'
    if isinstance(v, str):
        return repr(v)
    if isinstance(v, (list, tuple)) and all(isinstance(x, (int, float, bool)) for x in v):
        return "[" + ", ".join(_literal(x) for x in v) + "]"
    raise ColumnReplayError(f"a constant of type {type(v).__name__} ({v!r})")


def _tensor_type(v):
    t = v.type()
    return t if isinstance(t, torch._C.TensorType) else None


class _Translator:
    """One pass over a recording's graph, emitting TorchScript source on columns."""

    def __init__(self, graph, n_obs: int, batch: int, max_width: int):
        self.graph, self.n_obs, self.B, self.max_width = graph, n_obs, batch, max_width
        self.lines: list[str] = []
        self.n = 0
        self.reps: dict[int, object] = {}
        self.tensor_consts: list[Tensor] = []
        self.elem_cache: dict[tuple, str] = {}
        self.fill_cache: dict[tuple, str] = {}
        self.const_values: dict[str, Tensor] = {}
        self.ops = 0  # tensor ops emitted

    # ------------------------------------------------------------------ emitting
    def fresh(self, prefix: str = "t") -> str:
        self.n += 1
        return f"{prefix}{self.n}"

    def emit(self, expr: str, prefix: str = "t", op: bool = True) -> str:
        name = self.fresh(prefix)
        self.lines.append(f"    {name} = {expr}")
        self.ops += op
        return name

    def call(self, node, args: Sequence[str]) -> str:
        """``aten::<kind>(args)`` for ``node``'s schema, kwarg-only arguments by name (the same
        overload as the recorded node)."""
        schema = node.schema()
        if schema == "(no schema)":
            raise ColumnReplayError(f"{node.kind()} has no schema")
        parsed = torch._C.parse_schema(schema)
        parts = []
        for a, s in zip(parsed.arguments, args, strict=True):
            parts.append(f"{a.name}={s}" if a.kwarg_only else s)
        name = node.kind().split("::")[1]
        return f"torch.ops.aten.{name}({', '.join(parts)})"

    # ------------------------------------------------------------------ values
    def rep(self, v):
        u = v.unique()
        if u in self.reps:
            return self.reps[u]
        n = v.node()
        if n.kind() != "prim::Constant":
            raise ColumnReplayError(f"value {v.debugName()} used before it is defined")
        val = v.toIValue()
        if isinstance(val, Tensor):
            name = f"consts[{len(self.tensor_consts)}]"
            self.tensor_consts.append(val)
            r = _Plain(self.emit(name, "k", op=False), tuple(val.shape), val.dtype)
            self.const_values[r.name] = val
        else:
            r = _Const(val)
        self.reps[u] = r
        return r

    def check_width(self, w: int, what: str) -> None:
        if w > self.max_width:
            raise ColumnReplayError(
                f"{what}: {w} numbers per sample, more than max_width={self.max_width}"
            )

    def cols(self, arr: np.ndarray, dtype: torch.dtype, what: str) -> _Cols:
        self.check_width(arr.size, what)
        return _Cols(arr, dtype)

    def sample(self, shape: Sequence[int], what: str) -> tuple[int, ...]:
        """The sample shape ``(k, r...)`` of a batch-first ``shape`` ``(B*k, r...)``, within
        ``max_width``."""
        if not shape or shape[0] % self.B:
            raise ColumnReplayError(f"{what}: shape {list(shape)} is not batch-first")
        sample = (shape[0] // self.B, *shape[1:])
        self.check_width(math.prod(sample), what)
        return sample

    def split(self, name: str, shape: Sequence[int], dtype: torch.dtype, what: str) -> _Cols:
        """Columns of a batch-first tensor ``name`` of logical ``shape`` (dim 0 = B*k)."""
        sample = self.sample(shape, what)
        w = math.prod(sample)
        if w == 1:
            col = self.emit(f"{name}.reshape([{self.B}])") if len(shape) != 1 else name
            return _Cols(np.array([col], dtype=object).reshape(sample), dtype)
        lst = self.emit(f"{name}.reshape([{self.B}, {w}]).t().contiguous().unbind(0)", "l")
        names = [self.emit(f"{lst}[{i}]", "c", op=False) for i in range(w)]
        return _Cols(np.array(names, dtype=object).reshape(sample), dtype)

    def plain_cols(self, r: _Plain, what: str) -> _Cols:
        """Columns of an unbatched value of batch size (a constant ``zeros(B, n)`` folded by the
        recording's constant propagation): cut once at translation for a constant."""
        if r.name not in self.const_values:
            return self.split(r.name, r.shape, r.dtype, what)
        sample = self.sample(r.shape, what)
        names = []
        cut = self.const_values[r.name].reshape(self.B, math.prod(sample)).t().contiguous()
        for col in cut.unbind(0):
            names.append(self.emit(f"consts[{len(self.tensor_consts)}]", "k", op=False))
            self.tensor_consts.append(col)
        return _Cols(np.array(names, dtype=object).reshape(sample), r.dtype)

    def materialize(self, r: _Cols) -> str:
        """The batch-first tensor ``(B*k, r...)`` of columns."""
        shape = [self.B * r.arr.shape[0], *r.arr.shape[1:]]
        flat = list(r.arr.reshape(-1))
        if len(flat) == 1:
            return flat[0] if len(shape) == 1 else self.emit(f"{flat[0]}.view({shape})")
        stacked = self.emit(f"torch.stack([{', '.join(flat)}], 1)")
        return self.emit(f"{stacked}.view({shape})", op=False)

    def as_source(self, r) -> str:
        """An argument for an op on whole tensors (batched values rebuilt)."""
        if isinstance(r, _Cols):
            return self.materialize(r)
        if isinstance(r, _Plain):
            return r.name
        if isinstance(r, _Const):
            return _literal(r.value)
        if isinstance(r, _List):
            return "[" + ", ".join(self.as_source(x) for x in r.items) + "]"
        raise ColumnReplayError(f"an argument of type {type(r).__name__}")

    def element(self, p: _Plain, idx: tuple[int, ...]) -> str:
        """The element of plain ``p`` at ``idx`` (a 0-d view, made once per call)."""
        if all(s == 1 for s in p.shape):
            return p.name
        key = (p.name, idx)
        if key not in self.elem_cache:
            expr = p.name + "".join(f".select(0, {i})" for i in idx)
            self.elem_cache[key] = self.emit(expr, "e")
        return self.elem_cache[key]

    # ------------------------------------------------------------------ helpers
    def dim(self, d: int, ndim: int, what: str) -> int:
        d = d + ndim if d < 0 else d
        if not 0 <= d < ndim:
            raise ColumnReplayError(f"{what}: dim {d} out of range")
        return d

    def nonbatch(self, d: int, ndim: int, what: str) -> int:
        d = self.dim(d, ndim, what)
        if d == 0:
            raise ColumnReplayError(f"{what} along the batch dimension")
        return d

    def out_shape(self, node, i: int = 0) -> tuple[int, ...]:
        t = _tensor_type(node.outputsAt(i))
        if t is None or t.sizes() is None or any(s is None for s in t.sizes()):
            raise ColumnReplayError(f"{node.kind()}: output shape unknown")
        return tuple(t.sizes())

    def out_dtype(self, node, i: int = 0) -> torch.dtype:
        t = _tensor_type(node.outputsAt(i))
        if t is None or t.dtype() is None:
            raise ColumnReplayError(f"{node.kind()}: output dtype unknown")
        return t.dtype()

    def const(self, r, what: str):
        if not isinstance(r, _Const):
            raise ColumnReplayError(f"{what}: a computed (non-constant) argument")
        return r.value

    # ------------------------------------------------------------------ translation
    def run(self):
        inputs = list(self.graph.inputs())
        for i, v in enumerate(inputs):
            name = f"a{i}"
            t = _tensor_type(v)
            if t is None or t.sizes() is None or t.dtype() is None:
                raise ColumnReplayError(f"input {v.debugName()} is not a tensor of known shape")
            if i < self.n_obs:
                self.reps[v.unique()] = self.split(
                    name, tuple(t.sizes()), t.dtype(), f"input {v.debugName()}"
                )
            else:
                self.reps[v.unique()] = _Plain(name, tuple(t.sizes()), t.dtype())
        for node in self.graph.nodes():
            kind = node.kind()
            if kind == "prim::Constant":
                continue
            outs = self.node(node)
            for o, r in zip(node.outputs(), outs, strict=True):
                self.reps[o.unique()] = r
        rets = list(self.graph.return_node().inputs())
        if len(rets) == 1 and rets[0].node().kind() == "prim::TupleConstruct":
            rets = list(rets[0].node().inputs())
            tuple_out = True
        else:
            tuple_out = False
        outs = []
        for v in rets:
            r = self.rep(v)
            if isinstance(r, _Cols):
                outs.append(self.emit(f"{self.materialize(r)}.contiguous()"))
            elif isinstance(r, _Plain):
                outs.append(r.name)
            else:
                raise ColumnReplayError("an output that is not a tensor")
        ret = f"({', '.join(outs)},)" if tuple_out else outs[0]
        n_in = len(inputs)
        head = [
            "def replay("
            + ", ".join(f"a{i}: Tensor" for i in range(n_in))
            + (", " if n_in else "")
            + "consts: List[Tensor]):"
        ]
        return "\n".join([*head, *self.lines, f"    return {ret}", ""])

    def node(self, node) -> list:
        kind = node.kind()
        ins = [self.rep(v) for v in node.inputs()]
        if kind == "prim::ListConstruct":
            if all(isinstance(r, _Const) for r in ins):
                return [_Const([r.value for r in ins])]
            return [_List(ins)]
        if kind == "prim::ListUnpack":
            (lst,) = ins
            if not isinstance(lst, _List) or len(lst.items) != node.outputsSize():
                raise ColumnReplayError("prim::ListUnpack of a list of unknown length")
            return list(lst.items)
        if kind == "prim::TupleConstruct":
            return [_List(ins)]
        batched = any(
            isinstance(r, _Cols)
            or (isinstance(r, _List) and any(isinstance(x, _Cols) for x in r.items))
            for r in ins
        )
        if not batched:
            return self.plain(node, ins)
        if kind.endswith("_") or kind in ("aten::copy_", "aten::fill_"):
            raise ColumnReplayError(f"in-place op {kind}")
        handler = _HANDLERS.get(kind)
        if handler is not None:
            return handler(self, node, ins)
        if kind in _ROWWISE_FALLBACK:
            return self.fallback(node, ins)
        raise ColumnReplayError(f"{kind} is not translated (not a known row-wise op)")

    def plain(self, node, ins) -> list:
        """An op on unbatched values: emitted as recorded."""
        if node.outputsSize() != 1:
            raise ColumnReplayError(f"{node.kind()} on unbatched values with several outputs")
        t = _tensor_type(node.output())
        if t is None:
            raise ColumnReplayError(f"{node.kind()} on unbatched values returns a non-tensor")
        shape = self.out_shape(node)
        name = self.emit(self.call(node, [self.as_source(r) for r in ins]))
        return [_Plain(name, shape, self.out_dtype(node))]

    def fallback(self, node, ins) -> list:
        """A row-wise op on the rebuilt batch-first values, its output cut into columns."""
        if node.outputsSize() != 1:
            raise ColumnReplayError(f"{node.kind()} with several outputs")
        name = self.emit(self.call(node, [self.as_source(r) for r in ins]))
        return [self.split(name, self.out_shape(node), self.out_dtype(node), node.kind())]

    # ------------------------------------------------------------------ elementwise
    def broadcast_operands(self, node, ins):
        """The output's sample shape and, per tensor operand, a function idx -> source."""
        out_shape = self.out_shape(node)
        ndim = len(out_shape)
        if ndim == 0 or out_shape[0] % self.B:
            raise ColumnReplayError(f"{node.kind()}: output {list(out_shape)} is not batch-first")
        k = out_shape[0] // self.B
        sample = (k, *out_shape[1:])
        getters = []
        for r in ins:
            if isinstance(r, _Cols):
                if r.arr.ndim != ndim or r.arr.shape[0] != k:
                    raise ColumnReplayError(
                        f"{node.kind()}: a batched operand of sample shape {list(r.arr.shape)} "
                        f"broadcast to {list(sample)}"
                    )
                arr = np.broadcast_to(r.arr, sample)
                getters.append(lambda idx, arr=arr: arr[idx])
            elif isinstance(r, _Plain) and len(r.shape) == ndim and r.shape[0] == out_shape[0]:
                arr = np.broadcast_to(self.plain_cols(r, node.kind()).arr, sample)
                getters.append(lambda idx, arr=arr: arr[idx])
            elif isinstance(r, _Plain):
                shp = r.shape
                if len(shp) > ndim:
                    raise ColumnReplayError(f"{node.kind()}: an unbatched operand of more dims")
                if len(shp) == ndim and shp[0] != 1:
                    raise ColumnReplayError(
                        f"{node.kind()}: an unbatched operand {list(shp)} with a batch dimension"
                    )
                off = ndim - len(shp)

                def get(idx, r=r, shp=shp, off=off):
                    sub = tuple(0 if shp[j] == 1 else idx[off + j] for j in range(len(shp)))
                    return self.element(r, sub)

                getters.append(get)
            elif isinstance(r, _Const):
                lit = _literal(r.value)
                getters.append(lambda idx, lit=lit: lit)
            else:
                raise ColumnReplayError(f"{node.kind()}: a list operand")
        return sample, getters

    def check_dtypes(self, node, ins) -> torch.dtype:
        kind = node.kind()
        tensors = [r for r in ins if isinstance(r, (_Cols, _Plain))]
        if kind == "aten::where":
            tensors = tensors[1:] if isinstance(ins[0], (_Cols, _Plain)) else tensors
        dtypes = {r.dtype for r in tensors}
        if len(dtypes) != 1:
            raise ColumnReplayError(f"{kind} on mixed dtypes {sorted(map(str, dtypes))}")
        out = self.out_dtype(node)
        if kind not in ("aten::gt", "aten::lt") and out != next(iter(dtypes)):
            raise ColumnReplayError(f"{kind}: output dtype {out} differs from its operands'")
        return out

    def elementwise(self, node, ins) -> list:
        dtype = self.check_dtypes(node, ins)
        sample, getters = self.broadcast_operands(node, ins)
        out = np.empty(sample, dtype=object)
        for idx in np.ndindex(*sample):
            out[idx] = self.emit(self.call(node, [g(idx) for g in getters]), "c")
        return [self.cols(out, dtype, node.kind())]


# ---------------------------------------------------------------------- handlers


def _h_elementwise(t: _Translator, node, ins):
    return t.elementwise(node, ins)


def _single_cols(t: _Translator, node, r) -> _Cols:
    if isinstance(r, _Plain) and r.shape and r.shape[0] % t.B == 0 and r.shape[0] >= t.B:
        return t.plain_cols(r, node.kind())
    if not isinstance(r, _Cols):
        raise ColumnReplayError(f"{node.kind()}: expected a batched tensor")
    return r


def _h_select(t, node, ins):
    x = _single_cols(t, node, ins[0])
    d = t.nonbatch(t.const(ins[1], "select dim"), x.arr.ndim, "select")
    i = t.const(ins[2], "select index")
    return [_Cols(np.take(x.arr, i, axis=d), x.dtype)]


def _h_slice(t, node, ins):
    x = _single_cols(t, node, ins[0])
    d = t.dim(t.const(ins[1], "slice dim"), x.arr.ndim, "slice")
    start, end, step = (t.const(r, "slice bounds") for r in ins[2:5])
    if d == 0:
        full = t.B * x.arr.shape[0]
        s, e, st = slice(start, end, step).indices(full)
        if (s, e, st) != (0, full, 1):
            raise ColumnReplayError("slice along the batch dimension")
        return [x]
    sl = [slice(None)] * x.arr.ndim
    sl[d] = slice(start, end, step)
    return [_Cols(x.arr[tuple(sl)], x.dtype)]


def _h_unsqueeze(t, node, ins):
    x = _single_cols(t, node, ins[0])
    d = t.dim(t.const(ins[1], "unsqueeze dim"), x.arr.ndim + 1, "unsqueeze")
    if d == 0:
        raise ColumnReplayError("unsqueeze before the batch dimension")
    return [_Cols(np.expand_dims(x.arr, d), x.dtype)]


def _h_squeeze(t, node, ins):
    x = _single_cols(t, node, ins[0])
    shape = t.out_shape(node)
    if shape[0] != t.B * x.arr.shape[0]:
        raise ColumnReplayError("squeeze of the batch dimension")
    return [_Cols(x.arr.reshape((x.arr.shape[0], *shape[1:])), x.dtype)]


def _h_view(t, node, ins):
    x = _single_cols(t, node, ins[0])
    shape = t.out_shape(node)
    if not shape or shape[0] % t.B:
        raise ColumnReplayError(f"{node.kind()} to {list(shape)}: not batch-first")
    return [_Cols(x.arr.reshape((shape[0] // t.B, *shape[1:])), x.dtype)]


def _h_identity(t, node, ins):
    return [_single_cols(t, node, ins[0])]


def _h_transpose(t, node, ins):
    x = _single_cols(t, node, ins[0])
    nd = x.arr.ndim
    a = t.nonbatch(t.const(ins[1], "transpose dim"), nd, "transpose")
    b = t.nonbatch(t.const(ins[2], "transpose dim"), nd, "transpose")
    return [_Cols(np.swapaxes(x.arr, a, b), x.dtype)]


def _h_permute(t, node, ins):
    x = _single_cols(t, node, ins[0])
    dims = [t.dim(d, x.arr.ndim, "permute") for d in t.const(ins[1], "permute dims")]
    if dims[0] != 0:
        raise ColumnReplayError("permute moves the batch dimension")
    return [_Cols(np.transpose(x.arr, dims), x.dtype)]


def _h_expand(t, node, ins):
    x = _single_cols(t, node, ins[0])
    shape = t.out_shape(node)
    if len(shape) != x.arr.ndim or shape[0] != t.B * x.arr.shape[0]:
        raise ColumnReplayError(f"{node.kind()} changes the batch dimension")
    return [t.cols(np.broadcast_to(x.arr, (x.arr.shape[0], *shape[1:])), x.dtype, node.kind())]


def _list_cols(t, node, r) -> list[_Cols]:
    if not isinstance(r, _List) or not all(isinstance(x, _Cols) for x in r.items):
        raise ColumnReplayError(f"{node.kind()} of a list with unbatched tensors")
    if len({x.dtype for x in r.items}) != 1:
        raise ColumnReplayError(f"{node.kind()} of mixed dtypes")
    return r.items


def _h_stack(t, node, ins):
    items = _list_cols(t, node, ins[0])
    nd = items[0].arr.ndim + 1
    d = t.nonbatch(t.const(ins[1], "stack dim"), nd, "stack")
    arr = np.stack([x.arr for x in items], axis=d)
    return [t.cols(arr, items[0].dtype, "stack")]


def _h_cat(t, node, ins):
    items = _list_cols(t, node, ins[0])
    d = t.nonbatch(t.const(ins[1], "cat dim"), items[0].arr.ndim, "cat")
    arr = np.concatenate([x.arr for x in items], axis=d)
    return [t.cols(arr, items[0].dtype, "cat")]


def _h_unbind(t, node, ins):
    x = _single_cols(t, node, ins[0])
    d = t.nonbatch(t.const(ins[1], "unbind dim"), x.arr.ndim, "unbind")
    parts = [_Cols(np.take(x.arr, i, axis=d), x.dtype) for i in range(x.arr.shape[d])]
    return [_List(parts)]


def _zero(t: _Translator, like: str, dtype: torch.dtype, value: float = 0.0) -> str:
    key = (dtype, value)
    if key not in t.fill_cache:
        t.fill_cache[key] = t.emit(f"torch.full_like({like}, {_literal(value)})", "z")
    return t.fill_cache[key]


def _h_diag_embed(t, node, ins):
    x = _single_cols(t, node, ins[0])
    offset, d1, d2 = (t.const(r, "diag_embed arguments") for r in ins[1:4])
    nd = x.arr.ndim + 1
    if (
        offset != 0
        or t.dim(d1, nd, "diag_embed") != nd - 2
        or t.dim(d2, nd, "diag_embed") != nd - 1
    ):
        raise ColumnReplayError("diag_embed other than on the last two dimensions")
    n = x.arr.shape[-1]
    z = _zero(t, x.arr.reshape(-1)[0], x.dtype)
    arr = np.full((*x.arr.shape, n), z, dtype=object)
    for idx in np.ndindex(*x.arr.shape):
        arr[(*idx, idx[-1])] = x.arr[idx]
    return [t.cols(arr, x.dtype, "diag_embed")]


def _h_fill_like(value_of):
    def handler(t, node, ins):
        x = _single_cols(t, node, ins[0])
        value = value_of(t, ins)
        dtype = t.out_dtype(node)
        if dtype != x.dtype:
            raise ColumnReplayError(f"{node.kind()} to another dtype")
        # dtype, layout, device, memory format: the output's dtype is checked above; a column
        # has the input's device, and a layout or memory format of its own
        if not all(isinstance(r, _Const) for r in ins[1:]):
            raise ColumnReplayError(f"{node.kind()} with computed arguments")
        z = _zero(t, x.arr.reshape(-1)[0], dtype, float(value))
        return [_Cols(np.full(x.arr.shape, z, dtype=object), dtype)]

    return handler


def _full(t, ins):
    return t.const(ins[1], "full_like value")


def _reduce(t: _Translator, node, x: _Cols, dims, keep: bool, count: int | None, combine):
    """A reduction over the sample dims ``dims`` as ``combine(t, columns) -> column`` per
    output element; ``None`` where ``count`` (the number of reduced elements ``combine``
    handles; ``None``: any) does not match."""
    nd = x.arr.ndim
    dims = sorted({t.dim(d, nd, node.kind()) for d in dims})
    if 0 in dims:
        raise ColumnReplayError(f"{node.kind()[6:]} over the batch dimension")
    if count is not None and math.prod(x.arr.shape[d] for d in dims) != count:
        return None
    moved = np.moveaxis(x.arr, dims, range(nd - len(dims), nd))
    outer = moved.shape[: nd - len(dims)]
    flat = moved.reshape((*outer, -1))
    out = np.empty(outer, dtype=object)
    for idx in np.ndindex(*outer):
        out[idx] = combine(t, list(flat[idx]))
    if keep:
        for d in dims:
            out = np.expand_dims(out, d)
    return [_Cols(out, x.dtype)]


def _sum_in_order(t: _Translator, terms: list[str]) -> str:
    """torch's sum of a few numbers: the first, then each next one added."""
    acc = terms[0]
    for c in terms[1:]:
        acc = t.emit(f"torch.add({acc}, {c})", "c")
    return acc


def _norm2(t: _Translator, terms: list[str]) -> str:
    """torch's float32 2-norm of two numbers: ``sqrt(fma(b, b, a*a))``, rounded once."""
    a, b = terms
    aa = t.emit(f"torch.mul({a}, {a})", "c")
    s = t.emit(f"torch.addcmul({aa}, {b}, {b})", "c")
    t.ops += 2  # the two conversions
    return t.emit(f"torch.sqrt({s}.double()).float()", "c")


def _h_sum(t, node, ins):
    x = ins[0]
    if not isinstance(x, _Cols):
        raise ColumnReplayError("sum of an unbatched value")
    dims, keep, dtype = (t.const(r, "sum arguments") for r in ins[1:4])
    if dtype is not None or dims is None:
        return t.fallback(node, ins)
    return _reduce(t, node, x, dims, keep, None, _sum_in_order)


def _h_norm(t, node, ins):
    x = ins[0]
    if not isinstance(x, _Cols) or x.dtype != torch.float32:
        return t.fallback(node, ins)
    ordv, dims, keep, dtype = (t.const(r, "norm arguments") for r in ins[1:5])
    if ordv != 2 or dtype is not None or dims is None:
        return t.fallback(node, ins)
    return _reduce(t, node, x, dims, keep, 2, _norm2) or t.fallback(node, ins)


def _h_bmm(t, node, ins):
    a, b = ins
    if not (isinstance(a, _Cols) and isinstance(b, _Cols)) or a.dtype != b.dtype:
        return t.fallback(node, ins)
    k, n, p = a.arr.shape
    k2, p2, q = b.arr.shape
    if (k, p) != (k2, p2):
        raise ColumnReplayError("bmm of mismatched shapes")
    if n * p * q >= _NAIVE_BMM:
        return t.fallback(node, ins)
    out = np.empty((k, n, q), dtype=object)
    for kk, i, j in np.ndindex(k, n, q):
        acc = t.emit(f"torch.mul({a.arr[kk, i, 0]}, {b.arr[kk, 0, j]})", "c")
        for s in range(1, p):
            prod = t.emit(f"torch.mul({a.arr[kk, i, s]}, {b.arr[kk, s, j]})", "c")
            acc = t.emit(f"torch.add({acc}, {prod})", "c")
        out[kk, i, j] = acc
    return [t.cols(out, a.dtype, "bmm")]


def _h_index_select(t, node, ins):
    x = _single_cols(t, node, ins[0])
    d = t.nonbatch(t.const(ins[1], "index_select dim"), x.arr.ndim, "index_select")
    idx = ins[2]
    if not isinstance(idx, _Plain) or idx.name not in t.const_values:
        raise ColumnReplayError("index_select with a computed index")
    val = t.const_values[idx.name]
    return [t.cols(np.take(x.arr, val.tolist(), axis=d), x.dtype, "index_select")]


def _h_to(t, node, ins):
    x = _single_cols(t, node, ins[0])
    if t.out_dtype(node) == x.dtype:
        return [x]
    return t.fallback(node, ins)


_HANDLERS = {
    **{k: _h_elementwise for k in ELEMENTWISE},
    "aten::select": _h_select,
    "aten::slice": _h_slice,
    "aten::unsqueeze": _h_unsqueeze,
    "aten::squeeze": _h_squeeze,
    "aten::view": _h_view,
    "aten::reshape": _h_view,
    "aten::contiguous": _h_identity,
    "aten::clone": _h_identity,
    "aten::transpose": _h_transpose,
    "aten::permute": _h_permute,
    "aten::expand": _h_expand,
    "aten::expand_as": _h_expand,
    "aten::stack": _h_stack,
    "aten::cat": _h_cat,
    "aten::unbind": _h_unbind,
    "aten::diag_embed": _h_diag_embed,
    "aten::zeros_like": _h_fill_like(lambda t, ins: 0.0),
    "aten::ones_like": _h_fill_like(lambda t, ins: 1.0),
    "aten::full_like": _h_fill_like(_full),
    "aten::sum": _h_sum,
    "aten::linalg_vector_norm": _h_norm,
    "aten::bmm": _h_bmm,
    "aten::index_select": _h_index_select,
    "aten::to": _h_to,
}


class ColumnReplay:
    """A recording replayed on contiguous ``(B,)`` columns (see the module docstring).

    Args:
        graph: The recording's graph (:class:`policies.tracing.TracedAct`): inputs the
            observation tensors, batch-first, then the parameters and buffers.
        n_obs: How many of the inputs are observation tensors.
        example: One call's inputs (observations, then the rest), on which the replay must
            reproduce ``reference`` bitwise.
        reference: The recording's outputs on ``example``, or a function computing them
            (called only once the translation succeeded).
        batch: The batch size of the signature.
        max_width: The most numbers per sample of any value.

    Raises:
        ColumnReplayError: What keeps the graph from this form, or the check's difference.
    """

    def __init__(
        self,
        graph,
        n_obs: int,
        example: Sequence[Tensor],
        reference,
        batch: int,
        max_width: int = COLUMN_MAX_WIDTH,
    ):
        tr = _Translator(graph, n_obs, batch, max_width)
        self.source = tr.run()
        self.n_ops = tr.ops
        self._consts = tr.tensor_consts
        try:
            cu = torch.jit.CompilationUnit(self.source)
        except Exception as e:
            raise ColumnReplayError(f"the column code does not compile: {e}") from e
        self._fn = cu.replay
        self._check_overloads(graph)
        got = self(*example)
        want = reference() if callable(reference) else reference
        got_t = got if isinstance(got, tuple) else (got,)
        want_t = want if isinstance(want, tuple) else (want,)
        if len(got_t) != len(want_t) or not all(
            same_values(a, b) for a, b in zip(got_t, want_t, strict=True)
        ):
            raise ColumnReplayError("the column replay differs from the recording")

    def _check_overloads(self, graph) -> None:
        """The generated code calls the recorded ops with their recorded overloads, or the ops of
        the translation itself (:data:`_EMITTED`); a tensor passed where a Scalar is expected (an
        argument resolved to another overload) is refused."""
        recorded = {n.schema() for n in graph.nodes() if n.kind().startswith("aten::")}
        for n in self._fn.graph.nodes():
            k = n.kind()
            if k == "aten::ScalarImplicit":
                raise ColumnReplayError("the column code converts a tensor to a scalar")
            if not k.startswith("aten::") or k == "aten::__getitem__" or k in _EMITTED:
                continue
            if n.schema() not in recorded:
                raise ColumnReplayError(
                    f"the column code calls {n.schema()}, which the recording does not"
                )

    def __call__(self, *args: Tensor):
        with torch.jit.optimized_execution(False):
            return self._fn(*args, self._consts)
