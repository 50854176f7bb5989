"""An RMP-tree* as a policy: observation adapter + tree + resolve.

Eager by default. :meth:`RMPPolicy.compile` is the explicit switch to a ``torch.compile``d
action path (adapter + tree + resolve as one graph: the core has no host syncs or data-dependent
branches); it is numerically equal to eager up to float rounding (a test), costs a one-off
compile per new input shape (``benchmarks.bench_rmp`` reports it), and needs a C++ compiler.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from policies.base import BasePolicy, ObsDict
from policies.rmp import RMPOutput, RMPTree

__all__ = ["RMPPolicy"]

Adapter = Callable[[dict[str, Tensor]], tuple[Tensor, Tensor, dict[str, Tensor]]]


class RMPPolicy(BasePolicy):
    """A policy whose action is the resolved root acceleration of an RMP-tree*.

    Args:
        tree: The RMP-tree*.
        adapter: Maps batched observation tensors to ``(q, qd, aux)`` of the tree.
        name, env_id, obs_keys, config: see :class:`~policies.base.BasePolicy`.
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
    ):
        super().__init__(name, env_id, obs_keys, config)
        self.tree = tree
        self.adapter = adapter
        self._compiled_act = None

    def _act_eager(self, obs: dict[str, Tensor]) -> Tensor:
        q, qd, aux = self.adapter(obs)
        return self.tree(q, qd, aux).qdd

    def act(self, obs: dict[str, Tensor]) -> Tensor:
        """The resolved acceleration ``(B, n)``; the compiled path after :meth:`compile`."""
        if self._compiled_act is not None:
            return self._compiled_act(obs)
        return self._act_eager(obs)

    def compile(self, **options) -> RMPPolicy:
        """Use a ``torch.compile``d action path from now on (``act``, ``forward``, ``predict``).

        Explicit and opt-in: eager stays the default. The first call for each input shape
        compiles (seconds); later calls reuse the graph. :meth:`evaluate` (the full RMP output,
        ``nodes=True``) stays eager. Call :meth:`eager` to switch back.

        Args:
            **options: Passed to :func:`torch.compile` (default ``dynamic=False``: one graph per
                batch size, the fastest for the fixed sizes of control and training loops).

        Returns:
            ``self``.
        """
        options.setdefault("dynamic", False)
        self._compiled_act = torch.compile(self._act_eager, **options)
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

    def lyapunov(self, obs: ObsDict) -> Tensor:
        """The Lyapunov value ``V`` (Theorem 2) of the current state, ``(B,)``."""
        return self.evaluate(obs).V
