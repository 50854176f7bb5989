"""An RMP-tree* as a policy: observation adapter + tree + resolve.

Eager by default, through the lean path of :mod:`policies.tracing`: from the second call with an
input signature on, the eager aten ops of ``act`` are replayed without the Python around them
(bitwise the same outputs and gradients; ``RMPPolicy(..., trace=False)`` or :meth:`set_tracing`
turns it off). :meth:`RMPPolicy.compile` is the explicit switch to a ``torch.compile``d
action path (adapter + tree + resolve as one graph: the core has no host syncs or data-dependent
branches); it is numerically equal to eager up to float rounding (a test), costs a one-off
compile per new input shape (``tools.perf.bench_rmp`` reports it), and needs a C++ compiler. Its
graphs keep dynamo's guards on the inputs only (``compile(guards="inputs")``, the default; see there).
"""

from __future__ import annotations

import types
from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch import Tensor

from policies.base import BasePolicy, ObsDict
from policies.rmp import RMPOutput, RMPTree
from policies.tracing import DatasetAct, DatasetActError, TracedAct

__all__ = ["CPU_INDUCTOR_OPTIONS", "RMPPolicy"]

CPU_INDUCTOR_OPTIONS: dict[str, Any] = {"cpp_wrapper": True}
"""Inductor settings of every :meth:`RMPPolicy.compile` on the CPU: the generated code calls its
kernels from C++ instead of a Python wrapper. Compiled ``act`` for one state, the same policy
compiled both ways in one process (AMD EPYC, one thread): Franka expert 398 -> 289 us, 2d2level
107 -> 93 us; the 2d2level batch 10,000 and BC step unchanged. A policy builder adds its own
(``inductor_options``)."""

Adapter = Callable[[dict[str, Tensor]], tuple[Tensor, Tensor, dict[str, Tensor]]]

_GLOBAL_GUARDS = frozenset(
    {
        "GLOBAL_STATE",  # grad mode, autocast, torch function and deterministic settings
        "GRAD_MODE",
        "DEFAULT_DEVICE",
        "TORCH_FUNCTION_MODE_STACK",
        "DETERMINISTIC_ALGORITHMS",
        "SHAPE_ENV",
    }
)
_GUARDS = ("inputs", "all")


def _input_guards(entries) -> list[bool]:
    """Dynamo's guard filter of ``compile(guards="inputs")``: keep the guards on the observation
    tensors (``obs``: type, keys, dtype, device, shape, strides, requires_grad) and on the global
    state, drop those on the module and the globals it reads (~650 for the Franka expert, about
    100 us of guard evaluation per call here)."""
    return [
        e.guard_type in _GLOBAL_GUARDS or e.name == "obs" or e.name.startswith("obs[")
        for e in entries
    ]


class RMPPolicy(BasePolicy):
    """A policy whose action is the resolved root acceleration of an RMP-tree*.

    Args:
        tree: The RMP-tree*.
        adapter: Maps batched observation tensors to ``(q, qd, aux)`` of the tree.
        name, env_id, obs_keys, config: see :class:`~policies.base.BasePolicy`.
        inductor_options: Inductor settings of :meth:`compile` on the CPU for this tree, on top
            of :data:`CPU_INDUCTOR_OPTIONS` (e.g. the Franka builder's buffer materialisation).
        trace: Replay ``act``'s eager ops from a recording per input signature
            (:class:`policies.tracing.TracedAct`; the default): the same numbers, less Python.
            After changing the tree's Python attributes or structure (a gain, an edge), call
            :meth:`clear_traces`.
    """

    def __init__(
        self,
        tree: RMPTree,
        adapter: Adapter,
        *,
        name: str,
        env_id: str,
        obs_keys: tuple[str, ...],
        config: dict | None = None,
        inductor_options: Mapping[str, Any] | None = None,
        trace: bool = True,
    ):
        super().__init__(name, env_id, obs_keys, config)
        self.tree = tree
        self.adapter = adapter
        self.inductor_options = {**CPU_INDUCTOR_OPTIONS, **dict(inductor_options or {})}
        self._compiled_act = None
        self._traced: TracedAct | None = None
        self._traced_qv: TracedAct | None = None
        self.set_tracing(trace)

    def __getstate__(self) -> dict[str, Any]:
        # recordings are not copied (deepcopy, pickle): the copy records its own
        state = self.__dict__.copy()
        if state.get("_traced") is not None:
            state["_traced"] = True
        state.pop("_traced_qv", None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        super().__setstate__(state)
        self._traced_qv = None
        if self.__dict__.get("_traced") is True:
            self._traced = None
            self.set_tracing(True)

    def _apply(self, fn, recurse=True):
        # to(), double(), ...: recordings hold the old dtype's (device's) constants
        before = (self.dtype, self.device)
        out = super()._apply(fn, recurse)
        if getattr(self, "_traced", None) is not None and (self.dtype, self.device) != before:
            self.clear_traces()
        return out

    @property
    def tracing(self) -> bool:
        """Whether ``act`` takes the lean (recorded) path where it applies."""
        return self._traced is not None

    def set_tracing(self, enabled: bool, *, columns: bool | None = None) -> RMPPolicy:
        """Turn the lean path of ``act`` and :meth:`act_and_lyapunov` on or off (off: plain
        eager every call); returns ``self``.

        Args:
            enabled: The lean path on or off.
            columns: With the lean path on, whether recordings made without autograd at wide
                batches are replayed on columns (:mod:`policies.columns`; on by default; the
                same numbers either way). ``None`` keeps the current setting. Takes effect for
                new recordings (:meth:`clear_traces` drops the old ones).
        """
        if not enabled:
            self._traced = self._traced_qv = None
        elif self._traced is None:
            self._traced = TracedAct(self, self._act_eager)
            self._traced_qv = TracedAct(self, self._act_lyapunov_eager)
        if columns is not None and self._traced is not None:
            self._traced.columns = self._traced_qv.columns = bool(columns)
        return self

    @property
    def column_failures(self) -> dict[int, str]:
        """Why the lean path's column replay was refused, per batch size (empty with the lean
        path off or where nothing was refused)."""
        return {} if self._traced is None else dict(self._traced.column_failures)

    def clear_traces(self) -> None:
        """Drop the recordings of the lean path (after changing the tree's Python attributes or
        structure: gains, weights' methods, edges); the next calls record again."""
        for traced in (self._traced, self._traced_qv):
            if traced is not None:
                traced.clear()

    def _act_eager(self, obs: dict[str, Tensor]) -> Tensor:
        q, qd, aux = self.adapter(obs)
        return self.tree(q, qd, aux).qdd

    def _act_lyapunov_eager(self, obs: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        q, qd, aux = self.adapter(obs)
        out = self.tree(q, qd, aux)
        return out.qdd, out.V

    def act(self, obs: dict[str, Tensor]) -> Tensor:
        """The resolved acceleration ``(B, n)``; the compiled path after :meth:`compile`, else
        the lean path (:mod:`policies.tracing`) unless :meth:`set_tracing` turned it off."""
        if self._compiled_act is not None:
            return self._compiled_act(obs)
        if self._traced is not None:
            return self._traced(obs)
        return self._act_eager(obs)

    def dataset_act(self, data: Mapping[str, Tensor], batch: int) -> DatasetAct:
        """:meth:`act` on minibatches of rows of a fixed dataset (behaviour cloning), with what
        does not depend on the parameters computed once for the dataset
        (:class:`policies.tracing.DatasetAct`): ``dataset_act(data, b)(idx)`` equals
        ``act({k: v[idx] for k, v in data.items()})`` bitwise, outputs and gradients.

        The tree's Python numbers and structure are constants of it, as of the lean path's
        recordings: make a new one after changing them (or the dataset).

        Args:
            data: The dataset, batched observation tensors ``(N, ...)`` of the policy's dtype.
            batch: The minibatch size of the calls.

        Raises:
            policies.tracing.DatasetActError: The lean path is off (:meth:`set_tracing`),
                :meth:`compile` is on, or the recording cannot be split (the message says why).
        """
        if self._compiled_act is not None or self._traced is None:
            raise DatasetActError(
                "dataset_act needs the lean path: it is "
                + ("replaced by compile()" if self._compiled_act is not None else "off")
            )
        return self._traced.for_dataset(data, batch)

    def compile(self, guards: str = "inputs", **options) -> RMPPolicy:
        """Use a ``torch.compile``d action path from now on (``act``, ``forward``, ``predict``).

        Explicit and opt-in: eager (with its lean path, :mod:`policies.tracing`) stays the
        default. The first call for each input shape
        compiles (seconds); later calls reuse the graph. :meth:`evaluate` (the full RMP output,
        ``nodes=True``) stays eager. Call :meth:`eager` to switch back.

        On the CPU the inductor settings :attr:`inductor_options` apply unless ``options`` or
        ``mode`` is given. Each call compiles a private copy of the action function (its own code
        object): dynamo keeps its graphs, and counts recompilations against
        ``torch._dynamo.config.recompile_limit`` (8), per code object, so any number of compiled
        policies can share a process, each with up to 8 input shapes.

        Args:
            guards: Which of dynamo's guards a compiled graph keeps. ``"inputs"`` (the default):
                those on the observation tensors and the global state (grad mode, autocast,
                ...). As for the lean path's recordings, the tree's Python numbers and structure
                (gains, edges) and the parameters' shapes, dtypes and ``requires_grad`` are then
                constants of the compiled graphs: call :meth:`compile` again after changing
                them. Parameter and buffer VALUES are read at every call (``load_state_dict``,
                training and in-place updates take effect). This saves dynamo's guard
                evaluation on every call (about 100 us for the Franka expert here: compiled
                ``predict`` 349 -> 250 us).
                ``"all"``: dynamo's full guards (a change of the module recompiles by itself).
                ``"inputs"`` needs the ``options`` route: with ``mode=`` give ``guards="all"``.
            **options: Passed to :func:`torch.compile` (default ``dynamic=False``: one graph per
                batch size, the fastest for the fixed sizes of control and training loops).

        Returns:
            ``self``.

        Raises:
            ValueError: An unknown ``guards``, or ``guards="inputs"`` with ``mode=``.
        """
        if guards not in _GUARDS:
            raise ValueError(f"compile: guards must be one of {list(_GUARDS)}, got {guards!r}")
        options.setdefault("dynamic", False)
        if self.device.type == "cpu" and "options" not in options and "mode" not in options:
            options["options"] = dict(self.inductor_options)
        if guards == "inputs":
            if "mode" in options:
                raise ValueError(
                    "compile: guards='inputs' passes a guard filter through torch.compile's "
                    "options, which mode= excludes; give guards='all' with mode=, or inductor "
                    "options instead of a mode"
                )
            options["options"] = {
                **(options.get("options") or {}),
                "guard_filter_fn": _input_guards,
            }
        self._compiled_act = torch.compile(_private_copy(self._act_eager), **options)
        return self

    def eager(self) -> RMPPolicy:
        """Switch back to the eager action path (undoes :meth:`compile`); returns ``self``."""
        self._compiled_act = None
        return self

    @property
    def compiled(self) -> bool:
        """Whether :meth:`compile` is in effect."""
        return self._compiled_act is not None

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """:meth:`BasePolicy.predict <policies.base.BasePolicy.predict>` under
        ``torch.inference_mode`` (about 20 % faster for one state than ``no_grad``: no autograd
        bookkeeping at all); same result."""
        with torch.inference_mode():
            return super().predict(observation, state, episode_start, deterministic)

    def evaluate(self, obs: ObsDict, nodes: bool = False) -> RMPOutput:
        """The RMP output (``qdd, f, M, G, B, L, V, Phi`` and optionally every node).

        Args:
            obs: A single or batched observation (numpy or torch). A single observation is
                evaluated as a batch of one; the output always has the batch axis.
            nodes: Also return each named node's ``x, xd, f, M, G, B, L, V, Phi``.
        """
        t, _ = self.as_tensors(obs)
        q, qd, aux = self.adapter(t)
        return self.tree(q, qd, aux, nodes=nodes)

    def act_and_lyapunov(self, obs: ObsDict) -> tuple[Tensor, Tensor]:
        """``(qdd (B, n), V (B,))`` of :meth:`evaluate`, bitwise, on the lean path
        (:mod:`policies.tracing`; eager when it is off or after :meth:`compile`): what a rollout
        that records ``V`` calls every control step.

        Args:
            obs: A single or batched observation (numpy or torch), as for :meth:`evaluate`.
        """
        t, _ = self.as_tensors(obs)
        if self._traced_qv is not None and self._compiled_act is None:
            return self._traced_qv(t)
        return self._act_lyapunov_eager(t)

    def lyapunov(self, obs: ObsDict) -> Tensor:
        """The Lyapunov value ``V`` (Theorem 2) of the current state, ``(B,)``."""
        return self.evaluate(obs).V


def _private_copy(method: types.MethodType) -> types.MethodType:
    """``method`` bound to the same object, with a code object of its own.

    Dynamo attaches its compiled graphs and its recompilation count to the code object of the
    compiled frame; a shared ``_act_eager`` made every compiled policy of a process count against
    one ``recompile_limit`` (after 8, the next policies silently ran eager)."""
    f = method.__func__
    g = types.FunctionType(
        f.__code__.replace(), f.__globals__, f.__name__, f.__defaults__, f.__closure__
    )
    g.__qualname__, g.__kwdefaults__ = f.__qualname__, f.__kwdefaults__
    return types.MethodType(g, method.__self__)
