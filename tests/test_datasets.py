"""Datasets: deterministic regeneration, manifest, checksum refusal, paper-protocol shapes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from benchmarks.io import sha256_file
from benchmarks.protocol.datasets import (
    DatasetChecksumError,
    dataset_spec,
    generate_dataset,
    load_dataset,
    verify_dataset,
)

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def quick_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    generate_dataset("2d2level", "train", d, size="quick")
    generate_dataset("2d2level", "test", d, size="quick")
    return d


def test_regeneration_gives_same_checksum(quick_dir, tmp_path):
    again = generate_dataset("2d2level", "train", tmp_path, size="quick")
    assert again.sha256 == sha256_file(quick_dir / "2d2level" / "train.npz")


def test_manifest_contents(quick_dir):
    m = json.loads((quick_dir / "2d2level" / "manifest.json").read_text())
    assert m["schema_version"] == 1 and m["env_id"] == "rmp_envs/2d2level-v0"
    entry = m["files"]["train.npz"]
    assert entry["sha256"] == sha256_file(quick_dir / "2d2level" / "train.npz")
    assert entry["spec"]["seed"] == 1000 and entry["spec"]["n_samples"] == 60
    assert {"package_version", "git_commit", "torch_version"} <= set(entry["versions"])


def test_samples_follow_the_protocol(quick_dir):
    spec = dataset_spec("rmp_envs/2d2level-v0", "train", "quick")
    ds = load_dataset("2d2level", "train", quick_dir)
    a = ds.arrays
    n_traj = spec.n_envs * spec.n_traj
    assert len(ds) == n_traj * spec.n_samples
    assert a["obstacles"].shape == (len(ds), 2, 3) and a["action"].shape == (len(ds), 2)
    assert set(np.unique(a["env"])) == set(range(spec.n_envs))
    # unique initial states, and every trajectory has 60 samples equidistant in time
    assert len(np.unique(a["episode_q0"], axis=0)) == n_traj
    for e in range(n_traj):
        t = a["time"][a["episode"] == e]
        assert len(t) == 60 and t[0] == 0.0
        assert np.allclose(np.diff(t), np.diff(t).mean(), atol=0.011)
    # actions are the expert's at the recorded states
    from policies import make_policy

    expert = make_policy("expert", "2d2level").double()
    with torch.no_grad():
        pred = expert(ds.observations(slice(0, 50))).numpy()
    np.testing.assert_allclose(pred, a["action"][:50], rtol=1e-12, atol=1e-12)


def test_train_and_test_environments_differ(quick_dir):
    tr = load_dataset("2d2level", "train", quick_dir).episodes()
    te = load_dataset("2d2level", "test", quick_dir).episodes()
    assert not any(np.allclose(g, h) for g in te["goal"] for h in tr["goal"])


def test_checksum_mismatch_is_refused(quick_dir, tmp_path):
    import shutil

    d = tmp_path / "copy"
    shutil.copytree(quick_dir, d)
    path = d / "2d2level" / "train.npz"
    raw = bytearray(path.read_bytes())
    raw[-100] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(DatasetChecksumError, match="does not match the manifest"):
        load_dataset("2d2level", "train", d)
    with pytest.raises(FileNotFoundError, match="rmp-bench data generate --env 2d1level"):
        verify_dataset("2d1level", "train", d)


def test_committed_paper_datasets_verify():
    for env in ("2d1level", "2d2level", "FrankaObstacle"):
        for split in ("train", "test"):
            verify_dataset(env, split, "data")
