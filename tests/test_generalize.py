"""Multi-obstacle generalisation: a one-cylinder rmpfusion checkpoint runs in 2- and 3-cylinder trees."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from benchmarks.pipeline.generalize import load_for_obstacles
from policies import make_policy

pytestmark = pytest.mark.mujoco
torch.set_num_threads(1)


@pytest.mark.parametrize("n", [2, 3])
def test_checkpoint_loads_into_larger_tree(tmp_path, n):
    one = make_policy("rmpfusion", "FrankaObstacle", seed=4)
    with torch.no_grad():
        for p in one.parameters():
            p.add_(0.05 * torch.randn_like(p))
    one.save(tmp_path / "p.pt")
    many = load_for_obstacles(tmp_path / "p.pt", n)
    assert many.n_params == one.n_params
    for a, b in zip(one.parameters(), many.parameters(), strict=True):
        assert torch.equal(a, b)
    # the extra cylinders far away: the n-cylinder policy acts like the one-cylinder one
    rng = np.random.default_rng(0)
    q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8]) + rng.uniform(-0.1, 0.1, 7)
    obs1 = {
        "q": q,
        "qd": np.zeros(7),
        "goal": np.array([0.5, 0.2, 0.3]),
        "obstacles": np.array([[0.5, -0.3, 0.05, 0.4]]),
    }
    far = np.array([[5.0, 5.0, 0.05, 0.4]] * (n - 1))
    obsn = {**obs1, "obstacles": np.concatenate([obs1["obstacles"], far])}
    a1 = one.double().evaluate(obs1).qdd
    an = many.double().evaluate(obsn).qdd
    np.testing.assert_allclose(an.detach().numpy(), a1.detach().numpy(), rtol=1e-2, atol=1e-3)


def test_mismatched_checkpoint_is_refused(tmp_path):
    make_policy("rmpfusion", "2d1level").save(tmp_path / "p.pt")
    with pytest.raises(TypeError):
        load_for_obstacles(tmp_path / "p.pt", 2)
