"""policies.rmp.small: the closed-form contractions equal the torch expressions they replace
(values and gradients, broadcasting, every size up to SMALL and the fallback above it), and the
two forms the row count chooses between give the same numbers."""

from __future__ import annotations

import pytest
import torch

from policies.rmp.small import ROWS, SMALL, dot, mv, norm

DT = torch.float64


@pytest.mark.parametrize("batch", [5, ROWS])  # torch operations / closed forms
@pytest.mark.parametrize("n", range(1, SMALL + 3))
def test_dot_norm_and_mv_equal_torch(n, batch):
    g = torch.Generator().manual_seed(n)
    a = torch.randn(batch, 3, n, generator=g, dtype=DT, requires_grad=True)
    b = torch.randn(batch, 1, n, generator=g, dtype=DT, requires_grad=True)  # broadcast over 3
    A = torch.randn(batch, 3, 4, n, generator=g, dtype=DT, requires_grad=True)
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


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n", range(2, SMALL + 1))
def test_few_rows_give_the_bits_of_many_rows(n, dtype):
    """The rows of a small batch (torch operations) equal the same rows inside a large batch
    (closed forms) bit for bit: one state gets the numbers of a batch."""
    g = torch.Generator().manual_seed(n)
    a = (
        torch.randn(ROWS, n, generator=g, dtype=DT) * 10 ** (4 * torch.rand(ROWS, n, generator=g))
    ).to(dtype)
    b = torch.randn(ROWS, n, generator=g, dtype=DT).to(dtype)
    A = torch.randn(ROWS, 3, n, generator=g, dtype=DT).to(dtype)
    big = dot(a, b), norm(a), mv(A, b)
    for i in range(0, ROWS, 97):
        small = dot(a[i : i + 1], b[i : i + 1]), norm(a[i : i + 1]), mv(A[i : i + 1], b[i : i + 1])
        for x, y in zip(small, big, strict=True):
            assert torch.equal(x[0], y[i])
