"""RMP-tree*: RMPflow as the unit-weight case, batch/dtype consistency, training gradients,
RMPflow's 2-D example and per-node records."""

from __future__ import annotations

import pytest
import torch

from policies.rmp import (
    CollisionAvoidance,
    ConstantWeight,
    Features,
    GoalAttractor,
    IdentityMap,
    IdentityMetric,
    Leaf,
    MLPWeight,
    NaturalRMP,
    Node,
    RMPTree,
    SphereDistanceMap,
    TranslationMap,
)
from tests.layout import call
from tests.rmp_trees import random_state, random_tree

torch.set_num_threads(1)
DT = torch.float64
OUT_FIELDS = ("qdd", "f", "M", "G", "B", "L", "V", "Phi")
AUX2 = {"goal": (2,), "c1": (2,), "r1": (), "c2": (2,), "r2": ()}


class ScaledLeaf(Leaf):
    """Multiplies another leaf's whole NaturalRMP by ``c``."""

    def __init__(self, leaf: Leaf, c: float):
        self.leaf, self.c, self.dim, self.aux_keys = leaf, c, leaf.dim, leaf.aux_keys

    def evaluate(self, x, xd, aux):
        r = self.leaf.evaluate(x, xd, aux)
        return NaturalRMP(**{k: self.c * v for k, v in r.as_dict().items()})


def two_level_tree(
    w_att=None, w_obs=None, w_o=(None, None), scale=(1.0, 1.0, 1.0), mlp=False
) -> RMPTree:
    """The 2d2level shape: attractor, all-obstacle node over two obstacles, identity metric."""
    sizes = {"goal": 2, "c1": 2, "r1": 1, "c2": 2, "r2": 1}
    g = torch.Generator().manual_seed(0)

    def mw():
        f = Features(
            2,
            aux_keys=["goal"],
            distances=[("c1", "r1", None), ("c2", "r2", None)],
            aux_sizes=sizes,
        )
        return MLPWeight(f, hidden=(16, 16), generator=g)

    if mlp:
        w_att, w_obs, w_o = mw(), mw(), (mw(), mw())

    def leaf(lf, s):
        return lf if s == 1.0 else ScaledLeaf(lf, s)

    root = Node("root", 2)
    root.add(
        Node("attractor", 2, leaf(GoalAttractor(2), scale[0])),
        TranslationMap(2, "goal"),
        weight=w_att,
    )
    obs = root.add(Node("obstacles", 2), IdentityMap(2), weight=w_obs)
    for i in (1, 2):
        obs.add(
            Node(f"obstacle{i}", 1, leaf(CollisionAvoidance(alpha=1e-3, eta=0.3), scale[i])),
            SphereDistanceMap(2, center_key=f"c{i}", radius_key=f"r{i}"),
            weight=w_o[i - 1],
        )
    root.add(Node("identity", 2, IdentityMetric(2)), IdentityMap(2))
    return RMPTree(root, AUX2).double()


def two_level_state(B=8, seed=0, dtype=DT):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(B, 2, generator=g, dtype=DT) * 0.5 + torch.tensor([2.0, -2.0], dtype=DT)
    qd = torch.randn(B, 2, generator=g, dtype=DT)
    aux = {
        "goal": torch.randn(B, 2, generator=g, dtype=DT),
        "c1": torch.zeros(B, 2, dtype=DT),
        "r1": torch.full((B,), 0.5, dtype=DT),
        "c2": torch.tensor([[3.0, -3.5]], dtype=DT).expand(B, 2).clone(),
        "r2": torch.full((B,), 0.4, dtype=DT),
    }
    return q.to(dtype), qd.to(dtype), {k: v.to(dtype) for k, v in aux.items()}


def assert_outputs_close(a, b, tol=1e-12, fields=OUT_FIELDS):
    for k in fields:
        torch.testing.assert_close(getattr(a, k), getattr(b, k), rtol=tol, atol=tol, msg=k)


def test_unit_constant_weights_reproduce_rmpflow():
    q, qd, aux = two_level_state()
    plain = two_level_tree()
    one = two_level_tree(ConstantWeight(1.0), ConstantWeight(1.0), (ConstantWeight(1.0), 1.0))
    assert_outputs_close(plain(q, qd, aux), one(q, qd, aux))


def test_two_leaf_tree_equals_hand_written_rmpflow():
    q, qd, aux = two_level_state(seed=1)
    att, obs = GoalAttractor(2), CollisionAvoidance(alpha=1e-3, eta=0.3)
    mp_a, mp_o = TranslationMap(2, "goal"), SphereDistanceMap(2, center_key="c1", radius_key="r1")
    root = Node("root", 2)
    root.add(Node("att", 2, att), mp_a)
    root.add(Node("obs", 1, obs), mp_o)
    out = RMPTree(root, AUX2)(q, qd, aux)
    f, M = 0.0, 0.0
    for mp, lf in ((mp_a, att), (mp_o, obs)):
        y, J, Jdxd = call(mp, q, qd, aux)
        yd = torch.einsum("bij,bj->bi", J, qd)
        r = call(lf.evaluate, y, yd, aux)
        JT = J.transpose(-1, -2)
        f = f + torch.einsum("bij,bj->bi", JT, r.f - torch.einsum("bij,bj->bi", r.M, Jdxd))
        M = M + JT @ r.M @ J
    torch.testing.assert_close(out.f, f, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out.M, M, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out.qdd, torch.linalg.solve(M, f), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("c", [0.3, 2.5])
def test_constant_weight_equals_scaled_leaf(c):
    q, qd, aux = two_level_state(seed=2)
    # on a leaf edge
    assert_outputs_close(
        two_level_tree(w_o=(None, ConstantWeight(c)))(q, qd, aux),
        two_level_tree(scale=(1.0, 1.0, c))(q, qd, aux),
    )
    # on an internal edge: scales every leaf below it
    assert_outputs_close(
        two_level_tree(w_obs=ConstantWeight(c))(q, qd, aux),
        two_level_tree(scale=(1.0, c, c))(q, qd, aux),
    )
    # and a non-unit weight really changes the policy (the comparison is not vacuous)
    assert (
        two_level_tree(w_obs=c)(q, qd, aux).qdd - two_level_tree()(q, qd, aux).qdd
    ).abs().max() > 1e-6


@pytest.mark.parametrize("seed", [0, 1])
def test_batch_consistency(seed):
    tree = random_tree(2, seed).double()
    q, qd, aux = random_state(seed, batch=5)
    full = tree(q, qd, aux)
    for i in range(q.shape[0]):
        one = tree(q[i : i + 1], qd[i : i + 1], {k: v[i : i + 1] for k, v in aux.items()})
        for k in OUT_FIELDS:
            torch.testing.assert_close(
                getattr(one, k)[0], getattr(full, k)[i], rtol=1e-12, atol=1e-12, msg=k
            )


def test_batch_consistency_two_level_mlp():
    tree = two_level_tree(mlp=True)
    q, qd, aux = two_level_state(B=6, seed=3)
    full = tree(q, qd, aux)
    for i in range(6):
        one = tree(q[i : i + 1], qd[i : i + 1], {k: v[i : i + 1] for k, v in aux.items()})
        for k in OUT_FIELDS:
            torch.testing.assert_close(
                getattr(one, k)[0], getattr(full, k)[i], rtol=1e-12, atol=1e-12, msg=k
            )


def _rel(a, b):
    return ((a.double() - b).norm() / b.norm().clamp_min(1e-30)).item()


def test_dtype_consistency():
    seed = 4
    t64 = random_tree(2, seed).double()
    t32 = random_tree(2, seed).float()
    assert all(p.dtype == torch.float32 for p in t32.parameters())
    q, qd, aux = random_state(seed, batch=5)
    o64 = t64(q, qd, aux)
    o32 = t32(q.float(), qd.float(), {k: v.float() for k, v in aux.items()})
    for k in OUT_FIELDS:
        assert getattr(o32, k).dtype == torch.float32, k
        assert getattr(o64, k).dtype == torch.float64, k
        assert _rel(getattr(o32, k), getattr(o64, k)) < 1e-4, k
    # and .float() / .double() on one tree convert its weights both ways
    t = random_tree(2, seed).float().double()
    assert_outputs_close(t(q, qd, aux), t64(q, qd, aux), tol=1e-6)


def test_dtype_consistency_two_level_mlp():
    t64 = two_level_tree(mlp=True)
    t32 = two_level_tree(mlp=True).float()
    q, qd, aux = two_level_state(B=16, seed=5)
    o64 = t64(q, qd, aux)
    o32 = t32(q.float(), qd.float(), {k: v.float() for k, v in aux.items()})
    for k in OUT_FIELDS:
        assert getattr(o32, k).dtype == torch.float32
        assert _rel(getattr(o32, k), getattr(o64, k)) < 1e-4, k


@pytest.mark.parametrize("which", ["random", "two_level"])
def test_imitation_loss_gradient_matches_finite_differences(which):
    if which == "random":
        tree = random_tree(2, 7).double()
        q, qd, aux = random_state(7, batch=4)
    else:
        tree = two_level_tree(mlp=True)
        q, qd, aux = two_level_state(B=6, seed=6)
    target = torch.randn(q.shape, generator=torch.Generator().manual_seed(0), dtype=DT)

    def loss():
        return ((tree(q, qd, aux).qdd - target) ** 2).mean()

    params = [p for p in tree.parameters() if p.requires_grad]
    assert len(params) >= 4
    grads = torch.autograd.grad(loss(), params)
    gen = torch.Generator().manual_seed(1)
    picks = [
        0,
        1,
        len(params) // 2,
        len(params) - 2,
        len(params) - 1,
    ]  # first/last layers of several nets
    h = 1e-6
    checked = 0
    for pi in picks:
        p = params[pi]
        j = int(torch.randint(0, p.numel(), (1,), generator=gen))
        flat = p.data.view(-1)
        with torch.no_grad():
            old = flat[j].item()
            flat[j] = old + h
            lp = loss().item()
            flat[j] = old - h
            lm = loss().item()
            flat[j] = old
        fd = (lp - lm) / (2 * h)
        an = grads[pi].view(-1)[j].item()
        assert abs(an - fd) <= 1e-5 * abs(fd) + 1e-9, (pi, j, an, fd)
        checked += abs(fd) > 1e-8
    assert checked >= 3  # most picked parameters matter


def test_imitation_gradient_needs_grad_w_path(monkeypatch):
    """Detach grad w in the tree: the parameter gradient changes, so the check above covers the
    second-order path."""
    tree = two_level_tree(mlp=True)
    q, qd, aux = two_level_state(B=6, seed=6)
    target = torch.zeros_like(q)
    p = tree.weights["root->obstacles"].layers[0].weight
    (g_full,) = torch.autograd.grad(((tree(q, qd, aux).qdd - target) ** 2).mean(), p)
    import policies.rmp.tree as tree_mod

    orig = tree_mod.PullbackTerm

    def detached(rmp, J, Jdxd, w=None, gw=None):
        return orig(rmp, J, Jdxd, w, None if gw is None else gw.detach())

    monkeypatch.setattr(tree_mod, "PullbackTerm", detached)
    (g_det,) = torch.autograd.grad(((tree(q, qd, aux).qdd - target) ** 2).mean(), p)
    assert (g_full - g_det).abs().max() > 1e-6 * g_full.abs().max()


@pytest.mark.parametrize("dt", [0.01, 0.005])
def test_rmpflow_2d_example_reaches_goal(dt):
    """RMPflow's 2-D example: start (2.5, -3.2) at (-1, 2) m/s, goal (-3, 3), unit obstacle at 0,
    default leaf parameters, exact double-integrator steps for up to 30 s.

    V is checked at dt = 0.005 only: at dt = 0.01 the step error near the obstacle (clearance
    0.16, where the barrier is stiff) makes V rise by ~1e-4 relative for a few steps. The absolute
    1e-12 floor covers rounding of V ~ 4e-10 at the goal (the eps-smoothed potential).
    """
    root = Node("root", 2)
    root.add(Node("goal", 2, GoalAttractor(2)), TranslationMap(2, "goal"))
    root.add(
        Node("obstacle", 1, CollisionAvoidance()),
        SphereDistanceMap(2, center=[0.0, 0.0], radius=1.0),
    )
    root.add(Node("identity", 2, IdentityMetric(2)), IdentityMap(2))
    tree = RMPTree(root, {"goal": (2,)}).double()
    goal = torch.tensor([[-3.0, 3.0]], dtype=DT)
    q = torch.tensor([[2.5, -3.2]], dtype=DT)
    qd = torch.tensor([[-1.0, 2.0]], dtype=DT)
    aux = {"goal": goal}
    min_clear = float("inf")
    worst_rise = 0.0
    with torch.no_grad():
        out = tree(q, qd, aux, nodes=True)
        V_prev = out.V.item()
        for _ in range(round(30.0 / dt)):
            a = out.qdd
            q = q + dt * qd + 0.5 * dt * dt * a  # exact double integrator, zero-order hold
            qd = qd + dt * a
            out = tree(q, qd, aux, nodes=True)
            min_clear = min(min_clear, out.nodes["obstacle"].x.item())
            V = out.V.item()
            worst_rise = max(worst_rise, (V - V_prev - 1e-12) / abs(V_prev))
            V_prev = V
            if (q - goal).norm() < 1e-3 and qd.norm() < 1e-3:
                break
    assert (q - goal).norm().item() < 0.1
    assert min_clear > 0.0
    if dt <= 0.005:
        assert worst_rise <= 1e-6, worst_rise


def test_nodes_record():
    tree = two_level_tree(mlp=True)
    q, qd, aux = two_level_state(B=3, seed=8)
    out = tree(q, qd, aux, nodes=True)
    dims = {
        "root": 2,
        "attractor": 2,
        "obstacles": 2,
        "obstacle1": 1,
        "obstacle2": 1,
        "identity": 2,
    }
    assert set(out.nodes) == set(dims) == set(tree.node_names)
    for name, d in dims.items():
        rec = out.nodes[name]
        assert rec.x.shape == rec.xd.shape == rec.f.shape == (3, d), name
        assert rec.M.shape == rec.G.shape == rec.B.shape == (3, d, d), name
        assert rec.V.shape == rec.L.shape == rec.Phi.shape == (3,), name
    root = out.nodes["root"]
    for k in ("f", "M", "G", "B", "L", "V", "Phi"):
        torch.testing.assert_close(getattr(root, k), getattr(out, k), rtol=0, atol=0)
    torch.testing.assert_close(root.x, q, rtol=0, atol=0)
    for name in ("attractor", "obstacle1", "obstacle2", "identity"):
        rec = out.nodes[name]
        ke = 0.5 * torch.einsum("bi,bij,bj->b", rec.xd, rec.G, rec.xd)
        torch.testing.assert_close(rec.V, ke + rec.Phi, rtol=1e-12, atol=1e-12)
    # child states are the pushforward: attractor x = q - goal, obstacle distance from the map
    torch.testing.assert_close(out.nodes["attractor"].x, q - aux["goal"])
    d1 = (q - aux["c1"]).norm(dim=-1) / aux["r1"] - 1.0
    torch.testing.assert_close(out.nodes["obstacle1"].x[:, 0], d1)
    # without nodes=True nothing is recorded, and the output is identical
    plain = tree(q, qd, aux)
    assert plain.nodes is None
    assert_outputs_close(plain, out, tol=0)
