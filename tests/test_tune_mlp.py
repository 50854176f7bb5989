"""The tuned MLP baselines: validation split, optuna study, widths at the budget, relative
features, the untuned ``v1`` baselines kept, weight decay in TrainConfig (hash kept at 0)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from benchmarks.algorithms.bc import TrainConfig, train_config, train_policy
from benchmarks.algorithms.tuning import TuneConfig, run_study, split_by_group
from benchmarks.io import canonical_json, config_hash
from benchmarks.pipeline.cell import make_cell
from benchmarks.protocol.datasets import load_dataset
from benchmarks.protocol.methods import build_policy, get_method
from benchmarks.protocol.tasks import get_protocol
from policies import make_policy
from policies.mlp import (
    BUDGET_RTOL,
    MLPPolicy,
    derive_hidden,
    mlp_param_count,
    n_features,
    param_budget,
)
from policies.mlp_presets import DEFAULT_PRESET, PRESETS, get_preset
from policies.registry import task_info

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data"
ENVS = ("2d1level", "2d2level", "FrankaObstacle")


# --------------------------------------------------------------------------------------------------
# validation split
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("env", "by"), [("2d2level", "env"), ("FrankaObstacle", "episode")])
def test_validation_split_keeps_whole_groups_apart(env, by):
    ds = load_dataset(env, "train", DATA)
    train, val, info = split_by_group(ds, 0.2, seed=3)
    assert info["by"] == by
    # no trajectory (and, split by environment, no environment) on both sides
    for key in ("env", "episode") if by == "env" else ("episode",):
        assert not set(np.unique(train.arrays[key])) & set(np.unique(val.arrays[key]))
    assert sorted(np.unique(val.arrays[by]).tolist()) == info["val_groups"]
    assert len(train) + len(val) == len(ds) == info["n_train_samples"] + info["n_val_samples"]
    assert len(info["val_groups"]) == round(0.2 * info["n_groups"])
    # the samples are the dataset's own rows, observations and actions aligned
    mask = np.isin(ds.arrays[by], info["val_groups"])
    np.testing.assert_array_equal(val.actions, ds.actions[mask])
    np.testing.assert_array_equal(val.observations()["q"], ds.observations()["q"][mask])
    again = split_by_group(ds, 0.2, seed=3)[2]
    other = split_by_group(ds, 0.2, seed=4)[2]
    assert again == info and other["val_groups"] != info["val_groups"]


def test_validation_split_rejects_bad_fraction():
    ds = load_dataset("2d1level", "train", DATA)
    with pytest.raises(ValueError, match=r"val_fraction must be in \(0, 1\), got 1.0"):
        split_by_group(ds, 1.0)


# --------------------------------------------------------------------------------------------------
# the study
# --------------------------------------------------------------------------------------------------


def _tiny(out: Path) -> TuneConfig:
    return TuneConfig(
        envs=("2d1level",),
        methods=("mlp",),
        trials=3,
        iterations=6,
        full_iterations=8,
        recheck=1,
        n_reports=2,
        out=str(out),
    )


def _strip_times(record: dict) -> dict:
    r = json.loads(json.dumps(record))
    r.pop("provenance")
    for k in ("search_seconds", "recheck_seconds"):
        r["budget"].pop(k)
    for t in r["trials"] + r["recheck"] + [r["best"], r["v1"]]:
        t.pop("seconds", None)
    return r


def test_tiny_study_writes_valid_json_and_is_deterministic(tmp_path):
    rec = run_study(_tiny(tmp_path / "a"), "2d1level", "mlp", log=lambda *_: None)
    path = tmp_path / "a" / "2d1level__mlp.json"
    on_disk = json.loads(path.read_text())
    assert on_disk["env"] == "2d1level" and on_disk["method"] == "mlp"
    assert len(on_disk["trials"]) == 3 and on_disk["budget"]["iterations_per_trial"] == 6
    assert on_disk["budget"]["full_iterations"] == 8
    assert {t["state"] for t in on_disk["trials"]} <= {"COMPLETE", "PRUNED", "FAIL"}
    # trial 0 is the untuned setting, and it is re-checked at the full budget
    assert on_disk["trials"][0]["params"] == {
        "lr": 1e-3,
        "depth": 2,
        "use_weight_decay": False,
        "features": "raw",
        "weight_decay": 0.0,
    }
    assert on_disk["v1"]["trial"] == 0
    done = [t for t in on_disk["trials"] if t["state"] == "COMPLETE"]
    best_short = min(done, key=lambda t: t["value"])
    assert on_disk["recheck"][0]["trial"] == best_short["number"]
    assert on_disk["best"]["value_full"] == min(r["value_full"] for r in on_disk["recheck"])
    for t in done:  # the recorded network is at the budget
        budget = on_disk["search_space"]["budget_n_params"]
        assert abs(t["n_params"] - budget) <= BUDGET_RTOL * budget
    assert on_disk["split"]["by"] == "env"
    assert on_disk["provenance"]["dataset_sha256"] == load_dataset("2d1level", "train", DATA).sha256
    assert _strip_times(rec) == _strip_times(on_disk)
    rec2 = run_study(_tiny(tmp_path / "b"), "2d1level", "mlp", log=lambda *_: None)
    assert _strip_times(rec2) == _strip_times(rec)  # same seed: same trials, values, best


def test_study_validates_its_arguments(tmp_path):
    with pytest.raises(ValueError, match="method must be 'mlp' or 'mlp-large', got 'rmpfusion'"):
        run_study(_tiny(tmp_path), "2d1level", "rmpfusion")


# --------------------------------------------------------------------------------------------------
# widths at the parameter budget, features
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("env", ENVS)
@pytest.mark.parametrize("name", ["mlp", "mlp-large"])
@pytest.mark.parametrize("features", ["raw", "relative"])
def test_width_derivation_hits_the_parameter_budget(env, name, features):
    task = task_info(env)
    budget = param_budget(name, task)
    rmp = make_policy("rmpfusion", env).n_params
    assert budget == (rmp if name == "mlp" else round(5.8 * rmp))
    n_in = n_features(task.obs_dims, features)
    for depth in (1, 2, 3, 4):
        hidden = derive_hidden(n_in, task.action_dim, depth, budget)
        assert len(hidden) == depth and len(set(hidden)) == 1
        count = mlp_param_count(n_in, hidden, task.action_dim)
        assert abs(count - budget) <= BUDGET_RTOL * budget
        h = hidden[0]  # no other width is closer to the budget
        for w in (h - 1, h + 1):
            assert abs(mlp_param_count(n_in, (w,) * depth, task.action_dim) - budget) >= abs(
                count - budget
            )
        pol = make_policy(name, env)  # the built network has the counted parameters
        assert pol.n_params == mlp_param_count(pol.n_in, pol.hidden, task.action_dim)


def test_width_derivation_refuses_what_misses_the_budget():
    with pytest.raises(ValueError, match="no 4-layer width gives 30 parameters within 10%"):
        derive_hidden(26, 7, 4, 30)
    with pytest.raises(ValueError, match="depth must be an int >= 1, got 0"):
        derive_hidden(26, 7, 0, 1000)


def test_relative_features_are_goal_and_centres_minus_the_point():
    g = torch.Generator().manual_seed(0)
    B = 5
    obs2d = {
        "q": torch.randn(B, 2, generator=g, dtype=torch.float64),
        "qd": torch.randn(B, 2, generator=g, dtype=torch.float64),
        "goal": torch.randn(B, 2, generator=g, dtype=torch.float64),
        "obstacles": torch.randn(B, 2, 3, generator=g, dtype=torch.float64),
    }
    pol = MLPPolicy(
        "mlp", "x/y-v0", {k: tuple(v.shape[1:]) for k, v in obs2d.items()}, 2, features="relative"
    ).double()
    z = pol.flatten(obs2d)
    assert z.shape == (B, 12 + 2 + 4) == (B, pol.n_in)
    raw = torch.cat([obs2d[k].reshape(B, -1) for k in ("q", "qd", "goal", "obstacles")], -1)
    assert torch.equal(z[:, :12], raw)  # raw first (the SB3 critic's statistics slice these)
    assert torch.equal(z[:, 12:14], obs2d["goal"] - obs2d["q"])
    assert torch.equal(z[:, 14:16], obs2d["obstacles"][:, 0, :2] - obs2d["q"])
    assert torch.equal(z[:, 16:18], obs2d["obstacles"][:, 1, :2] - obs2d["q"])
    # Franka: relative to the end effector (3-D goal), cylinder centre in the plane
    task = task_info("FrankaObstacle")
    obs = {
        k: torch.randn(B, *s, generator=g, dtype=torch.float64) for k, s in task.obs_dims.items()
    }
    pol = MLPPolicy("mlp", task.env_id, task.obs_dims, 7, features="relative").double()
    z = pol.flatten(obs)
    assert torch.equal(z[:, -5:-2], obs["goal"] - obs["ee"])
    assert torch.equal(z[:, -2:], obs["obstacles"][:, 0, :2] - obs["ee"][:, :2])
    with pytest.raises(ValueError, match="features must be one of \\['raw', 'relative', 'ego"):
        MLPPolicy("mlp", "x/y-v0", {"q": (2,)}, 2, features="polar")
    with pytest.raises(ValueError, match="needs observation keys q, goal and obstacles"):
        MLPPolicy("mlp", "x/y-v0", {"q": (2,)}, 2, features="relative")


# --------------------------------------------------------------------------------------------------
# presets: v2 is what the methods build
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("env", ENVS)
@pytest.mark.parametrize("name", ["mlp", "mlp-large"])
def test_default_baselines_follow_the_tuned_preset(env, name):
    p = get_preset(DEFAULT_PRESET, env, name)
    pol = build_policy(name, env, seed=0)
    assert len(pol.hidden) == p.depth and pol.features == p.features
    tc = train_config(get_protocol(env), get_method(name), 0, "paper")
    assert tc.lr == p.lr and tc.weight_decay == p.weight_decay
    cell = make_cell(env, name, 0, "paper", {})
    assert cell.train == tc
    assert cell.train.lr == p.lr and cell.train.weight_decay == p.weight_decay
    assert cell.train.extra["settings"] == {
        "preset": DEFAULT_PRESET,
        "depth": p.depth,
        "features": p.features,
    }
    # the file round-trip rebuilds the same network from the recorded config
    back = make_policy(pol.name, pol.env_id, **pol.config)
    assert back.hidden == pol.hidden and back.features == pol.features
    assert set(PRESETS) == {"v3"} and DEFAULT_PRESET == "v3"
    with pytest.raises(ValueError, match=r"unknown MLP preset 'v9'; known presets: \['v3'\]"):
        make_policy(name, env, preset="v9")


# --------------------------------------------------------------------------------------------------
# weight decay in TrainConfig; other cells keep their hash
# --------------------------------------------------------------------------------------------------


def test_weight_decay_is_hashed_and_reaches_the_optimizer():
    base = TrainConfig("rmpfusion", "rmp_envs/2d1level-v0", 0, 10)
    assert '"weight_decay":0.0' in canonical_json(base)
    wd = TrainConfig("rmpfusion", "rmp_envs/2d1level-v0", 0, 10, weight_decay=1e-3)
    assert '"weight_decay":0.001' in canonical_json(wd) and config_hash(wd) != config_hash(base)
    ds = load_dataset("2d1level", "train", DATA)
    small = type(ds)(
        {k: v[:400] for k, v in ds.arrays.items() if v.shape[:1] == (len(ds),)}, {}, "", ds.path
    )
    out = {}
    for decay in (0.0, 0.5):
        pol = build_policy("mlp", "2d1level", seed=0)
        cfg = TrainConfig("mlp", "rmp_envs/2d1level-v0", 0, 3, eval_every=3, weight_decay=decay)
        train_policy(cfg, pol, small, small)
        out[decay] = torch.cat([p.detach().reshape(-1) for p in pol.parameters()])
    assert not torch.equal(out[0.0], out[0.5])


def test_cli_tune_writes_a_study(tmp_path):
    from benchmarks.cli import main

    args = ["tune", "--envs", "2d1level", "--methods", "mlp", "--trials", "1", "--iterations"]
    args += ["2", "--full-iterations", "2", "--recheck", "0", "--out", str(tmp_path)]
    assert main(args) == 0
    rec = json.loads((tmp_path / "2d1level__mlp.json").read_text())
    assert [t["number"] for t in rec["trials"]] == [0] and rec["best"]["trial"] == 0


@pytest.mark.parametrize("env", ENVS)
@pytest.mark.parametrize("name", ["mlp", "mlp-large"])
def test_tuned_preset_is_what_the_committed_study_chose(env, name):
    rec = json.loads((ROOT / "results" / "tuning" / f"{env}__{name}.json").read_text())
    best, p = rec["best"], get_preset(DEFAULT_PRESET, env, name)
    assert (p.depth, p.features, p.lr, p.weight_decay) == (
        best["depth"],
        best["features"],
        best["lr"],
        best["weight_decay"],
    )
    assert best["value_full"] == min(r["value_full"] for r in rec["recheck"])
    assert list(make_policy(name, env).hidden) == best["hidden"]
