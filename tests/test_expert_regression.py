"""The shipped experts reproduce their recorded float64 actions (tests/data/expert_actions.npz).

The states and actions were recorded with ``python -m tests.data.record_expert_actions`` before the
RMP core was restructured (stacked groups, lean hot path); re-record (that script, ``--env NAME``)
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


@pytest.mark.parametrize("short", list(ENVS))
def test_expert_reproduces_recorded_actions(short):
    obs, want = _load(short)
    env_id = ENVS[short][0]
    expert = make_policy("expert", env_id).double()
    assert sorted(obs) == sorted(expert.obs_keys)
    assert want.shape == (300, obs["q"].shape[1]) and np.isfinite(want).all()
    with torch.no_grad():
        got = expert.act({k: torch.as_tensor(v) for k, v in obs.items()}).numpy()
    err = np.abs(got - want) / (1.0 + np.abs(want))
    assert err.max() <= 1e-8, f"{short}: max relative deviation {err.max():.3g}"
