"""The Franka expert's weights (hand-designed, hidden from the learner, closed-form gradients).

* ``w_a = 3 - exp(-|ee - goal|^2 / (2 * 0.5^2))`` on ``ee -> attractor``: 2 at the goal, 3 far
  away. It grows AWAY from the goal on purpose: through ``Phi_a grad w_a`` in the reshaped
  potential ``w_a Phi_a`` a weight that grew towards the goal would create a spurious minimum ring
  around it.
* ``w_i = b_i + exp(-d / 0.05)`` on control point ``i``'s cylinder barriers, with ``d`` the
  clearance of sphere ``i`` to the finite cylinder (m,
  :func:`~policies.tasks.franka.cylinders.cylinder_distance`) and ``b_i`` = 1 on the hand and
  wrist (links 6-7), 0.5 on the forearm (link 5), 0.25 on links 1-4: obstacle avoidance is
  emphasised close to the cylinder and on the parts that go near it.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from policies.rmp import ShapeError, Weight
from policies.rmp.algebra import cached, scalar
from policies.robots import panda
from policies.tasks.franka.cylinders import (
    OBSTACLE_CENTER,
    OBSTACLE_HEIGHT,
    OBSTACLE_RADIUS,
    cylinder_distance,
    cylinder_rows,
)
from policies.tasks.franka.maps import N_CONTROL_POINTS
from policies.tasks.franka.weights import ControlPointWeights
from policies.tasks.point2d import GoalProximityWeight

__all__ = [
    "ControlPointProximityWeights",
    "CylinderProximityWeight",
    "expert_attractor_weight",
    "expert_cp_weight",
]


class CylinderProximityWeight(Weight):
    """Expert weight ``w = base + amp * exp(-d / length)``, ``d = D(x) - margin``.

    ``d`` is the clearance (m) of a sphere of radius ``margin`` at ``x`` (``(3, B)``, any trailing
    shape) to the upright cylinder (centre, radius, height from the auxiliary state;
    :func:`cylinder_distance`), computed from ``x``; closed-form gradient.
    """

    in_dim = 3

    def __init__(self, base: float, amp: float, length: float, margin: float = 0.0):
        super().__init__()
        self.base, self.amp, self.length, self.margin = base, amp, length, margin
        self.aux_keys = (OBSTACLE_CENTER, OBSTACLE_RADIUS, OBSTACLE_HEIGHT)

    def value_and_grad(self, x, aux):
        trail = x.shape[1:]
        D, gD, _ = cylinder_distance(
            x,
            aux[OBSTACLE_CENTER],
            aux[OBSTACLE_RADIUS].reshape(trail),
            aux[OBSTACLE_HEIGHT].reshape(trail),
        )
        g = torch.exp(-(D - self.margin) / self.length)
        return self.base + self.amp * g, (-self.amp / self.length) * g * gD

    def extra_repr(self) -> str:
        return f"base={self.base}, amp={self.amp}, length={self.length}, margin={self.margin}"


def expert_cp_weight(i: int) -> Weight:
    """The expert weight of control point ``i``'s cylinder barriers (module docstring)."""
    link = panda.CONTROL_POINT_LINKS[i]
    base = 1.0 if link >= 6 else 0.5 if link == 5 else 0.25
    return CylinderProximityWeight(base, 1.0, 0.05, margin=panda.CONTROL_POINT_RADII[i])


def expert_attractor_weight() -> Weight:
    """The expert weight of the attractor (module docstring)."""
    return GoalProximityWeight(base=3.0, amp=-1.0, length=0.5)


class ControlPointProximityWeights(ControlPointWeights):
    """The expert's 24 :class:`CylinderProximityWeight` stacked (no parameters):
    ``w_ik = base_i + amp * exp(-(D_ik - margin_i) / length)`` with per-point ``base`` and
    ``margin`` and a common ``amp`` and ``length`` (the formula of
    :meth:`CylinderProximityWeight.value_and_grad`, on the clearances ``D`` the nested group map
    already computed; ``tests/test_franka_tree.py`` checks it against the per-edge reference tree).

    Args:
        weights: The 24 per-point weights.
    """

    uses_distance = True

    def __init__(self, weights: Sequence[CylinderProximityWeight]):
        super().__init__()
        weights = list(weights)
        if len(weights) != N_CONTROL_POINTS or not all(
            isinstance(w, CylinderProximityWeight) for w in weights
        ):
            raise ShapeError(f"give {N_CONTROL_POINTS} CylinderProximityWeight objects")
        amps, lengths = {w.amp for w in weights}, {w.length for w in weights}
        if len(amps) != 1 or len(lengths) != 1:
            raise ShapeError(
                "ControlPointProximityWeights: the weights must share amp and length, got "
                f"amp {sorted(amps)}, length {sorted(lengths)}"
            )
        self.amp, self.length = amps.pop(), lengths.pop()
        self.base = tuple(float(w.base) for w in weights)
        self.margin = tuple(float(w.margin) for w in weights)
        self._consts: dict = {}

    def _per_point(self, x: Tensor) -> tuple[Tensor, Tensor]:
        return cached(
            self._consts,
            (x.dtype, x.device, self.base, self.margin),
            lambda: tuple(
                torch.tensor(v, dtype=x.dtype, device=x.device).view(-1, 1)
                for v in (self.base, self.margin)
            ),
        )

    def value_and_grad(self, x, aux, distance=None):
        R = x.shape[-1]
        K = aux[OBSTACLE_RADIUS].shape[0]
        P = N_CONTROL_POINTS
        D, gD = distance if distance is not None else cylinder_rows(x, None, aux, K)[:2]
        base, margin = self._per_point(x)  # (P, 1), against the rows i * B + b as (K, P, B)
        g = torch.exp((D.view(K, P, R // P) - margin) * scalar(-1.0 / self.length, x))
        w = (base + scalar(self.amp, x) * g).view(K, R)
        return w, (g.view(K, R) * scalar(-self.amp / self.length, x)) * gD
