"""Reference constructions of the Franka RMP-tree that tests compare the shipped tree with.

:func:`reference_tree`: a plain hand-fused torch RMPflow tree of the same work (serial-chain FK of
the 25 points with Jacobians and curvature by velocity propagation, 24 finite-cylinder barriers,
goal attractor, floor barriers, 14 joint-limit barriers, damper, identity metric, Cholesky solve;
no weights). ``tools/perf/bench_franka.py`` times the shipped expert against it.
"""

from __future__ import annotations

import torch
from torch import Tensor

from policies.franka import EXPERT_LEAVES, cylinder_distance

__all__ = ["REFERENCE_LEAVES", "RefConstants", "reference_tree"]


# --------------------------------------------------------------------------------------------------
# The hand-written reference tree
# --------------------------------------------------------------------------------------------------


def _cross(a: Tensor, b: Tensor) -> Tensor:
    """Explicit cross product over the last axis (broadcasting; no ``linalg.cross``)."""
    ax, ay, az = a.unbind(-1)
    bx, by, bz = b.unbind(-1)
    return torch.stack((ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx), -1)


#: The reference tree's leaf parameters (the expert's of issue 9's measurement; fixed here so that
#: the reference stays the same work when the expert is retuned).
REFERENCE_LEAVES: dict[str, dict[str, float]] = EXPERT_LEAVES


class RefConstants:
    def __init__(self, dtype: torch.dtype):
        from policies import panda

        rot = torch.tensor(
            [panda._quat_to_mat(qq) for qq in panda.BODY_QUAT], dtype=torch.float64
        )  # (8, 3, 3)
        self.R0 = rot[0].to(dtype)
        self.F = rot[1:].to(dtype)
        self.t = torch.tensor(panda.BODY_POS, dtype=dtype)
        self.links = panda.POINT_LINKS
        offs = torch.tensor((panda.EE_OFFSET, *panda.CONTROL_POINT_OFFSETS), dtype=dtype)
        # points grouped by link: (link, point indices, offsets (n, 3))
        self.by_link = []
        for link in range(1, 8):
            idx = [k for k, lk in enumerate(panda.POINT_LINKS) if lk == link]
            self.by_link.append((link, idx, offs[idx]))
        order = [k for _, idx, _ in self.by_link for k in idx]
        self.inverse = torch.argsort(torch.tensor(order))
        self.radii = torch.tensor(panda.CONTROL_POINT_RADII, dtype=dtype)
        self.upper = torch.tensor(panda.JOINT_UPPER, dtype=dtype)
        self.lower = torch.tensor(panda.JOINT_LOWER, dtype=dtype)
        self.p = REFERENCE_LEAVES
        amax = panda.ACCELERATION_LIMITS
        self.vlim = torch.tensor(panda.VELOCITY_LIMITS, dtype=dtype)
        self.metric0 = torch.tensor(
            [self.p["damper"]["metric"] * min(amax) / a for a in amax], dtype=dtype
        )


def _ref_kinematics(q: Tensor, qd: Tensor, C: RefConstants):
    """Serial-chain FK of the 25 points by velocity propagation: ``x, J, Jdot qd``."""
    B = q.shape[0]
    cq, sq = torch.cos(q), torch.sin(q)
    zero = q.new_zeros(B)
    one = q.new_ones(B)
    R = C.R0.expand(B, 3, 3)
    o = C.t[0].expand(B, 3)
    w = q.new_zeros(B, 3)
    al = q.new_zeros(B, 3)
    a = q.new_zeros(B, 3)
    zs, os_, frames = [], [], []
    for i in range(7):
        delta = R @ C.t[i + 1]
        a = a + _cross(al, delta) + _cross(w, _cross(w, delta))
        o = o + delta
        rz = torch.stack(
            (
                torch.stack((cq[:, i], -sq[:, i], zero), -1),
                torch.stack((sq[:, i], cq[:, i], zero), -1),
                torch.stack((zero, zero, one), -1),
            ),
            -2,
        )
        R = R @ C.F[i] @ rz
        z = R[:, :, 2]
        u = z * qd[:, i : i + 1]
        al = al + _cross(w, u)
        w = w + u
        zs.append(z)
        os_.append(o)
        frames.append((R, o, w, al, a))
    Zs, Os = torch.stack(zs, 1), torch.stack(os_, 1)  # (B, 7, 3)
    xs, Js, cs = [], [], []
    for link, idx, r in C.by_link:
        if not idx:
            continue
        R, o, w, al, a = frames[link - 1]
        d = (R[:, None] @ r[..., None])[..., 0]  # (B, n, 3)
        x = o[:, None] + d
        acc = a[:, None] + _cross(al[:, None], d) + _cross(w[:, None], _cross(w[:, None], d))
        cols = _cross(Zs[:, None, :link], x[:, :, None] - Os[:, None, :link])  # (B, n, link, 3)
        J = torch.cat((cols, cols.new_zeros(B, len(idx), 7 - link, 3)), 2).transpose(-1, -2)
        xs.append(x)
        Js.append(J)
        cs.append(acc)
    inv = C.inverse
    return torch.cat(xs, 1)[:, inv], torch.cat(Js, 1)[:, inv], torch.cat(cs, 1)[:, inv]


def _barrier(y: Tensor, yd: Tensor, power: float, eps: float, alpha: float, eta: float):
    """RMPflow's 1-D barrier: metric ``m`` (M = G + Xi) and force ``f``."""
    w = y ** (-power)
    vm = torch.clamp(yd, max=0.0)
    u = eps + vm * yd
    f = (power * w / y) * (alpha * w + 0.5 * yd * yd * u) - eta * w * u * yd
    return w * (u + vm * yd), f


def reference_tree(
    q: Tensor, qd: Tensor, goal: Tensor, obstacles: Tensor, C: RefConstants
) -> Tensor:
    """Hand-fused RMPflow policy for the Panda (no weights): ``qdd (B, 7)``.

    Leaves and parameters :data:`REFERENCE_LEAVES` (the expert's, :data:`policies.franka.EXPERT_LEAVES`),
    one cylinder per sample (``obstacles (B, 1, 4)``: x, y, radius, height), the filleted cylinder
    distance (:func:`policies.franka.cylinder_distance`), the floor barrier and the speed-dependent
    joint inertia/damping of the shipped expert.
    """
    p = C.p
    x, J, c = _ref_kinematics(q, qd, C)  # (B, 25, 3), (B, 25, 3, 7), (B, 25, 3)
    v = (J @ qd[:, None, :, None])[..., 0]  # (B, 25, 3)
    # attractor on ee - goal
    pa = p["attractor"]
    e, ve, Je = x[:, 0] - goal, v[:, 0], J[:, 0]
    x2 = (e * e).sum(-1)
    beta = torch.exp(-x2 / (2 * pa["sigma"] ** 2))
    wa = (pa["w_u"] - pa["w_l"]) * beta + pa["w_l"]
    gw = (-(pa["w_u"] - pa["w_l"]) / pa["sigma"] ** 2) * beta[:, None] * e
    r = torch.sqrt(x2 + 1e-12)
    xi = (ve * gw).sum(-1, keepdim=True) * ve - 0.5 * (ve * ve).sum(-1, keepdim=True) * gw
    fa = -(pa["gain"] * torch.tanh(pa["alpha"] * r) / r)[:, None] * e - pa["eta"] * wa[:, None] * ve
    fa = fa - xi - wa[:, None] * c[:, 0]
    M = wa[:, None, None] * (Je.transpose(1, 2) @ Je)
    f = (Je.transpose(1, 2) @ fa[..., None])[..., 0]
    # 24 cylinder barriers
    po = p["obstacle"]
    xc, vc, Jc, cc = x[:, 1:], v[:, 1:], J[:, 1:], c[:, 1:]
    ob = obstacles[:, 0]
    ctr, rad, hgt = ob[:, None, :2], ob[:, None, 2], ob[:, None, 3]
    D, grad, curv = cylinder_distance(xc, ctr, rad, hgt, vc)  # filleted rim, (B, 24, 3)
    s = rad + C.radii
    y = (D - C.radii) / s
    g = grad / s[..., None]
    jrow = (g[..., None, :] @ Jc)[..., 0, :]  # (B, 24, 7)
    yd = (jrow * qd[:, None]).sum(-1)
    cy = (g * cc).sum(-1) + curv / s
    m, fo = _barrier(y, yd, 4.0, po["epsilon"], po["alpha"], po["eta"])
    M = M + jrow.transpose(1, 2) @ (m[..., None] * jrow)
    f = f + (jrow * (fo - m * cy)[..., None]).sum(1)
    # 24 floor barriers on the sphere heights
    pf = p["floor"]
    jz = Jc[..., 2, :] / pf["scale"]  # (B, 24, 7)
    yz = (xc[..., 2] - C.radii) / pf["scale"]
    mz, fz = _barrier(yz, vc[..., 2] / pf["scale"], 4.0, pf["epsilon"], pf["alpha"], pf["eta"])
    M = M + jz.transpose(1, 2) @ (mz[..., None] * jz)
    f = f + (jz * (fz - mz * cc[..., 2] / pf["scale"])[..., None]).sum(1)
    # 14 joint limits
    pj = p["joint_limit"]
    mu, fu = _barrier(C.upper - q, -qd, 2.0, pj["epsilon"], pj["alpha"], pj["eta"])
    ml, fl = _barrier(q - C.lower, qd, 2.0, pj["epsilon"], pj["alpha"], pj["eta"])
    # speed-dependent joint inertia and damping (JointSpeedLimit), identity metric
    pd = p["damper"]
    s2 = (qd / C.vlim) ** 2
    md = C.metric0 + 2 * pd["metric_gain"] * s2
    bd = pd["damping"] + pd["damping_gain"] * s2
    M = M + torch.diag_embed(mu + ml + md + p["identity"]["scale"])
    f = f - fu + fl - bd * qd
    L, _ = torch.linalg.cholesky_ex(M)
    return torch.cholesky_solve(f[..., None], L)[..., 0]
