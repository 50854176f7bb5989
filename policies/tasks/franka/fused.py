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
from policies.rmp.algebra import metric_scale, scalar
from policies.rmp.small import dot, mv
from policies.robots.panda import _mm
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
    ``y_ik`` (``(B*24*K,)`` rows, Jacobian ``g_ik^T (1, 3)``, curvature ``c1_ik``) to control
    point ``i`` (velocity ``v_i``) with weights ``w_ik``, ``grad w_ik (3,)``::

        a_ik = w_ik (f_ik - M_ik c1_ik) - (v_i . grad w_ik) G_ik (g_ik . v_i)
        f_i = sum_k a_ik g_ik + L_ik grad w_ik,   M_i = sum_k w_ik M_ik g_ik g_ik^T  (G, B alike)

    and level 2, control point ``i`` (Jacobian ``J_i (3, 7)``, curvature ``c_i``, weight 1) to the
    root: ``f += J_i^T (f_i - M_i c_i)``, ``M += J_i^T M_i J_i``. With ``j_ik = J_i^T g_ik`` the
    root sums are ``M = sum_ik w_ik M_ik j_ik j_ik^T`` (one batched product for M, G and B) and
    ``f = sum_i J_i^T (sum_k (a_ik - w_ik M_ik (g_ik . c_i)) g_ik + L_ik grad w_ik)``.
    """
    B, P = x.shape[0], g.n
    stacked = g.stacked_aux(x, aux)
    y, J, c = g.group_map(x, xd, stacked)  # (B, P, 3), (B, P, 3, 7), (B, P, 3)
    n = x.shape[1]
    J2 = J.reshape(B, P * 3, n)  # a view when J is a slice of the FK's (B, 25, 3, n)
    v = _mm(xd.unsqueeze(1), J2.transpose(1, 2)).view(B, P, 3)  # as a row: bmm is faster
    R = B * P
    xr, vr = y.reshape(R, 3), v.reshape(R, 3)
    inner = g.child.groups[0]
    K = inner.n
    istacked = inner.stacked_aux(xr, g.row_aux(stacked))
    yo, Jo, co = inner.group_map(xr, vr, istacked)  # (R, K, 1), (R, K, 1, 3), (R, K, 1)
    gk = Jo.view(R, K, 3)
    yd = dot(gk, vr.unsqueeze(1))  # (R, K)
    leaf = inner.child.leaf.evaluate(yo.reshape(R * K, 1), yd.reshape(R * K, 1), {})
    f = leaf.f.view(R, K)
    Ms = leaf.M.view(R, K)
    Gs = Ms if leaf.G is leaf.M else leaf.G.view(R, K)
    Bs = Gs if leaf.B is leaf.G else leaf.B.view(R, K)
    L, V, Phi = leaf.L.view(R, K), leaf.V.view(R, K), leaf.Phi.view(R, K)
    a = f - Ms * co.view(R, K)
    if inner.weight is not None:
        w, gw = inner.weight.value_and_grad(xr, istacked)
        a = w * a
        wM, wG, wB = w * Ms, w * Gs, w * Bs
        if gw is not None:
            a = a - dot(gw, vr.unsqueeze(1)) * Gs * yd
        L, V, Phi = w * L, w * V, w * Phi
    else:
        gw = None
        wM, wG, wB = Ms, Gs, Bs
    # level 2: j_ik = J_i^T g_ik, (B, P*K, n), on the FK's contiguous (B, 25, 3, n) Jacobians (J is
    # their slice [:, 1:]; reshaping it to rows would copy it), the sum over the 3 task coordinates
    # written out (a batched matmul with an inner size of 3 runs about twice slower on CPU)
    if torch.compiler.is_compiling():
        j = _mm(gk, J.reshape(R, 3, n)).view(B, P * K, n)
        jT = j.transpose(1, 2).contiguous()
    else:  # summed straight into j^T's (B, n, P, K) layout, which the contraction reads
        gq, Jt = gk.view(B, 1, P, K, 3), J.permute(0, 3, 1, 2).unsqueeze(-2)  # (B, n, P, 1, 3)
        jT = x.new_zeros(B, n, P, K)
        for ax in range(3):
            jT.addcmul_(gq[..., ax], Jt[..., ax])
        jT = jT.view(B, n, P * K)
        j = jT.transpose(1, 2)  # (B, P*K, n)
    alpha = a - wM * dot(gk.view(B, P, K, 3), c.unsqueeze(2)).view(R, K)  # (R, K)
    fi = mv(gk.transpose(1, 2), alpha)  # (R, 3)
    if gw is not None:  # h's L grad w, with the unweighted L
        fi = fi + mv(gw.transpose(1, 2), leaf.L.view(R, K))
    fp = _mm(fi.view(B, 1, P * 3), J2).view(B, n)
    c_b = None if leaf.B is leaf.G else metric_scale(leaf)  # B = c G: G's product, scaled
    wB = wG if c_b is not None else wB
    cols = [wM] + ([] if wG is wM else [wG]) + ([] if (wB is wG or wB is wM) else [wB])
    cols = cols if metrics else cols[:1]
    prods = [_mm(jT * cc.view(B, 1, P * K), j) for cc in cols]  # one weighted copy at a time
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
        L=L.view(B, -1).sum(1),
        V=V.view(B, -1).sum(1),
        Phi=Phi.view(B, -1).sum(1),
    )
