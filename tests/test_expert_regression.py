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


@pytest.mark.parametrize("short", [s for s in ENVS if not ENVS[s][0].startswith("rmp_envs/Franka")])
def test_the_column_replay_reproduces_recorded_actions(short):
    """At a wide batch (the recorded states tiled to >= COLUMN_MIN_BATCH rows) the lean path
    replays on columns (policies.columns): bitwise eager at that batch, and every copy of the
    states gives the recorded actions."""
    from policies.columns import COLUMN_MIN_BATCH, ColumnReplay

    obs, want = _load(short)
    expert = make_policy("expert", ENVS[short][0]).double()
    reps = -(-COLUMN_MIN_BATCH // len(want))
    wide = {k: torch.as_tensor(np.tile(v, (reps,) + (1,) * (v.ndim - 1))) for k, v in obs.items()}
    with torch.no_grad():
        expert.act(wide)
        got = expert.act(wide)
        t = expert._traced
        assert isinstance(t._traces[t._signature(wide)][0], ColumnReplay), t.column_failures
        assert torch.equal(got, expert._act_eager(dict(wide)))
    got = got.numpy().reshape(reps, *want.shape)
    err = np.abs(got - want) / (1.0 + np.abs(want))
    assert err.max() <= 1e-8, f"{short}: max relative deviation {err.max():.3g}"
