"""Closed-form task maps and GDS leaves against the autodiff fallbacks (float64)."""

from __future__ import annotations

import pytest
import torch

from policies.rmp import (
    AffineMap,
    AutodiffMap,
    CollisionAvoidance,
    Damper,
    FunctionalGDSLeaf,
    GDSLeaf,
    GoalAttractor,
    IdentityMap,
    IdentityMetric,
    JointLimit,
    JointLimitMap,
    SphereDistanceMap,
    TranslationMap,
)
from tests.layout import batch_first, call

torch.set_num_threads(1)
DT = torch.float64
B = 7


def _gen(seed):
    return torch.Generator().manual_seed(seed)


# ---------------------------------------------------------------- maps
# Each case: (name, closed-form map, single-state reference fn(x, aux) written independently,
# in_dim, aux builder). The reference is differentiated by AutodiffMap.

A23 = torch.tensor([[0.5, -1.0, 2.0], [0.3, 0.0, -0.7]], dtype=DT)
b2 = torch.tensor([0.1, -0.2], dtype=DT)
C3 = [0.2, -0.4, 0.1]


def _aux(n, seed):
    g = _gen(seed)
    return {
        "goal": torch.randn(B, n, generator=g, dtype=DT),
        "off": torch.randn(B, 2, generator=g, dtype=DT),
        "c": torch.randn(B, n, generator=g, dtype=DT) * 0.2,
        "r": torch.rand(B, generator=g, dtype=DT) + 0.5,
    }


def _sphere_ref(center, radius_key, radius, margin, axes, normalize):
    def fn(x, aux):
        c = torch.as_tensor(center, dtype=x.dtype) if center is not None else aux["c"]
        r = aux["r"] if radius_key else torch.as_tensor(radius, dtype=x.dtype)
        idx = list(axes) if axes is not None else list(range(x.shape[0]))
        e = x[idx] - c[idx]
        d = torch.sqrt((e * e).sum())
        s = r + margin
        return (d / s - 1.0 if normalize else d - s).reshape(1)

    return fn


MAP_CASES = [
    ("identity", IdentityMap(3), lambda x, aux: x, 3, ()),
    ("affine", AffineMap(A23), lambda x, aux: A23 @ x, 3, ()),
    (
        "affine_b_offset",
        AffineMap(A23, b2, offset_key="off"),
        lambda x, aux: A23 @ x + b2 - aux["off"],
        3,
        ("off",),
    ),
    ("translation", TranslationMap(3, "goal"), lambda x, aux: x - aux["goal"], 3, ("goal",)),
    ("jl_upper", JointLimitMap(3, 1, 0.8, "upper"), lambda x, aux: (0.8 - x[1]).reshape(1), 3, ()),
    ("jl_lower", JointLimitMap(3, 2, -0.5, "lower"), lambda x, aux: (x[2] + 0.5).reshape(1), 3, ()),
]
for norm in (True, False):
    for margin in (0.0, 0.15):
        MAP_CASES.append(
            (
                f"sphere_const_n{norm}_m{margin}",
                SphereDistanceMap(3, center=C3, radius=0.7, margin=margin, normalize=norm),
                _sphere_ref(C3, None, 0.7, margin, None, norm),
                3,
                (),
            )
        )
        MAP_CASES.append(
            (
                f"sphere_aux_n{norm}_m{margin}",
                SphereDistanceMap(3, center_key="c", radius_key="r", margin=margin, normalize=norm),
                _sphere_ref(None, "r", None, margin, None, norm),
                3,
                ("c", "r"),
            )
        )
    MAP_CASES.append(
        (
            f"cylinder_aux_n{norm}",
            SphereDistanceMap(
                3, center_key="c", radius_key="r", margin=0.05, axes=(0, 1), normalize=norm
            ),
            _sphere_ref(None, "r", None, 0.05, (0, 1), norm),
            3,
            ("c", "r"),
        )
    )
    MAP_CASES.append(
        (
            f"cylinder_const_n{norm}",
            SphereDistanceMap(3, center=C3, radius=0.4, axes=(0, 1), normalize=norm),
            _sphere_ref(C3, None, 0.4, 0.0, (0, 1), norm),
            3,
            (),
        )
    )


def _states(n, seed):
    g = _gen(seed)
    x = torch.randn(B, n, generator=g, dtype=DT) * 1.5 + 0.3
    xd = torch.randn(B, n, generator=g, dtype=DT)
    return x, xd


@pytest.mark.parametrize("case", MAP_CASES, ids=[c[0] for c in MAP_CASES])
def test_closed_form_map_equals_autodiff(case):
    _, mp, ref, n, keys = case
    x, xd = _states(n, 1)
    aux = _aux(n, 2)
    y, J, curv = call(mp, x, xd, aux)
    ad = AutodiffMap(ref, n, y.shape[-1], aux_keys=keys)
    y_ad, J_ad, curv_ad = call(ad, x, xd, aux)
    assert y.shape == (B, ad.out_dim) and J.shape == (B, ad.out_dim, n) and curv.shape == y.shape
    assert y.dtype == DT and J.dtype == DT
    torch.testing.assert_close(y, y_ad, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(J, J_ad, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(curv, curv_ad, rtol=1e-10, atol=1e-12)
    # Jdot xd by a central difference of J(x + h xd) xd
    h = 1e-5
    Jp = call(mp, x + h * xd, xd, aux)[1]
    Jm = call(mp, x - h * xd, xd, aux)[1]
    fd = torch.einsum("bij,bj->bi", (Jp - Jm) / (2 * h), xd)
    torch.testing.assert_close(curv, fd, rtol=1e-6, atol=1e-8)


def test_sphere_map_nonzero_curvature_and_cylinder_ignores_axis():
    """Guards against a vacuous comparison: the sphere curvature is non-zero, and the cylinder
    does not see the third coordinate."""
    x, xd = _states(3, 4)
    mp = SphereDistanceMap(3, center=C3, radius=0.4, axes=(0, 1))
    y, J, curv = call(mp, x, xd, {})
    assert curv.abs().min() > 1e-6
    assert torch.all(J[:, 0, 2] == 0)
    x2 = x.clone()
    x2[:, 2] += 5.0
    torch.testing.assert_close(call(mp, x2, xd, {})[0], y)


# ---------------------------------------------------------------- leaves


def _leaf_states(dim, seed, barrier):
    g = _gen(seed)
    if barrier:
        x = 0.2 + 0.05 + torch.rand(B, 1, generator=g, dtype=DT) * 2.0
        xd = torch.randn(B, 1, generator=g, dtype=DT)
        xd[0], xd[1] = -0.7, 0.9  # both signs present
    else:
        x = torch.randn(B, dim, generator=g, dtype=DT) * 1.3
        xd = torch.randn(B, dim, generator=g, dtype=DT)
    return x, xd


LEAF_CASES = [
    ("goal_default", GoalAttractor(2), 2, False),
    (
        "goal_custom",
        GoalAttractor(3, gain=3.0, alpha=2.5, eta=0.7, w_u=4.0, w_l=0.5, sigma=0.6, eps=1e-2),
        3,
        False,
    ),
    ("collision_default", CollisionAvoidance(), 1, True),
    ("collision_custom", CollisionAvoidance(epsilon=0.3, alpha=1e-2, eta=0.4), 1, True),
    ("jointlimit", JointLimit(alpha=1e-2, eta=0.3), 1, True),
    ("damper", Damper(3, gain=0.8, metric=0.3), 3, False),
    ("damper_pure", Damper(2), 2, False),
    ("identity_metric", IdentityMetric(2, scale=0.05), 2, False),
]
FIELDS = ("f", "M", "G", "B", "L", "V", "Phi")


def _generic_evaluate(leaf, x, xd, aux):
    """The base-class algebra with autodiff grad Phi and curvature, on the leaf's own G, B, Phi."""

    class Forced(GDSLeaf):
        dim = leaf.dim

        def metric(self, x, xd, aux):
            return leaf.metric(x, xd, aux)

        def damping(self, x, xd, aux):
            return leaf.damping(x, xd, aux)

        def potential(self, x, aux):
            return leaf.potential(x, aux)

    return Forced().evaluate(x, xd, aux)


@pytest.mark.parametrize("case", LEAF_CASES, ids=[c[0] for c in LEAF_CASES])
def test_closed_form_leaf_equals_generic(case):
    _, leaf, dim, barrier = case
    x, xd = _leaf_states(dim, 3, barrier)
    aux = {}
    closed = call(leaf.evaluate, x, xd, aux)
    # 1. pieces: closed-form overrides vs the base-class autodiff
    torch.testing.assert_close(
        call(leaf.potential_gradient, x, aux),
        call(GDSLeaf.potential_gradient, leaf, x, aux),
        rtol=1e-10,
        atol=1e-10,
    )
    Xi, xi = call(leaf.curvature, x, xd, aux)
    Xi_ad, xi_ad = call(GDSLeaf.curvature, leaf, x, xd, aux)
    torch.testing.assert_close(Xi, Xi_ad, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(xi, xi_ad, rtol=1e-10, atol=1e-10)
    # 2. the base-class assembly (with the closed-form pieces) vs the leaf's fused evaluate
    assembled = call(GDSLeaf.evaluate, leaf, x, xd, aux)
    # 3. the fully generic paths: autodiff pieces + base assembly, and FunctionalGDSLeaf (whose
    # callables are batch-first)
    generic = call(_generic_evaluate, leaf, x, xd, aux)
    functional = FunctionalGDSLeaf(
        dim, batch_first(leaf.metric), batch_first(leaf.damping), batch_first(leaf.potential)
    )
    functional = call(functional.evaluate, x, xd, aux)
    for other in (assembled, generic, functional):
        for k in FIELDS:
            a, b = getattr(closed, k), getattr(other, k)
            assert a.shape == b.shape, k
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10, msg=k)
    # shapes and definitions
    assert closed.f.shape == (B, dim) and closed.M.shape == (B, dim, dim)
    ke = 0.5 * torch.einsum("bi,bij,bj->b", xd, closed.G, xd)
    torch.testing.assert_close(closed.V, ke + closed.Phi, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(closed.L, ke - closed.Phi, rtol=1e-12, atol=1e-12)


def test_barrier_metric_depends_on_velocity_sign():
    """RMPflow's collision metric: heavy when approaching (xd < 0), light when leaving."""
    leaf = CollisionAvoidance()
    x = torch.full((2, 1), 0.5, dtype=DT)
    xd = torch.tensor([[-1.0], [1.0]], dtype=DT)
    out = call(leaf.evaluate, x, xd, {})
    assert out.G[0, 0, 0] > 5 * out.G[1, 0, 0]
    assert out.M[0, 0, 0] != out.G[0, 0, 0]  # Xi != 0 when approaching
    torch.testing.assert_close(out.M[1], out.G[1])  # Xi = 0 when leaving
    assert torch.all(out.f > 0)  # repulsive


def test_goal_attractor_points_to_goal_and_saturates():
    leaf = GoalAttractor(2)
    x = torch.tensor([[1e-3, 0.0], [100.0, 0.0]], dtype=DT)
    g = call(leaf.potential_gradient, x, {})
    torch.testing.assert_close(
        g[0, 0], torch.tensor(10.0 * 1e-3, dtype=DT), rtol=1e-5, atol=0
    )  # spring
    torch.testing.assert_close(
        g[1, 0], torch.tensor(10.0, dtype=DT), rtol=1e-9, atol=0
    )  # saturated


@pytest.mark.parametrize("cls", ["CollisionAvoidance", "JointLimit"])
def test_saturated_barrier_is_exact_above_d_min_and_finite_beyond_contact(cls):
    import policies.rmp as R

    exact = getattr(R, cls)(epsilon=0.1, alpha=1e-4, eta=0.5)
    sat = getattr(R, cls)(epsilon=0.1, alpha=1e-4, eta=0.5, d_min=0.01)
    x = torch.tensor([[0.5], [0.02], [0.01]], dtype=torch.float64)
    xd = torch.tensor([[-0.3], [0.2], [-1.0]], dtype=torch.float64)
    a, b = call(exact.evaluate, x, xd, {}), call(sat.evaluate, x, xd, {})
    for f in ("f", "M", "G", "B", "V", "Phi"):
        torch.testing.assert_close(getattr(a, f), getattr(b, f), rtol=0, atol=0)
    # at and beyond contact (x <= 0) and just before it, float32: finite, the value at d_min,
    # and a force that pushes back towards x > 0 (the exact barrier: inf/NaN or a push outwards)
    xc = torch.tensor([[1e-4], [0.0], [-0.05]], dtype=torch.float32)
    vc = torch.full((3, 1), -0.5, dtype=torch.float32)
    out = call(sat.evaluate, xc, vc, {})
    ref = call(sat.evaluate, torch.full((3, 1), 0.01), vc, {})
    for f in ("f", "M", "V"):
        assert torch.isfinite(getattr(out, f)).all()
        torch.testing.assert_close(getattr(out, f), getattr(ref, f), rtol=0, atol=0)
    assert (out.f > 0).all()
    bad = call(exact.evaluate, xc, vc, {})
    assert not (torch.isfinite(bad.f).all() and (bad.f > 0).all())
    with pytest.raises(ValueError, match="d_min"):
        getattr(R, cls)(d_min=-1.0)
