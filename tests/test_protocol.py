"""The benchmark protocol tested like the core: metric definitions, online-loss sampling, the MLP's
normaliser, row identity against a committed reference, and every stage on both env families."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from benchmarks.algorithms.bc import TrainConfig, train_policy
from benchmarks.cli import main
from benchmarks.protocol import evaluate as E
from benchmarks.protocol.datasets import load_dataset
from benchmarks.protocol.methods import build_policy
from benchmarks.protocol.tasks import EvalProtocol, get_protocol
from benchmarks.report.leaderboard import read_leaderboard
from rmp_envs.rollout import Rollout

torch.set_num_threads(1)
REFERENCE = Path(__file__).parent / "data" / "quick_2d1level_reference.csv"
DATASET_FINGERPRINTS = Path(__file__).parent / "data" / "quick_2d1level_datasets.json"
FRANKA_REFERENCE = Path(__file__).parent / "data" / "quick_franka_reference.csv"


def _rollout(q, raw, length, dt, **kw) -> Rollout:
    n = len(length)
    return Rollout(
        q=q,
        qd=np.zeros_like(q),
        action=raw,
        raw_action=raw,
        V=kw.get("V"),
        length=np.asarray(length),
        success=np.asarray(kw.get("success", [True] * n)),
        collision=np.asarray(kw.get("collision", [False] * n)),
        clipped=np.zeros(n, np.int64),
        returns=np.zeros(n),
        action_bound=np.full(q.shape[-1], 1e3),
        dt=dt,
        extras=kw.get("extras", {}),
    )


class _ZeroExpert(torch.nn.Module):
    def act(self, obs):
        return torch.zeros(obs["q"].shape[0], 2, dtype=torch.float64)


def test_online_loss_samples_every_period_along_the_learners_own_states():
    # raw action = step index: the checkpoints 0, 100, 200 (1 s at 100 Hz) of a 250-step rollout
    T = 250
    raw = np.repeat(np.arange(T, dtype=float)[None, :, None], 2, -1)
    r = _rollout(np.zeros((1, T + 1, 2)), raw, [T], dt=0.01)
    ep = {"goal": np.zeros((1, 2)), "obstacles": np.zeros((1, 1, 3)), "env": np.zeros(1, int)}
    row, _ = E.rollout_metrics(r, _ZeroExpert().double(), ep, EvalProtocol())
    assert row["online_loss"] == pytest.approx((0**2 + 100**2 + 200**2) / 3)  # within the box
    assert row["online_loss_median"] == pytest.approx(100**2)
    half, _ = E.rollout_metrics(r, _ZeroExpert(), ep, EvalProtocol(online_period_s=2.0))
    assert half["online_loss"] == pytest.approx((0 + 200**2) / 2)
    ii, tt = E.online_sample_indices(np.array([3, 0, 5]), 2)
    assert ii.tolist() == [0, 0, 2, 2, 2] and tt.tolist() == [0, 2, 0, 2, 4]
    for p in ("rmp_envs/2d1level-v0", "rmp_envs/FrankaObstacle-v0"):
        assert get_protocol(p).eval.online_period_s == 1.0  # the paper's 1 s


def test_rates_path_metrics_and_lyapunov_definitions():
    row = E.rate_metrics(np.array([1, 1, 0, 0], bool), np.array([0, 0, 0, 1], bool))
    assert (row["success_rate"], row["collision_rate"], row["episodes"]) == (0.5, 0.25, 4)
    assert row["success_ci_low"] == pytest.approx(0.1500, abs=1e-4)  # Wilson, 2 of 4
    # a straight line of 3 unit steps in q and in the end effector, goal 1 m from the end
    q = np.zeros((1, 4, 7))
    q[0, :, 0] = [0, 1, 2, 3]
    ee = np.zeros((1, 4, 3))
    ee[0, :, 1] = [0, 1, 2, 3]
    ext = {"ee": ee, "time_to_goal": np.array([np.inf])}
    r = _rollout(q, np.zeros((1, 3, 7)), [3], dt=0.02, extras=ext)
    m = E.path_metrics(r, np.array([[0.0, 4.0, 0.0]]), timeout_s=10.0)
    assert m["conf_length"][0] == 3 and m["ee_length"][0] == 3
    assert m["goal_distance"][0] == 1 and m["time"][0] == 10.0  # never reached: the timeout
    V = np.array([[1.0, 0.9, 0.95, 0.5], [1.0, 1.2, 1.1, 1.0]])
    mono, rises = E.lyapunov_stats(V, np.array([3, 3]))
    assert mono.tolist() == [True, False]
    np.testing.assert_allclose(rises, [0.05, 0.2])


def test_mlp_inputs_are_standardised_by_training():
    env = "rmp_envs/2d1level-v0"
    rng = np.random.default_rng(0)
    n = 400
    obs = {
        "q": rng.normal(50.0, 3.0, (n, 2)),
        "qd": rng.normal(0.0, 0.1, (n, 2)),
        "goal": rng.normal(-20.0, 2.0, (n, 2)),
        "obstacles": rng.normal(1.0, 0.5, (n, 1, 3)),
    }
    actions = rng.normal(5.0, 4.0, (n, 2))
    ds = type("DS", (), {"observations": lambda self: obs, "actions": actions})()
    policy = build_policy("mlp", env, seed=0)
    cfg = TrainConfig("mlp", env, 0, iterations=1, lr=1e-9, eval_every=1)
    import benchmarks.algorithms.bc as TR

    orig = TR.batch_loss
    TR.batch_loss = lambda p, d, chunk=4096: 0.0
    try:
        train_policy(cfg, policy, ds, ds)
    finally:
        TR.batch_loss = orig
    t = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in obs.items()}
    z = (policy.flatten(t) - policy.in_mean) / policy.in_std
    np.testing.assert_allclose(z.mean(0).numpy(), 0.0, atol=1e-3)
    np.testing.assert_allclose(z.std(0).numpy(), 1.0, atol=1e-3)
    with torch.no_grad():
        out = policy.act(t)
        raw = policy.action_net(policy.policy_net(policy.flatten(t)))
    assert not torch.allclose(out, raw * policy.out_std + policy.out_mean)  # inputs standardised
    np.testing.assert_allclose(policy.out_mean.numpy(), actions.mean(0), rtol=1e-5)


def _assert_rows_equal_reference(rows: list[dict], reference: Path) -> None:
    """Same row identities and metrics as a committed reference (timing/provenance excluded)."""
    ref = pd.read_csv(reference)
    got = pd.DataFrame(rows)
    key = [k for k in ("env", "env_kwargs", "method", "seed", "snapshot") if k in ref]
    norm = {k: (lambda col: col.map(lambda v: "" if pd.isna(v) else str(v))) for k in key}
    ref = ref.assign(**{k: f(ref[k]) for k, f in norm.items()}).sort_values(key)
    got = got.assign(**{k: f(got[k]) for k, f in norm.items()}).sort_values(key)
    ref, got = ref.reset_index(drop=True), got.reset_index(drop=True)
    assert got[key].to_dict("records") == ref[key].to_dict("records")
    for c in ref.columns:
        if c in key:
            continue
        if ref[c].dtype.kind in "fi":
            # atol: an expert's batch loss is float32 rounding noise (~1e-11) that moves with the
            # summation order of its tree; every real metric is far above it. rtol: float32
            # kernels round differently on other CPUs (the reference: AVX-512; an AVX2 EPYC gives
            # online_loss 1.5e-6 off), and a rollout carries that along; a real change moves the
            # metrics by far more than 1e-4
            np.testing.assert_allclose(
                got[c].astype(float), ref[c].astype(float), rtol=1e-4, atol=1e-9, err_msg=c
            )
        else:
            assert (
                got[c].fillna("").astype(str).tolist() == ref[c].fillna("").astype(str).tolist()
            ), c


def test_quick_rows_equal_the_reference(tmp_path):
    """Same rows (identity) and metrics as before the restructure (timing/provenance excluded)."""
    args = ["run", "--suite", "quick", "--env", "2d1level", "--method", "expert", "rmpfusion"]
    args += ["mlp", "--seeds", "0", "--out", str(tmp_path), "--no-plots", "--workers", "1"]
    assert main(args) == 0
    rows = read_leaderboard(tmp_path / "leaderboard.csv")
    assert all(r["env_kwargs"] is None for r in rows)  # the base env, no variant
    _assert_rows_equal_reference(rows, REFERENCE)
    # the datasets are those of the generator when the reference was recorded: every array's
    # shape, sum and sum of |x| to 1e-9 relative (the file checksum is CPU-specific: the float64
    # rollouts differ in their last bits between an AVX-512 Xeon and an AVX2 EPYC)
    assert len({r["dataset_sha256"] for r in rows}) == 1
    ref = json.loads(DATASET_FINGERPRINTS.read_text())["datasets"]
    for split, arrays in ref.items():
        with np.load(tmp_path / "data" / "2d1level" / f"{split}.npz", allow_pickle=False) as z:
            assert sorted(z.files) == sorted(arrays), split
            for k, want in arrays.items():
                a = z[k].astype(np.float64)
                assert list(a.shape) == want["shape"], (split, k)
                np.testing.assert_allclose(
                    [a.sum(), np.abs(a).sum()],
                    [want["sum"], want["abs_sum"]],
                    rtol=1e-9,
                    atol=1e-9,
                    err_msg=f"{split}[{k!r}]",
                )


@pytest.mark.mujoco
def test_franka_stages_end_to_end(tmp_path, monkeypatch):
    """Franka: dataset generation, BC with snapshots, evaluation with path metrics, generalisation."""
    args = ["run", "--suite", "quick", "--env", "FrankaObstacle", "--method", "expert", "mlp"]
    assert main([*args, "--seeds", "0", "--out", str(tmp_path), "--workers", "1"]) == 0
    train = load_dataset("FrankaObstacle", "train", tmp_path / "data")
    assert {"ee", "goal_distance", "obstacle_distance"} <= set(train.observations())
    t = train.arrays["time"][train.arrays["episode"] == 0]
    np.testing.assert_allclose(np.diff(t), 0.1)  # a sample every 0.1 s
    assert len(train.episodes()["q0"]) == 6 and (train.arrays["step"] < 150).all()
    rows = read_leaderboard(tmp_path / "leaderboard.csv")
    snap = [None if np.isnan(r["snapshot"]) else r["snapshot"] for r in rows]
    ident = [(r["env"], r["env_kwargs"], r["method"], s) for r, s in zip(rows, snap, strict=True)]
    base = [(e, k, m, s) for e, k, m, s in ident if k is None]
    assert [(m, s) for _, _, m, s in base] == [("expert", None), ("mlp", 0), ("mlp", 30)]
    variants = {(k, m) for _, k, m, _ in ident if k is not None}
    assert variants == {
        (f"n_obstacles={n}", m) for n in (2, 3) for m in ("expert", "mlp[first-obstacle]")
    }
    expert = next(r for r in rows if r["method"] == "expert" and r["env_kwargs"] is None)
    for k in ("time", "conf_length", "ee_length", "goal_distance"):
        assert expert[f"{k}_ratio_mean"] == 1.0  # the expert against itself
    assert expert["collision_rate"] == 0.0 and expert["lyapunov_monotone"] == 1.0  # 3 s horizon
    cell = next((tmp_path / "cells").glob("FrankaObstacle__mlp__s0__*"))
    cfg = json.loads((cell / "config.json").read_text())
    assert cfg["train"]["optimizer"] == "adam" and cfg["stages"] == [0, 30]
    assert (tmp_path / "plots" / "FrankaObstacle_ratios.png").is_file()
    # the same rows and metrics as the pipeline before the restructure (generalisation included)
    _assert_rows_equal_reference(rows, FRANKA_REFERENCE)

    # the learner cell again, in this process: it takes the expert rollout its first run kept
    # (no expert rollout of its own: one rollout per snapshot) and gives the same rows
    import rmp_envs.rollout as R
    from benchmarks.pipeline import cell as C

    rollout = R.rollout
    assert len(C._EXPERT_ROLLOUTS) == 1
    calls = []
    monkeypatch.setattr(R, "rollout", lambda *a, **k: calls.append(a[0]) or rollout(*a, **k))
    for p in [cell / "row.json", *cell.glob("row_s*.json")]:
        p.unlink()
    assert main([*args, "--seeds", "0", "--out", str(tmp_path), "--workers", "1"]) == 0
    assert len(calls) == len(cfg["stages"]) and all(p.name != "expert" for p in calls)
    _assert_rows_equal_reference(read_leaderboard(tmp_path / "leaderboard.csv"), FRANKA_REFERENCE)
    monkeypatch.undo()
    # the two variants evaluated side by side in 2 worker processes: the same rows
    for p in (tmp_path / "cells").glob("*/row_gen*.json"):
        p.unlink()
    run = [*args, "--seeds", "0", "--out", str(tmp_path), "--workers", "2", "--no-plots"]
    assert main(run) == 0
    _assert_rows_equal_reference(read_leaderboard(tmp_path / "leaderboard.csv"), FRANKA_REFERENCE)


def test_protocol_registry_refuses_incomplete_and_duplicate():
    from benchmarks.protocol.tasks import register_protocol

    p = get_protocol("2d1level")
    with pytest.raises(ValueError, match="already registered"):
        register_protocol(p)
    broken = p.replace(env_id="x/y-v0", train={"paper": p.train["paper"]})
    with pytest.raises(ValueError, match="suite 'quick' needs a TrainProtocol"):
        register_protocol(broken)
    with pytest.raises(ValueError, match="unknown env 'nope'"):
        get_protocol("nope")
    assert dataclasses.is_dataclass(p) and p.short == "2d1level"


def test_cli_stages_train_evaluate_leaderboard_plot_data(tmp_path, capsys):
    """Every subcommand on a small 2-D suite: train, evaluate, leaderboard, plot, data, generalize."""
    out, data = tmp_path / "out", tmp_path / "data"
    sel = ["--suite", "quick", "--env", "2d1level", "--method", "mlp", "--seeds", "1"]
    sel += ["--out", str(out), "--data-dir", str(data), "--workers", "1"]
    assert main(["train", *sel]) == 0
    (cell,) = (out / "cells").glob("2d1level__mlp__s1__*")
    assert (cell / "policy.pt").is_file() and not (cell / "row.json").exists()
    assert main(["evaluate", *sel]) == 0
    assert (cell / "row.json").is_file()
    capsys.readouterr()
    assert main(["leaderboard", "--out", str(out)]) == 0
    table = capsys.readouterr().out
    assert (
        table.startswith("| env | method | snapshot | n | n_params |")
        and "| 2d1level | mlp |" in table
    )
    assert main(["leaderboard", "--out", str(tmp_path / "none")]) == 1
    assert "no leaderboard at" in capsys.readouterr().err
    assert main(["plot", "--out", str(out)]) == 0
    assert "2d1level_learning_curves.png" in capsys.readouterr().out
    assert main(["data", "verify", "--env", "2d1level", "--data-dir", str(data)]) == 0
    assert "2d1level test: OK sha256" in capsys.readouterr().out
    (data / "2d1level" / "test.npz").write_bytes(b"corrupt")
    assert main(["data", "verify", "--env", "2d1level", "--data-dir", str(data)]) == 1
    assert "2d1level test: FAILED" in capsys.readouterr().out
    argv = ["data", "generate", "--env", "2d1level", "--split", "test", "--size", "quick"]
    assert main([*argv, "--data-dir", str(data)]) == 0
    printed = capsys.readouterr().out
    assert "2d1level test:" in printed and "2d1level train:" not in printed  # --split works
    assert main(["data", "verify", "--env", "2d1level", "--data-dir", str(data)]) == 0
    assert main(["generalize", "--out", str(out), "--suite", "quick"]) == 0  # no 2-D variants
    # a paper-size dataset is refused by the quick suite
    argv = ["data", "generate", "--env", "2d1level", "--split", "test", "--size", "paper"]
    assert main([*argv, "--data-dir", str(data)]) == 0
    with pytest.raises(RuntimeError, match="the quick suite needs"):
        main(["evaluate", *sel])


def test_training_algorithms_are_registered():
    from benchmarks.algorithms import bc as TR

    assert TR.get_algorithm("bc") is TR.train_policy
    with pytest.raises(ValueError, match="'bc' is already registered"):
        TR.register_algorithm("bc", TR.train_policy)
    import benchmarks.algorithms.dagger as D

    assert TR.get_algorithm("dagger") is D.train_dagger
    with pytest.raises(
        ValueError, match=r"unknown training algorithm 'ppo'; registered: \['bc', 'dagger'\]"
    ):
        TR.get_algorithm("ppo")
    assert get_protocol("FrankaObstacle").train_for("paper").algorithm == "bc"


def test_ray_task_body_runs_a_cell_in_a_temporary_directory(tmp_path):
    """The body of a Ray task, in process: files in, files out, the dataset path rewritten."""
    from benchmarks.pipeline import backends, runner
    from benchmarks.pipeline.cell import make_cell

    data = tmp_path / "data"
    shas = runner.ensure_data(["2d1level"], data, "quick", log=lambda *a: None)
    cell = make_cell("2d1level", "expert", 0, "quick", shas["rmp_envs/2d1level-v0"])
    files = backends._read_files(data / "2d1level", backends._DATA_FILES)
    res = backends._cell_task(cell, "all", files, {}, str(data))
    assert res["ok"] and res["error"] is None and {"row.json", "rollouts.npz"} <= set(res["files"])
    assert json.loads(res["files"]["row.json"])["dataset"] == f"{data}/2d1level"
    broken = backends._cell_task(cell, "all", {}, {}, str(data))  # no dataset shipped
    assert not broken["ok"] and "FileNotFoundError" in broken["error"]
    assert sorted(["row.json", "a.pt", "row_s0.json"], key=backends._write_order)[-1] == "row.json"
