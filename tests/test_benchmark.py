"""The benchmark pipeline end to end (quick suite, reduced), resume, CSV schema and provenance."""

from __future__ import annotations

import csv
import json

import pytest
import torch

from benchmarks import cell as cellmod
from benchmarks.cli import main
from benchmarks.leaderboard import COLUMNS, read_leaderboard

torch.set_num_threads(1)


def _quick_run_args(out, *methods: str, in_process: bool = False) -> list[str]:
    """``rmp-bench run`` on the quick 2d1level suite, seed 0; ``in_process``: one worker, no plots
    (a monkeypatched ``run_cell`` cannot cross to spawned workers)."""
    args = ["run", "--suite", "quick", "--env", "2d1level", "--method", *methods, "--seeds", "0"]
    args += ["--out", str(out)]
    return args + (["--no-plots", "--workers", "1"] if in_process else [])


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("results")
    code = main(_quick_run_args(out, "expert", "rmpfusion", "mlp"))
    return out, code


def test_quick_suite_end_to_end(quick_run):
    out, code = quick_run
    assert code == 0
    rows = read_leaderboard(out / "leaderboard.csv")
    assert {(r["env"], r["method"]) for r in rows} == {
        ("2d1level", m) for m in ("expert", "rmpfusion", "mlp")
    }
    with open(out / "leaderboard.csv") as f:
        header = next(csv.reader(f))
    assert header[: len(COLUMNS)] == list(COLUMNS)
    by = {r["method"]: r for r in rows}
    assert by["expert"]["success_rate"] == 1.0 and by["expert"]["collision_rate"] == 0.0
    assert by["rmpfusion"]["lyapunov_monotone"] == 1.0  # Theorem 2, even after 300 iterations
    assert by["rmpfusion"]["collision_rate"] == 0.0
    assert (
        0
        <= by["mlp"]["success_ci_low"]
        <= by["mlp"]["success_rate"]
        <= by["mlp"]["success_ci_high"]
        <= 1
    )
    for r in rows:  # provenance
        assert (
            r["git_commit"] and r["torch_version"].startswith("2.") and len(r["config_hash"]) == 12
        )
        assert "train:" in r["dataset_sha256"] and r["episodes"] == 8
    cell = next((out / "cells").glob("2d1level__rmpfusion__*"))
    cfg = json.loads((cell / "config.json").read_text())
    assert cfg["train"]["iterations"] == 300 and cfg["train"]["optimizer"] == "rmsprop"
    assert (cell / "curve.csv").read_text().startswith("iteration,train_loss,test_loss")
    assert list((out / "plots").glob("*.png"))


def test_resume_skips_finished_cells_and_redoes_missing(quick_run, monkeypatch):
    out, _ = quick_run
    victim = next((out / "cells").glob("2d1level__mlp__*"))
    (victim / "row.json").unlink()
    ran = []
    real = cellmod.run_cell

    def spy(cell, *a, **k):
        ran.append(cell.method)
        return real(cell, *a, **k)

    monkeypatch.setattr(cellmod, "run_cell", spy)
    code = main(_quick_run_args(out, "expert", "rmpfusion", "mlp", in_process=True))
    assert code == 0 and ran == ["mlp"]
    assert (victim / "row.json").exists()


def test_failing_cell_is_reported_and_others_finish(tmp_path, monkeypatch):
    real = cellmod.run_cell

    def flaky(cell, *a, **k):
        if cell.method == "mlp":
            raise RuntimeError("boom")
        return real(cell, *a, **k)

    monkeypatch.setattr(cellmod, "run_cell", flaky)
    code = main(_quick_run_args(tmp_path, "expert", "mlp", in_process=True))
    assert code == 1
    rows = read_leaderboard(tmp_path / "leaderboard.csv")
    assert [r["method"] for r in rows] == ["expert"]


def test_cli_rejects_unknown_method_and_env(capsys):
    assert main(["run", "--method", "ppo"]) == 2
    err = capsys.readouterr().err
    assert "unknown method 'ppo'; registered methods: ['expert', 'rmpfusion', 'mlp'" in err
    assert main(["run", "--env", "3d9level"]) == 2
    assert "unknown env '3d9level'" in capsys.readouterr().err
    assert main(["run", "--method", "no_such_mod:make"]) == 2
    assert "cannot import module 'no_such_mod'" in capsys.readouterr().err
