"""The floor of the leaderboard: ``zero`` and ``linear`` (policies.linear), and the MLP baselines
clearing it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from benchmarks.algorithms.bc import batch_loss, train_policy
from benchmarks.pipeline.cell import make_cell
from benchmarks.protocol.datasets import Dataset, load_dataset
from benchmarks.protocol.methods import build_policy, get_method
from policies.mlp import feature_vector

torch.set_num_threads(1)
DATA = Path(__file__).resolve().parents[1] / "data"
ENVS = ("2d1level", "2d2level", "FrankaObstacle")


def _rows(ds: Dataset, n: int) -> Dataset:
    m = len(ds)
    arrays = {k: (v[:n] if v.shape[:1] == (m,) else v) for k, v in ds.arrays.items()}
    return Dataset(arrays, ds.manifest, ds.sha256, ds.path)


@pytest.mark.parametrize("env", ENVS)
def test_zero_loss_is_the_mean_square_of_the_targets(env):
    test = load_dataset(env, "test", DATA)
    pol = build_policy("zero", env)
    assert not get_method("zero").trainable and pol.n_params == 0
    want = float(np.mean(test.actions.astype(np.float64) ** 2))
    assert batch_loss(pol, test) == pytest.approx(want, rel=1e-6)
    assert batch_loss(pol.double(), test) == pytest.approx(want, rel=1e-12)


@pytest.mark.parametrize("env", ENVS)
def test_linear_is_the_least_squares_solution_of_the_mlp_features(env):
    train = _rows(load_dataset(env, "train", DATA), 3000)
    cell = make_cell(env, "linear", 0, "paper", {})
    assert cell.train.iterations == 0 and cell.checkpoint_rule.startswith("closed-form fit")
    pol = build_policy("linear", env)
    assert pol.features == build_policy("mlp", env).features
    res = train_policy(cell.train, pol, train, train)
    assert [r["iteration"] for r in res.curve] == [0]
    # cross-check with numpy's least squares on the same features (float64)
    obs = {k: torch.as_tensor(v, dtype=torch.float64) for k, v in train.observations().items()}
    x = feature_vector(obs, tuple(pol.obs_dims), pol.features).numpy()
    a = np.c_[x, np.ones(len(x))]
    sol = np.linalg.lstsq(a, train.actions.astype(np.float64), rcond=None)[0]
    w = pol.linear.weight.detach().double().numpy()
    b = pol.linear.bias.detach().double().numpy()
    np.testing.assert_allclose(w, sol[:-1].T, rtol=1e-4, atol=1e-4 * np.abs(sol).max())
    np.testing.assert_allclose(b, sol[-1], rtol=1e-4, atol=1e-4 * np.abs(sol).max())
    # the normal equations hold (to the float32 rounding of the stored weights): the residual
    # is orthogonal to every feature
    pred = pol.double().act(obs).detach().numpy()
    grad = a.T @ (pred - train.actions) / len(a)
    assert np.abs(grad).max() < 1e-6 * np.abs(a).max() ** 2 * np.abs(sol).max()
    # and no affine map of the features does better on its training data
    worse = pol.linear.weight.detach().clone()
    with torch.no_grad():
        pol.linear.weight.add_(1e-3)
    assert batch_loss(pol, train) > float(np.mean((pred - train.actions) ** 2))
    pol.linear.weight.data.copy_(worse)


@pytest.mark.parametrize(("env", "iterations"), [("2d2level", 3000), ("FrankaObstacle", 300)])
def test_mlp_beats_zero_and_linear_on_small_data(env, iterations):
    """A short run of the protocol (the cell's configuration at a few thousand iterations), scored
    on the test split (new scenes / a new obstacle placement): the early-stopped MLP is below both
    floors."""
    train, test = load_dataset(env, "train", DATA), load_dataset(env, "test", DATA)
    losses = {}
    for m in ("zero", "linear", "mlp"):
        pol = build_policy(m, env)
        cell = make_cell(env, m, 0, "paper", {}, iterations=iterations)
        if cell.train is not None:
            pol = train_policy(cell.train, pol, train, test).policy
        losses[m] = batch_loss(pol, test)
    assert losses["mlp"] < losses["linear"] < losses["zero"], losses


def test_committed_mlp_rows_beat_the_floors():
    """The bar of the leaderboard: on every env with ``zero`` and ``linear`` rows, every ``mlp*``
    BC row (mean over seeds; Franka: every snapshot but 0) has a lower test batch loss."""
    import pandas as pd

    board = pd.read_csv(Path(__file__).resolve().parents[1] / "results" / "leaderboard.csv")
    board = board[board.env_kwargs.isna()]
    if "scenes" in board:
        board = board[
            board.scenes.isna() | (board.scenes == board.groupby("env").scenes.transform("min"))
        ]
    checked = 0
    for env, rows in board.groupby("env"):
        floors = rows[rows.method.isin(["zero", "linear"])]
        if set(floors.method) != {"zero", "linear"}:
            continue
        floor = floors.groupby("method").batch_loss.mean().min()
        mlp = rows[rows.method.str.fullmatch(r"mlp(-large|-ego)?") & (rows.snapshot != 0)]
        for (method, snap), r in mlp.groupby(["method", "snapshot"]):
            assert r.batch_loss.mean() < floor, (env, method, snap, r.batch_loss.mean(), floor)
            checked += 1
    if not checked:
        pytest.skip("results/leaderboard.csv has no zero and linear rows yet (rmp-bench run)")
