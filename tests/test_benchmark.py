"""The benchmark pipeline end to end (quick suite, reduced), resume, CSV schema and provenance."""

from __future__ import annotations

import csv
import json
import logging
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from benchmarks.cli import main
from benchmarks.pipeline import cell as cellmod
from benchmarks.protocol.datasets import Dataset
from benchmarks.protocol.evaluate import (
    ONLINE_PERIOD_S,
    evaluate_policy,
    online_loss,
    online_sample_indices,
)
from benchmarks.report.leaderboard import COLUMNS, read_leaderboard
from policies import make_policy
from policies.base import BasePolicy

torch.set_num_threads(1)


def _quick_run_args(out, *methods: str, in_process: bool = False) -> list[str]:
    """``rmp-bench run`` on the quick 2d1level suite, seed 0; ``in_process``: one worker, no plots
    (a monkeypatched ``run_cell`` cannot cross to spawned workers)."""
    args = ["run", "--suite", "quick", "--env", "2d1level", "--method", *methods, "--seeds", "0"]
    args += ["--out", str(out)]
    return args + (["--no-plots", "--workers", "1"] if in_process else [])


_NOISE: list[str] = []  # what the quick run's driver warned


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """The quick run, with the warnings and matplotlib log warnings its driver emitted."""
    out = tmp_path_factory.mktemp("results")
    records: list[logging.LogRecord] = []
    handler = logging.Handler(logging.WARNING)
    handler.emit = records.append
    logging.getLogger("matplotlib").addHandler(handler)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            code = main(_quick_run_args(out, "expert", "rmpfusion", "mlp"))
    finally:
        logging.getLogger("matplotlib").removeHandler(handler)
    _NOISE[:] = [str(w.message) for w in caught] + [r.getMessage() for r in records]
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
    assert _NOISE == []  # a normal run is quiet (no warnings, no matplotlib log warnings)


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


# --------------------------------------------------------------------------------------------------
# online loss: executed (clipped) actions, 1 s period, states before contact


class _HugeBrake(BasePolicy):
    """Brakes with a huge gain: raw outputs ~1e9 m/s^2, executed bang-bang (+-100), stays put."""

    def __init__(self):
        super().__init__("huge", "rmp_envs/2d1level-v0", ("q", "qd", "goal", "obstacles"))

    def act(self, obs):
        return -1e9 * obs["qd"]


def _tiny_2d_dataset() -> Dataset:
    """Two hand-made 2d1level episodes: one far from its obstacle (holds 2.5 s), one aimed at it."""
    goal = np.array([[4.0, 4.0], [4.0, 0.0]])
    obstacles = np.array([[[-3.0, -3.0, 0.5]], [[1.0, 0.0, 0.5]]])
    q0 = np.array([[0.0, 0.0], [0.0, 0.0]])
    qd0 = np.array([[0.5, -0.3], [30.0, 0.0]])  # the second hits the obstacle within 0.1 s
    arrays = {
        "q": q0,
        "qd": qd0,
        "goal": goal,
        "obstacles": obstacles,
        "action": np.zeros((2, 2)),
        "episode_goal": goal,
        "episode_obstacles": obstacles,
        "episode_q0": q0,
        "episode_qd0": qd0,
        "episode_env": np.array([0, 1]),
    }
    return Dataset(arrays, {"env_id": "rmp_envs/2d1level-v0"}, "0" * 64, Path("tiny.npz"))


def test_online_loss_is_bounded_by_the_action_box_and_matches_a_hand_computation():
    from rmp_envs import point2d as P
    from rmp_envs.rollout import rollout

    expert = make_policy("expert", "2d1level").double()
    policy, test = _HugeBrake(), _tiny_2d_dataset()
    row, _ = evaluate_policy(policy, expert, test, max_steps=250)
    ep = test.episodes()
    r = rollout(
        policy, "rmp_envs/2d1level-v0", ep, max_steps=250, action_bounds="clip", record_V=False
    )
    assert list(r.length) == [250, int(r.length[1])] and r.collision.tolist() == [False, True]
    assert r.length[1] < 100  # the collision ends it before the 1 s state
    # by hand: states at 0, 1 and 2 s of the first rollout, the start of the second (the terminal
    # collision state is not sampled); both actions clipped to +-100 m/s^2
    ii, tt = np.array([0, 0, 0, 1]), np.array([0, 100, 200, 0])
    obs = {"q": r.q[ii, tt], "qd": r.qd[ii, tt], "goal": ep["goal"][ii]}
    obs["obstacles"] = ep["obstacles"][ii]
    with torch.no_grad():
        ex = expert.act({k: torch.as_tensor(v) for k, v in obs.items()}).numpy()
    learner = -1e9 * obs["qd"]
    per_state = ((np.clip(learner, -100, 100) - np.clip(ex, -100, 100)) ** 2).mean(-1)
    assert row["online_loss"] == pytest.approx(per_state.mean(), rel=1e-12)
    assert row["online_loss_median"] == pytest.approx(np.median(per_state), rel=1e-12)
    assert row["online_loss_raw"] == pytest.approx(((learner - ex) ** 2).mean(-1).mean(), rel=1e-9)
    bound = (2 * P.ACTION_BOUND) ** 2
    assert 0 < row["online_loss"] <= bound < 1e-6 * row["online_loss_raw"]


def test_online_loss_samples_every_second_and_never_the_terminal_state():
    from rmp_envs import point2d as P

    assert ONLINE_PERIOD_S == 1.0  # the paper's "1 second interval"
    every = round(ONLINE_PERIOD_S / P.DT)
    ii, tt = online_sample_indices(np.array([250, 100, 0, 1]), every)
    assert ii.tolist() == [0, 0, 0, 1, 3] and tt.tolist() == [0, 100, 200, 0, 0]
    with pytest.raises(ValueError, match="every must be >= 1 control step, got 0"):
        online_sample_indices(np.array([3]), 0)


def test_online_loss_clips_both_actions_per_dimension():
    class Const(BasePolicy):
        def __init__(self, value):
            super().__init__("c", "rmp_envs/2d1level-v0", ("q", "qd", "goal", "obstacles"))
            self.value = value

        def act(self, obs):
            return torch.full_like(obs["q"], self.value)

    obs = {k: v for k, v in _tiny_2d_dataset().observations().items()}
    got = online_loss(Const(1e30), obs, np.array([[-1e30, 3.0], [0.0, 0.0]]), np.array([10.0, 2.0]))
    # state 0: (-10 - 10)^2 and (2 - 2)^2; state 1: (0 - 10)^2 and (0 - 2)^2
    assert got["online_loss"] == pytest.approx(np.mean([200.0, 52.0]))
    assert got["online_loss_median"] == pytest.approx(126.0)
    assert math.isinf(got["online_loss_raw"]) or got["online_loss_raw"] > 1e59


# --------------------------------------------------------------------------------------------------
# CLI: expected failures are one line on stderr and a non-zero exit code


def _one_error_line(capsys, command: str) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(f"rmp-bench {command}: error: "), err
    return err


def test_cli_corrupted_dataset_is_one_line_and_exit_1(tmp_path, capsys, monkeypatch):
    from benchmarks.protocol.datasets import generate_dataset

    monkeypatch.delenv("RMP_BENCH_TRACEBACK", raising=False)
    for split in ("train", "test"):
        generate_dataset("2d1level", split, tmp_path / "data", size="quick")
    with open(tmp_path / "data/2d1level/test.npz", "ab") as fh:
        fh.write(b"x")
    args = _quick_run_args(tmp_path / "out", "expert", in_process=True)
    capsys.readouterr()
    assert main([*args, "--data-dir", str(tmp_path / "data")]) == 1
    err = _one_error_line(capsys, "run")
    assert f"{tmp_path}/data/2d1level/test.npz: sha256 " in err
    assert "does not match the manifest" in err and "rmp-bench data generate --env 2d1level" in err
    # the traceback on request
    monkeypatch.setenv("RMP_BENCH_TRACEBACK", "1")
    from benchmarks.protocol.datasets import DatasetChecksumError

    with pytest.raises(DatasetChecksumError):
        main([*args, "--data-dir", str(tmp_path / "data")])


def test_cli_bad_arguments_are_one_line_and_exit_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["run", "--seeds", "zero"])
    assert exc.value.code == 2
    err = _one_error_line(capsys, "run")
    assert err.startswith("rmp-bench run: error: Error parsing --seeds: ") and err.endswith(
        "from ['zero']. (see `rmp-bench run --help`)\n"
    )
    assert main(["run", "--env", "nonsense", "--suite", "quick", "--out", str(tmp_path)]) == 2
    assert _one_error_line(capsys, "run").startswith(
        "rmp-bench run: error: unknown env 'nonsense'; registered envs: "
    )


def test_cli_missing_cells_or_checkpoint_is_one_line(tmp_path, capsys):
    assert main(["generalize", "--out", str(tmp_path), "--workers", "0"]) == 1
    assert _one_error_line(capsys, "generalize") == (
        "rmp-bench generalize: error: --workers must be >= 1, got 0\n"
    )
    for command in ("plot", "generalize"):
        assert main([command, "--out", str(tmp_path)]) == 1
        assert _one_error_line(capsys, command) == (
            f"rmp-bench {command}: error: no benchmark cells in {tmp_path}/cells; run "
            f"`rmp-bench run --out {tmp_path}` first (or pass the --out of an earlier run)\n"
        )
    cell = tmp_path / "cells" / "FrankaObstacle__mlp__s0__00000000"
    cell.mkdir(parents=True)
    (cell / "row.json").write_text(
        json.dumps({"env": "FrankaObstacle", "method": "mlp", "seed": 0})
    )
    assert main(["generalize", "--out", str(tmp_path), "--n-obstacles", "2"]) == 1
    err = _one_error_line(capsys, "generalize")
    assert f"{cell}/policy.pt" in err and "No such file or directory" in err


# --------------------------------------------------------------------------------------------------
# Lyapunov allowance: what the zero-order hold explains


def test_lyapunov_allowance_per_env_is_what_the_hold_explains():
    from benchmarks.protocol.evaluate import LYAPUNOV_RTOL, lyapunov_rtol, lyapunov_stats

    # measured by tools/studies/lyapunov_zoh.py (see benchmarks.protocol.evaluate's docstring)
    assert lyapunov_rtol("rmp_envs/2d1level-v0") == 0.01
    assert lyapunov_rtol("rmp_envs/2d2level-v0") == 0.05
    assert lyapunov_rtol("rmp_envs/FrankaObstacle-v0") == 0.05
    assert lyapunov_rtol("someone/else-v0") == LYAPUNOV_RTOL == 0.05
    V = np.array(
        [
            [10.0, 9.0, 9.09, 5.0, 5.0],  # +0.9 % of V0 once: inside a 1 % allowance
            [10.0, 9.0, 9.11, 5.0, 5.0],  # +1.1 %: not monotone
            [10.0, 9.0, 9.5, 9.5, 9.5],  # +5 % but after its last step (length 1): not counted
        ]
    )
    mono, rises = lyapunov_stats(V, np.array([4, 4, 1]), 0.01)
    assert mono.tolist() == [True, False, True]
    np.testing.assert_allclose(rises, [0.009, 0.011, -0.1], rtol=1e-9)


def test_V_rise_of_expert_and_rmpfusion_is_hold_error_shrinking_with_dt():
    from benchmarks.protocol.evaluate import lyapunov_rtol
    from rmp_envs import point2d as P
    from tests.hold_error import max_rise_2d, tasks_2d

    tasks = tasks_2d(2, 3, 2, seed=5)
    for policy in (make_policy("expert", "2d2level"), make_policy("rmpfusion", "2d2level")):
        at_dt, at_half = (
            max_rise_2d(policy, tasks, dt, horizon_s=8.0).max() for dt in (P.DT, P.DT / 2)
        )
        assert at_dt < lyapunov_rtol("rmp_envs/2d2level-v0") / 10  # a margin over the hold
        if policy.name == "expert":  # (the untrained tree does not rise at all on these tasks)
            assert at_dt > 0 and at_half < at_dt / 2  # the rise is the hold's: it falls with dt


def test_dataset_manifest_without_spec_is_one_clear_line(tmp_path, capsys):
    from benchmarks.protocol.datasets import generate_dataset

    for split in ("train", "test"):
        generate_dataset("2d1level", split, tmp_path / "data", size="quick")
    mpath = tmp_path / "data/2d1level/manifest.json"
    manifest = json.loads(mpath.read_text())
    del manifest["files"]["train.npz"]["spec"]
    mpath.write_text(json.dumps(manifest))
    args = _quick_run_args(tmp_path / "out", "expert", in_process=True)
    capsys.readouterr()
    assert main([*args, "--data-dir", str(tmp_path / "data")]) == 1
    assert _one_error_line(capsys, "run") == (
        f"rmp-bench run: error: {mpath}: has no generator spec of train.npz; regenerate the "
        "dataset with `rmp-bench data generate --env 2d1level`\n"
    )
