"""Franka Panda kinematics in torch: batched forward kinematics, Jacobians and curvature terms.

Imports torch only (never mujoco or rmp_envs), so it runs on a real robot without the simulator.
The constants describe exactly the MuJoCo model of :mod:`rmp_envs.franka.model` (the
gymnasium-robotics ``kitchen_franka`` asset); ``tests/test_panda_kinematics.py`` checks them against
MuJoCo. Note that this model's joint 6 is offset by -pi/2 from Franka's DH table.

Conventions: a configuration batch is ``q: (B, 7)`` in rad (any leading batch shape ``(*batch, 7)``
works and is kept), dtype and device follow the input (float32 and float64 are supported). Frames are
the MuJoCo body frames ``panda0_link0`` .. ``panda0_link7`` (index 0..7); every joint turns about its
body's local z axis through the body origin.

Points: :data:`POINT_NAMES` = ``("ee", "cp0", ..., "cp23")``. ``ee`` is the MuJoCo site ``ee`` (the
point between the finger pads, 0.21 m along link 7's z axis). The control points ``cp*`` are the
centres of spheres, fixed in their link frames (:data:`CONTROL_POINT_LINKS`,
:data:`CONTROL_POINT_OFFSETS`, radii :data:`CONTROL_POINT_RADII` in m), whose union covers each
moving link's collision geometry (link 7's spheres also cover the hand and the welded fingers). The
fixed base (link 0) has no control points.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

__all__ = [
    "ACCELERATION_LIMITS",
    "BODY_POS",
    "BODY_QUAT",
    "CONTROL_POINT_LINKS",
    "CONTROL_POINT_OFFSETS",
    "CONTROL_POINT_RADII",
    "EE_LINK",
    "EE_OFFSET",
    "HOME_Q",
    "JOINT_LOWER",
    "JOINT_UPPER",
    "N_JOINTS",
    "POINT_LINKS",
    "POINT_NAMES",
    "POINT_RADII",
    "SHOULDER",
    "TORQUE_LIMITS",
    "VELOCITY_LIMITS",
    "PandaFK",
    "panda_fk",
    "panda_points",
]

N_JOINTS = 7

# Body frames panda0_link0..panda0_link7 relative to their parent (link0 relative to the world),
# copied from the compiled MuJoCo model (``model.body_pos`` / ``model.body_quat`` of bodies 1..8 of
# rmp_envs.franka.model.build_model(); the asset's chain.xml, euler angles converted by MuJoCo).
BODY_POS = (
    (0.0, 0.0, 0.0),
    (0.0, 0.0, 0.333),
    (0.0, 0.0, 0.0),
    (0.0, -0.316, 0.0),
    (0.0825, 0.0, 0.0),
    (-0.0825, 0.384, 0.0),
    (0.0, 0.0, 0.0),
    (0.088, 0.0, 0.0),
)
# (w, x, y, z)
BODY_QUAT = (
    (1.0, 0.0, 0.0, 0.0),
    (1.0, 0.0, 0.0, 0.0),
    (0.7071067811865475, -0.7071067811865475, 0.0, 0.0),
    (0.7071067811865475, 0.7071067811865475, 0.0, 0.0),
    (0.7071067811865475, 0.7071067811865475, 0.0, 0.0),
    (0.7071067811865475, -0.7071067811865475, 0.0, 0.0),
    (0.5003981633553667, 0.49999984146591736, -0.49960183664463337, 0.49999984146591736),
    (0.6535412948324305, 0.6530210694949806, -0.27049088605767296, 0.270706371007623),
)
# Joint i (1..7) is the local z axis of body panda0_link{i} (model.jnt_axis, all (0, 0, 1)).

# End-effector site "ee": link 7 frame offset (added by rmp_envs.franka.model at the asset's
# "end_effector" site).
EE_LINK = 7
EE_OFFSET = (0.0, 0.0, 0.21)
# Shoulder (joint 2 axis origin) in the world, for reach checks.
SHOULDER = (0.0, 0.0, 0.333)

# Joint limits of the model (model.jnt_range, from the asset's chain.xml), rad.
JOINT_LOWER = (-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -1.6573, -2.8973)
JOINT_UPPER = (2.8973, 1.7628, 2.8973, -0.4, 2.8973, 2.1127, 2.8973)
# Franka's published limits (frankaemika.github.io/docs/control_parameters.html).
VELOCITY_LIMITS = (2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61)  # rad/s
ACCELERATION_LIMITS = (15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0)  # rad/s^2
TORQUE_LIMITS = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)  # Nm (the asset's forcerange)
# Home pose: Franka's "ready" pose (0, -pi/4, 0, -3pi/4, 0, pi/2, pi/4) with joint 6 shifted by -pi/2.
HOME_Q = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, 0.0, math.pi / 4)

# Collision spheres, fitted once to this model's collision geometry: for each link, points were
# sampled on its collision meshes (vertices plus 4000 area-uniform samples per mesh; capsule and box
# surfaces for the finger geoms, expressed in link 7's frame), clustered (k-means with box-centre
# updates, best of 8 restarts), each radius grown to cover its cluster and then by 5 mm. Offsets in the
# link frame (m), rounded to 0.1 mm.
CONTROL_POINT_LINKS = (1, 1, 1, 2, 2, 2, 3, 3, 3, 4, 4, 4, 5, 5, 5, 5, 6, 6, 6, 7, 7, 7, 7, 7)
CONTROL_POINT_OFFSETS = (
    (0.0001, -0.0162, -0.1322),
    (0.0001, -0.0127, -0.0078),
    (0.0001, -0.0851, -0.0225),
    (0.0, -0.0656, 0.0373),
    (-0.0001, -0.138, 0.0145),
    (0.0, 0.0051, 0.0555),
    (0.0187, 0.0157, -0.0748),
    (0.0144, 0.0262, 0.0089),
    (0.086, 0.0437, -0.0127),
    (-0.0681, -0.0061, 0.0264),
    (0.0023, 0.0143, 0.0423),
    (-0.0662, 0.0767, 0.0153),
    (0.0, 0.0495, -0.0783),
    (0.0001, 0.0643, 0.0019),
    (0.0004, 0.0151, -0.2182),
    (-0.0002, 0.0322, -0.1485),
    (-0.0013, 0.0059, 0.0121),
    (0.0756, 0.0501, 0.0048),
    (0.0793, -0.016, 0.0056),
    (-0.0039, -0.0047, 0.0854),
    (-0.0423, -0.0382, 0.1267),
    (0.0408, 0.0397, 0.1439),
    (-0.0025, -0.0015, 0.2112),
    (0.041, 0.0354, 0.0821),
)
CONTROL_POINT_RADII = (
    0.0982, 0.0907, 0.088, 0.0877, 0.0944, 0.0882, 0.0971, 0.0835, 0.0856, 0.0844, 0.0861, 0.0958,
    0.0834, 0.084, 0.0863, 0.0788, 0.0747, 0.0695, 0.0755, 0.0643, 0.0656, 0.0595, 0.0588, 0.0613,
)  # fmt: skip

# All points returned by panda_points: the end effector first, then the control points.
POINT_NAMES = ("ee", *(f"cp{i}" for i in range(len(CONTROL_POINT_LINKS))))
POINT_LINKS = (EE_LINK, *CONTROL_POINT_LINKS)
POINT_RADII = (0.0, *CONTROL_POINT_RADII)  # the ee is a point


def _quat_to_mat(q: tuple[float, float, float, float]) -> tuple[tuple[float, ...], ...]:
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


_BODY_ROT = tuple(_quat_to_mat(q) for q in BODY_QUAT)
_POINT_OFFSETS = (EE_OFFSET, *CONTROL_POINT_OFFSETS)


class PandaFK(NamedTuple):
    """Forward kinematics of a batch (shapes for ``q: (*batch, 7)``; K = len(POINT_NAMES)).

    Attributes:
        positions: ``(*batch, 8, 3)`` origins of link frames 0..7 in the world, m.
        rotations: ``(*batch, 8, 3, 3)`` their rotation matrices (columns = frame axes in world).
        ee: ``(*batch, 3)`` end-effector site position, m.
        points: ``(*batch, K, 3)`` all points (ee first, then control-point sphere centres), m.
    """

    positions: torch.Tensor
    rotations: torch.Tensor
    ee: torch.Tensor
    points: torch.Tensor


def _check_q(q: torch.Tensor, name: str = "q") -> None:
    if not isinstance(q, torch.Tensor):
        raise TypeError(
            f"{name} must be a torch.Tensor of shape (*batch, 7), got {type(q).__name__}"
        )
    if q.shape[-1:] != (N_JOINTS,):
        raise ValueError(f"{name} must have shape (*batch, 7), got {tuple(q.shape)}")
    if not q.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got {q.dtype}; use q.double()")


def _frames(q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Link origins (B, 8, 3) and rotations (B, 8, 3, 3) for flat q (B, 7)."""
    dtype, device = q.dtype, q.device
    fixed_rot = torch.tensor(_BODY_ROT, dtype=dtype, device=device)
    fixed_pos = torch.tensor(BODY_POS, dtype=dtype, device=device)
    c, s = torch.cos(q), torch.sin(q)
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    rz = torch.stack(
        (
            torch.stack((c, -s, zero), -1),
            torch.stack((s, c, zero), -1),
            torch.stack((zero, zero, one), -1),
        ),
        -2,
    )  # (B, 7, 3, 3)
    batch = q.shape[0]
    rot = fixed_rot[0].expand(batch, 3, 3)
    pos = fixed_pos[0].expand(batch, 3)
    rots, poss = [rot], [pos]
    for i in range(1, 8):
        pos = pos + rot @ fixed_pos[i]
        rot = rot @ fixed_rot[i] @ rz[:, i - 1]
        rots.append(rot)
        poss.append(pos)
    return torch.stack(poss, 1), torch.stack(rots, 1)


def _points_from_frames(pos: torch.Tensor, rot: torch.Tensor) -> torch.Tensor:
    offsets = torch.tensor(_POINT_OFFSETS, dtype=pos.dtype, device=pos.device)  # (K, 3)
    links = torch.tensor(POINT_LINKS, device=pos.device)
    return pos[:, links] + (rot[:, links] @ offsets[..., None])[..., 0]


def panda_fk(q: torch.Tensor) -> PandaFK:
    """Batched forward kinematics.

    Args:
        q: ``(*batch, 7)`` joint angles, rad.

    Returns:
        :class:`PandaFK` with link frames, end effector and all points.
    """
    _check_q(q)
    batch = q.shape[:-1]
    flat = q.reshape(-1, N_JOINTS)
    pos, rot = _frames(flat)
    pts = _points_from_frames(pos, rot)
    return PandaFK(
        pos.reshape(*batch, 8, 3),
        rot.reshape(*batch, 8, 3, 3),
        pts[:, 0].reshape(*batch, 3),
        pts.reshape(*batch, len(POINT_NAMES), 3),
    )


def panda_points(
    q: torch.Tensor, qd: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Points on the arm with closed-form positional Jacobians and curvature terms.

    Column j of a point's Jacobian is ``z_j x (p - o_j)`` for joints j up to the point's link (0
    beyond), with ``z_j, o_j`` the world axis and origin of joint j. Its time derivative is
    ``(w_j x z_j) x (p - o_j) + z_j x (v_p - v_{o_j})`` with ``w_j`` the angular velocity of frame
    j, so ``Jdot_qd = sum_j qd_j d/dt J[:, j]``.

    Args:
        q: ``(*batch, 7)`` joint angles, rad.
        qd: ``(*batch, 7)`` joint velocities, rad/s, or ``None`` to skip the curvature term.

    Returns:
        ``x (*batch, K, 3)`` point positions (m; order :data:`POINT_NAMES`), ``J (*batch, K, 3, 7)``
        (m/rad) and ``Jdot_qd (*batch, K, 3)`` (m/s^2; ``None`` when ``qd`` is ``None``).
    """
    _check_q(q)
    batch = q.shape[:-1]
    n_points = len(POINT_NAMES)
    flat_q = q.reshape(-1, N_JOINTS)
    pos, rot = _frames(flat_q)
    x = _points_from_frames(pos, rot)  # (B, K, 3)
    z = rot[:, 1:, :, 2]  # (B, 7, 3) joint axes
    o = pos[:, 1:]  # (B, 7, 3) joint origins
    links = torch.tensor(POINT_LINKS, device=q.device)
    joints = torch.arange(1, N_JOINTS + 1, device=q.device)
    mask = (joints[None, :] <= links[:, None]).to(q.dtype)  # (K, 7)
    diff = x[:, :, None, :] - o[:, None, :, :]  # (B, K, 7, 3)
    zb = z[:, None].expand_as(diff)
    cols = torch.linalg.cross(zb, diff) * mask[None, :, :, None]  # (B, K, 7, 3)
    jac = cols.transpose(-1, -2)  # (B, K, 3, 7)
    if qd is None:
        return x.reshape(*batch, n_points, 3), jac.reshape(*batch, n_points, 3, N_JOINTS), None
    _check_q(qd, "qd")
    if qd.shape != q.shape:
        raise ValueError(f"qd must have the shape of q {tuple(q.shape)}, got {tuple(qd.shape)}")
    flat_qd = qd.reshape(-1, N_JOINTS)
    qdz = z * flat_qd[..., None]  # (B, 7, 3)
    w = torch.cumsum(qdz, dim=1)  # angular velocity of frames 1..7
    v_p = (jac @ flat_qd[:, None, :, None])[..., 0]  # (B, K, 3)
    # origin velocities: v_{o_i} = sum_{j < i} z_j qd_j x (o_i - o_j)
    odiff = o[:, :, None, :] - o[:, None, :, :]  # (B, i, j, 3)
    lower = torch.tril(torch.ones(N_JOINTS, N_JOINTS, dtype=q.dtype, device=q.device), -1)
    v_o = (torch.linalg.cross(qdz[:, None].expand_as(odiff), odiff) * lower[None, :, :, None]).sum(
        2
    )
    zdot = torch.linalg.cross(w, z)  # (B, 7, 3)
    dcols = torch.linalg.cross(zdot[:, None].expand_as(diff), diff) + torch.linalg.cross(
        zb, v_p[:, :, None, :] - v_o[:, None, :, :]
    )
    jdot_qd = (dcols * (mask[None] * flat_qd[:, None, :])[..., None]).sum(2)
    return (
        x.reshape(*batch, n_points, 3),
        jac.reshape(*batch, n_points, 3, N_JOINTS),
        jdot_qd.reshape(*batch, n_points, 3),
    )
