"""Behaviour cloning's optimizer on one flat parameter buffer (``benchmarks.algorithms.bc._FlatParameters``):
bitwise the updates of ``torch.optim`` on the separate parameters, for every shipped learner."""

from __future__ import annotations

import io
import math
from pathlib import Path

import pytest
import torch

import benchmarks.algorithms.bc as TR
from benchmarks.algorithms.bc import Fitter, TrainConfig, train_policy
from benchmarks.protocol.datasets import load_dataset
from benchmarks.protocol.methods import build_policy, save_checkpoint

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]

CASES = [
    ("rmp_envs/2d1level-v0", "rmpfusion", "rmsprop", 1e-3),
    ("rmp_envs/2d2level-v0", "rmpfusion", "rmsprop", 1e-3),
    ("rmp_envs/2d2level-v0", "mlp", "adam", 1e-3),
    ("rmp_envs/FrankaObstacle-v0", "rmpfusion", "adam", 3e-3),
    ("rmp_envs/FrankaObstacle-v0", "mlp-large", "adam", 1e-3),
]


class _Subset:
    """The first ``n`` samples of a dataset (what :class:`Fitter` reads of one)."""

    def __init__(self, ds, n: int):
        self._obs = {k: v[:n] for k, v in ds.observations().items()}
        self.actions = ds.actions[:n]

    def observations(self):
        return self._obs


def _data(env: str, n: int = 1500) -> _Subset:
    return _Subset(load_dataset(env, "train", ROOT / "data"), n)


def _train(env, method, optimizer, lr, monkeypatch, *, flat: bool, extra_param: bool = False):
    applies = TR._FlatParameters.__dict__["applies"].__func__
    used = []

    def spy(params):
        used.append(flat and applies(params))
        return used[-1]

    monkeypatch.setattr(TR._FlatParameters, "applies", staticmethod(spy))
    policy = build_policy(method, env, seed=0)
    if extra_param:  # a parameter the loss does not reach: torch.optim skips it
        policy.register_parameter("unused", torch.nn.Parameter(torch.ones(3)))
    cfg = TrainConfig(
        method, env, 0, 40, optimizer=optimizer, lr=lr, snapshots=(0, 20), eval_every=20
    )
    ds = _data(env)
    res = train_policy(cfg, policy, ds, ds)
    return policy, res, used


def _bytes(policy) -> bytes:
    buf = io.BytesIO()
    sd = {k: v.detach() for k, v in policy.state_dict().items()}
    torch.save(sd, buf)
    return buf.getvalue()


@pytest.mark.mujoco
@pytest.mark.parametrize(("env", "method", "optimizer", "lr"), CASES)
def test_flat_buffer_updates_bitwise_as_per_parameter(env, method, optimizer, lr, monkeypatch):
    a, ra, used_a = _train(env, method, optimizer, lr, monkeypatch, flat=True)
    b, rb, used_b = _train(env, method, optimizer, lr, monkeypatch, flat=False)
    assert used_a == [True] and used_b == [False]  # decided once, at the first step
    sa, sb = a.state_dict(), b.state_dict()
    assert list(sa) == list(sb)
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k
    assert ra.curve == rb.curve
    for it in (0, 20):
        for k, v in ra.snapshots[it].items():
            assert torch.equal(v, rb.snapshots[it][k]), (it, k)
    # trained: every parameter has its own storage again, so checkpoints are byte-identical
    for p in a.parameters():
        assert p.untyped_storage().nbytes() == p.numel() * p.element_size()
    assert _bytes(a) == _bytes(b)


def test_checkpoint_of_a_flat_trained_policy_is_byte_identical(tmp_path, monkeypatch):
    env, method = "rmp_envs/2d1level-v0", "mlp"
    a, _, _ = _train(env, method, "adam", 1e-3, monkeypatch, flat=True)
    b, _, _ = _train(env, method, "adam", 1e-3, monkeypatch, flat=False)
    pa = save_checkpoint(tmp_path / "a.pt", a, method, 0)
    pb = save_checkpoint(tmp_path / "b.pt", b, method, 0)
    assert pa.read_bytes() == pb.read_bytes()


def test_a_parameter_without_gradient_falls_back_to_per_parameter_updates(monkeypatch):
    env, args = "rmp_envs/2d1level-v0", ("rmpfusion", "rmsprop", 1e-3)
    a, ra, used = _train(env, *args, monkeypatch, flat=True, extra_param=True)
    b, rb, _ = _train(env, *args, monkeypatch, flat=False, extra_param=True)
    assert used == [False]  # one parameter got no gradient: torch.optim on the parameters
    assert torch.equal(a.unused, torch.ones(3))  # skipped, as torch.optim skips it
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k
    assert ra.curve == rb.curve


def test_training_resumes_on_the_flat_buffer_after_result(monkeypatch):
    """DAgger's phases: run, result (parameters released), run again: one optimizer state."""
    env, method = "rmp_envs/2d2level-v0", "mlp"
    cfg = TrainConfig(method, env, 0, 30, optimizer="adam", lr=1e-3, eval_every=10)
    ds = _data(env)
    pols = []
    for split in (True, False):
        policy = build_policy(method, env, seed=0)
        fit = Fitter(cfg, policy, ds, ds)
        if split:
            fit.run(10)
            fit.result()
            fit.run(30)
            assert fit.optim.flat is not None
        else:
            fit.run(30)
        fit.result()
        pols.append(policy)
    for k, v in pols[0].state_dict().items():
        assert torch.equal(v, pols[1].state_dict()[k]), k


def test_unknown_optimizer_is_refused():
    with pytest.raises(ValueError, match=r"unknown optimizer 'sgd'; valid: \['adam', 'rmsprop'\]"):
        TR.BCOptimizer([torch.nn.Parameter(torch.ones(2))], "sgd", 1e-3)


def test_a_non_finite_loss_stops_training_with_its_iteration():
    env = "rmp_envs/2d1level-v0"
    policy = build_policy("mlp", env, seed=0)
    cfg = TrainConfig("mlp", env, 0, 5, optimizer="adam", lr=1e-3, eval_every=10)
    ds = _data(env, 400)
    fit = Fitter(cfg, policy, ds, ds)
    fit.run(2)
    with torch.no_grad():
        policy.action_net.bias.fill_(float("inf"))
    with pytest.raises(
        FloatingPointError, match=r"^mlp on rmp_envs/2d1level-v0 seed 0: loss inf at iteration 3$"
    ):
        fit.run(5)


@pytest.mark.parametrize("optimizer", ["rmsprop", "adam"])
@pytest.mark.parametrize("weight_decay", [0.0, 1e-2])
@pytest.mark.parametrize("schedule", [False, True])
def test_flat_update_is_bitwise_torch_optim(optimizer, weight_decay, schedule):
    """The written-out update (``_FlatUpdate``) against ``torch.optim`` on the same parameters:
    every option the pipeline passes (weight decay, a LambdaLR schedule), 60 steps."""
    lam = (lambda k: 0.5 + 0.5 * math.cos(k / 7)) if schedule else None
    g = torch.Generator().manual_seed(1)
    shapes = [(5, 3), (5,), (2, 5), (2,)]
    init = [torch.randn(s, generator=g) for s in shapes]
    grads = [[torch.randn(s, generator=g) for s in shapes] for _ in range(60)]
    runs = []
    for flat in (True, False):
        params = [torch.nn.Parameter(t.clone()) for t in init]
        opt = TR.BCOptimizer(params, optimizer, 3e-2, weight_decay, lam, flat=flat)
        for gs in grads:
            opt.zero_grad()
            for p, gr in zip(params, gs, strict=True):
                p.grad = gr.clone()
            opt.step()
        assert (opt.update is not None) == flat
        opt.release()
        runs.append(params)
    for a, b, a0 in zip(*runs, init, strict=True):
        assert torch.equal(a, b)
        assert not torch.equal(a, a0)  # the updates moved every parameter
