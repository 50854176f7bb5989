"""DAgger (benchmarks.algorithms.dagger): mixture rollouts, labels, aggregation, determinism, the pipeline."""

from __future__ import annotations

import csv
import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch

from benchmarks.algorithms import dagger as D
from benchmarks.algorithms.bc import Fitter, TrainConfig, get_algorithm
from benchmarks.cli import main
from benchmarks.pipeline.cell import cell_dir, make_cell
from benchmarks.protocol.datasets import load_dataset
from benchmarks.protocol.methods import build_policy
from benchmarks.protocol.tasks import DaggerProtocol, get_protocol
from benchmarks.report.leaderboard import read_leaderboard
from rmp_envs.rollout import rollout

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]
ENV2D = "rmp_envs/2d1level-v0"
FRANKA = "rmp_envs/FrankaObstacle-v0"


def _episodes(env: str, n: int) -> dict[str, np.ndarray]:
    ep = load_dataset(env, "train", ROOT / "data").episodes()
    return {k: v[:n] for k, v in ep.items()}


def _obs_at(episodes, q, qd, ii):
    return {"q": q, "qd": qd, "goal": episodes["goal"][ii], "obstacles": episodes["obstacles"][ii]}


def _expert_clipped(expert, obs, bound):
    with torch.no_grad():
        a = expert.double().act(
            {k: torch.as_tensor(v, dtype=torch.float64) for k, v in obs.items()}
        )
    return np.clip(a.numpy(), -bound, bound)


# --------------------------------------------------------------------------------------------------
# the mixture policy


@pytest.mark.parametrize("env", [ENV2D, FRANKA])
def test_beta_one_is_the_expert_and_beta_zero_the_learner(env):
    ep = _episodes(env, 3)
    expert = build_policy("expert", env).double()
    learner = build_policy("mlp", env, seed=1).double()  # float64: the engine runs the 2-D in f64
    H = 60
    for beta, ref in ((1.0, expert), (0.0, learner)):
        data = D.collect_round(learner, expert, env, ep, beta, np.random.default_rng(0), horizon=H)
        want = rollout(ref, env, ep, max_steps=H, action_bounds="clip", record_V=False)
        r = data.rollout
        np.testing.assert_array_equal(r.length, want.length)
        np.testing.assert_array_equal(r.q, want.q)
        np.testing.assert_array_equal(r.qd, want.qd)
        np.testing.assert_array_equal(r.action, want.action)
        assert data.expert_step.all() if beta == 1.0 else not data.expert_step.any()
        assert len(data) == int(want.length.sum())
    # beta = 1: no learner step, so no online loss
    data = D.collect_round(learner, expert, env, ep, 1.0, np.random.default_rng(0), horizon=H)
    assert math.isnan(data.online_loss)


@pytest.mark.parametrize("env", [ENV2D, FRANKA])
def test_mixed_steps_execute_the_chosen_policy_and_labels_are_the_clipped_expert(env):
    """beta = 0.5: at every visited state the executed action is the clipped action of the policy
    the round says acted (recomputed at the recorded state), and the label is the clipped expert
    action there; the online loss is recomputed from the learner's steps."""
    ep = _episodes(env, 4)
    expert = build_policy("expert", env).double()
    learner = build_policy("mlp", env, seed=2)
    data = D.collect_round(learner, expert, env, ep, 0.5, np.random.default_rng(3), horizon=80)
    r = data.rollout
    b = r.action_bound
    ii = np.concatenate([np.full(int(L), i) for i, L in enumerate(r.length)])
    tt = np.concatenate([np.arange(int(L)) for L in r.length])
    q, qd = r.q[ii, tt], r.qd[ii, tt]
    np.testing.assert_array_equal(data.obs["q"], q)
    np.testing.assert_array_equal(data.obs["qd"], qd)
    np.testing.assert_array_equal(data.obs["goal"], ep["goal"][ii])
    labels = _expert_clipped(expert, _obs_at(ep, q, qd, ii), b)
    np.testing.assert_allclose(data.labels, labels, rtol=1e-12, atol=1e-12)
    assert (np.abs(data.labels) <= b).all()
    assert 0 < data.expert_step.sum() < len(data)  # both acted
    executed = r.action[ii, tt]
    e = data.expert_step
    np.testing.assert_allclose(executed[e], labels[e], rtol=1e-10, atol=1e-10)
    full = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in data.obs.items()}
    with torch.no_grad():
        la = learner.act(full).double().numpy()
    np.testing.assert_allclose(executed[~e], np.clip(la[~e], -b, b), rtol=1e-4, atol=1e-4)
    assert np.abs(executed[~e] - labels[~e]).max() > 1e-3  # the learner is not the expert
    want = np.mean(np.mean((np.clip(la[~e], -b, b) - labels[~e]) ** 2, axis=-1))
    assert data.online_loss == pytest.approx(want, rel=1e-4)


def test_expert_steps_refuses_calls_that_fit_no_backend():
    mix = D.MixturePolicy(None, None, 0.5, np.random.default_rng(0))
    mix.calls = [np.ones(3, bool), np.ones(1, bool)]
    out = mix.expert_steps(np.array([2, 1, 1]), 2)  # step 1: only trajectory 0 is live
    np.testing.assert_array_equal(out, [[True, True], [True, False], [True, False]])
    mix.calls = [np.ones(3, bool), np.ones(2, bool)]
    with pytest.raises(RuntimeError, match=r"call 1 had 2 rows, expected 3 \(every trajectory\)"):
        mix.expert_steps(np.array([2, 1, 1]), 2)
    with pytest.raises(ValueError, match=r"beta must lie in \[0, 1\], got 1.5"):
        D.MixturePolicy(None, None, 1.5, np.random.default_rng(0))


# --------------------------------------------------------------------------------------------------
# the algorithm


def _quick_setup():
    return load_dataset(ENV2D, "train", ROOT / "data"), load_dataset(ENV2D, "test", ROOT / "data")


def _cfg(seed=0, iterations=30, rounds=2, snapshots=()):
    dp = DaggerProtocol(rounds=rounds, beta0=0.5, beta_decay=0.5, tasks_per_round=3, horizon=60)
    return TrainConfig(
        "mlp",
        ENV2D,
        seed,
        iterations,
        eval_every=10,
        snapshots=snapshots,
        algorithm="dagger",
        extra={"dagger": asdict(dp)},
    )


def _small(ds, n_ep=20):
    """The first ``n_ep`` episodes of a dataset (a smaller train split, same keys)."""
    keep = ds.arrays["episode"] < n_ep
    arrays = {k: (v[:n_ep] if k.startswith("episode_") else v[keep]) for k, v in ds.arrays.items()}
    return type(ds)(arrays, ds.manifest, ds.sha256, ds.path)


def test_aggregated_dataset_grows_by_the_reported_labels_and_snapshots_are_global():
    train, test = _quick_setup()
    train = _small(train)
    cfg = _cfg(iterations=30, rounds=2, snapshots=(0, 10, 25, 30))
    policy = build_policy("mlp", ENV2D, seed=0)
    sizes = []
    orig = Fitter.add

    def add(self, obs, actions):
        before = self.n_samples
        orig(self, obs, actions)
        sizes.append((before, self.n_samples, len(actions)))

    Fitter.add = add
    try:
        res = get_algorithm("dagger")(cfg, policy, train, test)
    finally:
        Fitter.add = orig
    table = res.tables["dagger"]
    assert [r["round"] for r in table] == [1, 2]
    assert [r["beta"] for r in table] == [0.5, 0.25]
    assert [r["iteration"] for r in table] == [20, 30]  # 30 iterations over 3 phases
    labels = len(train)
    for (before, after, n), row in zip(sizes, table, strict=True):
        assert before == labels and after - before == n == row["states"]
        labels += row["states"]
        assert row["expert_labels"] == labels
        assert row["tasks"] == 3 and row["learner_steps"] <= row["states"]
    assert res.row == {"expert_labels": labels, "dagger_rounds": 2}
    assert sorted(res.snapshots) == [0, 10, 25, 30]
    n0, n1 = len(train), len(train) + table[0]["states"]
    # the data each snapshot was trained on: phases end at 10, 20, 30
    assert res.snapshot_labels == {0: n0, 10: n0, 25: labels, 30: labels}
    assert n1 < labels
    assert res.curve[-1]["iteration"] == 30
    sd = policy.state_dict()
    assert all(torch.equal(sd[k], res.snapshots[30][k]) for k in sd)


def test_dagger_is_seeded_deterministic():
    train, test = _quick_setup()
    train = _small(train)

    def run(seed):
        policy = build_policy("mlp", ENV2D, seed=seed)
        res = get_algorithm("dagger")(_cfg(seed=seed, iterations=20), policy, train, test)
        return policy.state_dict(), res.tables["dagger"]

    (a, ta), (b, tb), (c, tc) = run(0), run(0), run(1)
    assert all(torch.equal(a[k], b[k]) for k in a)
    drop = ("rollout_seconds",)  # wall time
    same = [{k: v for k, v in r.items() if k not in drop} for r in ta]
    assert json.dumps(same) == json.dumps(
        [{k: v for k, v in r.items() if k not in drop} for r in tb]
    )
    assert [r["online_loss"] for r in ta] != [r["online_loss"] for r in tc]
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_dagger_settings_are_validated():
    with pytest.raises(ValueError, match=r"DaggerProtocol: beta0 must lie in \[0, 1\]"):
        DaggerProtocol(beta0=2.0)
    with pytest.raises(ValueError, match="DaggerProtocol: rounds must be an integer >= 1"):
        DaggerProtocol(rounds=0)
    with pytest.raises(ValueError, match="3 training iterations cannot be split over 4 rounds"):
        D.phase_ends(3, 4)
    assert D.phase_ends(20_000, 4) == [4000, 8000, 12000, 16000, 20000]
    assert DaggerProtocol(beta0=0.5, beta_decay=0.5).beta(3) == 0.125
    cfg = TrainConfig("mlp", ENV2D, 0, 10, algorithm="dagger")
    with pytest.raises(ValueError, match=r"TrainConfig\.extra has no 'dagger' settings"):
        D.train_dagger(cfg, None, None, None)


# --------------------------------------------------------------------------------------------------
# cells and the CLI

# Cell directories of BC results computed before algorithms existed (results/cells on main): their
# configuration hashes must not change, or finished cells would be recomputed.
_SHAS = {
    "2d1level": {
        "train": "bc06b35fcfe54944602931117f3ff098c522212c437bfe95b2068d210172b76f",
        "test": "c9de62151ecdfacaf43abb0861da4d28f33053ea98f31d29347c3ba44af8ae79",
    },
    "2d2level": {
        "train": "8f1083507f8ec17eb9d89d328a33eaea30c971b09658e7ddab4fbe5cf2dfea3b",
        "test": "416d3f05353abdd4849e7598ff5a8736d05348747bfaf24a7bc86f7f63fadb2a",
    },
    "FrankaObstacle": {
        "train": "d1b4b7142fc8cb0bde959eccf3bd2589388909943b00a8320b88db343097febe",
        "test": "25d68b5f0c34191fcb908f37b265bf4a471adc9b377254361ee13413c72c5f33",
    },
}


@pytest.mark.parametrize(
    "env,method,seed",
    [
        ("2d1level", "rmpfusion", 2),
        ("2d2level", "rmpfusion", 0),
        ("FrankaObstacle", "rmpfusion", 1),
        ("FrankaObstacle", "expert", 0),
    ],
)
def test_bc_is_the_default_algorithm_and_dagger_cells_differ(env, method, seed):
    shas = _SHAS[env]
    name = cell_dir(Path("o"), make_cell(env, method, seed, "paper", shas)).name
    assert name.startswith(f"{env}__{method}__s{seed}__")
    assert cell_dir(Path("o"), make_cell(env, method, seed, "paper", shas, "bc")).name == name
    dag = make_cell(env, method, seed, "paper", shas, "dagger")
    if method == "expert":  # not repeated: the same cell for every algorithm
        assert cell_dir(Path("o"), dag).name == name
        return
    assert dag.label == f"{method}+dagger" and dag.method == method
    got = cell_dir(Path("o"), dag).name
    assert got.startswith(f"{env}__{method}+dagger__s{seed}__") and got != name
    dp = get_protocol(env).dagger_for("paper")
    assert dag.train.extra == {"dagger": asdict(dp)}


def _rows(out):
    return {r["method"]: r for r in read_leaderboard(Path(out) / "leaderboard.csv")}


def test_quick_suite_dagger_end_to_end(tmp_path):
    args = ["--suite", "quick", "--env", "2d1level", "--method", "mlp", "--out", str(tmp_path)]
    assert main(["run", *args, "--workers", "1", "--no-plots"]) == 0
    assert main(["run", *args, "--algo", "dagger", "--workers", "1"]) == 0
    rows = _rows(tmp_path)
    assert set(rows) == {"mlp", "mlp+dagger"}
    bc, dag = rows["mlp"], rows["mlp+dagger"]
    n_train = len(load_dataset(ENV2D, "train", tmp_path / "data"))
    assert bc["expert_labels"] == n_train
    assert dag["expert_labels"] > bc["expert_labels"]
    assert dag["dagger_rounds"] == get_protocol(ENV2D).dagger_for("quick").rounds == 2
    assert math.isnan(bc["dagger_rounds"])
    assert dag["train_iterations"] == bc["train_iterations"]
    (cell,) = (tmp_path / "cells").glob("2d1level__mlp+dagger__s0__*")
    with open(cell / "dagger.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    assert tuple(table[0]) == D.DAGGER_COLUMNS
    assert [int(r["round"]) for r in table] == [1, 2]
    assert int(table[-1]["expert_labels"]) == dag["expert_labels"]
    assert (tmp_path / "plots" / "2d1level_dagger_online_loss.png").stat().st_size > 1000


def test_train_then_evaluate_with_algo_dagger(tmp_path, capsys):
    sel = ["--suite", "quick", "--env", "2d1level", "--method", "mlp", "--seeds", "1"]
    sel += ["--out", str(tmp_path), "--workers", "1", "--algo", "dagger"]
    assert main(["train", *sel]) == 0
    (cell,) = (tmp_path / "cells").glob("2d1level__mlp+dagger__s1__*")
    assert (cell / "dagger.csv").is_file() and not (cell / "row.json").exists()
    assert main(["evaluate", *sel]) == 0
    row = json.loads((cell / "row.json").read_text())
    assert row["method"] == "mlp+dagger" and row["dagger_rounds"] == 2
    train = json.loads((cell / "train.json").read_text())
    assert row["expert_labels"] == train["row"]["expert_labels"] > 0
    capsys.readouterr()
    assert main(["leaderboard", "--out", str(tmp_path)]) == 0
    table = capsys.readouterr().out
    assert table.startswith("| env | method | snapshot | n | n_params | expert_labels |")
    assert "| 2d1level | mlp+dagger | 300 | 1 |" in table


def test_unknown_algo_is_one_line_error(tmp_path, capsys):
    code = main(["run", "--suite", "quick", "--algo", "foo", "--out", str(tmp_path)])
    assert code == 2
    err = capsys.readouterr().err
    assert err == (
        "rmp-bench run: error: unknown training algorithm 'foo'; registered: ['bc', 'dagger']\n"
    )


class _Ram(torch.nn.Module):
    """A learner that accelerates at the action bound straight at the (first) obstacle's centre."""

    dtype = torch.float64

    def act(self, obs):
        d = obs["obstacles"][:, 0, :2] - obs["q"]
        return 100.0 * d / d.norm(dim=-1, keepdim=True)


def test_labels_near_contact_are_clipped_to_the_action_box():
    """Ramming the obstacle reaches states where the expert's barrier acceleration leaves the
    +-100 m/s^2 box: the labels there are the clipped values, every label is inside the box."""
    ep = _episodes(ENV2D, 4)
    expert = build_policy("expert", ENV2D).double()
    data = D.collect_round(_Ram(), expert, ENV2D, ep, 0.0, np.random.default_rng(0), horizon=600)
    r = data.rollout
    assert r.collision.any()
    ii = np.concatenate([np.full(int(L), i) for i, L in enumerate(r.length)])
    with torch.no_grad():
        raw = expert.act(
            {k: torch.as_tensor(v, dtype=torch.float64) for k, v in data.obs.items()}
        ).numpy()
    b = r.action_bound
    outside = (np.abs(raw) > b).any(-1)
    assert outside.any()  # the expert's raw action leaves the box near contact
    np.testing.assert_array_equal(data.labels, np.clip(raw, -b, b))
    assert (np.abs(data.labels) <= b).all()
    np.testing.assert_array_equal(data.obs["obstacles"], ep["obstacles"][ii])


def test_generalization_of_a_dagger_cell_builds_the_cells_method_and_keeps_its_label(tmp_path):
    """A DAgger cell's rows say ``mlp+dagger``; its variant policy is built from config.json's
    ``method`` (``mlp``), and the variant row keeps the label."""
    from benchmarks.pipeline.generalize import _variant_policy
    from benchmarks.protocol.methods import save_checkpoint

    cell = tmp_path / "FrankaObstacle__mlp+dagger__s0__00000000"
    cell.mkdir()
    policy = build_policy("mlp", FRANKA, seed=0)
    save_checkpoint(cell / "policy.pt", policy, "mlp", 0)
    (cell / "config.json").write_text(json.dumps({"method": "mlp"}))
    got, label = _variant_policy(cell, "mlp+dagger", None, 2, FRANKA)
    assert label == "mlp+dagger[first-obstacle]"
    sd = got.base.state_dict()
    assert all(torch.equal(sd[k], v) for k, v in policy.state_dict().items())
