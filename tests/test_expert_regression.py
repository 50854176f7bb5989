"""The shipped experts reproduce their recorded float64 actions (tests/data/expert_actions.npz).

The states and actions were recorded with ``python -m tests.data.record_expert_actions`` with the unrolled
reference trees in float64; re-record (that script, ``--env NAME``)
only after an intended change of an expert, and say so in the commit.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policies import make_policy
from tests.data.record_expert_actions import ENVS, PATH

torch.set_num_threads(1)


def _load(short: str) -> tuple[dict[str, np.ndarray], np.ndarray]:
    with np.load(PATH, allow_pickle=False) as data:
        prefix = f"{short}:"
        arrays = {k[len(prefix) :]: data[k] for k in data.files if k.startswith(prefix)}
    action = arrays.pop("action")
    return arrays, action


# float32: 1e-5; the Franka tree's 7x7 resolve amplifies float32 rounding to ~1.4e-5
_FLOAT32_TOL = {"2d1level": 1e-5, "2d2level": 1e-5, "FrankaObstacle": 2e-5}


@pytest.mark.parametrize(
    ("short", "dtype"), [(s, d) for s in ENVS for d in (torch.float64, torch.float32)]
)
def test_expert_reproduces_recorded_actions(short, dtype):
    """Per state, the deviation relative to ``1 + max |a|``: 1e-10 in float64, 1e-5 in float32
    (:data:`_FLOAT32_TOL`)."""
    obs, want = _load(short)
    env_id = ENVS[short][0]
    expert = make_policy("expert", env_id).to(dtype)
    assert sorted(obs) == sorted(expert.obs_keys)
    assert want.shape == (300, obs["q"].shape[1]) and np.isfinite(want).all()
    with torch.no_grad():
        got = expert.act({k: torch.as_tensor(v, dtype=dtype) for k, v in obs.items()})
    err = np.abs(got.double().numpy() - want) / (1.0 + np.abs(want).max(1, keepdims=True))
    tol = 1e-10 if dtype == torch.float64 else _FLOAT32_TOL[short]
    assert err.max() <= tol, f"{short} {dtype}: max relative deviation {err.max():.3g}"
