"""Task maps of the Franka tree: the shared Panda kinematics, the point maps and the group maps.

* :class:`SharedPandaFK`: within one evaluation of a :class:`~policies.tasks.franka.tree.FrankaTree`
  the kinematics of all 25 points (:func:`policies.robots.panda.panda_points`: positions,
  Jacobians, curvature terms) are computed once; every map returns its slice.
* ``ee``: :class:`PandaPointMap` (point 0); the 24 control points: ONE :class:`PandaPointsGroupMap`.
* The K cylinders of each control point: ONE nested :class:`CylinderGroupMap`, RMPflow's
  normalised distance ``(D - rho_i) / (r_k + rho_i)`` of control point ``i``'s sphere (radius
  ``rho_i``) to obstacle ``k``'s cylinder of finite height (``D``:
  :func:`~policies.tasks.franka.cylinders.cylinder_distance`), 0 at contact.
* The 24 sphere heights above the floor: :class:`FloorGroupMap`; the 14 joint limits:
  :class:`JointLimitGroupMap`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping

import torch
from torch import Tensor

from policies.rmp import GroupMap, ShapeError, TaskMap
from policies.rmp.algebra import cached, scalar
from policies.robots import panda
from policies.tasks.franka.cylinders import (
    OBSTACLE_CENTER,
    OBSTACLE_HEIGHT,
    OBSTACLE_RADIUS,
    cylinder_rows,
)

__all__ = [
    "CP_MARGIN",
    "N_CONTROL_POINTS",
    "CylinderGroupMap",
    "FloorGroupMap",
    "JointLimitGroupMap",
    "PandaPointMap",
    "PandaPointsGroupMap",
    "SharedPandaFK",
    "cylinder_cached",
]

N_CONTROL_POINTS = len(panda.CONTROL_POINT_LINKS)

#: Per-copy constant of the control-point group: the sphere radius of control point ``i`` (m),
#: seen by the nested obstacle group as one value per row ``(24*B,)``.
CP_MARGIN = "cp_margin"


class SharedPandaFK:
    """:func:`policies.robots.panda.panda_points` computed once per tree evaluation for all point maps.

    Inside :meth:`scope` (entered by :meth:`FrankaTree.forward`), the first call for a given
    ``(q, qd)`` pair of tensor *objects* computes all 25 points and stores them; later calls with the
    same objects (same in-place version) return the stored result. The store is emptied when the
    outermost scope exits, so nothing outlives one evaluation and a new evaluation never sees old
    kinematics. Outside a scope every call computes afresh.
    """

    def __init__(self) -> None:
        self._depth = 0
        self._memo: dict[str, tuple] = {}

    @contextlib.contextmanager
    def scope(self) -> Iterator[None]:
        """Cache the kinematics for the duration of one evaluation."""
        self._depth += 1
        try:
            yield
        finally:
            self._depth -= 1
            if self._depth == 0:
                self._memo.clear()

    @staticmethod
    def _version(t: Tensor) -> int:
        # No in-place updates inside one traced evaluation; inference tensors have no version
        # counter (reading it raises, which cost ~10 us per call, 16 calls per Franka predict).
        if torch.compiler.is_compiling() or t.is_inference():
            return -1
        try:
            return t._version
        except (AttributeError, RuntimeError):  # functorch wrappers may not expose it
            return -1

    def memo(self, name: str, tensors: tuple[Tensor, ...], fn):
        """``fn()``, stored under ``name`` for the given tensor objects within the scope (as the
        kinematics are; e.g. the cylinder distances shared by a group map and its weight)."""
        if not self._depth:
            return fn()
        versions = tuple(self._version(t) for t in tensors)
        hit = self._memo.get(name)
        if (
            hit is not None
            and all(a is b for a, b in zip(hit[0], tensors, strict=True))
            and hit[1] == versions
        ):
            return hit[2]
        value = fn()
        self._memo[name] = (tensors, versions, value)
        return value

    def batch_first(self, q: Tensor, qd: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """:func:`policies.robots.panda.panda_points` of the dims-first ``q, qd (7, B)``, as it
        computes them: ``(x (B, 25, 3), J (B, 25, 3, 7), Jdot_qd (B, 25, 3))``."""
        return self.memo("points", (q, qd), lambda: panda.panda_points(q.t(), qd.t()))

    def __call__(self, q: Tensor, qd: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(x (3, 25, B), J (3, 7, 25, B), Jdot_qd (3, 25, B))`` of all points for the
        dims-first ``q, qd (7, B)`` (one copy of :meth:`batch_first`'s, stored in the scope)."""
        return self.memo(
            "points_dims_first", (q, qd), lambda: _dims_first(*self.batch_first(q, qd))
        )


def _dims_first(x: Tensor, J: Tensor, Jd: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The kinematics copied once into the dims-first layout (every map reads slices of them)."""
    return (
        x.permute(2, 1, 0).contiguous(),
        J.permute(2, 3, 1, 0).contiguous(),
        Jd.permute(2, 1, 0).contiguous(),
    )


class PandaPointMap(TaskMap):
    """``y = p_i(q)``: the world position of Panda point ``i`` (:data:`policies.robots.panda.POINT_NAMES`).

    Closed form (Jacobian and curvature from :func:`policies.robots.panda.panda_points`), shared through a
    :class:`SharedPandaFK`.

    Args:
        index: Point index, 0 = ``ee``, ``1 + i`` = ``cp{i}``.
        fk: The shared kinematics (a private one if ``None``).
    """

    in_dim = panda.N_JOINTS
    out_dim = 3

    def __init__(self, index: int, fk: SharedPandaFK | None = None):
        if not 0 <= index < len(panda.POINT_NAMES):
            raise ShapeError(
                f"PandaPointMap: index must lie in [0, {len(panda.POINT_NAMES)}), got {index}"
            )
        self.index = index
        self.fk = fk if fk is not None else SharedPandaFK()

    def forward(self, x, xd, aux):
        p, J, Jd = self.fk.batch_first(x, xd)
        i = self.index
        return (
            p[:, i].t().contiguous(),
            J[:, i].permute(1, 2, 0).contiguous(),
            Jd[:, i].t().contiguous(),
        )

    def __repr__(self) -> str:
        return f"PandaPointMap({panda.POINT_NAMES[self.index]!r})"


class FloorGroupMap(GroupMap):
    """The normalised heights of the 24 control-point spheres above the floor as ONE group map
    of 1-D copies: ``y_i = (z_i - rho_i) / scale`` (0 at contact with the floor ``z = 0``), from
    the shared kinematics; ``y (1, 24, B)``, ``J (1, 7, 24, B)`` (``J_i[z] / scale``),
    ``Jdot_qd (1, 24, B)``.

    Args:
        fk: The shared kinematics (a private one if ``None``).
        scale: Normalising length, m (> 0).
    """

    n = N_CONTROL_POINTS
    in_dim = panda.N_JOINTS
    out_dim = 1

    def __init__(self, fk: SharedPandaFK | None = None, scale: float = 0.1):
        if not scale > 0:
            raise ShapeError(f"FloorGroupMap: scale must be > 0, got {scale!r}")
        self.fk = fk if fk is not None else SharedPandaFK()
        self.scale = float(scale)
        self._radii: dict = {}

    def forward(self, x, xd, aux):
        p, J, Jd = self.fk.batch_first(x, xd)
        radii = cached(
            self._radii,
            (x.dtype, x.device),
            lambda: torch.tensor(
                panda.CONTROL_POINT_RADII, dtype=x.dtype, device=x.device
            ).unsqueeze(-1),
        )  # (24, 1)
        s = scalar(self.scale, x)
        z, Jz, Jdz = p[:, 1:, 2].t(), J[:, 1:, 2].permute(2, 1, 0), Jd[:, 1:, 2].t()  # heights
        return ((z - radii) / s).unsqueeze(0), (Jz / s).unsqueeze(0), (Jdz / s).unsqueeze(0)

    def __repr__(self) -> str:
        return f"FloorGroupMap(scale={self.scale})"


class PandaPointsGroupMap(GroupMap):
    """The 24 control points as ONE group map: ``y (3, 24, B)``, ``J (3, 7, 24, B)``,
    ``Jdot_qd (3, 24, B)`` from one :func:`policies.robots.panda.panda_points` call (shared with the
    ``ee`` map through :class:`SharedPandaFK`).

    Args:
        fk: The shared kinematics (a private one if ``None``).
    """

    n = N_CONTROL_POINTS
    in_dim = panda.N_JOINTS
    out_dim = 3

    def __init__(self, fk: SharedPandaFK | None = None):
        self.fk = fk if fk is not None else SharedPandaFK()

    def forward(self, x, xd, aux):
        p, J, Jd = self.fk(x, xd)
        return p[:, 1:], J[:, :, 1:], Jd[:, 1:]


class JointLimitGroupMap(GroupMap):
    """The 14 joint-limit distances as ONE group map, copy ``2j`` the upper limit of joint ``j``
    (``y = upper_j - q_j``), copy ``2j + 1`` its lower limit (``y = q_j - lower_j``): exactly
    the 14 :class:`~policies.rmp.JointLimitMap` of the unrolled tree, in that order.
    """

    in_dim = panda.N_JOINTS
    out_dim = 1

    def __init__(self):
        n = panda.N_JOINTS
        self.n = 2 * n
        sign = torch.tensor([-1.0, 1.0] * n, dtype=torch.float64).unsqueeze(-1)  # (14, 1)
        limit = torch.tensor(
            [v for j in range(n) for v in (panda.JOINT_UPPER[j], panda.JOINT_LOWER[j])],
            dtype=torch.float64,
        ).unsqueeze(-1)
        J = torch.zeros(1, n, self.n, 1, dtype=torch.float64)  # (1, 7, 14, 1)
        J[0, torch.arange(self.n) // 2, torch.arange(self.n), 0] = sign[:, 0]
        self._consts = {"sign": sign, "limit": limit, "J": J}
        self._cache: dict = {}
        self.index = torch.arange(self.n) // 2

    def _const(self, x: Tensor) -> dict[str, Tensor]:
        def make() -> dict[str, Tensor]:
            c = {k: v.to(dtype=x.dtype, device=x.device) for k, v in self._consts.items()}
            c["index"] = self.index.to(x.device)
            return c

        return cached(self._cache, (x.dtype, x.device), make)

    def forward(self, x, xd, aux):
        c = self._const(x)
        B = x.shape[-1]
        y = c["sign"] * (x.index_select(0, c["index"]) - c["limit"])  # (14, B)
        J = c["J"].expand(1, x.shape[0], self.n, B)  # one constant for every sample
        return y.unsqueeze(0), J, x.new_zeros(1, self.n, B)


def cylinder_cached(
    fk: SharedPandaFK | None, x: Tensor, xd: Tensor | None, aux: Mapping[str, Tensor], K: int
):
    """:func:`~policies.tasks.franka.cylinders.cylinder_rows`, computed once per evaluation for the group map (with ``xd``) and
    the weight (without) of the nested obstacle group (through ``fk``'s scope)."""
    if fk is None:
        return cylinder_rows(x, xd, aux, K)
    key = (x, aux[OBSTACLE_CENTER], aux[OBSTACLE_RADIUS], aux[OBSTACLE_HEIGHT])
    out = fk.memo("cylinder", key, lambda: cylinder_rows(x, xd, aux, K))
    if xd is not None and out[2] is None:
        out = cylinder_rows(x, xd, aux, K)
        fk.memo("cylinder", key, lambda: out)
    return out


class CylinderGroupMap(GroupMap):
    """The K cylinders of one control point as ONE (nested) group map.

    Parent: the control-point rows ``(3, R)`` of the control-point group (``R = 24*B``, row
    ``i*B + b``), each with its sphere radius ``cp_margin (R,)``; per-copy keys
    ``obstacle_center (2, K, R)``, ``obstacle_radius (K, R)``, ``obstacle_height (K, R)``.
    Child ``k`` is the normalised distance ``(D - margin) / (r_k + margin)`` with ``D`` the
    clearance of :func:`~policies.tasks.franka.cylinders.cylinder_distance`: ``y (1, K, R)``,
    ``J (1, 3, K, R)``, ``Jdot_xdot (1, K, R)``.

    Args:
        n: Number of cylinders K.
        fk: The tree's :class:`SharedPandaFK`, whose evaluation scope shares the distances with
            the weight (:func:`cylinder_cached`); ``None`` computes them here.
    """

    in_dim = 3
    out_dim = 1

    def __init__(self, n: int, fk: SharedPandaFK | None = None):
        self.n = int(n)
        self.fk = fk
        self.aux_keys = (OBSTACLE_CENTER, OBSTACLE_RADIUS, OBSTACLE_HEIGHT, CP_MARGIN)

    def forward(self, x, xd, aux):
        D, gD, curv = cylinder_cached(self.fk, x, xd, aux, self.n)
        m = aux[CP_MARGIN]  # (R,)
        s = aux[OBSTACLE_RADIUS] + m  # (K, R)
        y = (D - m) / s
        return y.unsqueeze(0), (gD / s).unsqueeze(0), (curv / s).unsqueeze(0)
