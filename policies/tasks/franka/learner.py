"""The RMPfusion learner's weights of the Franka tree (small MLPs, closed-form gradients).

``w_a`` on ``ee -> attractor``: an MLP of the ee position, the goal and their distance;
``w_i`` on control point ``i``'s cylinder barriers: an MLP per control point of the point, the goal,
the cylinder's geometry, the radial distance and the clearance to the cylinder, SHARED by all
cylinders and stacked into ONE network (:class:`ControlPointMLPWeights`).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from policies.rmp import Features, MLPWeight, ShapeError, Weight, stacked_mlp
from policies.rmp.algebra import norm
from policies.tasks.franka.cylinders import (
    OBSTACLE_CENTER,
    OBSTACLE_HEIGHT,
    OBSTACLE_RADIUS,
    cylinder_distance,
    cylinder_rows,
)
from policies.tasks.franka.maps import N_CONTROL_POINTS
from policies.tasks.franka.weights import ControlPointWeights

__all__ = [
    "LEARNER_HIDDEN",
    "OBSTACLE_HIDDEN",
    "ControlPointMLPWeights",
    "CylinderFeatures",
    "learner_attractor_weight",
    "learner_cp_weight",
]

LEARNER_HIDDEN = (16, 16)
OBSTACLE_HIDDEN = (8, 8)


class CylinderFeatures(Features):
    """:class:`~policies.rmp.Features` plus the clearance ``D(x)`` to the bound obstacle's finite
    cylinder (:func:`~policies.tasks.franka.cylinders.cylinder_distance`, m), appended last with its gradient."""

    def __init__(self, dim: int, **kwargs):
        super().__init__(dim, **kwargs)
        self.size += 1
        self.aux_keys = tuple(
            dict.fromkeys((*self.aux_keys, OBSTACLE_CENTER, OBSTACLE_RADIUS, OBSTACLE_HEIGHT))
        )

    def __call__(self, x, aux):
        z, J = super().__call__(x, aux)  # (k, B), (k, 3, B)
        B = x.shape[-1]
        D, gD, _ = cylinder_distance(
            x,
            aux[OBSTACLE_CENTER],
            aux[OBSTACLE_RADIUS].reshape(B),
            aux[OBSTACLE_HEIGHT].reshape(B),
        )
        return torch.cat((z, D.unsqueeze(0)), 0), torch.cat((J, gD.unsqueeze(0)), 0)


def learner_attractor_weight(g: torch.Generator) -> Weight:
    """The learner's attractor weight, initialised from ``g``."""
    feats = Features(3, aux_keys=["goal"], aux_sizes={"goal": 3}, distances=[("goal", None, None)])
    return MLPWeight(feats, hidden=LEARNER_HIDDEN, generator=g, floor=1e-2)


def learner_cp_weight(g: torch.Generator) -> Weight:
    """The learner's core weight of one control point, initialised from ``g``."""
    keys = ["goal", OBSTACLE_CENTER, OBSTACLE_RADIUS, OBSTACLE_HEIGHT]
    sizes = {"goal": 3, OBSTACLE_CENTER: 2, OBSTACLE_RADIUS: 1, OBSTACLE_HEIGHT: 1}
    feats = CylinderFeatures(
        3, aux_keys=keys, aux_sizes=sizes, distances=[(OBSTACLE_CENTER, OBSTACLE_RADIUS, (0, 1))]
    )
    return MLPWeight(feats, hidden=OBSTACLE_HIDDEN, generator=g, floor=1e-2)


class ControlPointMLPWeights(ControlPointWeights):
    """The learner's 24 per-point :class:`~policies.rmp.MLPWeight` networks as ONE stacked
    network: parameters ``weight{l} (24, out, in)``, ``bias{l} (24, out)`` (the same count as the
    24 networks), applied to all rows with one batched matmul per layer
    (:func:`policies.rmp.stacked_mlp`), closed-form gradient.

    Features as :class:`CylinderFeatures` (in order): the point ``x (3)``, ``goal (3)``, the
    cylinder's centre (2), radius, height, the radial distance ``|x_xy - c| - r`` and the
    clearance ``D`` (:func:`~policies.tasks.franka.cylinders.cylinder_distance`).

    Args:
        weights: The 24 per-point MLP weights (their parameters are copied).
    """

    aux_keys = ("goal", OBSTACLE_CENTER, OBSTACLE_RADIUS, OBSTACLE_HEIGHT)
    uses_distance = True

    def __init__(self, weights: Sequence[MLPWeight]):
        super().__init__()
        weights = list(weights)
        if len(weights) != N_CONTROL_POINTS or not all(isinstance(w, MLPWeight) for w in weights):
            raise ShapeError(f"give {N_CONTROL_POINTS} MLPWeight objects")
        if not all(isinstance(w.features, CylinderFeatures) for w in weights):
            raise ShapeError("ControlPointMLPWeights: the networks must see CylinderFeatures")
        shapes = {tuple(tuple(p.shape) for p in w.parameters()) for w in weights}
        if len(shapes) != 1 or len({w.floor for w in weights}) != 1:
            raise ShapeError("ControlPointMLPWeights: the networks must share widths and floor")
        self.floor = weights[0].floor
        self.n_layers = len(weights[0].layers)
        for layer in range(self.n_layers):
            W = torch.stack([w.layers[layer].weight.detach() for w in weights]).clone()
            b = torch.stack([w.layers[layer].bias.detach() for w in weights]).clone()
            self.register_parameter(f"weight{layer}", nn.Parameter(W))
            self.register_parameter(f"bias{layer}", nn.Parameter(b))

    def value_and_grad(self, x, aux, distance=None):
        R = x.shape[-1]
        K = aux[OBSTACLE_RADIUS].shape[0]
        P = N_CONTROL_POINTS
        B = R // P
        c, r, h = aux[OBSTACLE_CENTER], aux[OBSTACLE_RADIUS], aux[OBSTACLE_HEIGHT]
        D, gD = distance if distance is not None else cylinder_rows(x, None, aux, K)[:2]
        e = x[:2].unsqueeze(1) - c  # (2, K, R)
        nrm = norm(e)  # (K, R); torch's vector_norm over this leading axis is ~60x slower on CPU
        xk = x.unsqueeze(1).expand(3, K, R)
        gk = aux["goal"].unsqueeze(1).expand(3, K, R)
        z = torch.cat(
            (xk, gk, c, r.unsqueeze(0), h.unsqueeze(0), (nrm - r).unsqueeze(0), D.unsqueeze(0)),
            0,
        )  # (12, K, R), R = 24*B with row i * B + b
        nf = z.shape[0]
        # per point i, its K*B columns (k, b): (P, 12, K*B)
        zT = z.view(nf, K, P, B).permute(2, 0, 1, 3).reshape(P, nf, K * B)
        Ws = [getattr(self, f"weight{i}") for i in range(self.n_layers)]
        bs = [getattr(self, f"bias{i}") for i in range(self.n_layers)]
        w, dz = stacked_mlp(Ws, bs, zT, self.floor)  # (P, K*B), (P, 12, K*B)
        dz = dz.view(P, nf, K, B).permute(1, 2, 0, 3).reshape(nf, K, R)
        # chain with dz/dx: x (identity), radial distance (e / |e|, 0), clearance (grad D)
        g = dz[:3] + dz[-1:] * gD
        gxy = g[:2] + (dz[-2] / nrm) * e
        g = torch.cat((gxy, g[2:]), 0)
        return w.view(P, K, B).permute(1, 0, 2).reshape(K, R), g
