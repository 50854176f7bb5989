"""Model selection of the MLP baselines (benchmarks.protocol.validation): held-out training scenes or
trajectories, the policy of the lowest validation MSE, the test split never read."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from benchmarks.algorithms.bc import SelectingFitter, TrainConfig, batch_loss, train_policy
from benchmarks.pipeline.cell import make_cell
from benchmarks.protocol.datasets import Dataset, load_dataset
from benchmarks.protocol.methods import build_policy, get_method
from benchmarks.protocol.validation import SPLIT_SEED, holdout_split

torch.set_num_threads(1)
DATA = Path(__file__).resolve().parents[1] / "data"


def _scenes(ds: Dataset, scenes: list[int]) -> Dataset:
    keep = np.isin(ds.arrays["env"], scenes)
    n = len(ds)
    arrays = {k: (v[keep] if v.shape[:1] == (n,) else v) for k, v in ds.arrays.items()}
    return Dataset(arrays, ds.manifest, ds.sha256, ds.path)


@pytest.fixture(scope="module")
def small():
    """6 scenes of the 2d2level training data (a learner memorises them quickly)."""
    return _scenes(load_dataset("2d2level", "train", DATA), [0, 1, 2, 3, 4, 5])


def _params(policy) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1) for p in policy.parameters()])


def test_holdout_split_holds_out_whole_scenes_and_whole_trajectories(small):
    fit, val = holdout_split(small, 0.34)
    f_env, v_env = set(fit.arrays["env"]), set(val.arrays["env"])
    assert f_env.isdisjoint(v_env) and f_env | v_env == set(range(6)) and len(v_env) == 2
    assert len(fit) + len(val) == len(small)
    franka = load_dataset("FrankaObstacle", "train", DATA)
    fit, val = holdout_split(franka, 0.2)
    f_ep, v_ep = set(fit.arrays["episode"]), set(val.arrays["episode"])
    assert f_ep.isdisjoint(v_ep) and len(v_ep) == 22 and len(f_ep) == 88
    # the draw has its own seed, not the training seed
    again = holdout_split(franka, 0.2, SPLIT_SEED)[1]
    assert set(again.arrays["episode"]) == v_ep
    with pytest.raises(ValueError, match=r"validation fraction must lie in \(0, 1\), got 1.0"):
        holdout_split(small, 1.0)


def test_the_returned_policy_is_the_lowest_validation_loss_not_the_last_iteration(small):
    cfg = TrainConfig(
        "mlp",
        "rmp_envs/2d2level-v0",
        0,
        1500,
        optimizer="adam",
        lr=3e-2,
        eval_every=100,
        lr_final_fraction=1.0,
        validation=0.34,
    )
    fit_part, val = holdout_split(small, cfg.validation)
    fit = SelectingFitter(cfg, build_policy("mlp", "2d2level"), fit_part, val, val)
    fit.run(cfg.iterations)
    last = _params(fit.policy)
    res = fit.result()
    curve = [r["val_loss"] for r in res.curve]
    best = int(np.argmin(curve))
    assert res.curve[best]["iteration"] == res.row["selected_iteration"] < cfg.iterations
    assert not torch.equal(_params(res.policy), last)  # early stopping went back
    assert batch_loss(res.policy, val) == pytest.approx(min(curve), rel=1e-6)
    assert batch_loss(res.policy, val) < curve[-1]


def test_selection_never_reads_the_test_split(small):
    """Training with a scrambled test split gives bitwise the same selected policy."""
    test = load_dataset("2d2level", "test", DATA)
    bad = dataclasses.replace(test, arrays={**test.arrays, "action": -7 * test.arrays["action"]})
    cfg = TrainConfig(
        "mlp",
        "rmp_envs/2d2level-v0",
        0,
        400,
        optimizer="adam",
        lr=1e-2,
        eval_every=50,
        validation=0.34,
    )
    out = []
    for t in (test, bad):
        res = train_policy(cfg, build_policy("mlp", "2d2level"), small, t)
        out.append((_params(res.policy), res.row["selected_iteration"], res.row["val_loss"]))
    assert torch.equal(out[0][0], out[1][0]) and out[0][1:] == out[1][1:]


def test_snapshots_are_the_best_policy_up_to_their_iteration():
    franka = load_dataset("FrankaObstacle", "train", DATA)
    cfg = TrainConfig(
        "mlp",
        "rmp_envs/FrankaObstacle-v0",
        0,
        200,
        optimizer="adam",
        lr=3e-2,
        snapshots=(0, 100, 200),
        eval_every=20,
        lr_final_fraction=1.0,
        validation=0.2,
    )
    fit_part, val = holdout_split(franka, 0.2)
    fit = SelectingFitter(cfg, build_policy("mlp", "FrankaObstacle"), fit_part, val, val)
    fit.run(cfg.iterations)
    res = fit.result()
    probe = build_policy("mlp", "FrankaObstacle")
    for s in cfg.snapshots:
        probe.load_state_dict(res.snapshots[s])
        best = min(r["val_loss"] for r in res.curve if r["iteration"] <= s)
        assert batch_loss(probe, val) == pytest.approx(best, rel=1e-6)
    with pytest.raises(ValueError, match="snapshot 30 is not a learning-curve point"):
        bad = dataclasses.replace(cfg, snapshots=(0, 30))
        SelectingFitter(bad, build_policy("mlp", "FrankaObstacle"), fit_part, val, val).run(40)


@pytest.mark.parametrize("method", ["mlp", "mlp-large", "mlp-ego"])
def test_the_mlp_baselines_train_with_model_selection(method):
    assert get_method(method).validation == 0.2
    cell = make_cell("2d2level", method, 0, "paper", {})
    assert cell.train.validation == 0.2 and "lowest validation MSE" in cell.checkpoint_rule
    assert make_cell("2d2level", method, 0, "paper", {}, algo="dagger").train.validation == 0
    assert make_cell("2d2level", "rmpfusion", 0, "paper", {}).train.validation == 0
