"""Behaviour cloning through ``torch.compile`` (``TrainConfig.compile``) trains the same policy
as eager BC, within float32 rounding; make_cell compiles training and evaluation only for runs
that are long enough."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

from benchmarks.algorithms.bc import COMPILE_MIN_ITERATIONS, TrainConfig, train_policy
from benchmarks.pipeline.cell import make_cell
from benchmarks.protocol.datasets import load_dataset
from policies import make_policy

torch.set_num_threads(1)
DATA = Path(__file__).resolve().parents[1] / "data"


def _small(split: str, n: int):
    ds = load_dataset("2d1level", split, DATA)
    return type(ds)(
        {k: v[:n] for k, v in ds.arrays.items() if v.shape[:1] == (len(ds),)}, {}, "", ds.path
    )


def test_make_cell_compiles_long_runs_unless_told_not_to():
    paper = make_cell("2d1level", "rmpfusion", 0, "paper", {})
    assert paper.train.iterations >= COMPILE_MIN_ITERATIONS and paper.train.compile
    assert paper.compile and make_cell("2d1level", "expert", 0, "paper", {}).compile
    off = make_cell("2d1level", "rmpfusion", 0, "paper", {}, compile=False)
    assert not off.compile and not off.train.compile
    quick = make_cell("2d1level", "rmpfusion", 0, "quick", {})
    assert quick.train.iterations < COMPILE_MIN_ITERATIONS and not quick.train.compile
    assert not quick.compile


@pytest.mark.skipif(
    shutil.which("g++") is None and shutil.which("c++") is None,
    reason="torch.compile's CPU backend needs a C++ compiler",
)
def test_compiled_bc_trains_the_same_policy_as_eager_bc():
    train, test = _small("train", 600), _small("test", 300)
    params = {}
    for compile_ in (False, True):
        policy = make_policy("rmpfusion", "2d1level", seed=0)
        cfg = TrainConfig("rmpfusion", "rmp_envs/2d1level-v0", 0, 6, eval_every=3, compile=compile_)
        res = train_policy(cfg, policy, train, test)
        assert policy.compiled == compile_
        params[compile_] = torch.cat([p.detach().reshape(-1) for p in policy.parameters()])
        params[f"curve{compile_}"] = [r["train_loss"] for r in res.curve]
    torch.testing.assert_close(params[True], params[False], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(params["curveTrue"], params["curveFalse"], rtol=1e-4, atol=1e-6)
    assert not torch.equal(
        params[False],
        torch.cat(
            [
                p.detach().reshape(-1)
                for p in make_policy("rmpfusion", "2d1level", seed=0).parameters()
            ]
        ),
    )
