"""RMP-algebra*: resolve (Cholesky, LU, closed forms, pinv fallback) and pullback* against RMPflow."""

from __future__ import annotations

import pytest
import torch

from policies.rmp import NaturalRMP, PullbackTerm, pullback, pushforward, resolve
from policies.rmp.maps import AffineMap, SphereDistanceMap

torch.set_num_threads(1)
DT = torch.float64


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _spd(B: int, n: int, seed: int) -> torch.Tensor:
    A = torch.randn(B, n, n, generator=_gen(seed), dtype=DT)
    return A @ A.transpose(-1, -2) + 0.1 * torch.eye(n, dtype=DT)


def _pinv_solve(M: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    return (torch.linalg.pinv(M) @ f.unsqueeze(-1)).squeeze(-1)


def _df(t: torch.Tensor) -> torch.Tensor:
    """A batch-first test value ``(B, ...)`` in the core's layout ``(..., B)``."""
    return t.movedim(0, -1)


def _bf(t: torch.Tensor) -> torch.Tensor:
    """A core value ``(..., B)`` batch-first, ``(B, ...)``."""
    return t.movedim(-1, 0)


def _resolve(f: torch.Tensor, M: torch.Tensor) -> torch.Tensor:
    """:func:`resolve` on batch-first test values."""
    return _bf(resolve(_df(f), _df(M)))


@pytest.mark.parametrize("n", [1, 2, 3, 7])
def test_resolve_spd_equals_linalg_solve(n):
    M = _spd(16, n, n)
    f = torch.randn(16, n, generator=_gen(100 + n), dtype=DT)
    a = _resolve(f, M)
    torch.testing.assert_close(a, torch.linalg.solve(M, f), rtol=1e-10, atol=1e-12)
    # and it really solves the system
    torch.testing.assert_close((M @ a.unsqueeze(-1)).squeeze(-1), f, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_resolve_nonsymmetric_invertible(n):
    g = _gen(7)
    M = torch.randn(8, n, n, generator=g, dtype=DT) + 3 * torch.eye(n, dtype=DT)
    if n > 1:
        assert (M - M.transpose(-1, -2)).abs().max() > 0.1
    f = torch.randn(8, n, generator=g, dtype=DT)
    a = _resolve(f, M)
    torch.testing.assert_close(a, torch.linalg.solve(M, f), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("n", [3, 7, 8])
def test_fused_lu_solve_equals_lu_solve(n):
    """The written-out LU solve of the compiled resolve: LAPACK's row interchanges (pivoting
    happens in most of these matrices) and both substitutions."""
    from policies.rmp.resolve import _lu_solve_fused

    g = _gen(40 + n)
    M = torch.randn(32, n, n, generator=g, dtype=DT)
    b = torch.randn(32, n, generator=g, dtype=DT)
    LU, piv, _ = torch.linalg.lu_factor_ex(M)
    assert (piv != torch.arange(1, n + 1, dtype=piv.dtype)).any(-1).float().mean() > 0.5
    want = torch.linalg.lu_solve(LU, piv, b.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(_lu_solve_fused(LU, piv, b), want, rtol=1e-10, atol=1e-12)


def test_compiled_resolve_equals_eager_with_singular_entries():
    """torch.compile'd resolve (fused LU solves) equals eager on regular and singular 7x7
    entries, forward and gradient."""
    import shutil

    if shutil.which("g++") is None and shutil.which("c++") is None:
        pytest.skip("torch.compile's CPU backend needs a C++ compiler")
    g = _gen(5)
    M = torch.randn(6, 7, 7, generator=g, dtype=DT) + 4 * torch.eye(7, dtype=DT)
    A = torch.randn(7, 5, generator=g, dtype=DT)
    M[0] = A @ A.T  # rank 5: the Tikhonov branch
    M[1] = 0.0
    f = torch.randn(6, 7, generator=g, dtype=DT)
    Mc, fc = M.clone().requires_grad_(), f.clone().requires_grad_()
    Me, fe = M.clone().requires_grad_(), f.clone().requires_grad_()
    out_c = torch.compile(_resolve, dynamic=False)(fc, Mc)
    out_e = _resolve(fe, Me)
    torch.testing.assert_close(out_c, out_e, rtol=1e-9, atol=1e-10)
    w = torch.randn(6, 7, generator=g, dtype=DT)
    (out_c * w).sum().backward()
    (out_e * w).sum().backward()
    torch.testing.assert_close(fc.grad, fe.grad, rtol=1e-8, atol=1e-9)
    torch.testing.assert_close(Mc.grad, Me.grad, rtol=1e-8, atol=1e-9)


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_resolve_singular_falls_back_to_pinv(n):
    g = _gen(11 + n)
    B = 6
    # rank-deficient PSD (numerically singular, not exactly) and an exactly singular matrix;
    # non-zero singular values in [0.1, 1] relative (the n >= 3 fallback is iterated Tikhonov,
    # equal to pinv up to (mu / s^2)^2, see resolve's docstring)
    A = torch.randn(B, n, max(n - 1, 1), generator=g, dtype=DT)
    if n >= 3:
        U = torch.linalg.qr(torch.randn(B, n, n, generator=g, dtype=DT)).Q
        s = torch.cat(
            (0.1 + 0.9 * torch.rand(B, n - 1, generator=g, dtype=DT), torch.zeros(B, 1, dtype=DT)),
            1,
        )
        A = U * s.sqrt().unsqueeze(1)
    M = A @ A.transpose(-1, -2)
    if n == 1:
        M = torch.zeros(B, 1, 1, dtype=DT)
    M[0] = 0.0
    # mix in two regular entries: they must stay exact solves
    M[1] = _spd(1, n, 3)[0]
    M[2] = torch.randn(n, n, generator=g, dtype=DT) + 3 * torch.eye(n, dtype=DT)
    f = torch.randn(B, n, generator=g, dtype=DT)
    a = _resolve(f, M)
    assert torch.isfinite(a).all()
    torch.testing.assert_close(a[1:3], torch.linalg.solve(M[1:3], f[1:3]), rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(a[0], torch.zeros(n, dtype=DT))
    torch.testing.assert_close(a[3:], _pinv_solve(M[3:], f[3:]), rtol=1e-6, atol=1e-8)
    # a least-squares solution: the normal equations hold
    res = (M.transpose(-1, -2) @ ((M @ a.unsqueeze(-1)).squeeze(-1) - f).unsqueeze(-1)).squeeze(-1)
    assert res.abs().max() <= 1e-8 * f.abs().max()


def test_resolve_singular_float32_and_gradient_finite():
    v = torch.tensor([0.3, 0.7])
    u = torch.tensor([0.1, 0.3, 0.7])
    M = torch.stack([torch.outer(v, v), torch.tensor([[1.0, 2.0], [2.0, 4.0]]), torch.eye(2)])
    f = torch.tensor([[1.0, 2.0], [1.0, 2.0], [1.0, 1.0]], requires_grad=True)
    M3 = (torch.outer(u, u) + torch.outer(u.flip(0), u.flip(0))).expand(2, 3, 3)
    a3 = _resolve(torch.ones(2, 3), M3)
    torch.testing.assert_close(a3, _pinv_solve(M3, torch.ones(2, 3)), rtol=1e-3, atol=1e-3)
    a = _resolve(f, M)
    assert a.dtype == torch.float32 and torch.isfinite(a).all()
    torch.testing.assert_close(a, _pinv_solve(M, f.detach()), rtol=1e-4, atol=1e-5)
    a.sum().backward()
    assert torch.isfinite(f.grad).all()


def _rand_rmp(B: int, m: int, seed: int) -> NaturalRMP:
    """A random RMP, batch-first (the test's reference formulas); :func:`_df_rmp` for the core."""
    g = _gen(seed)
    A = torch.randn(B, m, m, generator=g, dtype=DT)
    return NaturalRMP(
        f=torch.randn(B, m, generator=g, dtype=DT),
        M=A @ A.transpose(-1, -2) + torch.eye(m, dtype=DT) + 0.3 * A,  # non-symmetric M allowed
        G=A @ A.transpose(-1, -2),
        B=torch.eye(m, dtype=DT).expand(B, m, m) * 0.5,
        L=torch.randn(B, generator=g, dtype=DT),
        V=torch.rand(B, generator=g, dtype=DT),
        Phi=torch.rand(B, generator=g, dtype=DT),
    )


def _df_rmp(r: NaturalRMP) -> NaturalRMP:
    return NaturalRMP(**{k: _df(v) for k, v in r.as_dict().items()})


def test_pullback_unit_weights_is_rmpflow():
    """No weight == weight 1 with zero gradient == RMPflow's sum J^T (f - M Jdot xd), J^T M J."""
    B, n = 5, 3
    g = _gen(0)
    x = torch.randn(B, n, generator=g, dtype=DT) + 3.0
    xd = torch.randn(B, n, generator=g, dtype=DT)
    maps = [
        AffineMap(torch.randn(2, n, generator=g, dtype=DT)),
        SphereDistanceMap(n, center=[0.0, 0.0, 0.0], radius=1.0),
    ]
    rmps = [_rand_rmp(B, 2, 1), _rand_rmp(B, 1, 2)]
    terms, one, f_ref, M_ref, G_ref = [], [], 0.0, 0.0, 0.0
    for mp, r in zip(maps, rmps, strict=True):
        _, _, Jd, Jdxd_d = pushforward(mp, _df(x), _df(xd), {})
        rd = _df_rmp(r)
        terms.append(PullbackTerm(rd, Jd, Jdxd_d))
        one.append(
            PullbackTerm(rd, Jd, Jdxd_d, torch.ones(B, dtype=DT), torch.zeros(n, B, dtype=DT))
        )
        J, Jdxd = _bf(Jd), _bf(Jdxd_d)
        JT = J.transpose(-1, -2)
        f_ref = f_ref + torch.einsum("bij,bj->bi", JT, r.f - torch.einsum("bij,bj->bi", r.M, Jdxd))
        M_ref = M_ref + JT @ r.M @ J
        G_ref = G_ref + JT @ r.G @ J
    out, out1 = pullback(terms, _df(xd)), pullback(one, _df(xd))
    torch.testing.assert_close(_bf(out.f), f_ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(_bf(out.M), M_ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(_bf(out.G), G_ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out.V, rmps[0].V + rmps[1].V, rtol=1e-12, atol=1e-12)
    for k, v in out.as_dict().items():
        torch.testing.assert_close(getattr(out1, k), v, rtol=1e-12, atol=1e-12)


def test_pullback_weighted_formula():
    """pullback* with w, grad w: f = w J^T(f - M Jdot xd) + L grad w - (xd.grad w) J^T G J xd."""
    B, n = 4, 2
    g = _gen(5)
    xd = torch.randn(B, n, generator=g, dtype=DT)
    J = torch.randn(B, 2, n, generator=g, dtype=DT)
    Jdxd = torch.randn(B, 2, generator=g, dtype=DT)
    w = torch.rand(B, generator=g, dtype=DT) + 0.1
    gw = torch.randn(B, n, generator=g, dtype=DT)
    r = _rand_rmp(B, 2, 9)
    out = pullback([PullbackTerm(_df_rmp(r), _df(J), _df(Jdxd), w, _df(gw))], _df(xd))
    out = NaturalRMP(**{k: _bf(v) for k, v in out.as_dict().items()})
    JT = J.transpose(-1, -2)
    Gp = JT @ r.G @ J
    f_ref = w[:, None] * torch.einsum("bij,bj->bi", JT, r.f - torch.einsum("bij,bj->bi", r.M, Jdxd))
    f_ref = (
        f_ref
        + r.L[:, None] * gw
        - (xd * gw).sum(-1, keepdim=True) * torch.einsum("bij,bj->bi", Gp, xd)
    )
    torch.testing.assert_close(out.f, f_ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out.G, w[:, None, None] * Gp, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out.M, w[:, None, None] * (JT @ r.M @ J), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out.B, w[:, None, None] * (JT @ r.B @ J), rtol=1e-12, atol=1e-12)
    for k in ("L", "V", "Phi"):
        torch.testing.assert_close(getattr(out, k), w * getattr(r, k), rtol=1e-12, atol=1e-12)


def test_pullback_needs_a_term():
    with pytest.raises(ValueError, match="pullback needs at least one child term"):
        pullback([], torch.zeros(2, 1))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_scalar_constants_are_cached_and_give_the_same_bits_as_python_numbers(dtype):
    from policies.rmp.algebra import scalar

    x = torch.randn(257, 3, generator=_gen(5), dtype=dtype)
    c = scalar(0.1, x)
    assert c.shape == () and c.dtype == dtype and c is scalar(0.1, x)  # one tensor per key
    assert scalar(0.1, x.float()).dtype == torch.float32
    with torch.inference_mode():  # built outside inference mode: usable under autograd later
        assert not scalar(0.37, x).is_inference()
    for v in (0.1, -2.0 / 3.0, 1e-12, 7.0):
        k = scalar(v, x)
        for got, want in (
            (x * k, x * v),
            (k * x, v * x),
            (x + k, x + v),
            (x - k, x - v),
            (k - x, v - x),
            (x / k, x / v),
        ):
            assert got.dtype == want.dtype and torch.equal(got, want)
    # ``v / x`` is ``x.reciprocal() * v`` in torch (two roundings): the same bits only for v = 1
    assert torch.equal(scalar(1.0, x) / x, 1.0 / x)
    # autograd: the constant is not a leaf that collects gradients, the input's gradient is v
    y = x.clone().requires_grad_(True)
    (y * scalar(3.0, y)).sum().backward()
    assert torch.equal(y.grad, torch.full_like(x, 3.0)) and scalar(3.0, y).grad is None


def test_scalar_cache_is_bounded(monkeypatch):
    import policies.rmp.algebra as A

    monkeypatch.setattr(A, "_SCALARS", {})
    monkeypatch.setattr(A, "_MAX_ENTRIES", 8)
    x = torch.zeros(2, dtype=DT)
    got = [A.scalar(float(i), x) for i in range(50)]
    assert len(A._SCALARS) <= 8 and [float(t) for t in got] == [float(i) for i in range(50)]


def test_scaled_damping_tag_counts_only_with_its_own_metric():
    """A damping tagged ``c G`` pulls back as ``c J^T G J`` in both pullbacks*; the same tensor
    beside another metric (e.g. after a sum) is contracted like any other damping."""
    from policies.rmp.algebra import metric_scale, scaled_metric
    from policies.rmp.group_pullback import pullback_group

    g = torch.Generator().manual_seed(3)
    B, N, n = 5, 3, 4
    G = torch.rand(1, 1, N * B, generator=g, dtype=DT) + 0.1  # rows i * B + b
    Bd = scaled_metric(0.7, G)
    r = NaturalRMP(
        f=torch.randn(1, N * B, generator=g, dtype=DT),
        M=G + 0.2,
        G=G,
        B=Bd,
        L=torch.randn(N * B, dtype=DT),
        V=torch.randn(N * B, dtype=DT),
        Phi=torch.randn(N * B, dtype=DT),
    )
    other = NaturalRMP(**{**r.as_dict(), "G": G.clone()})  # B is no longer 0.7 x this G
    assert metric_scale(r) == 0.7 and metric_scale(other) is None
    J = torch.randn(1, n, N, B, generator=g, dtype=DT)
    c = torch.randn(1, N, B, generator=g, dtype=DT)
    xd = torch.randn(n, B, generator=g, dtype=DT)
    yd = (J * xd.view(1, n, 1, B)).sum(1)
    w = torch.rand(N, B, generator=g, dtype=DT)
    want = torch.einsum("ib,nib,mib->nmb", w * Bd.view(N, B), J[0], J[0])
    for rmp in (r, other):
        got = pullback_group(rmp, J, c, yd, xd, w).B
        torch.testing.assert_close(got, want, rtol=1e-12, atol=0)
    # a wrong tag would show: B tagged as 0.7 G but beside a metric twice as large
    wrong = NaturalRMP(**{**r.as_dict(), "G": 2 * G})
    got = pullback_group(wrong, J, c, yd, xd, w).B
    torch.testing.assert_close(got, want, rtol=1e-12, atol=0)
    # the plain pullback* of a 2-D child (general Jacobian)
    Jd = torch.randn(B, 2, n, generator=g, dtype=DT)
    G2 = torch.rand(B, 2, 2, generator=g, dtype=DT)
    G2 = G2 @ G2.transpose(1, 2) + torch.eye(2, dtype=DT)
    G2d = _df(G2)
    r2 = NaturalRMP(
        f=torch.randn(2, B, dtype=DT),
        M=G2d,
        G=G2d,
        B=scaled_metric(0.3, G2d),
        L=r.L[:B],
        V=r.V[:B],
        Phi=r.Phi[:B],
    )
    out = pullback([PullbackTerm(r2, _df(Jd), torch.zeros(2, B, dtype=DT))], xd)
    want2 = Jd.transpose(1, 2) @ (0.3 * G2) @ Jd
    torch.testing.assert_close(_bf(out.B), want2, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("jacobian", ["identity", "one-row", "general"])
def test_scaled_damping_stays_tagged_through_weighted_edges(jacobian):
    """A child damping ``B = c G`` pulls back through a weighted edge (identity, 1-D and general
    Jacobian) as ``w J^T B J``, and the result is again tagged ``c G`` of the pulled-back metric,
    so an ancestor scales instead of contracting."""
    from policies.rmp.algebra import _identity_jacobian, metric_scale, scaled_metric

    g = torch.Generator().manual_seed(11)
    B, n = 6, 3
    m = {"identity": n, "one-row": 1, "general": 2}[jacobian]
    A = torch.randn(B, m, m, generator=g, dtype=DT)
    G = A @ A.transpose(1, 2) + torch.eye(m, dtype=DT)
    Gd = _df(G)
    child = NaturalRMP(
        f=torch.randn(m, B, generator=g, dtype=DT),
        M=Gd + 0.5 * torch.eye(m, dtype=DT).unsqueeze(-1),
        G=Gd,
        B=scaled_metric(0.4, Gd),
        L=torch.randn(B, generator=g, dtype=DT),
        V=torch.randn(B, generator=g, dtype=DT),
        Phi=torch.randn(B, generator=g, dtype=DT),
    )
    x = torch.randn(n, B, generator=g, dtype=DT)
    J = (
        _identity_jacobian(x)
        if jacobian == "identity"
        else torch.randn(m, n, B, generator=g, dtype=DT)
    )
    w = torch.rand(B, generator=g, dtype=DT) + 0.5
    gw = torch.randn(n, B, generator=g, dtype=DT)
    term = PullbackTerm(child, J, torch.randn(m, B, generator=g, dtype=DT), w, gw)
    out = pullback([term], torch.randn(n, B, generator=g, dtype=DT))
    Jf = _bf(J).contiguous()
    want = w.view(-1, 1, 1) * (Jf.transpose(1, 2) @ (0.4 * G) @ Jf)
    torch.testing.assert_close(_bf(out.B), want, rtol=1e-12, atol=1e-14)
    assert metric_scale(out) == 0.4
