"""The energy identity dV_r/dt = -qd^T B_r qd (Theorem 2, ERRATA.md) on random RMP-trees*."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from policies.rmp import algebra
from tests.rmp_trees import energy_residual, random_state, random_tree

torch.set_num_threads(1)


@settings(max_examples=8, deadline=None)
@given(depth=st.integers(1, 3), seed=st.integers(0, 10_000))
def test_energy_identity_random_trees(depth, seed):
    tree = random_tree(depth, seed).double()
    q, qd, aux = random_state(seed)
    assert energy_residual(tree, q, qd, aux) <= 1e-6


def test_energy_identity_fails_without_h(monkeypatch):
    """Drop the correction h_i from pullback*: the identity must break (the test can fail)."""
    tree = random_tree(2, 3).double()
    q, qd, aux = random_state(3)
    assert energy_residual(tree, q, qd, aux) <= 1e-6

    original = algebra.pullback

    def pullback_without_h(terms, xd, **kw):
        stripped = [algebra.PullbackTerm(t.rmp, t.J, t.Jdot_xdot, t.w, None) for t in terms]
        return original(stripped, xd, **kw)

    monkeypatch.setattr("policies.rmp.tree.pullback", pullback_without_h)
    assert energy_residual(tree, q, qd, aux) > 1e-3


def test_energy_identity_fails_without_curvature(monkeypatch):
    """Drop Jdot xdot: the identity must break too."""
    tree = random_tree(1, 5).double()
    q, qd, aux = random_state(5)
    original = algebra.pullback

    def pullback_flat(terms, xd, **kw):
        stripped = [
            algebra.PullbackTerm(t.rmp, t.J, torch.zeros_like(t.Jdot_xdot), t.w, t.grad_w)
            for t in terms
        ]
        return original(stripped, xd, **kw)

    monkeypatch.setattr("policies.rmp.tree.pullback", pullback_flat)
    assert energy_residual(tree, q, qd, aux) > 1e-3


@pytest.mark.parametrize("seed", [0, 1])
def test_closed_loop_V_non_increasing(seed):
    """Integrate the resolved flow with small steps: V never rises beyond integration error."""
    tree = random_tree(1, seed).double()
    q, qd, aux = random_state(seed, batch=4)
    dt = 1e-3
    with torch.no_grad():
        V_prev = tree(q, qd, aux).V
        for _ in range(150):
            out = tree(q, qd, aux)
            # semi-implicit midpoint-ish step (velocity Verlet on the current acceleration)
            q = q + dt * qd + 0.5 * dt * dt * out.qdd
            qd = qd + dt * out.qdd
            V = tree(q, qd, aux).V
            assert torch.all(V_prev + 1e-4 * (1 + V_prev.abs()) >= V)
            V_prev = V
