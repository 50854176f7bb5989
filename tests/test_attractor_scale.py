"""benchmarks.attractor_scale: the scaled attractor weight keeps the tree an RMP-tree (energy identity)."""

from __future__ import annotations

import pytest
import torch

from benchmarks.attractor_scale import EDGE, scaled_attractor
from policies import make_policy
from policies.franka import franka_policy
from tests.rmp_trees import energy_residual
from tests.test_franka_tree import _inputs

torch.set_num_threads(1)

ENV_ID = "rmp_envs/FrankaObstacle-v0"


def test_scaled_attractor_keeps_the_energy_identity_and_changes_the_action():
    q, qd, aux = _inputs(1, seed=5)
    base = franka_policy("rmpfusion", ENV_ID, seed=1).double()
    scaled = scaled_attractor(franka_policy("rmpfusion", ENV_ID, seed=1).double(), 2.0)
    assert energy_residual(scaled.tree, q, qd, aux) <= 1e-6
    a0, a1 = base.tree(q, qd, aux), scaled.tree(q, qd, aux)
    assert not torch.allclose(a0.qdd, a1.qdd)
    # scaling the value alone (not its gradient) breaks the identity: the test can fail
    broken = franka_policy("rmpfusion", ENV_ID, seed=1).double()
    w = broken.tree.weights[EDGE]
    inner = w.value_and_grad
    w.value_and_grad = lambda x, aux: (2.0 * inner(x, aux)[0], inner(x, aux)[1])
    assert energy_residual(broken.tree, q, qd, aux) > 1e-3


def test_scaled_attractor_refuses_bad_input():
    with pytest.raises(ValueError, match=r"^scale must be a finite number > 0, got 0.0$"):
        scaled_attractor(franka_policy("rmpfusion", ENV_ID), 0.0)
    with pytest.raises(
        ValueError,
        match=r"^MLPPolicy has no 'ee->attractor' weight; give a Franka rmpfusion policy$",
    ):
        scaled_attractor(make_policy("mlp", ENV_ID), 2.0)
