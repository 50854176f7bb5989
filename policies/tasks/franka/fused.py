"""The fused evaluation of the Franka tree's control-point group (:class:`~policies.tasks.franka.tree.FrankaTree`).

Without recorded nodes, the tree evaluates its control-point group (24 points, each with the
nested group of K cylinder barriers) in one pass: the cylinder rows are pulled back straight to
the root through ``j_ik = J_i^T grad y_ik`` (the 3x3 RMPs of the control points are never formed),
with the same pullback* sums (``h`` included) as the generic group evaluation
(:mod:`policies.rmp.groups`), which ``nodes=True`` and ``tree.fused = False`` use (tests compare
them).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from policies.rmp import NaturalRMP
from policies.rmp.algebra import dot, metric_scale, scalar
from policies.tasks.franka.maps import CylinderGroupMap, PandaPointsGroupMap

__all__ = ["fusable_cp_group", "fused_cp_group"]


def fusable_cp_group(g) -> bool:
    """The grouped control-point group as :func:`~policies.tasks.franka.tree.build_tree` makes it (one nested group of 1-D
    leaves on a leafless 3-D template)."""
    c = g.child
    if not isinstance(g.group_map, PandaPointsGroupMap) or g.weight is not None:
        return False
    if c.leaf is not None or c.edges or len(c.groups) != 1:
        return False
    inner = c.groups[0]
    leaf = inner.child
    return (
        isinstance(inner.group_map, CylinderGroupMap)
        and leaf.leaf is not None
        and not leaf.edges
        and not leaf.groups
        and not getattr(leaf.leaf, "aux_keys", ())
    )


def fused_cp_group(
    g, x: Tensor, xd: Tensor, aux: Mapping[str, Tensor], metrics: bool = True
) -> NaturalRMP:
    """The control-point group's contribution to the root RMP, fused (module docstring); without
    ``metrics``, ``G`` and ``B`` are not formed (``None``, as in :func:`~policies.rmp.pullback`).

    Exactly the two pullback* levels of the generic evaluation: level 1, the K barriers
    ``y_ik`` (``(K*24*B,)`` rows, row ``(k*24 + i)*B + b``, Jacobian ``g_ik^T (1, 3)``, curvature
    ``c1_ik``) to control point ``i`` (velocity ``v_i``) with weights ``w_ik``,
    ``grad w_ik (3,)``::

        a_ik = w_ik (f_ik - M_ik c1_ik) - (v_i . grad w_ik) G_ik (g_ik . v_i)
        f_i = sum_k a_ik g_ik + L_ik grad w_ik,   M_i = sum_k w_ik M_ik g_ik g_ik^T  (G, B alike)

    and level 2, control point ``i`` (Jacobian ``J_i (3, 7)``, curvature ``c_i``, weight 1) to the
    root: ``f += J_i^T (f_i - M_i c_i)``, ``M += J_i^T M_i J_i``. With ``j_ik = J_i^T g_ik`` the
    root sums are ``M = sum_ik w_ik M_ik j_ik j_ik^T`` (one product over the ``(k, i)`` axis for
    each of M, G and B) and ``f = sum_i J_i^T (sum_k (a_ik - w_ik M_ik (g_ik . c_i)) g_ik +
    L_ik grad w_ik)``.
    """
    n, B = x.shape
    P = g.n
    stacked = g.stacked_aux(x, aux)
    # the kinematics batch-first, as computed (B, 25, ...), point 0 the end effector: the level-2
    # products are batched matrix products in that layout (no dims-first copy of J)
    xb, Jb, cb = g.group_map.fk.batch_first(x, xd)
    Jb = Jb.view(B * 25, 3, n)
    y = xb[:, 1:].permute(2, 1, 0).contiguous()  # (3, P, B)
    c = cb[:, 1:].permute(2, 1, 0).contiguous()
    v = torch.bmm(Jb.view(B, 75, n), xd.t().contiguous().unsqueeze(-1)).view(B, 25, 3)[:, 1:]
    v = v.permute(2, 1, 0).contiguous()  # J xd, (3, P, B)
    R = P * B
    xr, vr = y.reshape(3, R), v.reshape(3, R)  # rows i * B + b
    inner = g.child.groups[0]
    K = inner.n
    istacked = inner.stacked_aux(xr, g.row_aux(stacked))
    yo, Jo, co = inner.group_map(xr, vr, istacked)  # (1, K, R), (1, 3, K, R), (1, K, R)
    gk = Jo[0]  # (3, K, R)
    yd = dot(gk, vr.unsqueeze(1))  # (K, R)
    leaf = inner.child.leaf.evaluate(yo.reshape(1, K * R), yd.reshape(1, K * R), {})
    f = leaf.f.view(K, R)
    Ms = leaf.M.view(K, R)
    Gs = Ms if leaf.G is leaf.M else leaf.G.view(K, R)
    Bs = Gs if leaf.B is leaf.G else leaf.B.view(K, R)
    L, V, Phi = leaf.L.view(K, R), leaf.V.view(K, R), leaf.Phi.view(K, R)
    a = f - Ms * co.view(K, R)
    if inner.weight is not None:
        w, gw = inner.weight.value_and_grad(xr, istacked)  # (K, R), (3, K, R)
        a = w * a
        wM, wG, wB = w * Ms, w * Gs, w * Bs
        if gw is not None:
            a = a - dot(gw, vr.unsqueeze(1)) * Gs * yd
        L, V, Phi = w * L, w * V, w * Phi
    else:
        gw = None
        wM, wG, wB = Ms, Gs, Bs
    alpha = a - wM * dot(gk, c.reshape(3, 1, R))  # (K, R)
    fi = (gk * alpha).sum(1)  # (3, R)
    if gw is not None:  # h's L grad w, with the unweighted L
        fi = fi + (gw * leaf.L.view(K, R)).sum(1)
    # level 2: sum_i J_i^T f_i (n, B) and j_ik = J_i^T g_ik, (B, K*P, n) in copy order k*P + i,
    # as batched products over the 25 points (point 0's rows zero)
    f25 = torch.cat((fi.new_zeros(B, 1, 3), fi.view(3, P, B).permute(2, 1, 0)), 1)
    fp = torch.bmm(f25.reshape(B, 1, 75), Jb.view(B, 75, n)).view(B, n).t()
    g25 = torch.cat((gk.new_zeros(B, 1, K, 3), gk.view(3, K, P, B).permute(3, 2, 1, 0)), 1)
    j = torch.bmm(g25.reshape(B * 25, K, 3), Jb).view(B, 25, K, n)[:, 1:]  # (B, P, K, n)
    jb = j.transpose(1, 2).reshape(B, K * P, n)
    c_b = None if leaf.B is leaf.G else metric_scale(leaf)  # B = c G: G's product, scaled
    wB = wG if c_b is not None else wB
    cols = [wM] + ([] if wG is wM else [wG]) + ([] if (wB is wG or wB is wM) else [wB])
    cols = cols if metrics else cols[:1]
    prods = [_outer_sum(jb, cc.reshape(K * P, B)) for cc in cols]
    Mp = prods[0]
    Gp = Bp = None
    if metrics:
        Gp = Mp if wG is wM else prods[1]
        Bp = Gp if wB is wG else (Mp if wB is wM else prods[-1])
        Bp = Bp if c_b is None else scalar(c_b, Gp) * Gp
    return NaturalRMP(
        f=fp,
        M=Mp,
        G=Gp,
        B=Bp,
        L=L.reshape(-1, B).sum(0),
        V=V.reshape(-1, B).sum(0),
        Phi=Phi.reshape(-1, B).sum(0),
    )


def _outer_sum(jb: Tensor, s: Tensor) -> Tensor:
    """``sum_r s_r j_r j_r^T`` over the copy axis: ``jb (B, C, n)`` (batch-first, the layout
    of bmm), ``s (C, B)`` -> ``(n, n, B)``, one batched product (no ``(n, n, C, B)``
    temporary, whose allocation costs more than its arithmetic at large batches)."""
    return torch.bmm(jb.transpose(1, 2), jb * s.t().unsqueeze(-1)).permute(1, 2, 0)
