"""Tests of benchmarks.io, benchmarks.provenance, benchmarks.report.leaderboard and benchmarks.report.plots."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import logging
import math
import pickle
import re
import warnings

import numpy as np
import pytest

from benchmarks import io as lb_io
from benchmarks.io import (
    atomic_savez,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    config_hash,
    sha256_file,
)
from benchmarks.provenance import provenance
from benchmarks.report import leaderboard as lb
from benchmarks.report import summary as sm

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _row(env="2d2level", method="rmpfusion", seed=0, **kw):
    row = {"env": env, "method": method, "seed": seed}
    row.update(kw)
    return row


def _same(a, b) -> bool:
    """Equality with NaN == NaN and exact types."""
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and a == b


def _nofile_tmp(directory):
    return [p.name for p in directory.iterdir() if p.name.endswith(".tmp")]


# --------------------------------------------------------------------------------------------------
# io


def test_atomic_writes_roundtrip_and_leave_no_tmp(tmp_path):
    p = atomic_write_text(tmp_path / "sub" / "a.txt", "hello\nworld\n")
    assert p.read_text() == "hello\nworld\n"
    atomic_write_bytes(tmp_path / "b.bin", b"\x00\x01")
    assert (tmp_path / "b.bin").read_bytes() == b"\x00\x01"
    atomic_write_json(tmp_path / "c.json", {"b": 1, "a": [1.5, None], "c": {"z": 1, "y": 2}})
    text = (tmp_path / "c.json").read_text()
    assert (
        text
        == json.dumps({"a": [1.5, None], "b": 1, "c": {"y": 2, "z": 1}}, indent=2, sort_keys=True)
        + "\n"
    )
    # overwrite is atomic (replace), and no temporary files remain anywhere
    atomic_write_text(tmp_path / "sub" / "a.txt", "new")
    assert (tmp_path / "sub" / "a.txt").read_text() == "new"
    assert _nofile_tmp(tmp_path) == [] and _nofile_tmp(tmp_path / "sub") == []


def test_atomic_write_failure_keeps_old_file_and_no_tmp(tmp_path):
    target = tmp_path / "x.json"
    atomic_write_json(target, {"ok": 1})
    with pytest.raises(TypeError, match="cannot convert object"):
        atomic_write_json(target, {"bad": object()})
    assert json.loads(target.read_text()) == {"ok": 1}
    assert _nofile_tmp(tmp_path) == []


def test_atomic_savez_deterministic_and_loadable(tmp_path):
    rng = np.random.default_rng(0)
    arrays = {"q": rng.normal(size=(3, 5, 2)), "length": np.arange(3), "V": rng.normal(size=(3, 5))}
    atomic_savez(tmp_path / "a.npz", **arrays)
    # different keyword order, a second later: same bytes
    atomic_savez(tmp_path / "b.npz", V=arrays["V"], length=arrays["length"], q=arrays["q"])
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    assert sha256_file(tmp_path / "a.npz") == sha256_file(tmp_path / "b.npz")
    with np.load(tmp_path / "a.npz") as z:
        assert sorted(z.files) == ["V", "length", "q"]
        for k, v in arrays.items():
            np.testing.assert_array_equal(z[k], v)
            assert z[k].dtype == v.dtype
    # a change in the data changes the bytes
    arrays["q"][0, 0, 0] += 1e-12
    atomic_savez(tmp_path / "c.npz", **arrays)
    assert (tmp_path / "c.npz").read_bytes() != (tmp_path / "a.npz").read_bytes()
    assert _nofile_tmp(tmp_path) == []


def test_sha256_file_known_value(tmp_path):
    atomic_write_bytes(tmp_path / "abc", b"abc")
    assert (
        sha256_file(tmp_path / "abc")
        == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
    )


@dataclasses.dataclass
class _Cfg:
    env: str = "2d2level"
    lr: float = 1e-3
    layers: tuple[int, ...] = (32, 32)


def test_config_hash_stable_and_sensitive():
    h = config_hash({"a": 1, "b": [1, 2], "c": {"x": 0.5}})
    assert re.fullmatch(r"[0-9a-f]{12}", h)
    assert h == config_hash({"c": {"x": 0.5}, "b": [1, 2], "a": 1})  # key order irrelevant
    assert h == config_hash({"c": {"x": 0.5}, "b": (1, 2), "a": 1})  # tuple == list
    assert h != config_hash({"a": 1, "b": [2, 1], "c": {"x": 0.5}})
    assert h != config_hash({"a": 1, "b": [1, 2], "c": {"x": 0.5000001}})
    assert h != config_hash({"a": 1.0, "b": [1, 2], "c": {"x": 0.5}})  # int vs float
    # dataclasses through asdict, nested too; numpy scalars as Python numbers
    assert config_hash(_Cfg()) == config_hash({"env": "2d2level", "lr": 1e-3, "layers": [32, 32]})
    assert config_hash(_Cfg()) != config_hash(_Cfg(lr=2e-3))
    assert config_hash({"cfg": _Cfg()}) == config_hash({"cfg": dataclasses.asdict(_Cfg())})
    assert config_hash({"x": np.float64(0.5)}) == config_hash({"x": 0.5})
    assert len(config_hash({}, length=8)) == 8
    # a pinned value: the canonical form must not drift (cell directory names depend on it)
    assert config_hash({"a": 1}) == "015abd7f5cc5"


# --------------------------------------------------------------------------------------------------
# provenance


def test_provenance_keys_and_values():
    p = provenance("ab" * 32)
    assert set(p) == {
        "package_version",
        "git_commit",
        "dataset_sha256",
        "torch_version",
        "gymnasium_version",
        "mujoco_version",
        "numpy_version",
        "python_version",
        "platform",
        "cpu",
        "timestamp",
    }
    assert re.fullmatch(r".+ \(torch (DEFAULT|AVX2|AVX512|unknown|\w+)\)", p["cpu"]), p["cpu"]
    assert p["dataset_sha256"] == "ab" * 32
    assert provenance()["dataset_sha256"] is None
    assert p["git_commit"] == "unknown" or re.fullmatch(r"[0-9a-f]{40}(-dirty)?", p["git_commit"])
    assert p["numpy_version"] == np.__version__
    assert re.fullmatch(r"\d+\.\d+\.\d+\S*", p["python_version"])
    assert p["timestamp"].endswith("+00:00")
    import datetime

    datetime.datetime.fromisoformat(p["timestamp"])
    assert p["package_version"] not in ("", None)


def test_git_commit_outside_repo_is_unknown(tmp_path):
    from benchmarks.provenance import git_commit

    assert git_commit(tmp_path) == "unknown"


# --------------------------------------------------------------------------------------------------
# wilson and t


@pytest.mark.parametrize(
    ("k", "n", "low", "high"),
    [
        (5, 10, 0.2366, 0.7634),
        (0, 10, 0.0, 0.2775),
        (10, 10, 0.7225, 1.0),
        (1, 20, 0.0089, 0.2361),
        (0, 1, 0.0, 0.7935),
    ],
)
def test_wilson_known_values(k, n, low, high):
    lo, hi = lb.wilson_interval(k, n)
    assert lo == pytest.approx(low, abs=1e-4)
    assert hi == pytest.approx(high, abs=1e-4)
    assert 0.0 <= lo <= k / n <= hi <= 1.0


def test_wilson_edge_cases():
    lo, hi = lb.wilson_interval(0, 0)
    assert math.isnan(lo) and math.isnan(hi)
    lo, hi = lb.wilson_interval(3, 7)
    assert (1 - hi, 1 - lo) == pytest.approx(lb.wilson_interval(4, 7))  # symmetry
    with pytest.raises(ValueError, match="successes must be in"):
        lb.wilson_interval(11, 10)
    with pytest.raises(ValueError, match="n must be >= 0"):
        lb.wilson_interval(0, -1)


def _t_cdf(t: float, df: int, steps: int = 20000) -> float:
    """Student t CDF by Simpson's rule on [0, t] (t > 0)."""
    c = math.exp(math.lgamma((df + 1) / 2) - math.lgamma(df / 2)) / math.sqrt(df * math.pi)
    h = t / steps
    xs = np.linspace(0.0, t, steps + 1)
    f = c * (1 + xs**2 / df) ** (-(df + 1) / 2)
    integral = h / 3 * (f[0] + f[-1] + 4 * f[1:-1:2].sum() + 2 * f[2:-1:2].sum())
    return 0.5 + integral


@pytest.mark.parametrize("df", [1, 2, 3, 5, 10, 19, 30])
def test_student_t_table_matches_integral(df):
    assert lb.student_t_975(df) == pytest.approx(_t_cdf_inv(df), abs=1e-4)


def _t_cdf_inv(df: int) -> float:
    lo, hi = 1.0, 20.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if _t_cdf(mid, df) < 0.975:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def test_student_t_beyond_table_and_invalid():
    assert lb.student_t_975(2) == pytest.approx(4.303, abs=1e-3)
    assert lb.student_t_975(31) == pytest.approx(2.0395, abs=1e-4)  # no normal cut-off at 30
    assert lb.student_t_975(1000) == pytest.approx(1.9623, abs=1e-4)
    with pytest.raises(ValueError, match="df must be >= 1"):
        lb.student_t_975(0)


# --------------------------------------------------------------------------------------------------
# CSV


def _full_rows():
    rows = []
    for seed in (2, 0, 1):
        for method in ("rmpfusion", "mlp"):
            # missing: NaN for numbers, None for text columns (what read_leaderboard gives back)
            r = {c: None if c in lb.STRING_COLUMNS else math.nan for c in lb.COLUMNS}
            r.update(
                env="2d2level",
                method=method,
                seed=seed,
                n_params=1234,
                batch_loss=2.45e-4 * (1 + seed),
                online_loss=0.1 + seed / 3,
                collision_rate=0.0,
                success_rate=1.0,
                lyapunov_monotone=method == "rmpfusion",
                episodes=50,
                eval_seeds="1000-1049",
                checkpoint_rule="final",
                train_iterations=20000,
                dataset="2d2level-v1",
                dataset_sha256="0123456789",  # all digits: must stay a string
                config_hash="12e456789012",  # parses as a float: must stay a string
                git_commit="deadbeef-dirty",
                timestamp="2024-01-01T00:00:00+00:00",
            )
            r["mujoco_version"] = None
            rows.append(r)
    return rows


def test_columns_schema_order():
    assert lb.COLUMNS[:4] == ("env", "env_kwargs", "method", "seed")  # a row's identity
    assert lb.COLUMNS[-1] == "timestamp"
    assert len(set(lb.COLUMNS)) == len(lb.COLUMNS) == 47
    for a, b in [("collision_rate", "collision_ci_high"), ("success_rate", "success_ci_low"),
                 ("episodes", "checkpoint_rule"), ("dataset", "dataset_sha256"),
                 ("config_hash", "package_version"), ("online_loss", "online_loss_median"),
                 ("online_loss_median", "online_loss_raw"), ("train_iterations", "expert_labels"),
                 ("expert_labels", "dagger_rounds"), ("dagger_rounds", "snapshot")]:  # fmt: skip
        assert lb.COLUMNS.index(a) < lb.COLUMNS.index(b)


def test_write_read_roundtrip_exact(tmp_path):
    rows = _full_rows()
    rows[0]["batch_loss"] = 0.1 + 0.2  # repr precision: 0.30000000000000004
    rows[1]["lyapunov_max_increase"] = float("inf")
    path = lb.write_leaderboard(rows, tmp_path / "lb.csv")
    back = lb.read_leaderboard(path)
    assert len(back) == len(rows)
    expected = sorted(rows, key=lb.sort_key)
    for got, want in zip(back, expected, strict=True):
        assert list(got) == list(lb.COLUMNS)
        for c in lb.COLUMNS:
            assert _same(got[c], want[c]), (c, got[c], want[c])
    # sorted by (env, method, seed): mlp before rmpfusion, seeds ascending
    assert [(r["method"], r["seed"]) for r in back] == [
        ("mlp", 0), ("mlp", 1), ("mlp", 2), ("rmpfusion", 0), ("rmpfusion", 1), ("rmpfusion", 2)
    ]  # fmt: skip
    # writing what was read gives the same bytes (stable format)
    lb.write_leaderboard(back, tmp_path / "lb2.csv")
    assert (tmp_path / "lb.csv").read_bytes() == (tmp_path / "lb2.csv").read_bytes()
    assert _nofile_tmp(tmp_path) == []


def test_missing_metrics_are_empty_cells(tmp_path):
    lb.write_leaderboard([_row(batch_loss=1.5)], tmp_path / "lb.csv")
    with open(tmp_path / "lb.csv", newline="") as fh:
        header, line = list(csv.reader(fh))
    assert header == list(lb.COLUMNS)
    cells = dict(zip(header, line, strict=True))
    assert cells["batch_loss"] == "1.5"
    assert cells["time_ratio_mean"] == "" and cells["lyapunov_monotone"] == ""
    back = lb.read_leaderboard(tmp_path / "lb.csv")[0]
    assert math.isnan(back["time_ratio_mean"])
    assert back["git_commit"] is None


def test_extra_columns_at_end_sorted(tmp_path):
    rows = [_row(zeta=1.0, alpha="x"), _row(seed=1, mid_metric=3)]
    lb.write_leaderboard(rows, tmp_path / "lb.csv")
    with open(tmp_path / "lb.csv", newline="") as fh:
        header = next(csv.reader(fh))
    assert header == [*lb.COLUMNS, "alpha", "mid_metric", "zeta"]
    back = lb.read_leaderboard(tmp_path / "lb.csv")
    assert back[0]["zeta"] == 1.0 and back[0]["alpha"] == "x" and math.isnan(back[0]["mid_metric"])
    assert back[1]["mid_metric"] == 3


def test_snapshot_sort(tmp_path):
    rows = [
        _row(env="FrankaObstacle", snapshot=1200),
        _row(env="FrankaObstacle", snapshot=0),
        _row(env="FrankaObstacle", snapshot=300),
    ]
    lb.write_leaderboard(rows, tmp_path / "lb.csv")
    assert [r["snapshot"] for r in lb.read_leaderboard(tmp_path / "lb.csv")] == [0, 300, 1200]


def test_missing_required_key_error_names_key_and_cell(tmp_path):
    cell = tmp_path / "cells" / "2d2level__mlp__s0__abcdef12"
    cell.mkdir(parents=True)
    atomic_write_json(cell / "row.json", {"env": "2d2level", "seed": 0, "batch_loss": 1.0})
    with pytest.raises(
        ValueError, match=r"2d2level__mlp__s0__abcdef12.*missing required key 'method'"
    ):
        lb.collect_rows(tmp_path)
    with pytest.raises(ValueError, match=r"missing required key 'seed'.*"):
        lb.write_leaderboard([{"env": "2d1level", "method": "mlp"}], tmp_path / "lb.csv")
    with pytest.raises(ValueError, match="value of 'bad' is a dict"):
        lb.validate_row(_row(bad={"x": 1}))
    assert not (tmp_path / "lb.csv").exists()


def test_collect_rows_and_build(tmp_path):
    for method, seed in [("mlp", 1), ("rmpfusion", 0), ("mlp", 0)]:
        cell = tmp_path / "cells" / f"2d1level__{method}__s{seed}__0000aaaa"
        cell.mkdir(parents=True)
        atomic_write_json(
            cell / "row.json", _row("2d1level", method, seed, batch_loss=0.5, mujoco_version=None)
        )
    # a Franka cell with one row per snapshot
    cell = tmp_path / "cells" / "FrankaObstacle__rmpfusion__s0__0000bbbb"
    cell.mkdir(parents=True)
    atomic_write_json(cell / "row_s0.json", _row("FrankaObstacle", snapshot=0))
    atomic_write_json(cell / "row.json", [_row("FrankaObstacle", snapshot=300)])
    # an unfinished cell (no row.json) is skipped
    cell = tmp_path / "cells" / "FrankaObstacle__mlp__s0__0000eeee"
    cell.mkdir(parents=True)
    atomic_write_json(cell / "row_s0.json", _row("FrankaObstacle", "mlp", snapshot=0))
    rows = lb.collect_rows(tmp_path)
    assert [(r["env"], r["method"], r["seed"], r.get("snapshot")) for r in rows] == [
        ("2d1level", "mlp", 0, None), ("2d1level", "mlp", 1, None),
        ("2d1level", "rmpfusion", 0, None),
        ("FrankaObstacle", "rmpfusion", 0, 0), ("FrankaObstacle", "rmpfusion", 0, 300),
    ]  # fmt: skip
    path, rows2 = lb.build_leaderboard(tmp_path)
    assert len(rows2) == 5
    assert path == tmp_path / "leaderboard.csv" and len(lb.read_leaderboard(path)) == 5
    assert lb.collect_rows(tmp_path / "nothing") == []


# --------------------------------------------------------------------------------------------------
# aggregation and markdown


def test_aggregate_mean_std_ci():
    vals = [1.0, 2.0, 4.0]
    rows = [
        _row(seed=s, batch_loss=v, success_rate=1.0, lyapunov_monotone=s != 2, dataset="d1")
        for s, v in enumerate(vals)
    ]
    rows.append(_row(method="mlp", seed=0, batch_loss=0.5, dataset="d1"))
    agg = sm.aggregate(rows)
    assert [(a["method"], a["n_seeds"]) for a in agg] == [("mlp", 1), ("rmpfusion", 3)]
    mlp, rmp = agg
    mean = 7 / 3
    std = math.sqrt(sum((v - mean) ** 2 for v in vals) / 2)
    assert rmp["batch_loss_mean"] == pytest.approx(mean)
    assert rmp["batch_loss_std"] == pytest.approx(std)
    assert rmp["batch_loss_ci"] == pytest.approx(4.303 * std / math.sqrt(3), rel=1e-4)
    assert rmp["success_rate_std"] == 0.0 and rmp["success_rate_ci"] == 0.0
    assert rmp["lyapunov_monotone_mean"] == pytest.approx(2 / 3)
    assert rmp["seeds"] == "0 1 2" and rmp["dataset"] == "d1"
    assert "seed_mean" not in rmp and "timestamp" not in rmp
    assert mlp["batch_loss_mean"] == 0.5
    assert math.isnan(mlp["batch_loss_std"]) and math.isnan(mlp["batch_loss_ci"])
    assert math.isnan(mlp["success_rate_mean"])  # absent for every seed


def test_aggregate_groups_by_snapshot_and_skips_nan():
    rows = [
        _row(env="FrankaObstacle", seed=s, snapshot=snap, time_ratio_mean=v)
        for s in range(2)
        for snap, v in ((0, 3.0 + s), (300, math.nan if s == 0 else 1.2))
    ]
    agg = sm.aggregate(rows)
    assert [a["snapshot"] for a in agg] == [0, 300]
    assert agg[0]["time_ratio_mean_mean"] == 3.5
    assert agg[1]["time_ratio_mean_mean"] == 1.2  # the NaN seed is left out
    assert math.isnan(agg[1]["time_ratio_mean_std"])


def test_to_markdown():
    rows = [_row(seed=s, batch_loss=5.42e-5 * (1 + 0.1 * s), success_rate=1.0) for s in range(3)]
    rows += [
        _row(method="mlp", seed=s, batch_loss=0.111 + 0.01 * s, collision_rate=0.28)
        for s in range(3)
    ]
    md = sm.to_markdown(
        sm.aggregate(rows), metrics=["batch_loss", "success_rate", "collision_rate"]
    )
    lines = md.strip().splitlines()
    assert lines[0] == "| env | method | n | batch_loss | success_rate | collision_rate |"
    assert lines[1].startswith("|---|---|---|---:")
    assert len(lines) == 4
    assert lines[2].startswith("| 2d2level | mlp | 3 | 0.121 ± 0.0248 | — | 0.28 ± 0 |")
    assert lines[3] == "| 2d2level | rmpfusion | 3 | 5.96e-05 ± 1.35e-05 | 1 ± 0 | — |"
    # default metrics, snapshot column appears only with snapshots
    md2 = sm.to_markdown(sm.aggregate([_row(env="FrankaObstacle", snapshot=300, batch_loss=1e-2)]))
    assert "| snapshot |" in md2 and "| 300 | 1 |" in md2 and "| 0.01 |" in md2
    assert md2.splitlines()[0].endswith(
        "| lyapunov_monotone | lyapunov_max_increase | time_ratio_mean | goal_distance_ratio_mean |"
    )
    # a variant (env_kwargs) is part of the row's identity: its column appears with one
    md3 = sm.to_markdown(
        sm.aggregate([_row(env="FrankaObstacle", env_kwargs="n_obstacles=3", success_rate=0.95)]),
        metrics=["success_rate"],
    )
    assert md3.splitlines()[0] == "| env | env_kwargs | method | n | success_rate |"
    assert md3.splitlines()[2] == "| FrankaObstacle | n_obstacles=3 | rmpfusion | 1 | 0.95 |"


def test_format_number():
    assert sm.format_number(5.4213e-5) == "5.42e-05"
    assert sm.format_number(0.111) == "0.111"
    assert sm.format_number(12.2034) == "12.2"
    assert sm.format_number(123456.0) == "1.23e+05"
    assert sm.format_number(math.nan) == "—"
    assert sm.format_number(20000) == "2.00e+04"
    assert sm.format_number(7) == "7"


# --------------------------------------------------------------------------------------------------
# plots


def _assert_png(path):
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    assert len(data) > 1024
    assert _nofile_tmp(path.parent) == []


def _synthetic_2d(n=4, t=30, seed=0):
    rng = np.random.default_rng(seed)
    start = rng.uniform(-4, 4, (n, 1, 2))
    goal = np.array([0.0, 0.0])
    s = np.linspace(0, 1, t + 1)[None, :, None]
    q = start * (1 - s) + goal * s + 0.3 * np.sin(np.pi * s) * rng.normal(size=(n, 1, 2))
    length = rng.integers(t // 2, t, n)
    return goal, q, length


def test_plot_functions_write_png(tmp_path):
    from benchmarks.report import plots

    goal, q, length = _synthetic_2d()
    obstacles = np.array([[1.0, 1.0, 0.5], [-1.0, 2.0, 0.7]])
    p = plots.plot_trajectories_2d(
        tmp_path / "traj.png", goal, obstacles, q, length, q[:, ::-1] * 0.9, length, "test",
        learner_qd0=np.ones((4, 2)),
    )  # fmt: skip
    _assert_png(p)
    V = np.exp(-np.linspace(0, 3, 31))[None] * np.arange(1, 5)[:, None]
    _assert_png(
        plots.plot_lyapunov(
            tmp_path / "V.png", {"it 0": (V, length), "it 300": (V, None)}, 0.01, "V"
        )
    )
    curve = [
        {"iteration": i, "train_loss": 1 / (i + 1), "test_loss": 2 / (i + 1)} for i in range(50)
    ]
    _assert_png(
        plots.plot_learning_curves(
            tmp_path / "lc.png", {"mlp": [curve], "rmpfusion": [curve[::2], curve]}
        )
    )
    ratios = [
        _row("FrankaObstacle", m, s, snapshot=snap, time_ratio_mean=1.1, time_ratio_std=0.1,
             conf_length_ratio_mean=1.2, conf_length_ratio_std=0.2, ee_length_ratio_mean=0.9,
             ee_length_ratio_std=0.05, goal_distance_ratio_mean=1.5, goal_distance_ratio_std=0.3)
        for m, snap in (("rmpfusion", 0), ("rmpfusion", 300), ("mlp", math.nan), ("expert", math.nan))
        for s in range(2)
    ]  # fmt: skip
    _assert_png(plots.plot_franka_ratios(tmp_path / "ratios.png", ratios))
    with pytest.raises(ValueError, match="no learner rows"):
        plots.plot_franka_ratios(tmp_path / "none.png", ratios[-2:])


@contextlib.contextmanager
def _no_warnings():
    """Python warnings become errors; matplotlib's logged warnings are collected and must be none
    (matplotlib reports e.g. "Ignoring fixed y limits" through ``logging``, not ``warnings``)."""
    records: list[logging.LogRecord] = []
    handler = logging.Handler(logging.WARNING)
    handler.emit = records.append
    logger = logging.getLogger("matplotlib")
    logger.addHandler(handler)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            yield
    finally:
        logger.removeHandler(handler)
    assert [r.getMessage() for r in records] == []


def test_plots_are_quiet(tmp_path):
    from benchmarks.report import plots

    goal, q, length = _synthetic_2d()
    wide = q * np.array([3.0, 0.3])  # a wide, flat scene: equal axes must not fight the limits
    obstacles = np.array([[1.0, 0.2, 0.3], [-1.0, 0.5, 0.2]])
    with _no_warnings():
        p = plots.plot_trajectories_2d(
            tmp_path / "wide.png", goal, obstacles, wide, length, wide * 0.9, length, "wide",
            learner_qd0=np.ones((4, 2)),
        )  # fmt: skip
    _assert_png(p)
    # the default suite with DAgger: 9 methods x 3 seeds on one axes (the legend must fit)
    curves = {
        f"method{m}": [
            [{"iteration": i, "train_loss": (m + s + 1) / (i + 1), "test_loss": 2 / (i + 1)}
             for i in range(0, 20_000, 500)]
            for s in range(3)
        ]
        for m in range(9)
    }  # fmt: skip
    with _no_warnings():
        _assert_png(plots.plot_learning_curves(tmp_path / "lc.png", curves, "many"))


def test_plot_all_from_cells(tmp_path):
    from benchmarks.report import plots

    _, q, length = _synthetic_2d(n=6)
    env_index = np.array([0, 0, 0, 1, 1, 1])
    V = np.exp(-np.linspace(0, 3, q.shape[1]))[None] * np.arange(1, 7)[:, None]
    for method, seed in [("rmpfusion", 0), ("rmpfusion", 1), ("mlp", 0), ("expert", 0)]:
        cell = tmp_path / "cells" / f"2d2level__{method}__s{seed}__0000cccc"
        cell.mkdir(parents=True)
        atomic_write_json(cell / "config.json", {"env": "2d2level", "method": method, "seed": seed})
        atomic_write_json(cell / "row.json", _row("2d2level", method, seed))
        arrays = dict(
            goal=np.zeros((2, 2)), obstacles=np.array([[[1.0, 1.0, 0.5], [-1, 2, 0.7]]] * 2),
            env_index=env_index, q=q, qd=np.ones_like(q), length=length, expert_q=q * 0.95,
            expert_length=length,
        )  # fmt: skip
        if method == "rmpfusion":
            arrays.update(
                stage_0_V=V * 2, stage_0_length=length, stage_300_V=V, stage_300_length=length
            )
        atomic_savez(cell / "rollouts.npz", **arrays)
        if method != "expert":
            with open(cell / "curve.csv", "w") as fh:
                fh.write("iteration,train_loss,test_loss\n0,1.0,1.2\n100,0.1,0.15\n200,0.01,\n")
    # a Franka cell: ee top view and ratios
    cell = tmp_path / "cells" / "FrankaObstacle__rmpfusion__s0__0000dddd"
    cell.mkdir(parents=True)
    for snap in (0, 300, 1200):  # the runner's layout: row_s<snap>.json, row.json last
        name = "row.json" if snap == 1200 else f"row_s{snap}.json"
        atomic_write_json(
            cell / name,
            _row("FrankaObstacle", snapshot=snap, time_ratio_mean=1.1, time_ratio_std=0.1),
        )
    ee = np.concatenate([q[:3] * 0.1, np.full((3, q.shape[1], 1), 0.4)], axis=-1)
    atomic_savez(
        # per-trajectory goals and obstacles (N, 3), (N, 1, 4), as the runner writes them
        cell / "rollouts.npz", goal=np.array([[0.5, 0.1, 0.4], [0.5, -0.1, 0.4], [0.55, 0.1, 0.4]]),
        obstacles=np.array([[[0.45, 0.0, 0.05, 0.6]]] * 3),
        env_index=np.zeros(3, int), q=np.zeros((3, q.shape[1], 7)), length=length[:3], ee=ee,
        expert_ee=ee * 1.01, expert_length=length[:3],
    )  # fmt: skip
    written = plots.plot_all(tmp_path)
    names = sorted(p.name for p in written)
    assert names == [
        "2d2level_learning_curves.png",
        "2d2level_lyapunov.png",
        "2d2level_trajectories_expert.png",
        "2d2level_trajectories_mlp.png",
        "2d2level_trajectories_rmpfusion.png",
        "FrankaObstacle_ratios.png",
        "FrankaObstacle_trajectories_rmpfusion.png",
    ]
    for p in written:
        assert p.parent == tmp_path / "plots"
        _assert_png(p)
    assert plots.plot_all(tmp_path / "empty") == []


def test_atomic_write_gives_default_permissions(tmp_path):
    import os
    import stat

    mask = os.umask(0o022)
    try:
        path = lb_io.atomic_write_text(tmp_path / "f.txt", "x")
    finally:
        os.umask(mask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644


def test_string_columns_cover_provenance():
    assert set(lb.PROVENANCE_COLUMNS) <= lb.STRING_COLUMNS
    assert {"env", "method", "checkpoint_rule"} <= lb.STRING_COLUMNS


# --------------------------------------------------------------------------------------------------
# files read back are data: parsed and validated, errors name the file

_REGEN = "delete it (or its cell directory) and rerun the command to regenerate it"


class _Exploit:
    """Unpickling this would create a marker file: the readers must never unpickle."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_read_npz_refuses_pickles_without_running_them(tmp_path):
    marker = tmp_path / "pwned"
    bad = tmp_path / "rollouts.npz"
    np.savez(bad, q=np.array([_Exploit(marker)], dtype=object), goal=np.zeros(2))
    with pytest.raises(lb_io.BenchmarkFileError) as exc:
        lb_io.read_npz(bad, "a cell's rollouts")
    assert str(exc.value).startswith(f"{bad}: cannot be read as numeric arrays without pickle (")
    assert str(exc.value).endswith(f"; expected a cell's rollouts; {_REGEN}")
    raw = tmp_path / "raw.npz"  # a bare pickle named .npz
    raw.write_bytes(pickle.dumps(_Exploit(marker)))
    with pytest.raises(lb_io.BenchmarkFileError, match="without pickle"):
        lb_io.read_npz(raw, "a cell's rollouts")
    assert not marker.exists()
    # plot_all reads the cells' rollouts through it
    cell = tmp_path / "out" / "cells" / "2d1level__expert__s0__00000000"
    cell.mkdir(parents=True)
    atomic_write_json(cell / "row.json", {"env": "2d1level", "method": "expert", "seed": 0})
    (cell / "rollouts.npz").write_bytes(bad.read_bytes())
    from benchmarks.report import plots

    with pytest.raises(lb_io.BenchmarkFileError, match=re.escape(f"{cell}/rollouts.npz: ")):
        plots.plot_all(tmp_path / "out")
    assert not marker.exists()
    np.savez(bad, q=np.zeros((1, 2, 2)), goal=np.array(["a"]))
    with pytest.raises(lb_io.BenchmarkFileError, match="array 'goal' has dtype <U1, not a number"):
        lb_io.read_npz(bad, "x")
    np.savez(bad, q=np.zeros((1, 2, 2)))
    with pytest.raises(lb_io.BenchmarkFileError, match=r"has no array\(s\) \['goal'\]"):
        lb_io.read_npz(bad, "x", required=("q", "goal"))


def test_read_json_checks_keys_and_types(tmp_path):
    f = tmp_path / "train.json"
    want = "a cell's train.json"
    for text, problem in [
        ('{"train_seconds": "fast"}', "'train_seconds' is str 'fast', not a number"),
        ('{"train_seconds": true}', "'train_seconds' is bool True, not a number"),
        ("{}", "has no 'train_seconds'"),
        ("[1.5]", "holds a JSON list, not an object"),
        ('{"train_seconds": 1', "is not valid JSON (Expecting ',' delimiter: line 1 column 20 (char 19))"),
    ]:  # fmt: skip
        f.write_text(text)
        with pytest.raises(lb_io.BenchmarkFileError) as exc:
            lb_io.read_json(f, want, keys={"train_seconds": lb_io.NUMBER})
        assert str(exc.value) == f"{f}: {problem}; expected {want}; {_REGEN}"
    f.write_bytes(b'{"train_seconds": 1.5, "note": "\xff"}')
    with pytest.raises(lb_io.BenchmarkFileError, match="is not UTF-8 text"):
        lb_io.read_json(f, want)
    f.write_text('{"train_seconds": 1.5}')
    assert lb_io.read_json(f, want, keys={"train_seconds": lb_io.NUMBER}) == {"train_seconds": 1.5}


def test_curve_csv_is_validated(tmp_path):
    from benchmarks.report import plots

    f = tmp_path / "curve.csv"
    f.write_text("iteration,train_loss,test_loss\n0,1.5,\n50,0.5,0.25\n")
    assert [r["iteration"] for r in plots.read_curve_csv(f)] == [0.0, 50.0]
    assert math.isnan(plots.read_curve_csv(f)[0]["test_loss"])
    want = "a cell's learning curve"
    for text, problem in [
        ("step,loss\n0,1\n", "has header ['step', 'loss'], not ['iteration', 'train_loss', 'test_loss']"),
        ("iteration,train_loss,test_loss\n0,1.5,nope\n", "line 2: test_loss = 'nope' is not a number"),
        ("iteration,train_loss,test_loss\n0,1.5\n", "line 2 has 2 fields, the header 3"),
        ("", "has header nothing, not ['iteration', 'train_loss', 'test_loss']"),
    ]:  # fmt: skip
        f.write_text(text)
        with pytest.raises(lb_io.BenchmarkFileError) as exc:
            plots.read_curve_csv(f)
        assert str(exc.value) == f"{f}: {problem}; expected {want}; {_REGEN}"


def test_row_files_and_leaderboard_csv_are_validated(tmp_path):
    cell = tmp_path / "cells" / "2d1level__mlp__s0__00000000"
    cell.mkdir(parents=True)
    f = cell / "row.json"
    f.write_text('{"env": "2d1level", "method": "mlp", "seed": "0"}')
    with pytest.raises(lb_io.BenchmarkFileError) as exc:
        lb.collect_rows(tmp_path)
    assert str(exc.value) == (
        f"leaderboard row of cell {f}: 'seed' is str '0', expected an integer; {_REGEN}"
    )
    f.write_text('["a row"]')
    with pytest.raises(
        lb_io.BenchmarkFileError, match=re.escape(f"{f}: holds a str, not an object")
    ):
        lb.collect_rows(tmp_path)
    f.write_text('{"env": "2d1level", "method": "mlp", "seed": 0, "x": {"nested": 1}}')
    with pytest.raises(lb_io.BenchmarkFileError, match="value of 'x' is a dict"):
        lb.collect_rows(tmp_path)
    csv_path = tmp_path / "leaderboard.csv"
    csv_path.write_text("method,seed\nmlp,0\n")
    with pytest.raises(lb_io.BenchmarkFileError) as exc:
        lb.read_leaderboard(csv_path)
    assert str(exc.value) == (
        f"{csv_path}: has no column(s) ['env']; expected a leaderboard CSV "
        f"(header env,method,seed,...); {_REGEN}"
    )


def test_leaderboard_command_filters_methods_and_picks_metrics(tmp_path, capsys):
    from benchmarks.cli import main

    rows = [
        _row(method="rmpfusion", seed=s, batch_loss=0.1 * (s + 1), time_ratio_mean=1.0)
        for s in range(2)
    ]
    rows += [
        _row(method="rmpfusion+ppo", seed=s, batch_loss=1.0, time_ratio_mean=0.8 + 0.1 * s)
        for s in range(2)
    ]
    rows.append(_row(method="ppo", seed=0, batch_loss=2.0, time_ratio_mean=3.0))
    lb.write_leaderboard(rows, tmp_path / "leaderboard.csv")
    assert main(["leaderboard", "--out", str(tmp_path), "--method", "*+ppo", "ppo",
                 "--metrics", "time_ratio_mean"]) == 0  # fmt: skip
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0] == "| env | method | n | time_ratio_mean |"
    assert [ln.split(" | ")[1] for ln in lines[2:]] == ["ppo", "rmpfusion+ppo"]
    assert lines[-1].startswith("| 2d2level | rmpfusion+ppo | 2 | 0.85 ± ")
    assert main(["leaderboard", "--out", str(tmp_path), "--method", "mlp*"]) == 2
    assert capsys.readouterr().err.strip() == (
        f"rmp-bench leaderboard: error: no rows of {tmp_path / 'leaderboard.csv'} match "
        "--method mlp*"
    )


def test_finetune_plots_from_curves_and_bad_curve_refused(tmp_path):
    from benchmarks.io import BenchmarkFileError
    from benchmarks.report.plots import FINETUNE_CURVE_COLUMNS, _finetune_plots

    cols = (*FINETUNE_CURVE_COLUMNS, "success_rate", "lyapunov_monotone")
    for method, seed in (("rmpfusion+ppo", 0), ("rmpfusion+ppo", 1), ("ppo", 0)):
        d = tmp_path / "finetune" / f"2d2level__{method}__s{seed}"
        d.mkdir(parents=True)
        body = [
            ",".join(map(str, (t, 7.0, 5.0 + t / 1e3, 1.0 - t / 1e4, 1.0, "")))
            for t in (0, 512, 1024)
        ]
        (d / "curve.csv").write_text(",".join(cols) + "\n" + "\n".join(body) + "\n")
    (png,) = _finetune_plots(tmp_path, tmp_path / "plots")
    assert png == tmp_path / "plots" / "2d2level_finetune.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (tmp_path / "finetune" / "2d2level__ppo__s0" / "curve.csv").write_text("iteration,loss\n0,1\n")
    with pytest.raises(BenchmarkFileError, match="a fine-tuning curve"):
        _finetune_plots(tmp_path, tmp_path / "plots")
