"""What a dims-first RMP core buys the 2-D trees: ``python -m tools.studies.dims_first_core``.

A small RMP core in the layout that ``docs/design/core-layout.md`` describes: states ``(n, B)``,
Jacobians ``(m, n, B)``, matrices ``(n, n, B)``, scalars ``(B,)``, and a stacked group's values
``(..., N, B)`` on rows ``i * B + b``. It has the shape of :mod:`policies.rmp`: leaves, maps and
weights as objects; generic pushforward, pullback* (identity and general edges, weights, ``h``
terms), group pullback* and the guarded 2x2 resolve; and a recursive tree. It is built here for
the 2d2level expert only. Each call pays what the library's does: the observation adapter and
the tree's input checks, the copies into the layout and a contiguous action.

It prints the largest difference from the expert policy's action (float64, relative to
``|a| + 1``). Then it prints, timed in turns in one process (one torch thread, float32), the
speed of the policy, of this core and of the hand-fused expert
(:func:`tests.point2d_reference.fused_expert`) over the plain RMPflow tree at batch 10,000, and
their time over the plain tree for one state.

Usage::

    python -m tools.studies.dims_first_core [--repeats 9]
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

import torch
from torch import Tensor
from torch.nn.functional import softplus

from policies.rmp import CollisionAvoidance, GoalAttractor
from policies.rmp.algebra import scalar as k
from policies.tasks.point2d import ATTRACTOR, expert_weights, obs_adapter

IDENTITY = "identity"  # a map's Jacobian marker: J = I
DTYPES = (torch.float32, torch.float64)


@dataclass(frozen=True)
class RMP:
    """``f (n, B)``, ``M, G (n, n, B)`` (``G`` may be ``None``), ``L, V, Phi (B,)``."""

    f: Tensor
    M: Tensor
    G: Tensor | None
    L: Tensor
    V: Tensor
    Phi: Tensor


def mv(A: Tensor, v: Tensor) -> Tensor:
    """``(m, n, B), (n, B) -> (m, B)``."""
    return (A * v.unsqueeze(0)).sum(1)


def mm(A: Tensor, C: Tensor) -> Tensor:
    """``(m, k, B), (k, n, B) -> (m, n, B)``."""
    return (A.unsqueeze(2) * C.unsqueeze(0)).sum(1)


_EYE: dict[tuple, Tensor] = {}


def eye(n: int, x: Tensor) -> Tensor:
    """``I`` as ``(n, n, 1)`` in ``x``'s dtype (cached)."""
    key = (n, x.dtype, x.device)
    if key not in _EYE:
        _EYE[key] = torch.eye(n, dtype=x.dtype, device=x.device).unsqueeze(-1)
    return _EYE[key]


class Attractor:
    """:class:`policies.rmp.GoalAttractor` on ``x (n, B)``."""

    def __init__(self, leaf: GoalAttractor):
        self.p = leaf

    def evaluate(self, x: Tensor, xd: Tensor, aux: dict) -> RMP:
        p = self.p
        x2 = (x * x).sum(0)
        beta = torch.exp(x2 * k(-0.5 / p.sigma**2, x))
        w = beta * k(p.w_u - p.w_l, x) + k(p.w_l, x)
        r = torch.sqrt(x2 + k(p.eps**2, x))
        z = k(p.alpha, x) * r
        Phi = (z + softplus(k(-2.0, x) * z) - k(math.log(2.0), x)) * k(p.gain / p.alpha, x)
        v2 = (xd * xd).sum(0)
        cb = beta * k(-(p.w_u - p.w_l) / p.sigma**2, x)
        cx = (k(0.5, x) * cb) * v2 - k(p.gain, x) * torch.tanh(z) / r
        cv = k(-p.eta, x) * w - cb * (xd * x).sum(0)
        G = eye(x.shape[0], x) * w
        ke = k(0.5, x) * w * v2
        return RMP(cx * x + cv * xd, G, G, ke - Phi, ke + Phi, Phi)


class Barrier:
    """:class:`policies.rmp.CollisionAvoidance` on rows ``x (1, R)``."""

    def __init__(self, leaf: CollisionAvoidance):
        self.p = leaf

    def evaluate(self, x: Tensor, xd: Tensor, aux: dict) -> RMP:
        p, d, v = self.p, x[0], xd[0]
        w = d ** (-p.power)
        vm = torch.clamp(v, max=0.0)
        vmv = vm * v
        u = vmv + k(p.epsilon, d)
        g = w * u
        Phi = k(0.5 * p.alpha, d) * w * w
        vv = v * v
        f = (k(p.power, d) * w / d) * torch.addcmul(k(p.alpha, d) * w, vv, u, value=0.5)
        ke = k(0.5, d) * g * vv
        M = (w * (u + vmv)).view(1, 1, -1)
        return RMP(f.unsqueeze(0), M, g.view(1, 1, -1), ke - Phi, ke + Phi, Phi)


class Translation:
    """``y = x - goal``, ``J = I``, no curvature."""

    def __call__(self, x: Tensor, xd: Tensor, aux: dict):
        return x - aux["goal"], IDENTITY, None


class Identity:
    """``y = x``."""

    def __call__(self, x: Tensor, xd: Tensor, aux: dict):
        return x, IDENTITY, None


class SphereDistances:
    """N sphere distances ``|x - c_i| / r_i - 1`` at once, from ``centers (n, N, B)`` and
    ``radii (N, B)``: ``y (1, N, B)``, ``J (1, n, N, B)``, curvature ``(1, N, B)``."""

    def __call__(self, x: Tensor, xd: Tensor, aux: dict):
        c, r = aux["centers"], aux["radii"]
        e = x.unsqueeze(1) - c
        n = torch.sqrt((e * e).sum(0))
        inv = 1.0 / (n * r)
        ev = (e * xd.unsqueeze(1)).sum(0)
        curv = ((xd * xd).sum(0) - ev * ev / (n * n)) * inv
        return (n / r - 1.0).unsqueeze(0), (e * inv).unsqueeze(0), curv.unsqueeze(0)


class GoalWeight:
    """:class:`policies.tasks.point2d.GoalProximityWeight`: ``(B,)``, gradient ``(n, B)``."""

    def __init__(self, w):
        self.base, self.amp, self.length = w.base, w.amp, w.length

    def value_and_grad(self, x: Tensor, aux: dict):
        e = x - aux["goal"]
        g = torch.exp((e * e).sum(0) * k(-0.5 / self.length**2, x))
        w = k(self.base, x) + k(self.amp, x) * g
        return w, k(-self.amp / self.length**2, x) * g * e


class ObstacleWeights:
    """:class:`policies.tasks.point2d.ObstacleProximityGroupWeight`: ``(N, B)``, ``(n, N, B)``."""

    def __init__(self, ws):
        self.bases = {d: torch.tensor([w.base for w in ws], dtype=d).unsqueeze(-1) for d in DTYPES}
        self.amp, self.length = ws[0].amp, ws[0].length

    def value_and_grad(self, x: Tensor, aux: dict):
        e = x.unsqueeze(1) - aux["centers"]
        n = torch.sqrt((e * e).sum(0))
        g = torch.exp((aux["radii"] - n) * k(1.0 / self.length, x))
        w = self.bases[x.dtype] + k(self.amp, x) * g
        return w, (k(-self.amp / self.length, x) * g / n) * e


def pullback(terms, xd: Tensor, metrics: bool) -> RMP:
    """pullback* of ``(rmp, J, curvature, w, grad w)`` terms (paper Eq. 5)."""
    f = M = G = L = V = Phi = None
    for r, J, c, w, gw in terms:
        a = r.f if c is None else r.f - mv(r.M, c)
        if J is IDENTITY:
            f_i, M_i, G_i = a, r.M, r.G
        else:
            JT = J.transpose(0, 1)
            f_i, M_i = mv(JT, a), mm(JT, mm(r.M, J))
            G_i = M_i if r.G is r.M else mm(JT, mm(r.G, J))
        L_i, V_i, Phi_i = r.L, r.V, r.Phi
        if w is not None:
            h = None if gw is None else L_i * gw - (xd * gw).sum(0) * mv(G_i, xd)
            f_i, M_i = w * f_i, w * M_i
            G_i = M_i if G_i is r.M or not metrics else w * G_i
            f_i = f_i if h is None else f_i + h
            L_i, V_i, Phi_i = w * L_i, w * V_i, w * Phi_i
        if f is None:
            f, M, G, L, V, Phi = f_i, M_i, G_i, L_i, V_i, Phi_i
        else:
            same = G is M and G_i is M_i
            f, M, L, V, Phi = f + f_i, M + M_i, L + L_i, V + V_i, Phi + Phi_i
            G = M if same else (G + G_i if metrics else None)
    return RMP(f, M, G if metrics else None, L, V, Phi)


def pullback_group(r: RMP, J: Tensor, c: Tensor, yd: Tensor, xd: Tensor, w, gw) -> RMP:
    """pullback* of N 1-D copies on rows ``(1, N*B)``: ``J (1, n, N, B)``, ``c, yd (1, N, B)``,
    ``w (N, B)``, ``grad w (n, N, B)``."""
    N, B = J.shape[2], J.shape[3]
    f, Ms, Gs = r.f.view(N, B), r.M.view(N, B), r.G.view(N, B)
    L = r.L.view(N, B)
    a = w * (f - Ms * c[0]) - (gw * xd.unsqueeze(1)).sum(0) * Gs * yd[0]
    j = J[0]
    jj = j.unsqueeze(1) * j.unsqueeze(0)  # (n, n, N, B)
    return RMP(
        f=(j * a).sum(1) + (gw * L).sum(1),
        M=(jj * (w * Ms)).sum(2),
        G=(jj * (w * Gs)).sum(2),
        L=(w * L).sum(0),
        V=(w * r.V.view(N, B)).sum(0),
        Phi=(w * r.Phi.view(N, B)).sum(0),
    )


def add(a: RMP, b: RMP) -> RMP:
    G = None if a.G is None else a.G + b.G
    return RMP(a.f + b.f, a.M + b.M, G, a.L + b.L, a.V + b.V, a.Phi + b.Phi)


def solve_2x2(M: Tensor, f: Tensor) -> Tensor:
    """:func:`policies.rmp.resolve` for ``n = 2`` (with its singular guard) on ``(2, 2, B)``."""
    a, b, c, d = M[0, 0], M[0, 1], M[1, 0], M[1, 1]
    ad, bc = a * d, b * c
    det = ad - bc
    tiny = torch.finfo(M.dtype).tiny
    rcond = max(1e-12, 20 * torch.finfo(M.dtype).eps)
    ok = det.abs() > k(rcond, M) * torch.maximum(ad.abs(), bc.abs()).clamp_min(tiny)
    nrm2 = (M * M).sum((0, 1))
    den = torch.where(ok, det, torch.where(nrm2 > k(tiny, M), nrm2, k(1.0, M)))
    x0 = torch.where(ok, d * f[0] - b * f[1], a * f[0] + c * f[1]) / den
    x1 = torch.where(ok, a * f[1] - c * f[0], b * f[0] + d * f[1]) / den
    return torch.stack((x0, x1), 0)


class Node:
    def __init__(self, leaf=None):
        self.leaf, self.edges, self.groups = leaf, [], []


class ExpertTree:
    """The 2d2level expert tree (:func:`policies.tasks.point2d.build_tree`) in this core."""

    def __init__(self):
        from policies import make_policy

        ew = expert_weights(2)
        self.root = Node()
        attractor = Node(Attractor(GoalAttractor(2, **ATTRACTOR)))
        self.root.edges.append((attractor, Translation(), GoalWeight(ew["attractor"])))
        obstacles = Node()
        self.root.edges.append((obstacles, Identity(), GoalWeight(ew["obstacles"])))
        weights = ObstacleWeights([ew["obstacle0"], ew["obstacle1"]])
        obstacles.groups.append((Node(Barrier(CollisionAvoidance())), SphereDistances(), weights))
        self.checks = make_policy("expert", "rmp_envs/2d2level-v0").tree.check_inputs

    def _eval(self, node: Node, x: Tensor, xd: Tensor, aux: dict, metrics: bool) -> RMP:
        if node.leaf is not None:
            return node.leaf.evaluate(x, xd, aux)
        terms = []
        for child, task_map, weight in node.edges:
            y, J, c = task_map(x, xd, aux)
            yd = xd if J is IDENTITY else mv(J, xd)
            terms.append(
                (self._eval(child, y, yd, aux, True), J, c, *weight.value_and_grad(x, aux))
            )
        out = pullback(terms, xd, metrics) if terms else None
        for child, group_map, weight in node.groups:
            y, J, c = group_map(x, xd, aux)
            yd = (J * xd.view(1, -1, 1, xd.shape[-1])).sum(1)  # (1, N, B)
            rows = self._eval(child, y.flatten(1), yd.flatten(1), aux, True)
            part = pullback_group(rows, J, c, yd, xd, *weight.value_and_grad(x, aux))
            out = part if out is None else add(out, part)
        return out

    def act(self, obs: dict[str, Tensor]) -> Tensor:
        """qdd ``(B, 2)`` (contiguous) for batch-first observation tensors."""
        self.checks(*obs_adapter(obs))
        o = obs["obstacles"]
        aux = {
            "goal": torch.stack(obs["goal"].unbind(1)),
            "centers": o[..., :2].permute(2, 1, 0).contiguous(),
            "radii": o[..., 2].t().contiguous(),
        }
        q, qd = torch.stack(obs["q"].unbind(1)), torch.stack(obs["qd"].unbind(1))
        r = self._eval(self.root, q, qd, aux, False)
        return solve_2x2(r.M, r.f).t().contiguous()


def main(argv: list[str] | None = None) -> None:
    from policies import make_policy
    from tests.point2d_reference import fused_expert, plain_tree
    from tools.perf.bench_rmp import ENV_ID, make_obs
    from tools.perf.timing import interleaved_medians

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=9)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    tree, pol = ExpertTree(), make_policy("expert", ENV_ID)
    with torch.inference_mode():
        obs = make_obs(3_000, torch.float64)
        a, b = pol.double().act(obs), tree.act(obs)
        print(
            f"largest difference from the policy (float64): {((a - b).abs() / (a.abs() + 1)).max():.1e}"
        )
        pol.float()
        plain, fused = plain_tree(), fused_expert()
        big, one = make_obs(10_000), make_obs(1, seed=1)
        for label, o, kw in (
            ("batch 10,000, speed over", big, {}),
            ("one state, time over", one, {"min_time": 0.05}),
        ):
            fns = {
                "policy": pol.act,
                "dims-first core": tree.act,
                "hand-fused": fused,
                "plain": plain,
            }
            t = interleaved_medians(
                {n: (lambda f=f, o=o: f(o)) for n, f in fns.items()}, args.repeats, **kw
            )
            for n in ("policy", "dims-first core", "hand-fused"):
                r = t["plain"] / t[n] if not kw else t[n] / t["plain"]
                print(f"2d2level {label} the plain tree: {n:<16} {r:5.2f}x")


if __name__ == "__main__":
    main()
