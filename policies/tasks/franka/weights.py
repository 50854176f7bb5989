"""The stacked control-point weights of the Franka tree (one module for the 24 points).

One weight function per control point ``i`` (24), SHARED by the K cylinders: a tree for more
cylinders has exactly the parameters of the one-obstacle tree (train with one, run with many).
The 24 functions are ONE module (:class:`ControlPointWeights`), registered once on the tree as
``tree.cp_weights`` whatever K; the nested obstacle group binds it (:class:`BoundCPWeights`).
The expert's and the learner's stacked forms are in :mod:`policies.tasks.franka.expert` and
:mod:`policies.tasks.franka.learner`; :class:`ControlPointCoreWeights` stacks any others.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from torch import Tensor, nn

from policies.rmp import GroupWeight, ShapeError, Weight
from policies.tasks.franka.cylinders import OBSTACLE_CENTER, OBSTACLE_HEIGHT, OBSTACLE_RADIUS
from policies.tasks.franka.maps import N_CONTROL_POINTS, SharedPandaFK, cylinder_cached

__all__ = ["BoundCPWeights", "ControlPointCoreWeights", "ControlPointWeights"]


class ControlPointWeights(nn.Module):
    """Base of the stacked control-point weights of the grouped tree (:class:`~policies.tasks.franka.tree.FrankaTree`).

    One weight function per control point ``i`` (24), shared by the K cylinders, evaluated for
    all rows of the nested obstacle group at once: ``value_and_grad(x (B*24, 3), aux) ->
    (w (B*24, K), grad_x w (B*24, K, 3))``, with row ``b * 24 + i`` the control point ``i`` of
    sample ``b`` (the row layout of :mod:`policies.rmp.groups`) and aux as a nested group weight
    sees it (per-copy obstacle keys ``(B*24, K, ...)``, shared keys such as ``goal`` ``(B*24, ...)``).
    """

    n_points = N_CONTROL_POINTS
    aux_keys: tuple[str, ...] = (OBSTACLE_CENTER, OBSTACLE_RADIUS, OBSTACLE_HEIGHT)

    #: Whether :meth:`value_and_grad` reads the clearances ``D, grad D`` (``distance``).
    uses_distance = False

    def value_and_grad(
        self,
        x: Tensor,
        aux: Mapping[str, Tensor],
        distance: tuple[Tensor, Tensor] | None = None,
    ) -> tuple[Tensor, Tensor]:
        """``(w (B*24, K), grad_x w (B*24, K, 3))``; ``distance``: the clearances ``D (B*24, K)``
        and ``grad D (B*24, K, 3)`` of :func:`~policies.tasks.franka.cylinders.cylinder_distance` when already computed."""
        raise NotImplementedError


class ControlPointCoreWeights(ControlPointWeights):
    """Any 24 per-point core weights (the generic fallback of the grouped tree: a loop over the
    points and cylinders, each core on its rows, reading the generic obstacle keys)."""

    def __init__(self, weights: Sequence[Weight]):
        super().__init__()
        weights = list(weights)
        if len(weights) != N_CONTROL_POINTS:
            raise ShapeError(f"give {N_CONTROL_POINTS} control-point weights, got {len(weights)}")
        self.cores = nn.ModuleList(weights)
        self.aux_keys = tuple(dict.fromkeys(k for w in weights for k in w.aux_keys))

    def value_and_grad(self, x, aux, distance=None):
        R = x.shape[0]
        K = aux[OBSTACLE_RADIUS].shape[1]
        B, P = R // N_CONTROL_POINTS, N_CONTROL_POINTS
        local = (OBSTACLE_CENTER, OBSTACLE_RADIUS, OBSTACLE_HEIGHT)
        xv = x.view(B, P, 3)
        ws = x.new_zeros(B, P, K)
        gs = x.new_zeros(B, P, K, 3)
        for i, core in enumerate(self.cores):
            for k in range(K):
                sub = {
                    key: aux[key].view(B, P, *aux[key].shape[1:])[:, i, k]
                    if key in local
                    else aux[key].view(B, P, *aux[key].shape[1:])[:, i]
                    for key in core.aux_keys
                }
                w, g = core.value_and_grad(xv[:, i], sub)
                ws[:, i, k] = w
                if g is not None:
                    gs[:, i, k] = g
        return ws.view(R, K), gs.view(R, K, 3)


class BoundCPWeights(GroupWeight):
    """The nested obstacle group's weight: binds the tree's :class:`ControlPointWeights`
    (registered once on the :class:`~policies.tasks.franka.tree.FrankaTree`, so its state-dict keys do not depend on K;
    this binding has no parameters of its own)."""

    in_dim = 3

    def __init__(
        self,
        core: ControlPointWeights,
        n: int,
        fk: SharedPandaFK | None = None,
    ):
        super().__init__()
        object.__setattr__(self, "_core", core)  # not a submodule (see above)
        self.n = int(n)
        self.aux_keys = tuple(core.aux_keys)
        self.fk = fk

    def value_and_grad(self, x, aux):
        distance = None
        if self._core.uses_distance:  # the map's clearances (finite cylinder), computed once
            distance = cylinder_cached(self.fk, x, None, aux, self.n)[:2]
        return self._core.value_and_grad(x, aux, distance)

    def extra_repr(self) -> str:
        return f"{type(self._core).__name__}, n={self.n}"
