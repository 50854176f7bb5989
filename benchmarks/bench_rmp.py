"""Throughput and latency of the RMP core on a 2d2level-shaped RMP-tree* (a script, not a test).

The tree: root (2-D) -> attractor (TranslationMap to the goal + GoalAttractor), root -> all-obstacle
node (IdentityMap) -> two obstacle leaves (SphereDistanceMap with aux centre/radius +
CollisionAvoidance), every one of these edges weighted by an MLPWeight (tanh, hidden 16x16) of
x, the goal and the two obstacle distances, plus an IdentityMetric on the root.

Baseline: the same tree without weights (RMPflow: attractor + 2 obstacles + identity metric),
hand-written inline in batched torch with a closed-form 2x2 solve.

Prints median states/s (>= 7 timed repeats after warm-up, ``time.perf_counter``) for batch 1,
100 and 10,000 in float32 and float64, under ``torch.inference_mode`` and with grad enabled, the
median single-state latency, and a training step (MSE on qdd at batch 200, backward, RMSprop).

Usage::

    python -m benchmarks.bench_rmp [--threads 1] [--repeats 15] [--profile]

Targets: batch 10,000 >= 3M states/s (float32), one state <= 300 us, a training step at batch
200 <= 3 ms.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from policies.rmp import (
    CollisionAvoidance,
    Features,
    GoalAttractor,
    IdentityMap,
    IdentityMetric,
    MLPWeight,
    Node,
    RMPTree,
    SphereDistanceMap,
    TranslationMap,
)

AUX_SPEC = {"goal": (2,), "c1": (2,), "r1": (), "c2": (2,), "r2": ()}
AUX_SIZES = {"goal": 2, "c1": 2, "r1": 1, "c2": 2, "r2": 1}


def build_tree(seed: int = 0, hidden=(16, 16)) -> RMPTree:
    """The 2d2level-shaped tree with four MLP weights."""
    g = torch.Generator().manual_seed(seed)

    def weight():
        feats = Features(
            2,
            aux_keys=["goal"],
            distances=[("c1", "r1", None), ("c2", "r2", None)],
            aux_sizes=AUX_SIZES,
        )
        return MLPWeight(feats, hidden=hidden, generator=g)

    root = Node("root", 2)
    root.add(Node("attractor", 2, GoalAttractor(2)), TranslationMap(2, "goal"), weight=weight())
    obs = root.add(Node("obstacles", 2), IdentityMap(2), weight=weight())
    for i in (1, 2):
        obs.add(
            Node(f"obstacle{i}", 1, CollisionAvoidance()),
            SphereDistanceMap(2, center_key=f"c{i}", radius_key=f"r{i}"),
            weight=weight(),
        )
    root.add(Node("identity", 2, IdentityMetric(2)), IdentityMap(2))
    return RMPTree(root, AUX_SPEC)


def make_states(B: int, dtype: torch.dtype, seed: int = 0):
    """States outside both obstacles (clearance >= 0.3 normalised)."""
    g = torch.Generator().manual_seed(seed)
    ang = torch.rand(B, generator=g, dtype=torch.float64) * 6.283
    rad = 1.0 + torch.rand(B, generator=g, dtype=torch.float64) * 2.0
    q = torch.stack([rad * torch.cos(ang), rad * torch.sin(ang)], -1)
    qd = torch.randn(B, 2, generator=g, dtype=torch.float64)
    aux = {
        "goal": torch.tensor([-3.0, 3.0], dtype=torch.float64).expand(B, 2).clone(),
        "c1": torch.zeros(B, 2, dtype=torch.float64),
        "r1": torch.full((B,), 0.6, dtype=torch.float64),
        "c2": torch.tensor([4.0, 4.0], dtype=torch.float64).expand(B, 2).clone(),
        "r2": torch.full((B,), 0.5, dtype=torch.float64),
    }
    return q.to(dtype), qd.to(dtype), {k: v.to(dtype) for k, v in aux.items()}


# ---------------------------------------------------------------------------- baseline


def baseline_rmpflow(
    q,
    qd,
    aux,
    *,
    gain=10.0,
    alpha=1.0,
    eta=2.0,
    w_u=10.0,
    w_l=1.0,
    sigma=1.0,
    eps=1e-6,
    c_eps=0.2,
    c_alpha=1e-5,
    c_eta=0.0,
    scale=1e-2,
):
    """RMPflow on the same tree, unit weights, written inline (GoalAttractor/CollisionAvoidance
    defaults). Returns qdd ``(B, 2)``."""
    x = q - aux["goal"]
    x2 = (x * x).sum(-1)
    beta = torch.exp(-x2 / (2 * sigma**2))
    w = (w_u - w_l) * beta + w_l
    gw = (-(w_u - w_l) / sigma**2) * beta[:, None] * x
    r = torch.sqrt(x2 + eps**2)
    v2 = (qd * qd).sum(-1)
    xi = (qd * gw).sum(-1, keepdim=True) * qd - 0.5 * v2[:, None] * gw
    f = -(gain * torch.tanh(alpha * r) / r)[:, None] * x - (eta * w)[:, None] * qd - xi
    m00 = w + scale
    m11 = w + scale
    m01 = torch.zeros_like(w)
    for c_key, r_key in (("c1", "r1"), ("c2", "r2")):
        s = aux[r_key]
        e = q - aux[c_key]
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
        uu = c_eps + vm * dd
        g = wd * uu
        m = g + dd * wd * vm
        fo = -(c_alpha * wd * dw) - c_eta * g * dd - 0.5 * dd * dd * uu * dw
        f = f + J * (fo - m * curv)[:, None]
        m00 = m00 + m * J[:, 0] * J[:, 0]
        m11 = m11 + m * J[:, 1] * J[:, 1]
        m01 = m01 + m * J[:, 0] * J[:, 1]
    det = m00 * m11 - m01 * m01
    return torch.stack(
        ((m11 * f[:, 0] - m01 * f[:, 1]) / det, (m00 * f[:, 1] - m01 * f[:, 0]) / det), -1
    )


# ---------------------------------------------------------------------------- timing


def median_time(
    fn: Callable[[], object], repeats: int, warmup: int = 3, min_time: float = 0.0
) -> float:
    """Median wall time of ``fn`` in seconds over ``repeats`` runs after ``warmup`` runs.

    For fast calls each timed sample loops ``fn`` until ``min_time`` has passed and divides.
    """
    for _ in range(warmup):
        fn()
    inner = 1
    if min_time > 0:
        t0 = time.perf_counter()
        fn()
        one = max(time.perf_counter() - t0, 1e-7)
        inner = max(1, int(min_time / one))
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        samples.append((time.perf_counter() - t0) / inner)
    return statistics.median(samples)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    ap.add_argument("--repeats", type=int, default=9, help="timed repeats per figure (>= 7)")
    ap.add_argument("--profile", action="store_true", help="print a torch.profiler table too")
    args = ap.parse_args(argv)
    repeats = max(7, args.repeats)
    torch.set_num_threads(args.threads)
    print(
        f"torch {torch.__version__}, threads {torch.get_num_threads()}, repeats {repeats} (median)"
    )

    tree32 = build_tree()
    tree64 = build_tree().double()
    n_params = sum(p.numel() for p in tree32.parameters())
    print(f"tree: 2d2level shape, 4 MLPWeights (hidden 16x16, tanh), {n_params} parameters\n")

    rows = []
    for dtype, tree in ((torch.float32, tree32), (torch.float64, tree64)):
        for B in (1, 100, 10_000):
            q, qd, aux = make_states(B, dtype)
            min_t = 0.05 if B < 10_000 else 0.0

            def ours_inf(tree=tree, q=q, qd=qd, aux=aux):
                with torch.inference_mode():
                    return tree(q, qd, aux).qdd

            def ours_grad(tree=tree, q=q, qd=qd, aux=aux):
                return tree(q, qd, aux).qdd

            def base(q=q, qd=qd, aux=aux):
                with torch.inference_mode():
                    return baseline_rmpflow(q, qd, aux)

            t_inf = median_time(ours_inf, repeats, min_time=min_t)
            t_grad = median_time(ours_grad, repeats, min_time=min_t)
            t_base = median_time(base, repeats, min_time=min_t)
            rows.append(
                (str(dtype).split(".")[1], B, B / t_inf, B / t_grad, B / t_base, t_inf / t_base)
            )

    print(
        f"{'dtype':8} {'batch':>7} {'ours inference':>16} {'ours grad-on':>14} {'baseline':>12} {'ours/base time':>15}"
    )
    print(f"{'':8} {'':>7} {'states/s':>16} {'states/s':>14} {'states/s':>12} {'':>15}")
    for dt, B, a, b, c, ratio in rows:
        print(f"{dt:8} {B:7d} {a:16,.0f} {b:14,.0f} {c:12,.0f} {ratio:15.1f}x")

    # single-state latency (float32, inference mode)
    q1, qd1, aux1 = make_states(1, torch.float32)

    def one():
        with torch.inference_mode():
            return tree32(q1, qd1, aux1).qdd

    def one_base():
        with torch.inference_mode():
            return baseline_rmpflow(q1, qd1, aux1)

    lat = median_time(one, repeats, min_time=0.05) * 1e6
    lat_b = median_time(one_base, repeats, min_time=0.05) * 1e6

    # training step at batch 200 (float32)
    qb, qdb, auxb = make_states(200, torch.float32, seed=1)
    target = torch.randn(200, 2, generator=torch.Generator().manual_seed(2))
    tree_t = build_tree(seed=3)
    opt = torch.optim.RMSprop(tree_t.parameters(), lr=1e-3)

    def step():
        opt.zero_grad(set_to_none=True)
        loss = ((tree_t(qb, qdb, auxb).qdd - target) ** 2).mean()
        loss.backward()
        opt.step()

    t_step = median_time(step, repeats, min_time=0.1) * 1e3

    best32 = rows[2][2]
    print()
    print(
        f"single-state latency (float32, inference): {lat:8.1f} us   (baseline {lat_b:.1f} us; target <= 300 us)"
    )
    print(f"training step, batch 200 (float32, RMSprop): {t_step:6.2f} ms   (target <= 3 ms)")
    print(
        f"batch 10,000 float32 inference: {best32 / 1e6:.2f} M states/s   (target >= 3 M states/s)"
    )
    ok = [best32 >= 3e6, lat <= 300, t_step <= 3.0]
    print("targets met:", dict(zip(("throughput", "latency", "train step"), ok, strict=True)))

    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        for B in (1, 10_000):
            q, qd, aux = make_states(B, torch.float32)
            with torch.inference_mode(), profile(activities=[ProfilerActivity.CPU]) as prof:
                for _ in range(20 if B == 1 else 5):
                    tree32(q, qd, aux)
            print(f"\nprofile, batch {B}, float32 inference (self CPU time):")
            print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12))


if __name__ == "__main__":
    main()
