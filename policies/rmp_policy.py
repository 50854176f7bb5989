"""An RMP-tree* as a policy: observation adapter + tree + resolve."""

from __future__ import annotations

from collections.abc import Callable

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

    def act(self, obs: dict[str, Tensor]) -> Tensor:
        q, qd, aux = self.adapter(obs)
        return self.tree(q, qd, aux).qdd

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
