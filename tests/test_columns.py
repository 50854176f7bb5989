"""``policies.columns.ColumnReplay``: a recording replayed on contiguous ``(B,)`` columns for wide
batches without autograd; bitwise the recording (and so eager), refused with a reason where it
cannot be."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

import policies.columns as COL
from policies import make_policy
from policies.columns import (
    COLUMN_MIN_BATCH,
    ELEMENTWISE,
    ColumnReplay,
    ColumnReplayError,
    same_values,
)
from policies.tracing import ROW_OPS, TracedAct

torch.set_num_threads(1)
B = COLUMN_MIN_BATCH + 6  # not a multiple of the vector width: kernels' scalar tails run too


def _obs(seed: int, dtype=torch.float32, batch: int = B) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "x": torch.randn(batch, 3, generator=g, dtype=torch.float64).to(dtype),
        "y": torch.randn(batch, 2, 2, generator=g, dtype=torch.float64).to(dtype),
    }


class Toy(nn.Module):
    """Every op kind the translation handles, on tiny trailing dimensions."""

    def __init__(self):
        super().__init__()
        self.w = nn.Parameter(torch.tensor([0.5, -1.5, 2.0]))
        self.register_buffer("idx", torch.tensor([2, 0]))

    def forward(self, obs):
        x, y = obs["x"], obs["y"]
        n = x.shape[0]
        a = x[:, :2] * self.w[:2] + 0.5  # slice, a parameter's elements, a scalar
        n2 = torch.linalg.vector_norm(a, dim=-1)  # two numbers: fma and one rounding
        n3 = x.norm(dim=-1)  # three numbers: on the rebuilt tensor
        s = (y * a.unsqueeze(1)).sum(-1)  # broadcast over a sample dimension
        m = torch.bmm(y, y.transpose(1, 2))  # torch's naive kernel, in its order
        mv = torch.bmm(m, a.unsqueeze(-1)).squeeze(-1)
        d = torch.diag_embed(a) + m.permute(0, 2, 1)
        st = torch.stack([n2, n3, s[:, 0]], -1)
        u0, u1 = y.unbind(1)
        z = torch.zeros_like(a) + torch.full_like(a, 2.0) + torch.zeros(n, 2, dtype=x.dtype)
        p = torch.where(a > 0, a.clamp(-1.0, 1.0), F.softplus(a))  # softplus: rebuilt
        q = a.abs().pow(1.7).select(1, 0)  # non-integer power: rebuilt
        e = x.index_select(1, torch.tensor([2, 0])) - torch.maximum(u0, u1)
        r = x.view(n, 3, 1).expand(n, 3, 2).reshape(n * 3, 2).sum(-1, keepdim=True)
        t = torch.cat([st, a], 1).exp().tanh() / (1.0 + y.sum((1, 2))).unsqueeze(1)
        return d.reshape(n, 4), st, mv - u0, z * p, q, e.sqrt().abs(), r.view(n, 3), t


def _same(a, b) -> bool:
    return same_values(a, b)


def _columns_of(module, fn, obs, **kw):
    """The entry TracedAct made for ``obs`` (inference mode, recorded on the first call)."""
    traced = TracedAct(module, fn, min_calls=1, **kw)
    with torch.inference_mode():
        out = traced(obs)
        return traced, traced._traces[traced._signature(obs)][0], out


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_every_translated_op_is_bitwise_eager(dtype):
    toy = Toy().to(dtype)
    traced, entry, _out = _columns_of(toy, toy, _obs(0, dtype))
    assert isinstance(entry, ColumnReplay), traced.column_failures
    with torch.inference_mode():
        for seed in (0, 1, 2):
            obs = _obs(seed, dtype)
            got, want = traced(obs), toy(obs)
            assert len(got) == len(want)
            assert all(_same(a, b) for a, b in zip(got, want, strict=True))


def test_parameters_are_read_at_every_call():
    toy = Toy()
    traced, entry, _ = _columns_of(toy, toy, _obs(0))
    assert isinstance(entry, ColumnReplay)
    with torch.no_grad():
        toy.w.mul_(-0.7)
    with torch.inference_mode():
        got, want = traced(_obs(1)), toy(_obs(1))
    assert all(_same(a, b) for a, b in zip(got, want, strict=True))


def test_the_elementwise_ops_are_position_invariant_row_ops():
    """Only ops whose kernels give an element the same bits anywhere (checked for ROW_OPS in
    test_dataset_act.py) run column by column."""
    assert ELEMENTWISE <= ROW_OPS
    assert not {"aten::softplus", "aten::sigmoid", "aten::pow"} & ELEMENTWISE


def test_the_translation_emits_fewer_slow_ops():
    """Structure ops cost nothing: the 2d2level expert's replay at a wide batch has no bmm, no
    reduction over a tiny axis and no norm kernel left, and stacks only to return."""
    policy = make_policy("expert", "2d2level")
    obs = {k: v.float() for k, v in _point2d(B, 2, 0).items()}
    with torch.inference_mode():
        policy.act(obs)
        policy.act(obs)
        entry = policy._traced._traces[policy._traced._signature(obs)][0]
    assert isinstance(entry, ColumnReplay), policy._traced.column_failures
    kinds = [n.kind() for n in entry._fn.graph.nodes()]
    assert "aten::bmm" not in kinds and "aten::linalg_vector_norm" not in kinds
    assert "aten::sum" not in kinds


def _point2d(batch: int, K: int, seed: int) -> dict[str, torch.Tensor]:
    """States outside ``K`` obstacles around the origin (as the benchmark draws them)."""
    g = torch.Generator().manual_seed(seed)
    ang = torch.rand(batch, generator=g, dtype=torch.float64) * 6.283
    rad = 1.0 + torch.rand(batch, generator=g, dtype=torch.float64) * 2.0
    q = torch.stack([rad * torch.cos(ang), rad * torch.sin(ang)], -1)
    obstacles = torch.tensor([[0.0, 0.0, 0.6], [4.0, 4.0, 0.5]], dtype=torch.float64)[:K]
    return {
        "q": q,
        "qd": torch.randn(batch, 2, generator=g, dtype=torch.float64),
        "goal": (torch.rand(batch, 2, generator=g, dtype=torch.float64) * 6 - 3),
        "obstacles": obstacles.expand(batch, K, 3).clone(),
    }


@pytest.mark.parametrize("env,K", [("2d1level", 1), ("2d2level", 2)])
@pytest.mark.parametrize("name", ["expert", "rmpflow"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("mode", [torch.inference_mode, torch.no_grad])
def test_the_shipped_2d_trees_replay_on_columns_bitwise(env, K, name, dtype, mode):
    policy = make_policy(name, env, seed=3).to(dtype)
    rec, new = ({k: v.to(dtype) for k, v in _point2d(B, K, s).items()} for s in (0, 1))
    with mode():
        policy.act(rec)
        policy.act(rec)
        entry = policy._traced._traces[policy._traced._signature(rec)][0]
        assert isinstance(entry, ColumnReplay), policy._traced.column_failures
        got = policy.act(new)
        want = policy._act_eager(dict(new))
    assert _same(got, want)


def test_only_wide_batches_without_autograd_and_when_on():
    policy = make_policy("expert", "2d2level")
    wide = {k: v.float() for k, v in _point2d(B, 2, 0).items()}
    narrow = {k: v.float() for k, v in _point2d(COLUMN_MIN_BATCH - 1, 2, 0).items()}

    def entry(obs, mode):
        with mode():
            policy.act(obs)
            policy.act(obs)
            return policy._traced._traces[policy._traced._signature(obs)][0]

    assert isinstance(entry(wide, torch.inference_mode), ColumnReplay)
    assert not isinstance(entry(narrow, torch.inference_mode), ColumnReplay)
    assert not isinstance(entry(wide, torch.enable_grad), ColumnReplay)
    policy.clear_traces()
    policy.set_tracing(True, columns=False)
    assert not isinstance(entry(wide, torch.inference_mode), ColumnReplay)
    assert not policy._traced_qv.columns
    policy.clear_traces()
    policy.set_tracing(True, columns=True)
    assert isinstance(entry(wide, torch.inference_mode), ColumnReplay)


def test_the_franka_tree_is_refused_for_its_width_and_says_so():
    policy = make_policy("expert", "FrankaObstacle")
    from tools.perf.bench_franka import _states

    obs, _ = policy.as_tensors(_states(B))
    with torch.inference_mode():
        policy.act(obs)
        out = policy.act(obs)
        assert not isinstance(
            policy._traced._traces[policy._traced._signature(obs)][0], ColumnReplay
        )
        assert _same(out, policy._act_eager(dict(obs)))
    assert policy.column_failures == {B: "aten::mul: 21 numbers per sample, more than max_width=16"}
    policy.clear_traces()
    assert policy.column_failures == {}
    assert policy.set_tracing(False).column_failures == {}


class _Fn(nn.Module):
    def __init__(self, fn):
        super().__init__()
        self.fn = fn

    def forward(self, obs):
        return self.fn(obs)


@pytest.mark.parametrize(
    "fn,message",
    [
        (
            lambda o: o["x"] - o["x"].mean(0),
            "aten::mean is not translated (not a known row-wise op)",
        ),
        (lambda o: o["x"].sum(0), "sum over the batch dimension"),
        (lambda o: o["x"].cumsum(0), "aten::cumsum is not translated (not a known row-wise op)"),
        (
            lambda o: torch.cat([o["x"]] * 6, 1),
            "cat: 18 numbers per sample, more than max_width=16",
        ),
        (lambda o: (o["x"] * 2).add_(1.0), "in-place op aten::add_"),
        (lambda o: o["x"][::2] * 2, "slice along the batch dimension"),
        (lambda o: o["x"].unsqueeze(0) * 2, "unsqueeze before the batch dimension"),
        (lambda o: o["x"].t() * 2, "aten::t is not translated (not a known row-wise op)"),
        (
            lambda o: o["x"] * o["x"].double(),
            "aten::mul on mixed dtypes ['torch.float32', 'torch.float64']",
        ),
    ],
)
def test_refusals_say_what(fn, message):
    m = _Fn(fn)
    traced, entry, _out = _columns_of(m, m, _obs(0))
    assert not isinstance(entry, ColumnReplay)
    assert traced.column_failures == {B: message}
    with torch.inference_mode():
        assert torch.equal(traced(_obs(1)), fn(_obs(1)))


def test_a_replay_that_differs_is_refused(monkeypatch):
    real = ColumnReplay.__call__

    def off(self, *args):
        out = real(self, *args)
        return tuple(o + 1e-3 for o in out) if isinstance(out, tuple) else out + 1e-3

    monkeypatch.setattr(ColumnReplay, "__call__", off)
    toy = Toy()
    traced, entry, _ = _columns_of(toy, toy, _obs(0))
    assert not isinstance(entry, ColumnReplay)
    assert traced.column_failures == {B: "the column replay differs from the recording"}


def test_a_small_bmm_follows_the_naive_kernel_and_a_large_one_is_rebuilt():
    """Below 400 multiply-adds per sample torch's bmm is a plain loop (products added in order
    from zero), which the columns reproduce; from 400 on (BLAS) the op runs on the rebuilt
    tensors. Both bitwise."""
    for n, p, q in ((2, 2, 1), (2, 2, 2), (3, 3, 3), (7, 7, 7), (8, 8, 8)):
        m = _Fn(lambda o: torch.bmm(o["a"], o["b"]))
        g = torch.Generator().manual_seed(n)
        obs = {"a": torch.randn(B, n, p, generator=g), "b": torch.randn(B, p, q, generator=g)}
        with torch.inference_mode(), torch.jit.optimized_execution(False):
            recording, _ = TracedAct(m, m)._trace(obs)
            want = m(obs)
            cr = ColumnReplay(recording.graph, 2, [obs["a"], obs["b"]], want, B, max_width=200)
            kinds = {k.kind() for k in cr._fn.graph.nodes()}
            assert ("aten::bmm" in kinds) == (n * p * q >= 400), (n, p, q)
            assert _same(cr(obs["a"], obs["b"]), want)


def test_the_replay_is_refused_when_the_overload_would_change(monkeypatch):
    """The generated code must call the recorded overloads: a mis-resolved argument (a tensor
    taken as a Scalar) is refused, not run."""
    monkeypatch.setattr(COL._Translator, "call", _positional_call)
    m = _Fn(lambda o: o["x"] - o["x"] * 2)
    traced, entry, _ = _columns_of(m, m, _obs(0))
    assert not isinstance(entry, ColumnReplay)
    assert traced.column_failures == {B: "the column code converts a tensor to a scalar"}


def _positional_call(self, node, args):
    name = node.kind().split("::")[1]
    return f"torch.ops.aten.{name}({', '.join(args)})"  # kwarg-only alpha passed positionally


def test_a_direct_translation_says_what_is_too_wide():
    toy = Toy()
    obs = _obs(0)
    with torch.inference_mode(), torch.jit.optimized_execution(False):
        recording, slots = TracedAct(toy, toy)._trace(obs)
        args = [*obs.values(), *(getattr(m, a) for m, a in slots)]
        with pytest.raises(ColumnReplayError) as e:
            ColumnReplay(recording.graph, 2, args, recording(*args), B, max_width=2)
    assert str(e.value) == "input x: 3 numbers per sample, more than max_width=2"


def test_same_values_counts_nans_where_both_have_them():
    a = torch.tensor([1.0, float("nan"), 3.0])
    assert same_values(a, a.clone())
    assert not same_values(a, torch.tensor([1.0, 2.0, 3.0]))
    assert not same_values(a, torch.tensor([float("nan"), 1.0, 3.0]))
    assert not same_values(a, a.double())


@pytest.mark.parametrize("name", ["expert", "rmpflow"])
def test_act_and_lyapunov_replays_on_columns_bitwise(name):
    """The second output (the Lyapunov function V, a sum over the tree's nodes) too."""
    policy = make_policy(name, "2d2level", seed=3)
    rec, new = ({k: v.float() for k, v in _point2d(B, 2, s).items()} for s in (0, 1))
    with torch.inference_mode():
        policy.act_and_lyapunov(rec)
        policy.act_and_lyapunov(rec)
        t = policy._traced_qv
        assert isinstance(t._traces[t._signature(rec)][0], ColumnReplay), t.column_failures
        got = policy.act_and_lyapunov(new)
        want = policy._act_lyapunov_eager(dict(new))
    assert len(got) == 2 and all(_same(a, b) for a, b in zip(got, want, strict=True))
