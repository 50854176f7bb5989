"""Random RMP-tree* builders shared by the core tests (not a test module)."""

from __future__ import annotations

import torch

from policies.rmp import (
    AutodiffMap,
    CollisionAvoidance,
    Damper,
    Features,
    FunctionalGDSLeaf,
    GoalAttractor,
    IdentityMap,
    IdentityMetric,
    MLPWeight,
    ModuleWeight,
    Node,
    RMPTree,
    SphereDistanceMap,
    TranslationMap,
)

AUX_SPEC = {"goal": (2,), "center": (2,), "radius": ()}


def velocity_metric_leaf(dim: int) -> FunctionalGDSLeaf:
    """A generic GDS leaf with a metric that depends on position and velocity."""

    def metric(x, xd, aux):
        s = (
            1.0
            + 0.3 * torch.tanh(x).pow(2).sum(-1)
            + 0.2 * (xd * xd).sum(-1).sqrt().clamp_min(1e-9) ** 2
        )
        A = torch.eye(dim, dtype=x.dtype).expand(x.shape[0], dim, dim)
        outer = 0.1 * torch.tanh(xd).unsqueeze(-1) * torch.tanh(xd).unsqueeze(-2)
        return s[:, None, None] * A + outer

    def damping(x, xd, aux):
        return (0.5 + 0.1 * torch.sigmoid(x.sum(-1)))[:, None, None] * torch.eye(dim, dtype=x.dtype)

    def potential(x, aux):
        return (torch.cosh(0.5 * x) - 1.0).sum(-1) * 2.0

    return FunctionalGDSLeaf(dim, metric, damping, potential)


def _nonlinear_map(in_dim: int, out_dim: int, seed: int) -> AutodiffMap:
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(out_dim, in_dim, generator=g, dtype=torch.float64) * 0.7
    b = torch.randn(out_dim, generator=g, dtype=torch.float64) * 0.3

    def fn(x, aux):
        return torch.tanh(A.to(x) @ x + b.to(x)) + 0.3 * (A.to(x) @ x) ** 2 * 0.1 + x.sum() * 0.05

    return AutodiffMap(fn, in_dim, out_dim)


def _positive_distance_map(in_dim: int, seed: int) -> AutodiffMap:
    """A 1-D map that stays in (0.3, inf): a barrier leaf below it never sees d <= 0."""
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(in_dim, generator=g, dtype=torch.float64)

    def fn(x, aux):
        return (torch.nn.functional.softplus(a.to(x) @ x) + 0.3).reshape(1)

    return AutodiffMap(fn, in_dim, 1)


def _weight(dim: int, seed: int, kind: int):
    g = torch.Generator().manual_seed(seed)
    feats = Features(dim, aux_keys=["goal"], aux_sizes={"goal": 2})
    if kind == 0:
        return MLPWeight(feats, hidden=(8, 8), generator=g, floor=0.05)
    torch.manual_seed(seed)
    net = torch.nn.Sequential(
        torch.nn.Linear(feats.size, 6), torch.nn.Softplus(), torch.nn.Linear(6, 1)
    )
    return ModuleWeight(net, feats, floor=0.05)


def random_tree(depth: int, seed: int, *, branching: int = 2, root_dim: int = 2) -> RMPTree:
    """A random RMP-tree* of the given depth with nonlinear maps, velocity-dependent leaves and
    random positive weight networks on every edge below the root's native RMPs."""
    rng = torch.Generator().manual_seed(seed)
    counter = [0]

    def name(p):
        counter[0] += 1
        return f"{p}{counter[0]}"

    def build(node: Node, level: int):
        dim = node.dim
        for b in range(branching):
            s = int(torch.randint(0, 10_000, (1,), generator=rng))
            if level == depth:
                kind = (b + level + seed) % 3
                if kind == 0 and dim == 2:
                    child = Node(name("att"), 2, GoalAttractor(2, gain=3.0, eta=0.7))
                    m = TranslationMap(2, "goal")
                elif kind == 1:
                    child = Node(
                        name("bar"), 1, CollisionAvoidance(epsilon=0.3, alpha=1e-2, eta=0.4)
                    )
                    m = _positive_distance_map(dim, s)
                else:
                    child = Node(name("gds"), dim, velocity_metric_leaf(dim))
                    m = _nonlinear_map(dim, dim, s)
            else:
                cdim = 2 if b % 2 == 0 else 3
                child = Node(name("n"), cdim)
                m = _nonlinear_map(dim, cdim, s)
                build(child, level + 1)
            node.add(child, m, weight=_weight(dim, s, (b + level) % 2))

    root = Node("root", root_dim)
    build(root, 1)
    root.add(
        Node("damper", root_dim, Damper(root_dim, gain=0.2, metric=0.05)), IdentityMap(root_dim)
    )
    root.add(Node("identity", root_dim, IdentityMetric(root_dim, scale=0.1)), IdentityMap(root_dim))
    # an obstacle distance leaf on the root (closed-form map), always present
    root.add(
        Node("obstacle", 1, CollisionAvoidance(alpha=1e-3, eta=0.2)),
        SphereDistanceMap(root_dim, center_key="center", radius_key="radius"),
        weight=_weight(root_dim, seed + 7, 0),
    )
    return RMPTree(root, AUX_SPEC)


def random_state(seed: int, batch: int = 6, dtype=torch.float64):
    """States away from singularities: outside the unit obstacle at the origin (d >= 0.5)."""
    g = torch.Generator().manual_seed(seed)
    ang = torch.rand(batch, generator=g, dtype=dtype) * 6.283
    rad = 1.5 + torch.rand(batch, generator=g, dtype=dtype) * 2.0
    q = torch.stack([rad * torch.cos(ang), rad * torch.sin(ang)], -1)
    qd = torch.randn(batch, 2, generator=g, dtype=dtype)
    aux = {
        "goal": torch.randn(batch, 2, generator=g, dtype=dtype) * 2,
        "center": torch.zeros(batch, 2, dtype=dtype),
        "radius": torch.ones(batch, dtype=dtype),
    }
    return q, qd, aux


def energy_residual(tree, q, qd, aux):
    """Relative residual of dV/dt = -qd^T B qd, with dV/dt by autodiff along the resolved flow."""
    out = tree(q, qd, aux)
    gq, gqd = torch.func.grad(lambda a, b: tree(a, b, aux).V.sum(), argnums=(0, 1))(q, qd)
    dV = (gq * qd).sum(-1) + (gqd * out.qdd).sum(-1)
    rhs = -torch.einsum("bi,bij,bj->b", qd, out.B, qd)
    scale = rhs.abs() + (gq * qd).sum(-1).abs() + 1e-12
    return ((dV - rhs).abs() / scale).max().item()


# ---------------------------------------------------------------------------- trees with groups

GROUP_AUX_SPEC = {"goal": (2,), "center": (2,), "radius": ()}


def _copy_map_fn(in_dim: int, out_dim: int, seed: int):
    """``fn(x, off, scale)`` of one copy: a nonlinear map with per-copy offset and scale."""
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(out_dim, in_dim, generator=g, dtype=torch.float64) * 0.6

    def fn(x, off, scale):
        z = A.to(x) @ x
        return torch.tanh(z + off) * scale + 0.05 * z * z + 0.02 * x.sum()

    return fn


def _bar_fn(in_dim: int, seed: int):
    """``fn(x, shift)``: a 1-D map in (0.3, inf) with a per-copy shift."""
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(in_dim, generator=g, dtype=torch.float64)

    def fn(x, shift):
        return (torch.nn.functional.softplus(a.to(x) @ x + shift) + 0.3).reshape(1)

    return fn


def random_group_trees(seed: int):
    """A random tree with a (nested) stacked group, built grouped AND unrolled from ONE spec.

    Root (2-D) -> group "A" of N1 copies (dim 2 or 3, user autodiff map with per-copy offsets
    from N1 aux keys and per-copy constant scales; weight shared, stacked or per-copy) whose
    template has a velocity-dependent leaf, a goal attractor (2-D templates) and a nested group
    "A_bar" of N2 barrier copies (per-copy constant shifts, shared MLP weight); plus root-native
    damper, identity metric and an obstacle. Returns ``(grouped, unrolled, spec)``; ``spec`` has
    ``n1, n2, dim``, the aux keys of the offsets and the weight modules. Both trees share the
    weight modules, except a :class:`StackedMLPWeight` (copies of ``spec["stack_sources"]``).
    """
    from policies.rmp import (
        CopyWeights,
        PerCopyMap,
        SharedWeight,
        StackedMLPWeight,
    )

    rng = torch.Generator().manual_seed(seed)

    def rint(lo, hi):
        return int(torch.randint(lo, hi + 1, (1,), generator=rng))

    n1, n2 = rint(1, 3), rint(1, 3)
    cdim = 2 if rint(0, 1) == 0 else 3
    wkind = seed % 3
    off_keys = [f"off{i}" for i in range(n1)]
    spec_aux = dict(GROUP_AUX_SPEC, **{k: (cdim,) for k in off_keys})
    scales = 0.5 + torch.rand(n1, generator=rng, dtype=torch.float64)
    shifts = torch.randn(n2, generator=rng, dtype=torch.float64) * 0.5
    mfn = _copy_map_fn(2, cdim, seed)
    bfn = _bar_fn(cdim, seed + 1)
    leaf_map_fn = _nonlinear_map(cdim, cdim, seed + 2)
    # weights (modules shared by both constructions of the same seed: build them once per call)
    g = torch.Generator().manual_seed(seed + 3)
    feats2 = Features(
        2, aux_keys=["goal"], aux_sizes={"goal": 2}, distances=[("center", "radius", None)]
    )
    if wkind == 0:
        core = MLPWeight(feats2, hidden=(6, 6), generator=g, floor=0.05)
        per_copy_w = [core] * n1
        group_w = SharedWeight(core, n1)
    elif wkind == 1:
        per_copy_w = [MLPWeight(feats2, hidden=(6, 6), generator=g, floor=0.05) for _ in range(n1)]
        group_w = StackedMLPWeight.from_weights(per_copy_w)
    else:
        per_copy_w = [_weight(2, seed + 10 + i, 1) for i in range(n1)]
        group_w = CopyWeights(per_copy_w)
    bar_w = MLPWeight(Features(cdim), hidden=(5,), generator=g, floor=0.05)
    leaf_w = _weight(cdim, seed + 20, 0) if cdim == 2 else None
    obstacle_w = _weight(2, seed + 7, 0)

    def template(name: str, suffix: str, bar_maps, grouped: bool):
        node = Node(name, cdim)
        node.add(Node(f"{name}_gds", cdim, velocity_metric_leaf(cdim)), leaf_map_fn, weight=leaf_w)
        if cdim == 2:
            node.add(
                Node(f"{name}_att", 2, GoalAttractor(2, gain=2.0, eta=0.5)),
                TranslationMap(2, "goal"),
            )
        if grouped:
            node.add_group(
                Node(f"{name}_bar", 1, CollisionAvoidance(epsilon=0.3, alpha=1e-2, eta=0.4)),
                PerCopyMap(
                    AutodiffMap(lambda x, aux: bfn(x, aux["shift"]), cdim, 1, ["shift"]), n2
                ),
                weight=SharedWeight(bar_w, n2),
                per_copy_aux={"shift": shifts},
                copy_names="A{0}_bar{0}_{1}",  # the unrolled names (nested pattern)
            )
        else:
            for j in range(n2):
                node.add(
                    Node(
                        f"{name}_bar{suffix}{j}",
                        1,
                        CollisionAvoidance(epsilon=0.3, alpha=1e-2, eta=0.4),
                    ),
                    bar_maps[j],
                    weight=bar_w,
                )
        return node

    bar_maps = [
        AutodiffMap(lambda x, aux, s=shifts[j]: bfn(x, s.to(x)), cdim, 1) for j in range(n2)
    ]

    def build(grouped: bool) -> RMPTree:
        root = Node("root", 2)
        if grouped:
            child = template("A", "", bar_maps, True)
            root.add_group(
                child,
                PerCopyMap(
                    AutodiffMap(
                        lambda x, aux: mfn(x, aux["off"], aux["scale"]), 2, cdim, ["off", "scale"]
                    ),
                    n1,
                ),
                weight=group_w,
                per_copy_aux={"off": off_keys, "scale": scales},
                copy_names=[f"A{i}" for i in range(n1)],
            )
        else:
            for i in range(n1):
                m = AutodiffMap(
                    lambda x, aux, i=i: mfn(x, aux[f"off{i}"], scales[i].to(x)),
                    2,
                    cdim,
                    [f"off{i}"],
                )
                root.add(template(f"A{i}", f"{i}_", bar_maps, False), m, weight=per_copy_w[i])
        root.add(Node("damper", 2, Damper(2, gain=0.2, metric=0.05)), IdentityMap(2))
        root.add(Node("identity", 2, IdentityMetric(2, scale=0.1)), IdentityMap(2))
        root.add(
            Node("obstacle", 1, CollisionAvoidance(alpha=1e-3, eta=0.2)),
            SphereDistanceMap(2, center_key="center", radius_key="radius"),
            weight=obstacle_w,
        )
        return RMPTree(root, spec_aux)

    spec = {
        "n1": n1,
        "n2": n2,
        "dim": cdim,
        "off_keys": off_keys,
        "wkind": wkind,
        "group_weight": group_w,
        "stack_sources": per_copy_w,
        "aux_spec": spec_aux,
    }
    return build(True), build(False), spec


def random_group_state(seed: int, spec: dict, batch: int = 5, dtype=torch.float64):
    """A state for :func:`random_group_tree` (the base state plus the per-copy offsets)."""
    q, qd, aux = random_state(seed, batch, dtype)
    g = torch.Generator().manual_seed(seed + 99)
    for k in spec["off_keys"]:
        aux[k] = torch.randn(batch, spec["dim"], generator=g, dtype=dtype) * 0.5
    return q, qd, aux
