"""The Ray backend: same cell files and leaderboard rows as the local one; failures and resume."""

from __future__ import annotations

import importlib.util
import json

import pytest
import torch

from benchmarks.pipeline import runner
from benchmarks.protocol.datasets import generate_dataset

needs_ray = pytest.mark.skipif(
    importlib.util.find_spec("ray") is None,
    reason='needs the ray extra: pip install "rmp-envs[ray]"',
)

torch.set_num_threads(1)

# Fields that depend on when / how long / from which checkout state a cell ran, not on the result.
TIME_FIELDS = {"timestamp", "train_seconds", "eval_seconds", "git_commit"}


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    for split in ("train", "test"):
        generate_dataset("2d1level", split, d, size="quick")
    return d


def _cells(out):
    return {p.name: p for p in sorted((out / "cells").iterdir())}


def _row(path):
    return {k: v for k, v in json.loads(path.read_text()).items() if k not in TIME_FIELDS}


@needs_ray
def test_ray_rows_and_files_equal_local(tmp_path, data_dir):
    import ray

    common = dict(
        suite="quick",
        envs=("2d1level",),
        methods=("expert", "mlp"),
        seeds=(0,),
        data_dir=str(data_dir),
        plots=False,
    )
    local, remote = tmp_path / "local", tmp_path / "ray"
    assert runner.run_suite(runner.SuiteConfig(**common, out=str(local), workers=1)) == 0
    assert (
        runner.run_suite(runner.SuiteConfig(**common, out=str(remote), backend="ray", workers=2))
        == 0
    )
    assert not ray.is_initialized()  # the instance it started is shut down
    a, b = _cells(local), _cells(remote)
    assert list(a) == list(b) and len(a) == 2
    for name in a:
        files = sorted(p.name for p in a[name].iterdir())
        assert files == sorted(p.name for p in b[name].iterdir())
        for f in files:
            if f.startswith("row"):
                assert _row(a[name] / f) == _row(b[name] / f), f"{name}/{f}"
            elif f != "train.json":  # train.json holds train_seconds only
                assert (a[name] / f).read_bytes() == (b[name] / f).read_bytes(), f"{name}/{f}"
    # the leaderboard rows, too (the dataset column names the driver's data directory)
    from benchmarks.report.leaderboard import read_leaderboard

    ra, rb = (read_leaderboard(d / "leaderboard.csv") for d in (local, remote))
    strip = (
        [{k: v for k, v in r.items() if k not in TIME_FIELDS} for r in ra],
        [{k: v for k, v in r.items() if k not in TIME_FIELDS} for r in rb],
    )
    assert repr(strip[0]) == repr(strip[1])  # repr: NaN == NaN
    assert ra[0]["dataset"] == f"{data_dir}/2d1level"


@needs_ray
def test_ray_failing_cell_is_reported_others_land_and_rerun_completes(tmp_path, data_dir):
    import ray

    ok = runner.CellConfig("rmp_envs/2d1level-v0", "expert", 0, "quick", None)
    broken = runner.CellConfig("rmp_envs/2d2level-v0", "expert", 0, "quick", None)  # no dataset yet
    out = tmp_path / "out"
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    try:
        logs: list[str] = []
        fails = runner.run_cells([ok, broken], out, data_dir, backend="ray", log=logs.append)
        assert [c for c, _ in fails] == [broken]
        assert "dataset 2d2level/test not found" in fails[0][1]  # the task's own traceback
        assert (runner.cell_dir(out, ok) / "row.json").exists()
        assert not (runner.cell_dir(out, broken) / "row.json").exists()
        assert any("FAILED" in m for m in logs)
        assert ray.is_initialized()  # an instance it did not start is left running

        generate_dataset("2d2level", "test", data_dir, size="quick")  # fix the cause, rerun
        logs.clear()
        assert runner.run_cells([ok, broken], out, data_dir, backend="ray", log=logs.append) == []
        assert any("1 of 2 cells already finished" in m for m in logs)
        row = json.loads((runner.cell_dir(out, broken) / "row.json").read_text())
        assert row["env"] == "2d2level" and row["success_rate"] == 1.0
        assert row["dataset"] == f"{data_dir}/2d2level"
    finally:
        ray.shutdown()


def test_unknown_backend_and_address_without_ray_are_refused(tmp_path):
    with pytest.raises(ValueError, match="unknown backend 'dask'"):
        runner.run_cells([], tmp_path, tmp_path, backend="dask")
    with pytest.raises(ValueError, match="needs backend='ray'"):
        runner.run_cells([], tmp_path, tmp_path, address="auto")


def test_missing_ray_gives_an_actionable_import_error(monkeypatch):
    import sys

    from benchmarks.pipeline.backends import import_ray

    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ImportError, match=r'pip install "rmp-envs\[ray\]"'):
        import_ray()


# the fine-tuning rows also differ in these: throughput and evaluation time
FINETUNE_TIME_FIELDS = TIME_FIELDS | {"steps_per_second", "eval_seconds_training"}


@needs_ray
def test_ray_runs_the_finetuning_cells_with_the_local_files(tmp_path, data_dir):
    """``rmp-bench run --algo ppo --backend ray``: the BC checkpoint and the dataset are shipped to
    each task; the fine-tuning cells' files are the local backend's (paths, config hash and all)."""
    import ray

    common = dict(
        suite="quick",
        envs=("2d1level",),
        methods=("rmpfusion",),
        seeds=(0,),
        data_dir=str(data_dir),
        plots=False,
        algo="ppo",
    )
    local, remote = tmp_path / "local", tmp_path / "ray"
    assert runner.run_suite(runner.SuiteConfig(**common, out=str(local), workers=1)) == 0
    assert (
        runner.run_suite(runner.SuiteConfig(**common, out=str(remote), backend="ray", workers=2))
        == 0
    )
    assert not ray.is_initialized()
    names = sorted(p.name for p in (local / "finetune").iterdir() if p.is_dir())
    assert names == ["2d1level__ppo__s0", "2d1level__rmpfusion+ppo__s0"]
    assert names == sorted(p.name for p in (remote / "finetune").iterdir() if p.is_dir())
    for name in names:
        a, b = local / "finetune" / name, remote / "finetune" / name
        files = sorted(p.name for p in a.iterdir())
        assert files == sorted(p.name for p in b.iterdir())
        for f in ("curve.csv", "rollouts.npz", "policy.pt"):
            if (a / f).exists():
                assert (a / f).read_bytes() == (b / f).read_bytes(), f"{name}/{f}"
        # the config and row name each run's own BC checkpoint (OUT/cells/...): the only difference
        ca = (a / "config.json").read_text().replace(str(local), str(remote))
        assert ca == (b / "config.json").read_text(), name
        ra, rb = (json.loads((d / "row.json").read_text()) for d in (a, b))
        strip = [{k: v for k, v in r.items() if k not in FINETUNE_TIME_FIELDS} for r in (ra, rb)]
        strip[0] = json.loads(json.dumps(strip[0]).replace(str(local), str(remote)))
        strip[0]["config_hash"] = strip[1]["config_hash"] = None  # of the two configs
        assert repr(strip[0]) == repr(strip[1]), name
        from benchmarks.io import config_hash

        assert rb["config_hash"] == config_hash(json.loads((b / "config.json").read_text()))
        assert ra["config_hash"] == config_hash(json.loads((a / "config.json").read_text()))
    row = json.loads((remote / "finetune" / names[1] / "row.json").read_text())
    assert row["bc_checkpoint"].startswith(f"{remote}/cells/2d1level__rmpfusion__s0__")
    assert row["dataset"] == f"{data_dir}/2d1level"
