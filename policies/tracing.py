"""The lean path of a policy's action: its eager aten ops replayed without the Python around them.

An RMP-tree* evaluates a few hundred to a few thousand small tensor ops per call. For one state,
and for the small batches of control, rollouts and training, most of the eager time is Python: the
tree walk, the dataclasses, the argument parsing of every op. :class:`TracedAct` records the op
sequence of one call with :func:`torch.jit.trace` (per input signature) and replays it in
TorchScript's interpreter with graph optimisation OFF (:func:`torch.jit.optimized_execution`).

Replayed that way, every op is the same aten call on the same operands in the same order as eager,
and autograd records its ops as eager does: outputs are BITWISE equal to eager, and so are the
gradients of the shipped trees (tests), so training with it gives the same rows. Before replay,
graph passes drop work without changing any value (:func:`_simplify`: constant folding,
dead-code elimination and, for recordings without autograd, merging duplicate ops; the ops behind
the node values an action does not need, ``V`` or ``B``, are dead code there). (With
optimisation on, TorchScript differentiates with its own symbolic formulas, and the gradients
differ in the last bits; that mode is never used.)

What makes a recording valid for later inputs, and how this module keeps it so:

* The parameters and buffers of the module are inputs of the recording, read from the module at
  every call (``getattr``): new values, ``load_state_dict``, replaced tensors and
  :func:`torch.func.functional_call` all take effect.
* Everything the code decides in Python from shapes, strides, dtypes, devices, the grad, inference
  and autocast modes or ``training`` is part of the cache key (the signature): a new signature gets
  its own recording.
* The code must not decide anything in Python from tensor VALUES (``bool(t)``, ``t.item()``): the
  recording would keep the first call's decision. The RMP core has no such branch by design (no
  host syncs in the hot path); the shipped policies are checked on inputs other than the recorded
  ones in ``tests/test_rmp_traced.py``.
* Python numbers and structure (leaf gains, the tree's edges, the shapes of the parameters and
  buffers: sizes are folded into constants, :func:`_freeze_sizes`) are constants of a recording.
  Call :meth:`TracedAct.clear` (``RMPPolicy.clear_traces``) after changing them.

A signature is recorded on its ``min_calls``-th call (default 2): workloads whose shapes never
repeat pay nothing for it. At most ``max_entries`` recordings are kept (least recently used
evicted). Inside ``torch.compile``, ``torch.func`` transforms and another trace, and for inputs
that are not plain tensors, the eager function runs. If recording fails, the eager function runs
from then on and :attr:`TracedAct.failure` says why.

Recordings made without autograd at a wide batch (``>= policies.columns.COLUMN_MIN_BATCH``
rows) are replayed on contiguous ``(B,)`` columns instead (:class:`policies.columns.ColumnReplay`:
the same numbers without the slow ops on tiny trailing dimensions; 2.3x on the 2d2level expert
at batch 10,000) where the translation applies; :attr:`TracedAct.column_failures` says why where
it does not (the Franka tree's values are too wide), and ``TracedAct.columns = False`` turns it
off.

For behaviour cloning, :class:`DatasetAct` (:meth:`TracedAct.for_dataset`) splits one recording
into the row-wise ops that depend on the observations alone (:data:`ROW_OPS`), computed once for a
fixed dataset, and the rest, replayed per minibatch on the gathered rows: the same numbers, fewer
ops per training step.
"""

from __future__ import annotations

import math
import warnings
from collections import OrderedDict
from collections.abc import Callable, Mapping

import torch
from torch import Tensor, nn

__all__ = ["MAX_WIDTH", "ROW_OPS", "DatasetAct", "DatasetActError", "TracedAct"]

Obs = Mapping[str, Tensor]


_peek_functorch = getattr(getattr(torch._C, "_functorch", None), "peek_interpreter_stack", None)
_UNSUPPORTED = (
    None
    if _peek_functorch is not None and hasattr(torch.jit, "optimized_execution")
    else f"torch {torch.__version__} lacks what the lean path needs (functorch's interpreter "
    "stack, torch.jit.optimized_execution); act runs plain eager"
)


def _autocast_query() -> Callable[[], bool]:
    """Whether autocast is on for the CPU or CUDA, as the installed torch asks it (torch >= 2.4
    takes the device type; older versions have one function per device). Chosen once."""
    try:
        torch.is_autocast_enabled("cpu")
    except TypeError:
        return lambda: torch.is_autocast_cpu_enabled() or torch.is_autocast_enabled()
    return lambda: torch.is_autocast_enabled("cpu") or torch.is_autocast_enabled("cuda")


_autocast_enabled = _autocast_query()


def _in_transform() -> bool:
    """True under ``torch.compile``, a ``torch.func`` transform, or a jit trace/script."""
    if torch.compiler.is_compiling() or torch.jit.is_tracing() or torch.jit.is_scripting():
        return True
    return _peek_functorch() is not None


def _freeze_sizes(graph) -> int:
    """Replace every ``aten::size(t, dim)`` of a tensor whose recorded type has complete sizes by
    that size, a constant; returns how many.

    :func:`torch.jit.trace` keeps shape arithmetic dynamic (``size``, ``NumToTensor``, ``Int``
    and arithmetic on 0-d integer tensors: ~90 ops per action of a 2-D learner, ~40 of them
    ``aten::Int`` host reads). A recording is replayed only for its own signature (the input
    shapes); the shapes of the parameters and buffers are structure of the module, constants of a
    recording like the tree's edges. So the sizes are constants, and constant propagation then
    folds the whole shape arithmetic away (:func:`_simplify`). Values are unchanged."""
    done = 0
    for node in list(graph.nodes()):
        if node.kind() != "aten::size" or len(list(node.inputs())) != 2:
            continue
        t, dim = node.inputs()
        typ = t.type()
        if dim.node().kind() != "prim::Constant" or not isinstance(typ, torch._C.TensorType):
            continue
        sizes = typ.sizes()
        if sizes is None or any(s is None for s in sizes):
            continue
        graph.setInsertPoint(node)
        node.output().replaceAllUsesWith(graph.insertConstant(int(sizes[dim.toIValue()])))
        done += 1
    graph.setInsertPoint(graph.return_node())
    return done


def _simplify(graph, merge: bool) -> None:
    """Fold the recorded sizes (:func:`_freeze_sizes`) and ops on constants, merge duplicate ops
    (``merge``: the same op on the same operands; in the shipped trees a few products and
    differences) and drop dead ones, in place.

    Every kept op computes what it computed before, from the same operands: the forward values
    are bitwise unchanged. Merging is for recordings without autograd only: a merged op would
    receive the sum of its copies' output gradients before passing it on, which changes the order
    in which gradient contributions are summed (seen in the last bit of an input gradient)."""
    _freeze_sizes(graph)
    passes = ["_jit_pass_constant_propagation"] + (["_jit_pass_cse"] if merge else [])
    for name in (*passes, "_jit_pass_dce"):
        run = getattr(torch._C, name, None)  # private passes: skipped where a torch lacks one
        if run is not None:
            run(graph)


class TracedAct:
    """A signature-keyed cache of :func:`torch.jit.trace` recordings of ``fn(obs) -> Tensor``.

    Args:
        module: The module whose parameters and buffers ``fn`` reads (inputs of every recording).
        fn: The eager function, ``fn(obs: dict[str, Tensor]) -> Tensor``.
        min_calls: Record a signature on its ``min_calls``-th call (>= 1).
        max_entries: Most recordings kept (>= 1).
    """

    def __init__(
        self,
        module: nn.Module,
        fn: Callable[[dict[str, Tensor]], Tensor | tuple[Tensor, ...]],
        *,
        min_calls: int = 2,
        max_entries: int = 16,
    ):
        if min_calls < 1 or max_entries < 1:
            raise ValueError(
                f"TracedAct: min_calls and max_entries must be >= 1, got {min_calls} and "
                f"{max_entries}"
            )
        self.module, self.fn = module, fn
        self.min_calls, self.max_entries = min_calls, max_entries
        self.failure: str | None = _UNSUPPORTED
        self._traces: OrderedDict[tuple, tuple[Callable, list[tuple[nn.Module, str]]]] = (
            OrderedDict()
        )
        self._calls: dict[tuple, int] = {}
        #: Replay recordings made without autograd at wide batches on columns
        #: (:mod:`policies.columns`; the same numbers, fewer slow ops on tiny trailing dims).
        self.columns = True
        #: Why a column replay was refused, per batch size (the last few).
        self.column_failures: dict[int, str] = {}

    def __len__(self) -> int:
        """Recordings held now."""
        return len(self._traces)

    def clear(self) -> None:
        """Drop every recording and call count (after changing the module's Python attributes or
        structure); a recording failure is forgotten too."""
        self._traces.clear()
        self._calls.clear()
        self.column_failures.clear()
        self.failure = _UNSUPPORTED

    def _signature(self, obs: Obs) -> tuple | None:
        parts = []
        for k, v in obs.items():
            if type(v) is not Tensor and type(v) is not nn.Parameter:
                return None
            parts.append((k, tuple(v.shape), v.stride(), v.dtype, v.device))
        return (
            tuple(parts),
            torch.is_grad_enabled(),
            torch.is_inference_mode_enabled(),
            _autocast_enabled(),
            self.module.training,
        )

    def _slots(self) -> list[tuple[nn.Module, str]]:
        slots = []
        for m in self.module.modules():
            slots += [(m, n) for n, p in m._parameters.items() if p is not None]
            slots += [(m, n) for n, b in m._buffers.items() if b is not None]
        return slots

    def _trace(self, obs: Obs):
        """A simplified recording of ``fn(obs)`` and its parameter/buffer slots (raises what
        :func:`torch.jit.trace` raises)."""
        keys = list(obs)
        slots = self._slots()
        n = len(keys)
        fn = self.fn

        def replayable(*args: Tensor) -> Tensor | tuple[Tensor, ...]:
            return fn(dict(zip(keys, args[:n], strict=True)))

        args = tuple(obs[k] for k in keys) + tuple(getattr(m, a) for m, a in slots)
        with warnings.catch_warnings(), torch.jit.optimized_execution(False):
            warnings.simplefilter("ignore")  # TracerWarnings: shapes are in the signature
            traced = torch.jit.trace(replayable, args, check_trace=False, strict=False)
        _simplify(traced.graph, merge=not torch.is_grad_enabled())
        return traced, slots

    def _record(self, sig: tuple, obs: Obs):
        try:
            traced, slots = self._trace(obs)
        except Exception as e:  # any failure: eager from now on, and say why
            self.failure = f"{type(e).__name__}: {e}"
            self._traces.clear()
            return None
        self._traces[sig] = (self._columns(traced, slots, obs), slots)
        while len(self._traces) > self.max_entries:
            self._traces.popitem(last=False)
        return self._traces[sig]

    def _columns(self, traced, slots, obs: Obs):
        """The column replay of a new recording (:class:`policies.columns.ColumnReplay`) where
        it applies: without autograd, at batch >= :data:`policies.columns.COLUMN_MIN_BATCH`,
        with :attr:`columns` on; else (or where it is refused, the reason kept in
        :attr:`column_failures`) the recording itself."""
        from policies.columns import COLUMN_MIN_BATCH, ColumnReplay, ColumnReplayError

        rows = {int(v.shape[0]) if v.dim() else 0 for v in obs.values()}
        if not self.columns or torch.is_grad_enabled() or len(rows) != 1:
            return traced
        (batch,) = rows
        if batch < COLUMN_MIN_BATCH:
            return traced
        args = [*obs.values(), *(getattr(m, a) for m, a in slots)]
        try:
            with torch.jit.optimized_execution(False):
                return ColumnReplay(traced.graph, len(obs), args, lambda: traced(*args), batch)
        except ColumnReplayError as e:
            self.column_failures[batch] = str(e)
            while len(self.column_failures) > 16:
                self.column_failures.pop(next(iter(self.column_failures)))
            return traced

    def __call__(self, obs: Obs) -> Tensor | tuple[Tensor, ...]:
        """``fn(obs)``, replayed from a recording where one applies (bitwise the same)."""
        if self.failure is not None or _in_transform():
            return self.fn(dict(obs))
        sig = self._signature(obs)
        if sig is None:
            return self.fn(dict(obs))
        entry = self._traces.get(sig)
        if entry is None:
            count = self._calls.get(sig, 0) + 1
            if count < self.min_calls:
                if len(self._calls) >= 64 * self.max_entries:  # many one-off shapes: start over
                    self._calls.clear()
                self._calls[sig] = count
                return self.fn(dict(obs))
            self._calls.pop(sig, None)
            entry = self._record(sig, obs)
            if entry is None:
                return self.fn(dict(obs))
        else:
            self._traces.move_to_end(sig)
        traced, slots = entry
        with torch.jit.optimized_execution(False):
            return traced(*obs.values(), *[getattr(m, a) for m, a in slots])

    def for_dataset(self, data: Obs, batch: int) -> DatasetAct:
        """``fn`` on minibatches of rows of a fixed dataset, with the recording's
        parameter-independent part computed once for the whole dataset (:class:`DatasetAct`).

        Args:
            data: The dataset, batched observation tensors ``(N, ...)`` (contiguous, the dtype
                and device of the module).
            batch: The minibatch size of the later calls.

        Raises:
            DatasetActError: What keeps this recording from splitting (the lean path is off or
                unsupported, the recording failed, or the checks found a difference).
        """
        return DatasetAct(self, data, batch)


# ---------------------------------------------------------------------------- dataset split


class DatasetActError(RuntimeError):
    """:class:`DatasetAct` cannot split this recording; the message says why (use ``fn`` on the
    minibatch instead)."""


#: Ops that may run once for a dataset instead of per minibatch: each computes row ``i`` of its
#: output from row ``i`` of its inputs alone, and bitwise the same wherever the row sits in the
#: batch (``tests/test_dataset_act.py`` checks every one under permutations of the rows).
#: Left out on purpose: ``softplus``, ``sigmoid`` and ``pow`` with a non-integer exponent,
#: whose vectorised body and scalar tail differ in the last bit (a row's value would depend on
#: its position). The reversed-rows check of :class:`DatasetAct` covers kernels that could still
#: depend on it for a dataset's values (BLAS blocking of ``mm`` by the number of rows).
_ROW_ATEN = (
    "abs add addcmul bmm cat clamp clamp_min contiguous cos cumsum diag_embed div exp expand "
    "expand_as full_like gt index_select linalg_cross linalg_vector_norm log lt matmul maximum "
    "minimum mm mul neg new_ones new_zeros permute reshape select sin slice sqrt squeeze stack "
    "sub sum t tanh transpose unbind unsqueeze view where"
)
ROW_OPS = frozenset(
    [f"aten::{k}" for k in _ROW_ATEN.split(" ")] + ["prim::ListConstruct", "prim::ListUnpack"]
)


#: The widest boundary value (numbers per sample) :class:`DatasetAct` gathers per call; a wider
#: one is computed per call instead. Gathering is not free: 200 rows of 525 numbers (a Franka
#: point-Jacobian block) took ~270 us here. Measured on the Franka learner's BC step (paired
#: turns, one process): caps of 32, 128 and 600 gave 1.02x, 1.11x and 1.09x.
MAX_WIDTH = 128


def _dense_strides(sizes) -> list[int]:
    out, acc = [], 1
    for s in reversed(sizes):
        out.append(acc)
        acc *= max(int(s), 1)
    return out[::-1]


def _batch_axis(value, batch: int, dtype: torch.dtype) -> int | None:
    """Where a recorded value holds the rows of a minibatch: ``0``, a contiguous tensor
    ``(batch * k, ...)`` (row-major over the samples), or ``-1``, a contiguous ``(..., batch)``;
    ``None`` for anything else (another dtype, strides or layout)."""
    t = value.type()
    if not isinstance(t, torch._C.TensorType) or t.dtype() != dtype:
        return None
    sizes, strides = t.sizes(), t.strides()
    if sizes is None or strides is None or any(s is None for s in (*sizes, *strides)):
        return None
    if not sizes or list(strides) != _dense_strides(sizes):
        return None
    hits = [d for d, s in enumerate(sizes) if s % batch == 0 and s > 0]
    if len(hits) != 1:
        return None
    if hits[0] == 0:
        return 0
    if hits[0] == len(sizes) - 1 and sizes[-1] == batch:
        return -1
    return None


def _partition(graph, n_obs: int, batch: int, dtype: torch.dtype, max_width: int):
    """Split a recording's nodes into the static part (:data:`ROW_OPS` on observations and
    constants only) and the rest, so that every static value the rest reads (the boundary) has a
    :func:`_batch_axis` and at most ``max_width`` numbers per sample (a wider one is left to the
    per-call part: its producer moves there, and its inputs become boundary values); returns
    ``(static nodes, dynamic nodes, boundary values, their batch axes)``."""
    inputs = list(graph.inputs())
    obs_in = {v.unique() for v in inputs[:n_obs]}
    nodes = [n for n in graph.nodes() if n.kind() != "prim::Constant"]
    index = {n: i for i, n in enumerate(nodes)}
    forced: set[int] = set()
    while True:
        static_vals = set(obs_in)
        static = []
        for i, n in enumerate(nodes):
            ins = [v for v in n.inputs() if v.node().kind() != "prim::Constant"]
            if (
                i not in forced
                and n.kind() in ROW_OPS
                and all(v.unique() in static_vals for v in ins)
            ):
                static.append(i)
                static_vals.update(o.unique() for o in n.outputs())
        in_static = set(static)
        boundary: dict[int, object] = {}
        for i, n in enumerate(nodes):
            if i not in in_static:
                boundary.update((v.unique(), v) for v in n.inputs() if v.unique() in static_vals)
        boundary.update(
            (v.unique(), v) for v in graph.return_node().inputs() if v.unique() in static_vals
        )
        axes, bad = {}, set()
        for u, v in boundary.items():
            axis = _batch_axis(v, batch, dtype)
            wide = axis is not None and math.prod(v.type().sizes()) > max_width * batch
            if wide and v.unique() not in obs_in:
                axis = None  # cheaper to compute per call than to gather (see max_width)
            if axis is not None:
                axes[u] = axis
            elif v.unique() in obs_in:
                raise DatasetActError(
                    f"observation input {v.debugName()!r} is not a contiguous batch-first "
                    f"{dtype} tensor"
                )
            else:
                bad.add(index[v.node()])
        if not bad:
            values = list(boundary.values())
            return (
                [nodes[i] for i in static],
                [n for i, n in enumerate(nodes) if i not in in_static],
                values,
                [axes[v.unique()] for v in values],
            )
        forced |= bad


def _subgraph(nodes, inputs, outputs):
    """A new graph of ``nodes`` (in order) reading ``inputs`` and returning the tuple of
    ``outputs`` (constants are copied as they are used)."""
    g = torch._C.Graph()
    vmap = {}
    for v in inputs:
        nv = g.addInput()
        nv.setType(v.type())
        vmap[v.unique()] = nv

    def lookup(v):
        u = v.unique()
        if u not in vmap:  # a constant (every other value is mapped before its use)
            vmap[u] = g.insertNode(g.createClone(v.node(), lookup)).output()
        return vmap[u]

    for n in nodes:
        c = g.insertNode(g.createClone(n, lookup))
        for o, co in zip(n.outputs(), c.outputs(), strict=True):
            vmap[o.unique()] = co
    for v in outputs:
        g.registerOutput(lookup(v))
    g.makeMultiOutputIntoTuple()
    return g


class DatasetAct:
    """``fn(rows of a dataset)`` for a fixed dataset: what does not depend on the parameters is
    computed once, the rest per call, bitwise the same as the recording (and so as eager).

    Behaviour cloning evaluates the policy on minibatches of one fixed dataset, thousands of
    times. Much of each evaluation depends on the observation rows alone (a 2-D tree's task
    maps and leaf metrics, the Franka tree's forward kinematics and obstacle distances: 56 % and
    76 % of the recorded ops of the shipped learners; 221 of 451 and 298 of 709 end up computed
    once, the rest being behind a parameter, an op outside :data:`ROW_OPS` or a boundary value
    wider than :data:`MAX_WIDTH`). This class splits one recording (:class:`TracedAct`, at the
    minibatch's signature) into

    * the static part: the :data:`ROW_OPS` reachable from the observations without a parameter,
      run once per ``batch`` rows of the dataset, its boundary values (those the rest reads)
      packed into one ``(N, W)`` buffer; and
    * the dynamic part, replayed per call on the rows of that buffer (one ``index_select``, the
      boundary values restored to their recorded shapes and strides) and the parameters.

    Every op of the dynamic part is the recording's, on bitwise equal operands, so outputs and
    gradients are the recording's. Two checks make the static part's values the ones a minibatch
    would compute: every chunk of the dataset is computed a second time with its rows in reverse
    order and must give the same rows (row-wise ops, no dependence on a row's position in the
    batch), and two minibatches are compared with the full recording.

    Calls under other grad, inference or autocast modes or another ``training`` flag than at
    construction evaluate the lean path (:class:`TracedAct`) on the gathered rows instead (the
    same numbers, without the savings).

    Args:
        traced: The module's lean path.
        data: The dataset ``(N, ...)`` per observation key.
        batch: The minibatch size.

    Raises:
        DatasetActError: The recording cannot be split (see the message).
    """

    def __init__(self, traced: TracedAct, data: Obs, batch: int, max_width: int = MAX_WIDTH):
        if batch < 1:
            raise ValueError(f"DatasetAct: batch must be >= 1, got {batch}")
        if traced.failure is not None:
            raise DatasetActError(f"the lean path is unavailable: {traced.failure}")
        if _in_transform():
            raise DatasetActError("inside torch.compile, a torch.func transform or a trace")
        self.traced, self.batch = traced, int(batch)
        self.keys = list(data)
        self.data = {k: data[k] for k in self.keys}
        n = {int(v.shape[0]) for v in self.data.values()}
        if len(n) != 1 or 0 in n:
            raise DatasetActError(
                f"the dataset's tensors must have one nonzero number of rows, got "
                f"{ {k: tuple(v.shape) for k, v in self.data.items()} }"
            )
        self.n = n.pop()
        self.dtype = next(iter(self.data.values())).dtype
        rows = torch.arange(self.batch) % self.n
        sample = {k: v.index_select(0, rows) for k, v in self.data.items()}
        sig = traced._signature(sample)
        if sig is None:
            raise DatasetActError("the dataset's values are not plain tensors")
        self.signature = sig
        try:
            traced.fn(dict(sample))  # as the lean path: its recordings follow an eager call
            recording, self.slots = traced._trace(sample)
        except Exception as e:
            raise DatasetActError(f"recording failed: {type(e).__name__}: {e}") from e
        self.recording = recording
        g = recording.graph
        static, dynamic, bound, axes = _partition(
            g, len(self.keys), self.batch, self.dtype, max_width
        )
        if not static:
            raise DatasetActError("no parameter-independent row-wise ops to compute once")
        inputs = list(g.inputs())
        self.n_static, self.n_dynamic = len(static), len(dynamic)
        self._static = torch._C._create_function_from_graph(
            "dataset_static", _subgraph(static, inputs[: len(self.keys)], bound)
        )
        self._dynamic = torch._C._create_function_from_graph(
            "dataset_dynamic",
            _subgraph(dynamic, bound + inputs[len(self.keys) :], list(g.return_node().inputs())),
        )
        self._single = len(list(g.return_node().inputs())) == 1  # the function returns a 1-tuple
        shapes = [list(v.type().sizes()) for v in bound]
        widths = [math.prod(s) // self.batch for s in shapes]
        self.axes, self.shapes, self.widths = axes, shapes, widths
        self._unpack = _unpack_function(axes, widths, shapes)
        #: Each sample's boundary values in one row ``(N, W)`` (:func:`_unpack_function`).
        self.packed = self._precompute()
        self._check()

    def _rows(self, values: tuple[Tensor, ...]) -> Tensor:
        """The boundary values of one minibatch as packed rows ``(batch, W)``, in
        :func:`_packed_order`, each value's numbers of a sample in their recorded order."""
        cols = []
        for j in _packed_order(self.widths):
            v = values[j]
            cols.append(
                v.reshape(self.batch, -1) if self.axes[j] == 0 else v.reshape(-1, self.batch).t()
            )
        return torch.cat(cols, 1)

    def _static_rows(self, rows: Tensor) -> Tensor:
        obs = [self.data[k].index_select(0, rows) for k in self.keys]
        with torch.no_grad(), torch.jit.optimized_execution(False):
            return self._rows(self._static(*obs))  # a tuple, also of one value

    def _precompute(self) -> Tensor:
        """The packed boundary values of every row ``(N, W)``, one minibatch of rows at a time;
        each chunk is also computed with its rows reversed and must agree (row by row)."""
        chunks = []
        flip = torch.arange(self.batch - 1, -1, -1)
        for s in range(0, self.n, self.batch):
            rows = torch.arange(s, s + self.batch) % self.n
            packed = self._static_rows(rows)
            if not torch.equal(self._static_rows(rows.index_select(0, flip)), packed[flip]):
                raise DatasetActError(
                    f"rows {s}-{s + self.batch - 1}: the static part's values depend on the "
                    "order of the rows (an op that is not row-wise, or a kernel whose result "
                    "depends on a row's position)"
                )
            chunks.append(packed)
        return torch.cat(chunks)[: self.n].contiguous()

    def _check(self) -> None:
        """Two minibatches against the full recording, bitwise (a generator of its own: the
        global random state is not touched)."""
        g = torch.Generator().manual_seed(0)
        for _ in range(2):
            idx = torch.randint(0, self.n, (self.batch,), generator=g)
            want = self._replay_full(idx)
            got = self._split(idx)
            want = want if isinstance(want, tuple) else (want,)
            got = got if isinstance(got, tuple) else (got,)
            if not all(torch.equal(a, b) for a, b in zip(want, got, strict=True)):
                raise DatasetActError(
                    "the split recording differs from the full recording on a check minibatch"
                )

    def _params(self) -> list[Tensor]:
        return [getattr(m, a) for m, a in self.slots]

    def _replay_full(self, idx: Tensor):
        obs = [self.data[k].index_select(0, idx) for k in self.keys]
        with torch.jit.optimized_execution(False):
            return self.recording(*obs, *self._params())

    def __call__(self, idx: Tensor) -> Tensor | tuple[Tensor, ...]:
        """``fn({k: data[k][idx]})`` for row indices ``idx`` ``(batch,)`` (int64)."""
        if idx.shape != (self.batch,) or idx.dtype != torch.int64:
            raise ValueError(
                f"DatasetAct: idx must be an int64 tensor of shape ({self.batch},), got "
                f"{idx.dtype} {tuple(idx.shape)}"
            )
        if self._modes() != self.signature[1:]:
            return self.traced({k: self.data[k].index_select(0, idx) for k in self.keys})
        return self._split(idx)

    def _split(self, idx: Tensor) -> Tensor | tuple[Tensor, ...]:
        with torch.jit.optimized_execution(False):
            values = self._unpack(self.packed, idx)
            out = self._dynamic(*values, *self._params())
        return out[0] if self._single else out

    def _modes(self) -> tuple:
        return (
            torch.is_grad_enabled(),
            torch.is_inference_mode_enabled(),
            _autocast_enabled(),
            self.traced.module.training,
        )


def _unpack_function(axes, widths, shapes):
    """A TorchScript function ``(packed (N, W), idx (batch,)) -> boundary values``.

    ``packed`` holds each sample's boundary values in one row (the wider values first, then the
    one-number values): one ``index_select`` gathers the minibatch's rows ``(batch, W)``. A
    wider value is cut out and copied contiguous (transposed for a value with the batch last);
    the one-number values are transposed together into a contiguous ``(Wc, batch)`` whose rows
    (one ``unbind``) they are. A ``view`` restores each other recorded shape."""
    order = _packed_order(widths)
    wide = sum(widths[j] for j in order if widths[j] > 1)
    lines = [
        "def unpack(packed: Tensor, idx: Tensor):",
        "    r = packed.index_select(0, idx)",
        f"    c = r.narrow(1, {wide}, {sum(widths) - wide}).t().contiguous().unbind(0)",
    ]
    outs, off, off_c = {}, 0, 0
    for j in order:
        d, shape, w = axes[j], shapes[j], widths[j]
        if w == 1:
            view = "" if len(shape) == 1 else f".view({shape})"
            lines.append(f"    v{j} = c[{off_c}]{view}")
            off_c += 1
        elif d == 0:
            lines.append(f"    v{j} = r.narrow(1, {off}, {w}).contiguous().view({shape})")
        else:
            lines.append(f"    v{j} = r.narrow(1, {off}, {w}).t().contiguous().view({shape})")
        off += w if w > 1 else 0
        outs[j] = f"v{j}"
    lines.append(f"    return ({', '.join(outs[j] for j in range(len(widths)))},)\n")
    return torch.jit.CompilationUnit("\n".join(lines)).unpack


def _packed_order(widths) -> list[int]:
    """The order of the boundary values in a packed row: the wider ones, then the others."""
    return [j for j, w in enumerate(widths) if w > 1] + [j for j, w in enumerate(widths) if w == 1]
