"""References of the 2-D trees of :mod:`policies.tasks.point2d`.

* :func:`unrolled_tree` / :func:`unrolled_policy`: the trees with one edge per obstacle
  (``"obstacle{k}"``, no node group), which the tests compare the shipped grouped trees with (same
  functions, same parameter values for a seed, other parameter names).
* :func:`plain_tree` and :func:`fused_expert`: the 2d2level RMPflow tree and the 2d2level expert
  written inline in torch, the speed references of ``tools/perf/bench_rmp.py`` (the tests check
  that they equal the ``rmpflow`` and ``expert`` policies).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor
from torch.nn.functional import softplus

from policies.rmp import (
    CollisionAvoidance,
    ConstantWeight,
    GoalAttractor,
    IdentityMap,
    Node,
    RMPTree,
    SphereDistanceMap,
    TranslationMap,
    Weight,
)
from policies.rmp_policy import RMPPolicy
from policies.tasks.point2d import (
    ACTION_BOUND,
    ATTRACTOR,
    OBS_KEYS,
    aux_spec,
    expert_weights,
    learner_weights,
    obs_adapter,
)

__all__ = ["fused_expert", "plain_tree", "unrolled_policy", "unrolled_tree"]


def unrolled_tree(num_obstacles: int, weights: dict[str, Weight]) -> RMPTree:
    """The 2-D tree with K obstacle edges ``"obstacle{k}"`` (``weights["obstacle{k}"]`` each)."""
    root = Node("root", 2)
    root.add(
        Node("attractor", 2, GoalAttractor(2, **ATTRACTOR)),
        TranslationMap(2, "goal"),
        weight=weights["attractor"],
    )
    parent = root
    if num_obstacles > 1:
        parent = root.add(Node("obstacles", 2), IdentityMap(2), weight=weights["obstacles"])
    for k in range(num_obstacles):
        parent.add(
            Node(f"obstacle{k}", 1, CollisionAvoidance()),
            SphereDistanceMap(
                2, center_key=f"obstacle{k}_center", radius_key=f"obstacle{k}_radius"
            ),
            weight=weights[f"obstacle{k}"],
        )
    return RMPTree(root, aux_spec(num_obstacles))


def unrolled_policy(name: str, env_id: str, num_obstacles: int, seed: int = 0) -> RMPPolicy:
    """:func:`policies.tasks.point2d.point2d_policy` on the unrolled tree."""
    if name == "expert":
        weights = expert_weights(num_obstacles)
    elif name == "rmpfusion":
        weights = learner_weights(num_obstacles, seed)
    else:
        weights = {"attractor": ConstantWeight(1.0), "obstacles": ConstantWeight(1.0)}
        weights.update({f"obstacle{k}": ConstantWeight(1.0) for k in range(num_obstacles)})
    policy = RMPPolicy(
        unrolled_tree(num_obstacles, weights),
        obs_adapter,
        name=name,
        env_id=env_id,
        obs_keys=OBS_KEYS,
        config={} if name != "rmpfusion" else {"seed": seed},
    )
    policy.set_action_bounds((-ACTION_BOUND, -ACTION_BOUND), (ACTION_BOUND, ACTION_BOUND))
    return policy


def plain_tree() -> Callable[[dict[str, Tensor]], Tensor]:
    """The 2d2level RMPflow tree (attractor and two obstacle barriers, unit weights) written
    inline on the observation tensors, closed-form 2x2 solve; parameters read once from
    :mod:`policies.tasks.point2d`. Returns ``act(obs) -> qdd (B, 2)``."""
    at, ca = GoalAttractor(2, **ATTRACTOR), CollisionAvoidance()

    def act(obs: dict[str, Tensor]) -> Tensor:
        q, qd, o = obs["q"], obs["qd"], obs["obstacles"]
        x = q - obs["goal"]
        x2 = (x * x).sum(-1)
        beta = torch.exp(-x2 / (2 * at.sigma**2))
        w = (at.w_u - at.w_l) * beta + at.w_l
        gw = (-(at.w_u - at.w_l) / at.sigma**2) * beta[:, None] * x
        r = torch.sqrt(x2 + at.eps**2)
        v2 = (qd * qd).sum(-1)
        xi = (qd * gw).sum(-1, keepdim=True) * qd - 0.5 * v2[:, None] * gw
        f = -(at.gain * torch.tanh(at.alpha * r) / r)[:, None] * x - (at.eta * w)[:, None] * qd
        f = f - xi
        m00, m11, m01 = w, w, torch.zeros_like(w)
        for k in range(2):
            s = o[:, k, 2]
            e = q - o[:, k, :2]
            n = e.norm(dim=-1)
            u = e / n[:, None]
            d = n / s - 1.0
            J = u / s[:, None]
            dd = (J * qd).sum(-1)
            uv = (u * qd).sum(-1)
            curv = (v2 - uv * uv) / n / s
            wd = d ** (-4.0)
            dw = -4.0 * wd / d
            vm = torch.clamp(dd, max=0.0)
            uu = ca.epsilon + vm * dd
            g = wd * uu
            m = g + dd * wd * vm
            fo = -(ca.alpha * wd * dw) - ca.eta * g * dd - 0.5 * dd * dd * uu * dw
            f = f + J * (fo - m * curv)[:, None]
            m00 = m00 + m * J[:, 0] * J[:, 0]
            m11 = m11 + m * J[:, 1] * J[:, 1]
            m01 = m01 + m * J[:, 0] * J[:, 1]
        det = m00 * m11 - m01 * m01
        return torch.stack(
            ((m11 * f[:, 0] - m01 * f[:, 1]) / det, (m00 * f[:, 1] - m01 * f[:, 0]) / det), -1
        )

    return act


def fused_expert() -> Callable[[dict[str, Tensor]], Tensor]:
    """The 2d2level expert's action written inline on ``(B,)`` columns, hand-fused: the same
    math as the policy (the weighted attractor, the weighted all-obstacle node over two weighted
    barriers, the ``h`` terms of pullback*, the closed-form 2x2 solve without the singular
    guard), parameters read once from :mod:`policies.tasks.point2d`. Returns
    ``act(obs) -> qdd (B, 2)``."""
    at, ca, ew = GoalAttractor(2, **ATTRACTOR), CollisionAvoidance(), expert_weights(2)
    wa, wo, wks = ew["attractor"], ew["obstacles"], [ew["obstacle0"], ew["obstacle1"]]
    dwu = at.w_u - at.w_l

    def act(obs: dict[str, Tensor]) -> Tensor:
        q0, q1 = obs["q"].unbind(1)
        v0, v1 = obs["qd"].unbind(1)
        g0, g1 = obs["goal"].unbind(1)
        x0, x1 = q0 - g0, q1 - g1  # attractor space, and every weight's offset from the goal
        x2, v2, vx = x0 * x0 + x1 * x1, v0 * v0 + v1 * v1, v0 * x0 + v1 * x1
        # attractor leaf: f_a = cx x + cv v, G_a = M_a = w_g I, L_a = 1/2 w_g |v|^2 - Phi
        beta = torch.exp(x2 * (-0.5 / at.sigma**2))
        w_g = beta * dwu + at.w_l
        r = torch.sqrt(x2 + at.eps**2)
        z = at.alpha * r
        phi = (z + softplus(-2.0 * z) - math.log(2.0)) * (at.gain / at.alpha)
        cb = beta * (-dwu / at.sigma**2)
        cx = 0.5 * cb * v2 - at.gain * torch.tanh(z) / r
        cv = -at.eta * w_g - cb * vx
        L_a = 0.5 * w_g * v2 - phi
        # its edge, w_a = base + amp exp(-|x|^2 / 2 l^2), grad w_a = s_a x:
        # f = w_a f_a + L_a grad w_a - (v . grad w_a) G_a v,  M = w_a w_g I
        ga = torch.exp(x2 * (-0.5 / wa.length**2))
        w_a = wa.base + wa.amp * ga
        s_a = ga * (-wa.amp / wa.length**2)
        kx, kv = w_a * cx + L_a * s_a, w_a * cv - s_a * vx * w_g
        f0, f1, m = kx * x0 + kv * v0, kx * x1 + kv * v1, w_a * w_g
        # the all-obstacle node: both barriers through d = |q - c| / r - 1, J = e^T / (n r)
        fo0 = fo1 = m00 = m01 = m11 = gv0 = gv1 = L_o = 0.0
        for k, wk_ in enumerate(wks):
            c0, c1, rad = obs["obstacles"][:, k].unbind(1)
            e0, e1 = q0 - c0, q1 - c1
            n = torch.sqrt(e0 * e0 + e1 * e1)
            inv = 1.0 / (n * rad)
            j0, j1 = e0 * inv, e1 * inv
            d = n / rad - 1.0
            yd, ev = j0 * v0 + j1 * v1, e0 * v0 + e1 * v1
            curv = (v2 - ev * ev / (n * n)) * inv  # Jdot v
            w = d**-4.0
            vm = torch.clamp(yd, max=0.0)
            u = vm * yd + ca.epsilon
            g, vv = w * u, yd * yd
            f = (4.0 * w / d) * (ca.alpha * w + 0.5 * vv * u)
            M = w * (u + vm * yd)
            L = 0.5 * g * vv - 0.5 * ca.alpha * w * w
            gk = torch.exp((rad - n) / wk_.length)
            wk = wk_.base + wk_.amp * gk
            sk = (-wk_.amp / wk_.length) * gk / n  # grad w_k = sk e
            a = wk * (f - M * curv) - sk * ev * g * yd
            fo0, fo1 = fo0 + j0 * a + sk * e0 * L, fo1 + j1 * a + sk * e1 * L
            wm, wgy = wk * M, wk * g * yd  # G_o v = sum_k w_k g_k (j_k . v) j_k
            m00, m01, m11 = m00 + wm * j0 * j0, m01 + wm * j0 * j1, m11 + wm * j1 * j1
            gv0, gv1 = gv0 + wgy * j0, gv1 + wgy * j1
            L_o = L_o + wk * L
        go = torch.exp(x2 * (-0.5 / wo.length**2))
        w_o = wo.base + wo.amp * go
        s_o = go * (-wo.amp / wo.length**2)  # grad w_o = s_o x
        sv = s_o * vx
        F0 = f0 + w_o * fo0 + L_o * s_o * x0 - sv * gv0
        F1 = f1 + w_o * fo1 + L_o * s_o * x1 - sv * gv1
        a00, a01, a11 = m + w_o * m00, w_o * m01, m + w_o * m11
        det = a00 * a11 - a01 * a01
        return torch.stack(((a11 * F0 - a01 * F1) / det, (a00 * F1 - a01 * F0) / det), -1)

    return act
