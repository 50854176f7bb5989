"""Upright cylinders on the floor: the C2 filleted distance and the obstacle keys of the aux state.

Auxiliary (static task) state of obstacle ``k``: ``obstacle{k}_center`` ``(2,)`` (x, y),
``obstacle{k}_radius`` ``()``, ``obstacle{k}_height`` ``()`` (m). A per-control-point weight reads
the generic keys :data:`OBSTACLE_CENTER`, :data:`OBSTACLE_RADIUS`, :data:`OBSTACLE_HEIGHT`, which
the obstacle group binds to obstacle ``k``'s entries (:func:`obstacle_keys`).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from policies.rmp.algebra import dot, norm, scalar

__all__ = [
    "CYLINDER_FILLET",
    "OBSTACLE_CENTER",
    "OBSTACLE_HEIGHT",
    "OBSTACLE_RADIUS",
    "cylinder_distance",
    "cylinder_rows",
    "obstacle_keys",
]

#: Generic auxiliary keys a per-control-point core weight reads (bound to obstacle k on each edge).
OBSTACLE_CENTER, OBSTACLE_RADIUS, OBSTACLE_HEIGHT = (
    "obstacle_center",
    "obstacle_radius",
    "obstacle_height",
)


def obstacle_keys(k: int) -> dict[str, str]:
    """The aux keys of obstacle ``k`` by generic key."""
    return {
        OBSTACLE_CENTER: f"obstacle{k}_center",
        OBSTACLE_RADIUS: f"obstacle{k}_radius",
        OBSTACLE_HEIGHT: f"obstacle{k}_height",
    }


#: Fillet radius of the cylinders' top rim in the expert's and learner's distance (m), see
#: :func:`cylinder_distance`.
CYLINDER_FILLET = 0.02


def _fillet_square(t: Tensor, fillet: float) -> tuple[Tensor, Tensor, Tensor]:
    """``Q(t)`` with ``Q'``, ``Q''``: 0 for ``t <= 0``, ``t^2`` for ``t >= fillet``, C2 between.

    On ``(0, fillet)``, ``Q = fillet^2 P(t / fillet)`` with ``P(u) = 3u^3 - 3u^4 + u^5``, the
    quintic with ``P(0) = P'(0) = P''(0) = 0``, ``P(1) = 1``, ``P'(1) = 2``, ``P''(1) = 2``;
    ``P'`` and ``P''`` are positive on ``(0, 1)`` (their quadratic factors have no real roots), so
    ``Q`` is increasing and convex.
    """
    k = scalar  # the numbers as cached 0-d tensors
    f = k(fillet, t)
    u = (t / f).clamp_(0.0, 1.0)
    d = (t - f).clamp_(min=0.0)  # beyond the fillet, t^2 = f^2 P(1) + d (2 f + d)
    u2 = u * u
    P = u2 * u * (k(3.0, t) + u * (u - k(3.0, t)))
    dP = u2 * (k(9.0, t) + u * (k(5.0, t) * u - k(12.0, t)))
    ddP = u * (k(18.0, t) + u * (k(20.0, t) * u - k(36.0, t)))
    Q = torch.addcmul(k(fillet * fillet, t) * P, d, d + k(2.0 * fillet, t))
    return Q, torch.add(f * dP, d, alpha=2.0), ddP  # P'(1) = P''(1) = 2


def cylinder_distance(
    x: Tensor,
    center: Tensor,
    radius: Tensor,
    height: Tensor,
    xd: Tensor | None = None,
    fillet: float = CYLINDER_FILLET,
) -> tuple[Tensor, Tensor, Tensor | None]:
    """C2 distance from points to upright cylinders on the floor with a filleted top rim.

    With the radial excess ``a = |x_xy - c| - r`` and the height excess ``b = x_z - h`` (both
    shifted by the fillet radius ``f``: ``a' = a + f``, ``b' = b + f``)::

        D = sqrt(Q(a') + Q(b')) - f,      Q(t) = 0 (t <= 0), t^2 (t >= f), C2 quintic between

    (:func:`_fillet_square`). This is exactly the Euclidean distance to the solid cylinder beside
    it (``b <= -f``: ``D = a``) and above its top disc (``a <= -f``: ``D = b``), and beyond the rim
    (``a, b >= 0``) the distance to the cylinder whose rim is rounded with radius ``f``. Near the
    rim the level sets are rounded, so ``D`` is C2 everywhere outside the cylinder (C1 with a
    curvature jump of ``1/a`` across ``b = 0`` for the sharp rim, which made ``V`` kink). The body
    ``D <= 0`` lies inside the true cylinder: at the rim edge itself ``D = (sqrt 2 - 1) f``
    (8.3 mm for the default ``f = 0.02`` m), everywhere else the difference is smaller. The floor
    (``z = 0``) is not part of this distance. Deep inside (``a, b <= -f``) ``D = -f`` with a zero
    gradient (the envs terminate on contact long before).

    Coordinates first, any trailing shape ``(...)`` (the core's dims-first layout; the arguments
    broadcast): the nested obstacle group calls it on ``(3, 1, R)`` points against ``(2, K, R)``
    centres.

    Args:
        x: Points ``(3, ...)``, m.
        center: Axes ``(2, ...)`` (x, y), m.
        radius: ``(...)``, m.
        height: ``(...)``, m.
        xd: Point velocities ``(3, ...)`` for the curvature term, or ``None``.
        fillet: Fillet radius ``f`` of the rim, m (> 0).

    Returns:
        ``D (...)``, ``grad D (3, ...)`` and ``d^2 D [xd, xd] (...)`` (``None`` without ``xd``).
    """
    tiny = torch.finfo(x.dtype).tiny
    e = x[:2] - center
    rho = norm(e).clamp_min(tiny)
    u = e / rho
    f = scalar(fillet, x)
    a = rho - radius + f
    b = x[2] - height + f
    Qa, dQa, ddQa = _fillet_square(a, fillet)
    Qb, dQb, ddQb = _fillet_square(b, fillet)
    Ds = torch.sqrt(Qa + Qb).clamp_min(tiny)
    D = Ds - f
    half = scalar(0.5, x)
    ga, gb = half * dQa / Ds, half * dQb / Ds
    grad = torch.cat((ga * u, gb.unsqueeze(0)), 0)
    if xd is None:
        return D, grad, None
    vxy, vz = xd[:2], xd[2]
    adot = dot(u, vxy)
    add = (dot(vxy, vxy) - adot * adot) / rho  # d^2 a [v, v]; d^2 b [v, v] = 0
    Sdot = dQa * adot + dQb * vz
    Sdd = ddQa * adot * adot + dQa * add + ddQb * vz * vz
    Dsdot = half * Sdot / Ds
    curv = (half * Sdd - Dsdot * Dsdot) / Ds
    return D, grad, curv


def cylinder_rows(x: Tensor, xd: Tensor | None, aux: Mapping[str, Tensor], K: int):
    """:func:`cylinder_distance` of the control-point rows ``x (3, R)`` to the K cylinders
    (stacked aux ``(..., K, R)``), broadcast over the cylinder axis: ``D (K, R)``,
    ``grad D (3, K, R)``, curvature ``(K, R)`` or ``None``."""
    return cylinder_distance(
        x.unsqueeze(1),
        aux[OBSTACLE_CENTER],
        aux[OBSTACLE_RADIUS],
        aux[OBSTACLE_HEIGHT],
        None if xd is None else xd.unsqueeze(1),
    )
