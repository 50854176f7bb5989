"""``RMPPolicy.dataset_act`` (``policies.tracing.DatasetAct``): the recording split into a part
computed once for a dataset and a part per minibatch, bitwise the action (and its gradients) of
the minibatch's rows; behaviour cloning trains through it."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch
from torch import nn

import policies.tracing as TRC
from benchmarks.algorithms.bc import Fitter, TrainConfig, _tensors
from benchmarks.protocol.datasets import load_dataset
from benchmarks.protocol.methods import build_policy
from policies.mlp import FeatureRows
from policies.tracing import ROW_OPS, DatasetAct, DatasetActError, TracedAct

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
BATCH = 200

# ---------------------------------------------------------------------------- the op list


def _x(x, n=3):
    return x[:, :n]


#: One call of every op in ROW_OPS on a batch ``x`` (B, 12); each must be row-wise and give a
#: row the same bits wherever it sits in the batch.
EXAMPLES = {
    "aten::abs": lambda x: x.abs(),
    "aten::add": lambda x: x + 0.3 * x.flip(1),
    "aten::addcmul": lambda x: torch.addcmul(x, x, x.flip(1), value=0.7),
    "aten::bmm": lambda x: torch.bmm(x[:, :9].reshape(-1, 3, 3), x[:, 3:12].reshape(-1, 3, 3)),
    "aten::cat": lambda x: torch.cat([x, x * 2], 1),
    "aten::clamp": lambda x: x.clamp(-0.5, 0.5),
    "aten::clamp_min": lambda x: x.clamp_min(0.1),
    "aten::contiguous": lambda x: x.t().contiguous(),
    "aten::cos": lambda x: x.cos(),
    "aten::cumsum": lambda x: x.cumsum(-1),
    "aten::diag_embed": lambda x: torch.diag_embed(_x(x)),
    "aten::div": lambda x: x / (x.abs() + 0.5),
    "aten::exp": lambda x: x.exp(),
    "aten::expand": lambda x: x[:, None, :].expand(-1, 4, -1) * 1.5,
    "aten::expand_as": lambda x: x[:, :1].expand_as(x) * 1.5,
    "aten::full_like": lambda x: torch.full_like(x, 2.0) * x,
    "aten::gt": lambda x: (x > 0.1).to(x.dtype),
    "aten::index_select": lambda x: x.index_select(1, torch.tensor([3, 0, 2])),
    "aten::linalg_cross": lambda x: torch.linalg.cross(_x(x), x[:, 3:6], dim=-1),
    "aten::linalg_vector_norm": lambda x: torch.linalg.vector_norm(x, dim=-1),
    "aten::log": lambda x: (x.abs() + 0.1).log(),
    "aten::lt": lambda x: (x < 0.1).to(x.dtype),
    "aten::matmul": lambda x: x[:, :9].reshape(-1, 3, 3) @ x[:, 9:12, None],
    "aten::maximum": lambda x: torch.maximum(x, x.flip(1)),
    "aten::minimum": lambda x: torch.minimum(x, x.flip(1)),
    "aten::mm": lambda x: x.reshape(-1, 4) @ torch.linspace(-1, 1, 12, dtype=x.dtype).reshape(4, 3),
    "aten::mul": lambda x: x * x.flip(1),
    "aten::neg": lambda x: -x,
    "aten::new_ones": lambda x: x.new_ones(x.shape) + x,
    "aten::new_zeros": lambda x: x.new_zeros(x.shape) + x,
    "aten::permute": lambda x: x.reshape(-1, 3, 4).permute(0, 2, 1).contiguous(),
    "aten::reshape": lambda x: x.reshape(-1, 3, 4) * 2,
    "aten::select": lambda x: x.select(1, 2) * 2,
    "aten::sin": lambda x: x.sin(),
    "aten::slice": lambda x: x[:, 2:7] * 2,
    "aten::sqrt": lambda x: x.abs().sqrt(),
    "aten::squeeze": lambda x: x[:, :1].squeeze(1) * 2,
    "aten::stack": lambda x: torch.stack([x, x.flip(1)], -1),
    "aten::sub": lambda x: x - x.flip(1),
    "aten::sum": lambda x: x.sum(-1),
    "aten::t": lambda x: x.t().contiguous(),
    "aten::tanh": lambda x: x.tanh(),
    "aten::transpose": lambda x: x.reshape(-1, 3, 4).transpose(1, 2).contiguous(),
    "aten::unbind": lambda x: torch.stack(x.unbind(1)[::2], 1),
    "aten::unsqueeze": lambda x: x.unsqueeze(1) * 2,
    "aten::view": lambda x: x.view(-1, 6, 2) * 2,
    "aten::where": lambda x: torch.where(x > 0, x, -2 * x),
}


def test_every_row_op_has_a_check():
    """Adding an op to ROW_OPS needs its permutation check here."""
    assert set(EXAMPLES) == ROW_OPS - {"prim::ListConstruct", "prim::ListUnpack"}


def _rows_of(y, B):
    """``y``'s rows, batch first (``(B * k, ...)`` sample-major; the transposed examples hold
    the batch last)."""
    if y.shape[0] % B == 0:
        return y.reshape(B, -1)
    return y.t()


@pytest.mark.parametrize("op", sorted(EXAMPLES))
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_row_ops_give_a_row_the_same_bits_anywhere_in_the_batch(op, dtype):
    f = EXAMPLES[op]
    g = torch.Generator().manual_seed(0)
    for B in (200, 37):
        for _ in range(20):
            x = (torch.randn(B, 12, generator=g, dtype=torch.float64) * 3).to(dtype)
            perm = torch.randperm(B, generator=g)
            want = _rows_of(f(x), B)[perm]
            got = _rows_of(f(x[perm]), B)
            assert torch.equal(want, got), op


# ---------------------------------------------------------------------------- shipped learners


class _Data:
    """The first ``n`` samples of a committed training set, as Fitter reads them."""

    def __init__(self, env: str, n: int):
        ds = load_dataset(env, "train", ROOT / "data")
        self._obs = {k: v[:n] for k, v in ds.observations().items()}
        self.actions = ds.actions[:n]

    def observations(self):
        return self._obs


LEARNERS = [
    ("rmp_envs/2d1level-v0", "rmpfusion"),
    ("rmp_envs/2d2level-v0", "rmpfusion"),
    ("rmp_envs/2d2level-v0", "rmpflow"),
    ("rmp_envs/FrankaObstacle-v0", "rmpfusion"),
]


def _setup(env, method, n=1500):
    policy = build_policy(method, env, seed=0)
    obs, _ = _tensors(_Data(env, n), torch.float32)
    return policy, obs


def _grads(policy):
    return [None if p.grad is None else p.grad.clone() for p in policy.parameters()]


@pytest.mark.mujoco
@pytest.mark.parametrize(("env", "method"), LEARNERS)
def test_dataset_act_is_bitwise_act_and_its_gradients(env, method):
    policy, obs = _setup(env, method)
    rows = policy.dataset_act(obs, BATCH)
    assert rows.n_static > 0 and rows.n_dynamic > 0
    g = torch.Generator().manual_seed(5)
    for _ in range(4):
        idx = torch.randint(0, rows.n, (BATCH,), generator=g)
        want = policy.act({k: v.index_select(0, idx) for k, v in obs.items()})
        got = rows(idx)
        assert torch.equal(want, got)
        if not any(p.requires_grad for p in policy.parameters()):
            continue
        policy.zero_grad()
        (want**2).mean().backward()
        gw = _grads(policy)
        policy.zero_grad()
        (got**2).mean().backward()
        for a, b in zip(gw, _grads(policy), strict=True):
            assert (a is None and b is None) or torch.equal(a, b)


def test_the_expert_is_all_static_and_still_bitwise():
    """No parameter reaches the expert's action: the per-call part only gathers its rows."""
    policy, obs = _setup("rmp_envs/2d2level-v0", "expert")
    rows = policy.dataset_act(obs, BATCH)
    idx = torch.randint(0, rows.n, (BATCH,), generator=torch.Generator().manual_seed(1))
    assert torch.equal(rows(idx), policy.act({k: v.index_select(0, idx) for k, v in obs.items()}))


def _fit(env, method, *, rows: bool, iterations=30, add=None):
    cfg = TrainConfig(method, env, 0, iterations, optimizer="adam", lr=3e-3, eval_every=10)
    data = _Data(env, 1500)
    fit = Fitter(cfg, build_policy(method, env, seed=0), data, data)
    fit.use_dataset_act = rows
    fit.run(iterations // 2)
    made = fit._rows
    if add is not None:
        fit.add(*add)
    fit.run(iterations)
    return fit, made


@pytest.mark.mujoco
@pytest.mark.parametrize("env", ["rmp_envs/2d2level-v0", "rmp_envs/FrankaObstacle-v0"])
def test_training_through_dataset_act_is_bitwise(env):
    a, made = _fit(env, "rmpfusion", rows=True)
    b, none = _fit(env, "rmpfusion", rows=False)
    assert isinstance(made, DatasetAct) and a._rows is made and none is None
    assert a.curve == b.curve
    sa, sb = a.policy.state_dict(), b.policy.state_dict()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k


def test_aggregated_samples_make_a_new_split():
    """DAgger grows the data between phases: the split is made again for the grown data."""
    env = "rmp_envs/2d2level-v0"
    extra = _Data(env, 1700)
    add = ({k: v[1500:] for k, v in extra.observations().items()}, extra.actions[1500:])
    a, before = _fit(env, "rmpfusion", rows=True, add=add)
    b, _ = _fit(env, "rmpfusion", rows=False, add=add)
    assert a._rows is not before and a._rows.n == 1700
    assert a.curve == b.curve
    for k, v in a.policy.state_dict().items():
        assert torch.equal(v, b.policy.state_dict()[k]), k


@pytest.mark.mujoco
@pytest.mark.parametrize(
    ("env", "method"),
    [("rmp_envs/2d2level-v0", "mlp"), ("rmp_envs/FrankaObstacle-v0", "mlp-large")],
)
def test_an_mlp_trains_bitwise_through_its_feature_rows(env, method):
    a, made = _fit(env, method, rows=True)
    b, _ = _fit(env, method, rows=False)
    assert isinstance(made, FeatureRows) and a.dataset_act_failure is None
    assert a.curve == b.curve
    for k, v in a.policy.state_dict().items():
        assert torch.equal(v, b.policy.state_dict()[k]), k


def test_feature_rows_follow_the_normalizer():
    env = "rmp_envs/2d2level-v0"
    policy = build_policy("mlp", env, seed=0)
    data = _Data(env, 600)
    obs, _ = _tensors(data, torch.float32)
    rows = policy.dataset_act(obs, 50)
    idx = torch.arange(50) * 7
    before = rows(idx).detach().clone()
    policy.fit_normalizer(data.observations(), data.actions)  # new buffers' values
    want = policy.act({k: v.index_select(0, idx) for k, v in obs.items()})
    assert not torch.equal(before, want) and torch.equal(rows(idx), want)
    msg = "FeatureRows: idx must be an int64 tensor of shape (50,), got torch.int64 (2, 25)"
    with pytest.raises(ValueError, match=re.escape(msg)):
        rows(idx.reshape(2, 25))


def test_parameters_are_read_at_every_call():
    policy, obs = _setup("rmp_envs/2d2level-v0", "rmpfusion")
    rows = policy.dataset_act(obs, BATCH)
    idx = torch.arange(BATCH) * 3
    before = rows(idx).detach().clone()
    with torch.no_grad():
        for p in policy.parameters():
            p.mul_(1.1)
    after = rows(idx)
    assert not torch.equal(before, after)
    assert torch.equal(after, policy.act({k: v.index_select(0, idx) for k, v in obs.items()}))


def test_other_modes_take_the_lean_path_with_the_same_numbers():
    policy, obs = _setup("rmp_envs/2d2level-v0", "rmpfusion")
    rows = policy.dataset_act(obs, BATCH)
    idx = torch.arange(BATCH)
    want = policy.act({k: v.index_select(0, idx) for k, v in obs.items()}).detach()
    with torch.no_grad():
        assert torch.equal(rows(idx), want)
    with torch.inference_mode():
        assert torch.equal(rows(idx), want)
    policy.eval()
    assert torch.equal(rows(idx), want)


def test_exact_errors():
    policy, obs = _setup("rmp_envs/2d2level-v0", "rmpfusion", n=400)
    rows = policy.dataset_act(obs, BATCH)
    msg = "DatasetAct: idx must be an int64 tensor of shape (200,), got torch.int32 (200,)"
    with pytest.raises(ValueError, match=re.escape(msg)):
        rows(torch.zeros(BATCH, dtype=torch.int32))
    msg = "DatasetAct: idx must be an int64 tensor of shape (200,), got torch.int64 (199,)"
    with pytest.raises(ValueError, match=re.escape(msg)):
        rows(torch.zeros(BATCH - 1, dtype=torch.int64))
    with pytest.raises(ValueError, match=re.escape("DatasetAct: batch must be >= 1, got 0")):
        policy.dataset_act(obs, 0)
    policy.set_tracing(False)
    msg = "dataset_act needs the lean path: it is off"
    with pytest.raises(DatasetActError, match=re.escape(msg)):
        policy.dataset_act(obs, BATCH)


def test_a_policy_without_the_lean_path_trains_eagerly_and_says_why():
    env = "rmp_envs/2d2level-v0"
    cfg = TrainConfig("rmpfusion", env, 0, 4, optimizer="adam", eval_every=2)
    data = _Data(env, 400)
    fit = Fitter(cfg, build_policy("rmpfusion", env, seed=0).set_tracing(False), data, data)
    fit.run(4)
    assert fit._rows is None
    assert fit.dataset_act_failure == "dataset_act needs the lean path: it is off"


# ---------------------------------------------------------------------------- the checks


class _Toy(nn.Module):
    def __init__(self):
        super().__init__()
        self.w = nn.Parameter(torch.tensor([1.5, -0.5]))

    def act(self, obs):
        x = obs["x"]
        return (x * 2.0 + 1.0).sin() * self.w


class _Mixing(_Toy):
    def act(self, obs):  # cumsum over the BATCH: row i reads rows 0..i
        return obs["x"].cumsum(0) * self.w


def _toy_data(n=450):
    return {"x": torch.randn(n, 2, generator=torch.Generator().manual_seed(0))}


def test_a_toy_module_splits_and_matches():
    m = _Toy()
    rows = TracedAct(m, m.act).for_dataset(_toy_data(), 64)
    assert rows.n_static >= 3  # mul, add, sin on the observation
    idx = torch.randint(0, 450, (64,), generator=torch.Generator().manual_seed(2))
    assert torch.equal(rows(idx), m.act({"x": _toy_data()["x"].index_select(0, idx)}))


def test_an_op_that_mixes_rows_is_refused():
    m = _Mixing()
    with pytest.raises(DatasetActError, match=re.escape("rows 0-63: the static part's values")):
        TracedAct(m, m.act).for_dataset(_toy_data(), 64)


def test_a_split_that_differs_from_the_recording_is_refused(monkeypatch):
    """The final check compares whole minibatches: break the gather and it must refuse."""
    real = TRC._unpack_function

    def broken(*args):
        unpack = real(*args)
        return lambda packed, idx: unpack(packed, idx.flip(0))

    monkeypatch.setattr(TRC, "_unpack_function", broken)
    m = _Toy()
    msg = "the split recording differs from the full recording on a check minibatch"
    with pytest.raises(DatasetActError, match=re.escape(msg)):
        TracedAct(m, m.act).for_dataset(_toy_data(), 64)


def test_no_static_part_is_refused():
    m = _Toy()
    with pytest.raises(DatasetActError, match="no parameter-independent row-wise ops"):
        TracedAct(m, lambda obs: obs["x"] * m.w).for_dataset(_toy_data(), 64)
