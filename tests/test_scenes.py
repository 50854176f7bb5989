"""The data axis (``--scenes``): training sets of N scenes at the same number of trajectories and
samples, generated on demand, checksummed, carried in the rows and hashed into the cells."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from benchmarks.io import canonical_json, config_hash
from benchmarks.pipeline.cell import make_cell
from benchmarks.pipeline.runner import ensure_data
from benchmarks.protocol.datasets import (
    DatasetChecksumError,
    dataset_spec,
    file_name,
    load_dataset,
    own_scenes,
    scenes_spec,
)
from benchmarks.report.leaderboard import read_leaderboard


def test_scenes_spec_spreads_the_same_trajectories():
    spec = dataset_spec("2d2level", "train")
    assert (spec.n_envs, spec.n_traj) == (20, 50)
    assert scenes_spec(spec, None) is spec and scenes_spec(spec, 20) is spec
    s200 = scenes_spec(spec, 200)
    assert (s200.n_envs, s200.n_traj) == (200, 5) and s200.n_samples == spec.n_samples
    assert dataclasses.replace(s200, n_envs=20, n_traj=50) == spec
    with pytest.raises(ValueError, match=r"scenes must divide the 1000 training trajectories"):
        scenes_spec(spec, 300)
    with pytest.raises(ValueError, match="applies to the train split only"):
        scenes_spec(dataset_spec("2d2level", "test"), 10)
    with pytest.raises(ValueError, match="its training data has one scene"):
        own_scenes("FrankaObstacle", "train", 5)
    assert file_name("train", 200) == "train_scenes200.npz" and file_name("train") == "train.npz"


def test_the_default_scene_count_is_the_default_cell():
    base = make_cell("2d2level", "mlp", 0, "paper", {})
    assert make_cell("2d2level", "mlp", 0, "paper", {}, scenes=20) == base
    other = make_cell("2d2level", "mlp", 0, "paper", {}, scenes=200)
    assert other.scenes == 200 and other.n_scenes == 200 and base.n_scenes == 20
    assert config_hash(other) != config_hash(base)
    assert '"scenes":null' in canonical_json(base) and '"scenes":200' in canonical_json(other)


def test_ensure_data_generates_checks_and_refuses_a_modified_scene_set(tmp_path):
    shas = ensure_data(["2d1level"], tmp_path, "quick", scenes=8, log=lambda *a: None)
    n = own_scenes("2d1level", "train", 8, "quick")
    assert n == 8
    ds = load_dataset("2d1level", "train", tmp_path, 8)
    default = dataset_spec("2d1level", "train", "quick")
    assert (
        len(np.unique(ds.arrays["env"])) == 8 and ds.sha256 == shas["rmp_envs/2d1level-v0"]["train"]
    )
    assert len(ds.arrays["episode_q0"]) == default.n_envs * default.n_traj
    assert len(ds) == default.n_envs * default.n_traj * default.n_samples
    entry = json.loads((tmp_path / "2d1level" / "manifest.json").read_text())["files"]
    assert entry["train_scenes8.npz"]["spec"]["n_envs"] == 8
    assert "train.npz" not in entry  # the default set is not needed
    again = ensure_data(["2d1level"], tmp_path, "quick", scenes=8, log=lambda *a: None)
    assert again == shas  # cached
    path = tmp_path / "2d1level" / "train_scenes8.npz"
    path.write_bytes(path.read_bytes()[:-10] + b"0123456789")
    with pytest.raises(DatasetChecksumError, match="does not match the manifest"):
        load_dataset("2d1level", "train", tmp_path, 8)


def test_run_with_scenes_writes_the_scenes_column(tmp_path):
    from benchmarks.cli import main

    args = ["run", "--suite", "quick", "--env", "2d1level", "--method", "linear", "zero"]
    args += ["--scenes", "8", "--out", str(tmp_path), "--workers", "1", "--no-plots"]
    assert main(args) == 0
    rows = read_leaderboard(tmp_path / "leaderboard.csv")
    assert {r["method"]: r["scenes"] for r in rows} == {"linear": 8, "zero": 8}
    assert all(r["batch_loss"] > 0 for r in rows)
