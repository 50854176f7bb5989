"""An RMP-tree* as a policy: observation adapter + tree + resolve.

One execution path: plain eager torch. Every call reads the tree as it is now (a gain changed
between two calls takes effect at the next one). :meth:`RMPPolicy.compile` is the one
accelerator: ``torch.compile`` of the action path (adapter + tree + resolve as one graph; the
core has no host syncs or data-dependent branches) with dynamo's normal guards, so a change of
the tree recompiles instead of returning a stale action.
"""

from __future__ import annotations

import os
import shutil
import warnings
from collections.abc import Callable, Mapping
from functools import cache
from typing import Any

import torch
from torch import Tensor

from policies.base import BasePolicy, ObsDict
from policies.rmp import RMPOutput, RMPTree

__all__ = ["CPU_INDUCTOR_OPTIONS", "RMPPolicy", "has_cpp_compiler"]

CPU_INDUCTOR_OPTIONS: dict[str, Any] = {"cpp_wrapper": True, "cpp.enable_loop_tail_vec": False}
"""Inductor settings of every :meth:`RMPPolicy.compile` on the CPU: the generated code calls its
kernels from C++ instead of a Python wrapper (less per-call overhead for the small graphs of one
control step), and loops shorter than a vector (a one-state graph's batch of 1) run as scalar
code instead of masked vectors with a few lanes busy. A policy builder adds its own
(``inductor_options``)."""


def has_cpp_compiler() -> bool:
    """Whether a C++ compiler for torch.compile's CPU backend is on the PATH (``$CXX``,
    ``g++``, ``c++`` or ``clang++``)."""
    names = [os.environ.get("CXX", ""), "g++", "c++", "clang++"]
    return any(n and shutil.which(n) for n in names)


@cache
def _warn_once(message: str) -> None:
    warnings.warn(message, RuntimeWarning, stacklevel=3)


Adapter = Callable[[dict[str, Tensor]], tuple[Tensor, Tensor, dict[str, Tensor]]]


class RMPPolicy(BasePolicy):
    """A policy whose action is the resolved root acceleration of an RMP-tree*.

    Args:
        tree: The RMP-tree*.
        adapter: Maps batched observation tensors to ``(q, qd, aux)`` of the tree.
        name, env_id, obs_keys, config: see :class:`~policies.base.BasePolicy`.
        inductor_options: Inductor settings of :meth:`compile` on the CPU for this tree, on top
            of :data:`CPU_INDUCTOR_OPTIONS` (e.g. the Franka builder's buffer materialisation).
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
    ):
        super().__init__(name, env_id, obs_keys, config)
        self.tree = tree
        self.adapter = adapter
        self.inductor_options = {**CPU_INDUCTOR_OPTIONS, **dict(inductor_options or {})}
        self._compiled_act: Callable[[dict[str, Tensor]], Tensor] | None = None
        self._compiled_act_v: Callable[[dict[str, Tensor]], tuple[Tensor, Tensor]] | None = None

    def act_eager(self, obs: dict[str, Tensor]) -> Tensor:
        """:meth:`act` on the eager path, compiled or not (batches of varying size)."""
        q, qd, aux = self.adapter(obs)
        return self.tree(q, qd, aux, metrics=False).qdd

    def _act_lyapunov_eager(self, obs: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        q, qd, aux = self.adapter(obs)
        out = self.tree(q, qd, aux, metrics=False)
        return out.qdd, out.V

    def act(self, obs: dict[str, Tensor]) -> Tensor:
        """The resolved acceleration ``(B, n)`` (the compiled graph after :meth:`compile`)."""
        if self._compiled_act is not None:
            return self._compiled_act(obs)
        return self.act_eager(obs)

    def compile(self, **options) -> RMPPolicy:
        """Use a ``torch.compile``d action path from now on (``act``, ``forward``, ``predict``).

        The first call for each input shape compiles (seconds; needs a C++ compiler on the CPU);
        later calls reuse the graph. Dynamo's normal guards stay on: changing a gain, an edge or
        a parameter's shape recompiles, new parameter values are read at every call, so a
        compiled policy never returns an action of an earlier tree. Policies of one structure
        share their graphs (parameters are graph inputs). Each new shape or structure counts
        against ``torch._dynamo.config.recompile_limit``; past it, dynamo runs that call eagerly
        (with a warning): keep batch sizes fixed in hot loops. :meth:`evaluate` (the full RMP
        output) stays eager. :meth:`eager` switches back.

        Args:
            **options: Passed to :func:`torch.compile` (default ``dynamic=False``: one graph
                per batch size, the fastest for the fixed sizes of control and training loops).
                On the CPU, :attr:`inductor_options` apply unless ``options`` or ``mode`` is
                given.

        Returns:
            ``self``.
        """
        options.setdefault("dynamic", False)
        if self.device.type == "cpu":
            if not has_cpp_compiler():
                _warn_once(
                    "RMPPolicy.compile: no C++ compiler found (g++, c++, clang++ or $CXX); "
                    "torch.compile's CPU backend needs one, so this policy stays eager"
                )
                return self
            if "options" not in options and "mode" not in options:
                options["options"] = dict(self.inductor_options)
        eager, eager_v = self.act_eager, self._act_lyapunov_eager
        self._compiled_act = torch.compile(lambda obs: eager(obs), **options)
        self._compiled_act_v = torch.compile(lambda obs: eager_v(obs), **options)
        return self

    def eager(self) -> RMPPolicy:
        """Switch back to the eager action path (undoes :meth:`compile`); returns ``self``."""
        self._compiled_act = self._compiled_act_v = None
        return self

    @property
    def compiled(self) -> bool:
        """Whether :meth:`compile` is in effect."""
        return self._compiled_act is not None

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
        """``(qdd (B, n), V (B,))`` of :meth:`evaluate`: what a rollout that records ``V``
        calls every control step (compiled after :meth:`compile`).

        Args:
            obs: A single or batched observation (numpy or torch), as for :meth:`evaluate`.
        """
        t, _ = self.as_tensors(obs)
        if self._compiled_act_v is not None:
            return self._compiled_act_v(t)
        return self._act_lyapunov_eager(t)

    def lyapunov(self, obs: ObsDict) -> Tensor:
        """The Lyapunov value ``V`` (Theorem 2) of the current state, ``(B,)``."""
        return self.evaluate(obs).V
