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
"""

from __future__ import annotations

import warnings
from collections import OrderedDict
from collections.abc import Callable, Mapping

import torch
from torch import Tensor, nn

__all__ = ["TracedAct"]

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

    def __len__(self) -> int:
        """Recordings held now."""
        return len(self._traces)

    def clear(self) -> None:
        """Drop every recording and call count (after changing the module's Python attributes or
        structure); a recording failure is forgotten too."""
        self._traces.clear()
        self._calls.clear()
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

    def _record(self, sig: tuple, obs: Obs):
        keys = list(obs)
        slots = self._slots()
        n = len(keys)
        fn = self.fn

        def replayable(*args: Tensor) -> Tensor | tuple[Tensor, ...]:
            return fn(dict(zip(keys, args[:n], strict=True)))

        args = tuple(obs[k] for k in keys) + tuple(getattr(m, a) for m, a in slots)
        try:
            with warnings.catch_warnings(), torch.jit.optimized_execution(False):
                warnings.simplefilter("ignore")  # TracerWarnings: shapes are in the signature
                traced = torch.jit.trace(replayable, args, check_trace=False, strict=False)
        except Exception as e:  # any failure: eager from now on, and say why
            self.failure = f"{type(e).__name__}: {e}"
            self._traces.clear()
            return None
        _simplify(traced.graph, merge=not torch.is_grad_enabled())
        self._traces[sig] = (traced, slots)
        while len(self._traces) > self.max_entries:
            self._traces.popitem(last=False)
        return self._traces[sig]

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
