"""Stacked node groups (policies.rmp.groups): grouped trees equal the unrolled trees, the energy
identity holds with groups (and fails without h inside a group), errors, recorded copies."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from policies.rmp import (
    CollisionAvoidance,
    ConstantGroupWeight,
    CopyMaps,
    CopyWeights,
    Features,
    MissingAuxError,
    MLPWeight,
    Node,
    PerCopyMap,
    RMPTree,
    ShapeError,
    SharedWeight,
    SphereDistanceMap,
    StackedMLPWeight,
    TreeStructureError,
    group_pullback,
)
from policies.tasks.point2d import point2d_policy
from tests.point2d_reference import unrolled_policy
from tests.rmp_trees import energy_residual, random_group_state, random_group_trees

torch.set_num_threads(1)

FIELDS = ("qdd", "f", "M", "G", "B", "L", "V", "Phi")
NODE_FIELDS = ("x", "xd", "f", "M", "G", "B", "L", "V", "Phi")


def _close(a: torch.Tensor, b: torch.Tensor, what: str, rel: float = 1e-10) -> None:
    scale = b.abs().max().clamp_min(1e-300)
    err = ((a - b).abs().max() / scale).item() if b.numel() else 0.0
    assert a.shape == b.shape, f"{what}: shapes {tuple(a.shape)} vs {tuple(b.shape)}"
    assert err <= rel, f"{what}: relative deviation {err:.3g} > {rel}"


def _close_fields(a, b) -> None:
    """The RMP fields to 1e-10 relative; ``qdd`` by its backward error: ``M_ref qdd - f_ref``
    relative to ``f_ref`` (the forward error of a solve is the backward error times ``cond(M)``,
    up to 1e7 for states near a barrier), plus a forward check at 1e-10 * cond."""
    for fl in FIELDS[1:]:
        _close(getattr(a, fl), getattr(b, fl), fl)
    res = (b.M @ a.qdd.unsqueeze(-1)).squeeze(-1) - b.f
    scale = (b.M.abs() @ a.qdd.abs().unsqueeze(-1)).squeeze(-1) + b.f.abs()
    err = (res.abs() / scale).max().item()
    assert err <= 1e-10, f"qdd: backward error {err:.3g} > 1e-10"
    cond = torch.linalg.cond(b.M).max().item()
    _close(a.qdd, b.qdd, "qdd", 1e-10 * max(1.0, cond))


def _obs(K: int, B: int = 64, seed: int = 0) -> dict[str, torch.Tensor]:
    """2-D states near the obstacles (barrier terms large) with random velocities."""
    g = torch.Generator().manual_seed(seed)
    centers = torch.rand(B, K, 2, generator=g, dtype=torch.float64) * 4 - 2
    radii = 0.3 + 0.5 * torch.rand(B, K, generator=g, dtype=torch.float64)
    ang = torch.rand(B, generator=g, dtype=torch.float64) * 6.283
    gap = 0.15 + 0.5 * torch.rand(B, generator=g, dtype=torch.float64)
    q = centers[:, 0] + (radii[:, 0] + gap)[:, None] * torch.stack((ang.cos(), ang.sin()), -1)
    for k in range(1, K):  # keep q outside every obstacle
        d = (q - centers[:, k]).norm(dim=-1)
        radii[:, k] = torch.minimum(radii[:, k], (d - 0.15).clamp_min(0.5 * d))
    return {
        "q": q,
        "qd": torch.randn(B, 2, generator=g, dtype=torch.float64) * 2,
        "goal": torch.rand(B, 2, generator=g, dtype=torch.float64) * 6 - 3,
        "obstacles": torch.cat((centers, radii[..., None]), -1),
    }


def _unrolled_name(name: str, index: tuple[int, ...]) -> str:
    return name if not index else f"{name}{index[0]}"


@pytest.mark.parametrize("K", [1, 2, 3])
@pytest.mark.parametrize("name", ["expert", "rmpfusion", "rmpflow"])
def test_point2d_grouped_equals_unrolled(name, K):
    grouped = point2d_policy(name, "x", K, seed=4).double()
    unrolled = unrolled_policy(name, "x", K, seed=4).double()
    assert grouped.n_params == unrolled.n_params
    obs = _obs(K, seed=K)
    a, b = grouped.evaluate(obs, nodes=True), unrolled.evaluate(obs, nodes=True)
    _close_fields(a, b)
    assert a.nodes["obstacle"].x.shape == (64, K, 1)
    assert a.nodes["obstacle"].M.shape == (64, K, 1, 1)
    # every unrolled node has its grouped counterpart under the same name (copy_names), and the
    # stacked record holds the same values by index
    assert set(b.nodes) <= set(a.nodes)
    for node in b.nodes:
        for fl in NODE_FIELDS:
            _close(getattr(a.nodes[node], fl), getattr(b.nodes[node], fl), f"{node}.{fl}")
    for k in range(K):
        assert torch.equal(a.node("obstacle", k).M, a.nodes[f"obstacle{k}"].M)
        assert torch.equal(a.node(f"obstacle[{k}]").f, a.nodes[f"obstacle{k}"].f)
    if name == "rmpfusion":
        # the gradient of a loss wrt every learnable parameter: stacked copy k == edge k
        target = torch.randn(64, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
        for pol in (grouped, unrolled):
            pol.zero_grad()
            loss = ((pol.evaluate(obs).qdd - target) ** 2).mean()
            loss.backward()
        gw = dict(grouped.tree.weights.named_modules())
        uw = dict(unrolled.tree.weights.named_modules())
        parent = "root" if K == 1 else "obstacles"
        stacked = gw[f"{parent}->obstacle[{K}]"]
        for k in range(K):
            src = uw[f"{parent}->obstacle{k}"]
            for i, lin in enumerate(src.layers):
                _close(getattr(stacked, f"weight{i}").grad[k], lin.weight.grad, f"W{i}[{k}]")
                _close(getattr(stacked, f"bias{i}").grad[k], lin.bias.grad, f"b{i}[{k}]")
        shared = [k for k in uw if k and "obstacle" not in k.split("->")[-1][:8]]
        shared += ["root->obstacles"] if K > 1 else []
        for key in dict.fromkeys(shared):
            for (pn, p), (_, r) in zip(
                gw[key].named_parameters(), uw[key].named_parameters(), strict=True
            ):
                _close(p.grad, r.grad, f"{key}.{pn}")


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_random_group_trees_equal_unrolled_and_conserve_energy(seed):
    grouped, unrolled, spec = random_group_trees(seed)
    grouped, unrolled = grouped.double(), unrolled.double()
    q, qd, aux = random_group_state(seed, spec)
    a = grouped(q, qd, aux, nodes=True)
    b = unrolled(q, qd, aux, nodes=True)
    _close_fields(a, b)
    n1, n2 = spec["n1"], spec["n2"]
    assert a.nodes["A"].x.shape == (5, n1, spec["dim"])
    assert a.nodes["A_bar"].x.shape == (5, n1, n2, 1)
    for i in range(n1):
        for fl in NODE_FIELDS:
            _close(getattr(a.node("A", i), fl), getattr(b.nodes[f"A{i}"], fl), f"A{i}.{fl}")
            _close(
                getattr(a.node("A_gds", i), fl), getattr(b.nodes[f"A{i}_gds"], fl), f"gds{i}.{fl}"
            )
        for j in range(n2):
            got, want = a.node(f"A_bar[{i},{j}]"), b.nodes[f"A{i}_bar{i}_{j}"]
            named = a.nodes[f"A{i}_bar{i}_{j}"]  # copy_names pattern over (i, j)
            for fl in NODE_FIELDS:
                _close(getattr(got, fl), getattr(want, fl), f"A{i}_bar{j}.{fl}")
                assert torch.equal(getattr(named, fl), getattr(got, fl))
        assert torch.equal(a.nodes[f"A{i}"].x, a.node("A", i).x)
    assert energy_residual(grouped, q, qd, aux) <= 1e-6
    # gradients of a loss wrt every parameter
    for tree in (grouped, unrolled):
        tree.zero_grad()
        tree(q, qd, aux).qdd.square().sum().backward()
    stacked = spec["group_weight"] if isinstance(spec["group_weight"], StackedMLPWeight) else None
    own = {id(p) for p in stacked.parameters()} if stacked is not None else set()
    for p in unrolled.parameters():
        if stacked is not None and any(
            p is q_ for w in spec["stack_sources"] for q_ in w.parameters()
        ):
            continue
        assert p.grad is not None
    grads_u = {id(p): p.grad for p in unrolled.parameters()}
    for p in grouped.parameters():
        if id(p) in own:
            continue
        _close(p.grad, grads_u[id(p)], "shared parameter gradient")
    if stacked is not None:
        for i, src in enumerate(spec["stack_sources"]):
            for li, lin in enumerate(src.layers):
                _close(getattr(stacked, f"weight{li}").grad[i], lin.weight.grad, f"W{li}[{i}]")


def test_energy_identity_fails_without_h_inside_group(monkeypatch):
    grouped, _, spec = random_group_trees(11)
    grouped = grouped.double()
    q, qd, aux = random_group_state(11, spec)
    assert energy_residual(grouped, q, qd, aux) <= 1e-6
    original = group_pullback.pullback_group

    def without_h(rmp, J, Jdot_xdot, yd, xd, w=None, grad_w=None, **kw):
        return original(rmp, J, Jdot_xdot, yd, xd, w, None, **kw)

    monkeypatch.setattr("policies.rmp.tree.pullback_group", without_h)
    assert energy_residual(grouped, q, qd, aux) > 1e-3


def test_stacked_mlp_weight_equals_copies():
    feats = Features(
        2, aux_keys=["goal"], aux_sizes={"goal": 2}, distances=[("center", "radius", None)]
    )
    g = torch.Generator().manual_seed(0)
    copies = [MLPWeight(feats, hidden=(7, 5), generator=g).double() for _ in range(4)]
    stacked = StackedMLPWeight.from_weights(copies)
    assert sum(p.numel() for p in stacked.parameters()) == sum(
        p.numel() for w in copies for p in w.parameters()
    )
    B = 9  # dims-first: x (n, B), aux (*s, B), per-copy aux (*s, N, B)
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(2, B, generator=gen, dtype=torch.float64)
    aux = {
        "goal": torch.randn(2, B, generator=gen, dtype=torch.float64),
        "center": torch.randn(2, B, generator=gen, dtype=torch.float64) + 3,
        "radius": torch.rand(B, generator=gen, dtype=torch.float64),
    }
    w, gw = stacked.value_and_grad(x, aux)
    assert w.shape == (4, B) and gw.shape == (2, 4, B)
    for i, c in enumerate(copies):
        wi, gi = c.value_and_grad(x, aux)
        _close(w[i], wi, f"w[{i}]", 1e-12)
        _close(gw[:, i], gi, f"grad w[{i}]", 1e-12)
    # per-copy features (the distance reads a per-copy key): copy i sees its own centre
    stacked.per_copy_keys = frozenset({"center"})
    centers = torch.randn(2, 4, B, generator=gen, dtype=torch.float64) + 3
    w2, g2 = stacked.value_and_grad(x, {**aux, "center": centers})
    assert w2.shape == (4, B) and g2.shape == (2, 4, B)
    for i, c in enumerate(copies):
        wi, gi = c.value_and_grad(x, {**aux, "center": centers[:, i]})
        _close(w2[i], wi, f"per-copy w[{i}]", 1e-12)
        _close(g2[:, i], gi, f"per-copy grad w[{i}]", 1e-12)


def test_group_maps_agree():
    """PerCopyMap (one map on the rows) == CopyMaps (N maps). Dims-first: x (n, B), per-copy
    aux (*s, N, B)."""
    B, N = 6, 3
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(2, B, generator=gen, dtype=torch.float64) * 3
    xd = torch.randn(2, B, generator=gen, dtype=torch.float64)
    c = torch.randn(2, N, B, generator=gen, dtype=torch.float64) * 0.1
    r = 0.2 + torch.rand(N, B, generator=gen, dtype=torch.float64)
    aux = {"c": c, "r": r}
    per = PerCopyMap(SphereDistanceMap(2, center_key="c", radius_key="r"), N, ["c", "r"])
    maps = [SphereDistanceMap(2, center_key="c", radius_key="r") for _ in range(N)]
    loop = CopyMaps(maps, ["c", "r"])
    for u, v in zip(per(x, xd, aux), loop(x, xd, aux), strict=True):
        _close(u, v, "PerCopyMap vs CopyMaps", 1e-14)


@pytest.mark.parametrize("per_copy", [False, True])
def test_group_weight_forms_agree(per_copy):
    """SharedWeight (one core on the copy-major rows) == CopyWeights (N weights, a loop), with
    and without per-copy keys, and both == the core evaluated on each copy's own aux; the
    constant group weight. Dims-first: x (n, B), per-copy aux (*s, N, B), w (N, B),
    grad w (n, N, B)."""
    B, N = 6, 3
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(2, B, generator=gen, dtype=torch.float64) * 3
    c = torch.randn(2, N, B, generator=gen, dtype=torch.float64) * 0.1
    r = 0.2 + torch.rand(N, B, generator=gen, dtype=torch.float64)
    goal = torch.randn(2, B, generator=gen, dtype=torch.float64)
    aux = {"c": c, "r": r, "goal": goal}
    feats = Features(2, aux_keys=["goal"], aux_sizes={"goal": 2}, distances=[("c", "r", None)])
    if not per_copy:  # the distance reads parent keys, the same for every copy
        aux = {"c": c[:, 0], "r": r[0], "goal": goal}
    core = MLPWeight(feats, hidden=(4,), generator=gen).double()
    shared, loop = SharedWeight(core, N), CopyWeights([core] * N)
    if per_copy:
        shared.per_copy_keys = loop.per_copy_keys = frozenset({"c", "r"})
    ws, gs = shared.value_and_grad(x, aux)
    wc, gc = loop.value_and_grad(x, aux)
    assert ws.shape == (N, B) and gs.shape == (2, N, B)
    _close(ws, wc, "SharedWeight vs CopyWeights", 1e-14)
    _close(gs, gc, "SharedWeight grad vs CopyWeights", 1e-14)
    for i in range(N):
        sub = {"c": c[:, i], "r": r[i], "goal": goal} if per_copy else aux
        wi, gi = core.value_and_grad(x, sub)
        _close(ws[i], wi, f"SharedWeight w[{i}]", 1e-14)
        _close(gs[:, i], gi, f"SharedWeight grad w[{i}]", 1e-14)
    if per_copy:  # the copies differ (so a wrong copy order would show)
        assert (ws[0] - ws[1]).abs().max() > 1e-6
    wk, gk = ConstantGroupWeight([1.0, 2.0, 0.5], N).value_and_grad(x, aux)
    assert gk is None and torch.equal(wk, torch.tensor([[1.0] * B, [2.0] * B, [0.5] * B]).double())


def _group_root():
    root = Node("root", 2)
    return root, SphereDistanceMap(2, center_key="c", radius_key="r")


def test_group_errors():
    root, m = _group_root()
    with pytest.raises(ShapeError, match=r"per-copy entry 'c' lists 1 keys but the group has 2"):
        root.add_group(
            Node("o", 1, CollisionAvoidance()),
            PerCopyMap(m, 2),
            per_copy_aux={"c": ["c0"], "r": ["r0", "r1"]},
        )
        RMPTree(root, {"c0": (2,), "r0": (), "r1": ()})
    root, m = _group_root()
    root.add_group(
        Node("o", 1, CollisionAvoidance()),
        PerCopyMap(m, 2),
        per_copy_aux={"c": ["c0", "c1"], "r": ["r0", "r1"]},
    )
    with pytest.raises(MissingAuxError, match=r"per-copy entry 'c' reads aux key 'c1'"):
        RMPTree(root, {"c0": (2,), "r0": (), "r1": ()})
    root, m = _group_root()
    with pytest.raises(ShapeError, match=r"the weight has 3 copies but the map has 2"):
        root.add_group(
            Node("o", 1, CollisionAvoidance()), PerCopyMap(m, 2), weight=ConstantGroupWeight(1, 3)
        )
    with pytest.raises(TreeStructureError, match=r"group_map must be a GroupMap"):
        root.add_group(Node("o", 1, CollisionAvoidance()), m)
    with pytest.raises(ShapeError, match=r"per-copy constant 'c' must have shape \(2, \.\.\.\)"):
        root2, m2 = _group_root()
        root2.add_group(
            Node("o", 1, CollisionAvoidance()),
            PerCopyMap(m2, 2),
            per_copy_aux={"c": torch.zeros(3, 2), "r": torch.ones(2)},
        )
        RMPTree(root2, {})
    root, m = _group_root()
    root.add_group(
        Node("o", 1, CollisionAvoidance()), PerCopyMap(m, 2), per_copy_aux={"c": "cs", "r": "rs"}
    )
    with pytest.raises(
        ShapeError, match=r"reads 'cs' of per-sample shape \(3, 2\), which must start"
    ):
        RMPTree(root, {"cs": (3, 2), "rs": (2,)})
    tree = RMPTree(root, {"cs": (2, 2), "rs": (2,)})
    out = tree(
        torch.ones(1, 2) * 3,
        torch.zeros(1, 2),
        {"cs": torch.zeros(1, 2, 2), "rs": torch.ones(1, 2)},
        nodes=True,
    )
    with pytest.raises(KeyError, match=r"no node 'p'"):
        out.node("p")
