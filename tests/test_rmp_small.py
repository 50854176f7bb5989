"""policies.rmp.small: the closed-form contractions equal the torch expressions they replace
(values and gradients, broadcasting, every size up to SMALL and the fallback above it)."""

from __future__ import annotations

import pytest
import torch

from policies.rmp.small import SMALL, dot, mv, norm

DT = torch.float64


@pytest.mark.parametrize("n", range(1, SMALL + 3))
def test_dot_norm_and_mv_equal_torch(n):
    g = torch.Generator().manual_seed(n)
    a = torch.randn(5, 3, n, generator=g, dtype=DT, requires_grad=True)
    b = torch.randn(5, 1, n, generator=g, dtype=DT, requires_grad=True)  # broadcast over 3
    A = torch.randn(5, 3, 4, n, generator=g, dtype=DT, requires_grad=True)
    cases = [
        (dot(a, b), (a * b).sum(-1)),
        (dot(a, b, keepdim=True), (a * b).sum(-1, keepdim=True)),
        (norm(a), a.norm(dim=-1)),
        (mv(A, a), (A @ a.unsqueeze(-1)).squeeze(-1)),
    ]
    for got, want in cases:
        assert got.shape == want.shape
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
        w = torch.randn(want.shape, generator=g, dtype=DT)
        ga = torch.autograd.grad((got * w).sum(), (a, b, A), allow_unused=True)
        gb = torch.autograd.grad((want * w).sum(), (a, b, A), allow_unused=True)
        for x, y in zip(ga, gb, strict=True):
            assert (x is None) == (y is None)
            if x is not None:
                torch.testing.assert_close(x, y, rtol=1e-12, atol=1e-12)
