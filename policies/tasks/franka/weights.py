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
    all rows of the nested obstacle group at once: ``value_and_grad(x (3, 24*B), aux) ->
    (w (K, 24*B), grad_x w (3, K, 24*B))``, with row ``i * B + b`` the control point ``i`` of
    sample ``b`` (the copy-major row layout of :mod:`policies.rmp.groups`) and aux as a nested
    group weight sees it (per-copy obstacle keys ``(..., K, 24*B)``, shared keys such as ``goal``
    ``(3, 24*B)``).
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
        """``(w (K, 24*B), grad_x w (3, K, 24*B))``; ``distance``: the clearances
        ``D (K, 24*B)`` and ``grad D (3, K, 24*B)`` of
        :func:`~policies.tasks.franka.cylinders.cylinder_distance` when already computed."""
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
        R = x.shape[-1]
        K = aux[OBSTACLE_RADIUS].shape[0]
        P = N_CONTROL_POINTS
        B = R // P
        local = (OBSTACLE_CENTER, OBSTACLE_RADIUS, OBSTACLE_HEIGHT)
        xv = x.view(3, P, B)
        ws = x.new_zeros(K, P, B)
        gs = x.new_zeros(3, K, P, B)
        for i, core in enumerate(self.cores):
            for k in range(K):
                sub = {
                    key: aux[key].view(*aux[key].shape[:-2], K, P, B)[..., k, i, :]
                    if key in local
                    else aux[key].view(*aux[key].shape[:-1], P, B)[..., i, :]
                    for key in core.aux_keys
                }
                w, g = core.value_and_grad(xv[:, i], sub)
                ws[k, i] = w
                if g is not None:
                    gs[:, k, i] = g
        return ws.view(K, R), gs.view(3, K, R)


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
