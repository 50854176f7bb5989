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


_CONST_CACHE: dict[tuple[torch.dtype, torch.device], dict[str, torch.Tensor]] = {}


def _skew_basis() -> torch.Tensor:
    """``E (3, 3, 3)`` with ``[v]_x = sum_c v_c E[c]`` (``[v]_x u = v x u``)."""
    E = torch.zeros(3, 3, 3, dtype=torch.float64)
    for c, (a, e) in enumerate(((1, 2), (2, 0), (0, 1))):
        E[c, a, e], E[c, e, a] = -1.0, 1.0
    return E


def _constants(dtype: torch.dtype, device: torch.device) -> dict[str, torch.Tensor]:
    """The chain's constant tensors for one dtype/device, built once (plain, non-inference
    tensors, so they can be saved for backward in any mode)."""
    key = (dtype, torch.device(device))
    c = _CONST_CACHE.get(key)
    if c is not None:
        return c
    if torch.compiler.is_compiling():  # traced: plain conversions of the float64 constants
        return {
            k: v.to(device=device) if k == "links" else v.to(dtype=dtype, device=device)
            for k, v in _CONST_CACHE[(torch.float64, torch.device("cpu"))].items()
        }
    with torch.inference_mode(False), torch.no_grad():
        f64 = torch.float64
        rot = torch.tensor(_BODY_ROT, dtype=f64)  # (8, 3, 3)
        pos = torch.tensor(BODY_POS, dtype=f64)  # (8, 3)
        fixed = torch.cat(((rot[0] @ rot[1])[None], rot[2:]), 0)  # F_i, R_0 folded into F_1
        links = torch.tensor(POINT_LINKS)
        n_points = len(POINT_LINKS)
        offsets = torch.tensor(_POINT_OFFSETS, dtype=f64)  # (K, 3)
        E = _skew_basis()
        # S (3, 9): skew(v) flattened (row-major) = v @ S
        S = E.reshape(3, 9)
        # Z (6, 12): [z_j, o_j x z_j] @ Z = column j of the homogeneous Jacobian factor, laid
        # out (e, a): rows e < 3 are [z_j]_x[a, e] (so that sum_e x_e [z]_x[a, e] = (z x x)_a),
        # row e = 3 is (o_j x z_j)_a
        Z = torch.zeros(6, 4, 3, dtype=f64)
        Z[:3, :3, :] = E.transpose(1, 2)  # Z[c, e, a] = E[c, a, e]
        Z[3:, 3, :] = torch.eye(3, dtype=f64)
        # P (28, K): homogeneous point offsets scattered to their link's block (link 1..7)
        P = torch.zeros(N_JOINTS, 4, n_points, dtype=f64)
        for k, link in enumerate(POINT_LINKS):
            P[link - 1, :3, k] = offsets[k]
            P[link - 1, 3, k] = 1.0
        joints = torch.arange(1, N_JOINTS + 1)
        mask = (joints[None, :] <= links[:, None]).to(f64)[:, None, :].expand(n_points, 3, 7)
        c = {
            "R0": rot[0],
            "o0": pos[0],
            "F0": fixed[:, :, 0].contiguous(),  # (7, 3) first column of F_i
            "F1": fixed[:, :, 1].contiguous(),
            "F2": fixed[:, :, 2].contiguous(),
            "t": pos[1:].contiguous(),  # (7, 3) origin of link i in frame i-1
            "offsets": offsets,
            "S": S,
            "Z": Z.reshape(6, 12),
            "P": P.reshape(4 * N_JOINTS, n_points),
            "mask": mask.contiguous(),  # (K, 3, 7): J[k, :, j] != 0 iff joint j+1 <= link
            "eye": torch.eye(3, dtype=f64).reshape(9),
        }
        c = {k: v.to(dtype=dtype, device=device) for k, v in c.items()}
        c["links"] = links.to(device)
    _CONST_CACHE[key] = c
    return c


_constants(torch.float64, torch.device("cpu"))  # the source of every other dtype's constants


def _mm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a @ b`` for small per-sample matrices (a huge batch of them): a batched matmul in eager,
    a broadcast product and sum while ``torch.compile`` traces (a trace-time switch), which
    inductor fuses into one reduction loop instead of calling a batched GEMM on tiny matrices."""
    if torch.compiler.is_compiling():
        return (a.unsqueeze(-1) * b.unsqueeze(-3)).sum(-2)
    if a.dim() == 3 and b.dim() == 3 and a.shape[0] == b.shape[0]:
        return torch.bmm(a, b)  # matmul's kernel without its broadcasting wrapper
    return a @ b


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a x b`` over the last axis (3) for same-shape, non-expanded operands."""
    return torch.linalg.cross(a, b, dim=-1)


def _chain(q: torch.Tensor, c: dict[str, torch.Tensor]):
    """Frames of flat ``q (B, 7)``: rotations ``(B, 8, 3, 3)``, origins ``(B, 8, 3)`` and the
    offsets ``delta_i = o_i - o_{i-1}`` ``(B, 7, 3)`` of links 1..7."""
    B = q.shape[0]
    cq, sq = torch.cos(q).unsqueeze(-1), torch.sin(q).unsqueeze(-1)  # (B, 7, 1)
    F0, F1 = c["F0"], c["F1"]
    # A_i = F_i Rz(q_i), columns (F_i e_x c + F_i e_y s, F_i e_y c - F_i e_x s, F_i e_z)
    col0 = F0 * cq + F1 * sq
    col1 = F1 * cq - F0 * sq
    A = torch.stack((col0, col1, c["F2"].expand(B, N_JOINTS, 3)), -1)  # (B, 7, 3, 3)
    rots = [c["R0"].expand(B, 3, 3), A[:, 0]]
    R = A[:, 0]
    for i in range(1, N_JOINTS):
        R = _mm(R, A[:, i])
        rots.append(R)
    rot = torch.stack(rots, 1)  # (B, 8, 3, 3)
    # delta_i = R_{i-1} t_i, i = 1..7 (delta_1 uses R_0)
    delta = _mm(rot[:, :N_JOINTS], c["t"].unsqueeze(-1)).squeeze(-1)  # (B, 7, 3)
    pos = torch.cat((c["o0"].expand(B, 1, 3), c["o0"] + torch.cumsum(delta, 1)), 1)  # (B, 8, 3)
    return rot, pos, delta


def _points_from_frames(pos: torch.Tensor, rot: torch.Tensor) -> torch.Tensor:
    c = _constants(pos.dtype, pos.device)
    links = c["links"]
    return pos[:, links] + (rot[:, links] @ c["offsets"].unsqueeze(-1)).squeeze(-1)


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
    rot, pos, _ = _chain(flat, _constants(flat.dtype, flat.device))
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
    if qd is not None:
        _check_q(qd, "qd")
        if qd.shape != q.shape:
            raise ValueError(f"qd must have the shape of q {tuple(q.shape)}, got {tuple(qd.shape)}")
    batch = q.shape[:-1]
    x, jac, jdot_qd = _points_flat(
        q.reshape(-1, N_JOINTS), None if qd is None else qd.reshape(-1, N_JOINTS)
    )
    n_points = len(POINT_NAMES)
    return (
        x.reshape(*batch, n_points, 3),
        jac.reshape(*batch, n_points, 3, N_JOINTS),
        None if jdot_qd is None else jdot_qd.reshape(*batch, n_points, 3),
    )


def _points_flat(q: torch.Tensor, qd: torch.Tensor | None):
    """:func:`panda_points` for flat, checked ``q, qd (B, 7)``.

    Velocity propagation along the chain (qdd = 0): with ``u_i = z_i qd_i``, the angular velocity
    ``w_i = w_{i-1} + u_i``, the angular acceleration ``alpha_i = alpha_{i-1} + w_{i-1} x u_i`` and
    the origin acceleration ``a_i = a_{i-1} + alpha_{i-1} x delta_i + w_{i-1} x (w_{i-1} x
    delta_i)`` (``delta_i = o_i - o_{i-1}``). A point ``p = o_l + R_l r`` of link ``l`` then has
    ``Jdot qd = a_l + W_l R_l r`` with ``W_l = [alpha_l]_x + [w_l]_x^2``, and column ``j`` of its
    Jacobian is ``z_j x p + o_j x z_j``. Positions and curvature of all points come from ONE
    matrix product of the per-link homogeneous blocks ``[R_l, o_l; W_l R_l, a_l]`` with the point
    offsets scattered to their links, the Jacobians from one batched product of ``[p, 1]`` with
    the per-joint blocks ``[[z_j]_x; o_j x z_j]``.
    """
    c = _constants(q.dtype, q.device)
    B = q.shape[0]
    K = len(POINT_LINKS)
    rot, pos, delta = _chain(q, c)
    R, o = rot[:, 1:], pos[:, 1:]  # links 1..7: (B, 7, 3, 3), (B, 7, 3)
    z = R[..., 2]  # (B, 7, 3) joint axes
    rows = 3 if qd is None else 6  # the blocks' rows, written straight into H's (B, rows, 7, 4)
    H = q.new_empty(B, rows // 3, 3, N_JOINTS, 4)
    H[:, 0, ..., :3], H[:, 0, ..., 3] = R.transpose(1, 2), o.transpose(1, 2)
    if qd is not None:
        u = z * qd.unsqueeze(-1)  # (B, 7, 3)
        w = torch.cumsum(u, 1)  # angular velocities of links 1..7
        zero = q.new_zeros(B, 1, 3)
        w_prev = torch.cat((zero, w[:, :-1]), 1)  # w_{i-1}, (B, 7, 3)
        alpha = torch.cumsum(_cross(w_prev, u), 1)  # (B, 7, 3)
        alpha_prev = torch.cat((zero, alpha[:, :-1]), 1)
        acc = torch.cumsum(
            _cross(alpha_prev, delta) + _cross(w_prev, _cross(w_prev, delta)), 1
        )  # origin accelerations of links 1..7
        # W = [alpha]_x + w w^T - |w|^2 I, flattened (B, 7, 9)
        W = torch.addcmul(
            _mm(alpha, c["S"]).view(B, N_JOINTS, 3, 3), w.unsqueeze(-1), w.unsqueeze(-2)
        ) - ((w * w).sum(-1, keepdim=True) * c["eye"]).view(B, N_JOINTS, 3, 3)
        WR = _mm(W, R)  # (B, 7, 3, 3)
        H[:, 1, ..., :3], H[:, 1, ..., 3] = WR.transpose(1, 2), acc.transpose(1, 2)
    H = H.view(B * rows, 4 * N_JOINTS)
    pts = (H @ c["P"]).reshape(B, rows, K).transpose(1, 2)  # (B, K, rows)
    x = pts[..., :3]
    # Jacobians: J[k, a, j] = sum_e [x_k, 1]_e Zj[e, a, j], Zj from [z_j, o_j x z_j]
    zo = torch.cat((z, _cross(o, z)), -1)  # (B, 7, 6)
    Zj = _mm(zo, c["Z"]).transpose(1, 2).reshape(B, 4, 3 * N_JOINTS)  # (B, 4 (e), 3 * 7 (a, j))
    xh = torch.cat((x, x.new_ones(B, K, 1)), -1)  # (B, K, 4)
    jac = _mm(xh, Zj).view(B, K, 3, N_JOINTS).mul_(c["mask"])  # in place: bmm keeps no output
    if qd is None:
        return x.contiguous(), jac, None
    return x.contiguous(), jac, pts[..., 3:].contiguous()
