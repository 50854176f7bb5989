"""The lean path of RMPPolicy.act (policies.tracing): recorded aten ops, bitwise equal to eager."""

from __future__ import annotations

import copy
import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch

import rmp_envs  # noqa: F401
from policies import make_policy
from policies.tracing import TracedAct

torch.set_num_threads(1)

RMP_NAMES = ("expert", "rmpfusion", "rmpflow")


def _point2d_obs(B: int, K: int, seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    centers = torch.rand(B, K, 2, generator=g, dtype=torch.float64) * 4 - 2
    radii = 0.2 + 0.3 * torch.rand(B, K, 1, generator=g, dtype=torch.float64)
    return {
        "q": torch.rand(B, 2, generator=g, dtype=torch.float64) * 8 - 4,
        "qd": torch.randn(B, 2, generator=g, dtype=torch.float64),
        "goal": torch.rand(B, 2, generator=g, dtype=torch.float64) * 6 - 3,
        "obstacles": torch.cat((centers, radii), -1),
    }


_FRANKA_OBS: dict[tuple[int, int, int], dict[str, np.ndarray]] = {}


def _franka_obs(B: int, K: int, seed: int) -> dict[str, torch.Tensor]:
    """``B`` reset observations of the env with ``K`` cylinders (random layouts), random qd."""
    key = (B, K, seed)
    if key not in _FRANKA_OBS:
        env = gym.make("rmp_envs/FrankaObstacle-v0", n_obstacles=K)
        obs = [env.reset(seed=seed * 1000 + i)[0] for i in range(B)]
        env.close()
        stacked = {k: np.stack([o[k] for o in obs]) for k in obs[0]}
        stacked["qd"] = 0.5 * np.random.default_rng(seed).standard_normal(stacked["qd"].shape)
        _FRANKA_OBS[key] = stacked
    return {k: torch.as_tensor(v, dtype=torch.float64) for k, v in _FRANKA_OBS[key].items()}


CASES = [("2d1level", {}, 1), ("2d2level", {}, 2)] + [
    ("FrankaObstacle", {"n_obstacles": K}, K) for K in (1, 2, 3)
]


def _policy_and_obs(env: str, kw: dict, K: int, name: str, dtype: torch.dtype, B: int):
    policy = make_policy(name, env, seed=3, **kw).to(dtype)
    make = _franka_obs if env == "FrankaObstacle" else _point2d_obs
    cast = lambda o: {k: v.to(dtype) for k, v in o.items()}  # noqa: E731
    return policy, cast(make(B, K, 0)), cast(make(B, K, 1))


def _eager(policy, obs):
    return policy._act_eager(dict(obs))


@pytest.mark.parametrize("env,kw,K", CASES, ids=[f"{c[0]}-{c[2]}" for c in CASES])
@pytest.mark.parametrize("name", RMP_NAMES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_traced_act_is_bitwise_eager_on_other_inputs(env, kw, K, name, dtype):
    """Recorded on one batch, replayed on another (new states, goals and layouts): every bit
    equal to eager, in inference mode, under no_grad and with grad; one recording per mode."""
    B = 5
    policy, rec, new = _policy_and_obs(env, kw, K, name, dtype, B)
    for mode in (torch.inference_mode, torch.no_grad, torch.enable_grad):
        with mode():
            policy.act(rec)
            policy.act(rec)  # the second call records
            out = policy.act(new)
            ref = _eager(policy, new)
        assert torch.equal(out, ref), (mode, (out - ref).abs().max())
    assert policy._traced.failure is None
    assert len(policy._traced) == 3


@pytest.mark.parametrize("env,kw,K", [CASES[1], CASES[3]], ids=["2d2level", "Franka-1"])
def test_traced_gradients_are_bitwise_eager(env, kw, K):
    """The BC loss's gradient (every parameter) and the action's gradient with respect to the
    observation: bitwise those of eager."""
    policy, rec, new = _policy_and_obs(env, kw, K, "rmpfusion", torch.float32, 16)
    target = torch.randn(16, policy.act(rec).shape[-1], generator=torch.Generator().manual_seed(0))
    policy.act(rec)
    grads = []
    for fn in (policy.act, lambda o: _eager(policy, o)):
        q = new["q"].clone().requires_grad_(True)
        policy.zero_grad(set_to_none=True)
        loss = ((fn({**new, "q": q}) - target) ** 2).mean()
        loss.backward()
        grads.append([p.grad.clone() for p in policy.parameters()] + [q.grad])
    assert len(policy._traced) == 1
    assert len(grads[0]) == len(list(policy.parameters())) + 1
    for a, b in zip(*grads, strict=True):
        assert torch.equal(a, b)


def _learner_pair():
    a = make_policy("rmpfusion", "2d2level", seed=0).double()
    b = make_policy("rmpfusion", "2d2level", seed=1).double()
    return a, b, _point2d_obs(6, 2, 0), _point2d_obs(6, 2, 1)


def test_records_on_the_second_call_of_a_signature():
    policy, _, obs, _ = _learner_pair()
    with torch.no_grad():
        policy.act(obs)
        assert len(policy._traced) == 0
        policy.act(obs)
        assert len(policy._traced) == 1
        policy.act({k: v[:3] for k, v in obs.items()})  # a new batch size: eager, counted
        assert len(policy._traced) == 1
        policy.act(obs)
        assert len(policy._traced) == 1


def test_replay_reads_the_current_parameters():
    """New values (load_state_dict) and swapped tensors (torch.func.functional_call) take
    effect in a recording made with the old ones."""
    a, b, obs, new = _learner_pair()
    with torch.no_grad():
        a.act(obs)
        a.act(obs)
        before = a.act(new)
        b_out = _eager(b, new)
        assert not torch.equal(before, b_out)
        swapped = torch.func.functional_call(a, dict(b.named_parameters()), (new,))
        assert torch.equal(swapped, b.forward(new))
        a.load_state_dict(b.state_dict())
        assert torch.equal(a.act(new), b_out)
    assert len(a._traced) == 1


def test_torch_func_transforms_take_the_eager_path():
    policy, _, obs, _ = _learner_pair()
    policy.act(obs)
    policy.act(obs)
    one = {k: v[:1] for k, v in obs.items()}

    def act_q(q):
        return policy.act({**one, "q": q.unsqueeze(0)})[0]

    jac = torch.func.jacrev(act_q)(one["q"][0])
    q = one["q"][0].clone().requires_grad_(True)
    rows = [torch.autograd.grad(act_q(q)[i], q)[0] for i in range(2)]
    torch.testing.assert_close(jac, torch.stack(rows), rtol=1e-12, atol=1e-12)


def test_copies_record_their_own_and_dtype_changes_drop_recordings():
    policy, _, obs, new = _learner_pair()
    with torch.no_grad():
        policy.act(obs)
        policy.act(obs)
        for clone in (copy.deepcopy(policy), pickle.loads(pickle.dumps(policy))):
            assert clone.tracing and len(clone._traced) == 0
            assert torch.equal(clone.act(new), policy.act(new))
            assert clone._traced.module is clone
        policy.float()
        assert len(policy._traced) == 0
        obs32 = {k: v.float() for k, v in new.items()}
        policy.act(obs32)
        assert torch.equal(policy.act(obs32), _eager(policy, obs32))


def test_tracing_can_be_turned_off_and_a_failed_recording_falls_back_to_eager():
    policy, _, obs, _ = _learner_pair()
    assert policy.set_tracing(False) is policy and not policy.tracing
    with torch.no_grad():
        ref = policy.act(obs)
        policy.act(obs)
    assert policy._traced is None
    policy.set_tracing(True)

    def fn(o):
        if torch.jit.is_tracing():
            raise RuntimeError("cannot record this")
        return o["q"] * 2

    t = TracedAct(policy, fn)
    x = {"q": obs["q"]}
    assert torch.equal(t(x), obs["q"] * 2)
    assert torch.equal(t(x), obs["q"] * 2)  # the recording fails here
    assert t.failure == "RuntimeError: cannot record this"
    assert torch.equal(t(x), obs["q"] * 2) and len(t) == 0
    with torch.no_grad():
        assert torch.equal(policy.act(obs), ref)


def test_cache_bounds_and_clear():
    policy, _, obs, _ = _learner_pair()
    t = TracedAct(policy, policy._act_eager, min_calls=1, max_entries=2)
    with torch.no_grad():
        for B in (1, 2, 3):
            t({k: v[:B] for k, v in obs.items()})
    assert len(t) == 2
    t.clear()
    assert len(t) == 0
    with pytest.raises(
        ValueError,
        match=r"^TracedAct: min_calls and max_entries must be >= 1, "
        r"got 0 and 16$",
    ):
        TracedAct(policy, policy._act_eager, min_calls=0)


def _aten_nodes(entry) -> int:
    return sum(1 for n in entry[0].graph.nodes() if n.kind().startswith("aten::"))


def test_recordings_without_autograd_merge_duplicate_ops():
    """The 2d2level expert repeats some ops (shape arithmetic, a few products and differences
    of the obstacle maps and weights): a no_grad recording keeps one of each (fewer ops than the
    grad-mode recording, which keeps eager's summation order of gradients), with bitwise the same
    action."""
    policy = make_policy("expert", "2d2level")
    obs = {k: v.float() for k, v in _point2d_obs(4, 2, 0).items()}
    new = {k: v.float() for k, v in _point2d_obs(4, 2, 1).items()}
    entries = {}
    for grad in (False, True):
        with torch.set_grad_enabled(grad):
            policy.act(obs)
            policy.act(obs)
            entries[grad] = policy._traced._traces[policy._traced._signature(obs)]
            assert torch.equal(policy.act(new), _eager(policy, new))
    assert _aten_nodes(entries[False]) < 0.95 * _aten_nodes(entries[True])


_SHAPE_OPS = {"aten::size", "aten::Int", "prim::NumToTensor"}


@pytest.mark.parametrize("env,kw,K", CASES, ids=[f"{c[0]}-{c[2]}" for c in CASES])
@pytest.mark.parametrize("grad", [False, True])
def test_recordings_fold_the_shape_arithmetic(env, kw, K, grad):
    """A recording serves one signature, so its sizes are constants: no size reads, host
    ``Int`` conversions or integer-tensor arithmetic are left in the replayed graph (with or
    without autograd), and the replay stays bitwise eager on other inputs."""
    policy, obs, new = _policy_and_obs(env, kw, K, "rmpfusion", torch.float32, 5)
    with torch.set_grad_enabled(grad):
        policy.act(obs)
        policy.act(obs)
        ((traced, _),) = policy._traced._traces.values()
        left = [n.kind() for n in traced.graph.nodes() if n.kind() in _SHAPE_OPS]
        assert left == []
        assert torch.equal(policy.act(new), _eager(policy, new))


def test_freeze_sizes_replaces_every_recorded_size():
    from policies.tracing import _freeze_sizes

    def f(x):
        B = x.shape[0]
        return (x * 2).view(B, -1, 1).reshape(B * x.shape[1], -1)

    traced = torch.jit.trace(f, (torch.randn(3, 4),), check_trace=False)
    kinds = lambda: [n.kind() for n in traced.graph.nodes()]  # noqa: E731
    assert kinds().count("aten::size") == 2
    assert _freeze_sizes(traced.graph) == 2
    torch._C._jit_pass_constant_propagation(traced.graph)
    torch._C._jit_pass_dce(traced.graph)
    assert not _SHAPE_OPS & set(kinds())
    x = torch.randn(3, 4)
    assert torch.equal(traced(x), f(x))


def test_recordings_reuse_the_constants_of_eager():
    """Sizes read while tracing are 0-d tensors: the constant caches must still find eager's
    entries (no op rebuilding an identity or a 0-d scalar in every replay, no tensor-keyed
    cache entries)."""
    from policies.rmp import algebra

    policy, obs, _ = _policy_and_obs("FrankaObstacle", {"n_obstacles": 1}, 1, "expert",
                                     torch.float32, 1)  # fmt: skip
    with torch.inference_mode():
        policy.act(obs)
        policy.act(obs)
    (entry,) = policy._traced._traces.values()
    kinds = {n.kind() for n in entry[0].graph.nodes()}
    assert not kinds & {"aten::eye", "aten::detach", "aten::lift_fresh", "aten::to"}, kinds
    for cache in (algebra._CONSTANTS, algebra._SCALARS, algebra._OUTER_INDEX):
        assert not any(isinstance(k, torch.Tensor) for key in cache for k in key)


def test_strided_inputs_get_their_own_recording():
    """A recording made on contiguous rows may hold ``view``s that a strided input of the same
    shape cannot take: strides are part of the signature, and the strided replay is eager's."""
    policy, _, obs, new = _learner_pair()
    wide = {k: torch.cat([v, v], 0)[::2] for k, v in new.items()}  # same shapes, other strides
    assert any(wide[k].stride() != new[k].stride() for k in new)
    with torch.no_grad():
        for o in (obs, obs, wide, wide):
            policy.act(o)
        assert len(policy._traced) == 2
        assert torch.equal(policy.act(wide), _eager(policy, wide))


def test_a_recorded_policy_is_garbage_collected():
    """The recording refers back to its policy (a cycle through TorchScript objects): it must
    still be freed, or every policy of a long run (DAgger rounds, evaluations) would stay."""
    import gc
    import weakref

    _, _, obs, _ = _learner_pair()
    refs = []
    for seed in range(3):
        policy = make_policy("rmpfusion", "2d2level", seed=seed).double()
        with torch.no_grad():
            policy.act(obs)
            policy.act(obs)
        assert len(policy._traced) == 1
        refs.append(weakref.ref(policy))
        del policy
    gc.collect()
    assert [r() for r in refs] == [None, None, None]


@pytest.mark.parametrize("env,kw,K", CASES, ids=[f"{c[0]}-{c[2]}" for c in CASES])
@pytest.mark.parametrize("name", RMP_NAMES)
def test_act_and_lyapunov_is_bitwise_evaluate(env, kw, K, name):
    """What the rollouts call per step when they record V: evaluate's qdd and V, every bit, from
    a recording (inference mode, as the rollouts run), on new inputs and after a dtype change."""
    for dtype in (torch.float32, torch.float64):
        policy, rec, new = _policy_and_obs(env, kw, K, name, dtype, 4)
        with torch.inference_mode():
            policy.act_and_lyapunov(rec)
            policy.act_and_lyapunov(rec)  # the second call records
            qdd, V = policy.act_and_lyapunov(new)
            ref = policy.evaluate(new)
        assert len(policy._traced_qv) == 1 and policy._traced_qv.failure is None
        assert torch.equal(qdd, ref.qdd) and torch.equal(V, ref.V)
        assert V.shape == (4,)


def test_act_and_lyapunov_follows_tracing_copies_and_clear_traces():
    policy, _, obs, new = _learner_pair()
    with torch.inference_mode():
        policy.act_and_lyapunov(obs)
        policy.act_and_lyapunov(obs)
        assert len(policy._traced_qv) == 1
        clone = pickle.loads(pickle.dumps(policy))  # recordings are not copied
        assert len(clone._traced_qv) == 0
        assert torch.equal(clone.act_and_lyapunov(new)[1], policy.act_and_lyapunov(new)[1])
        policy.clear_traces()
        assert len(policy._traced_qv) == 0
        policy.set_tracing(False)
        assert policy._traced_qv is None
        qdd, V = policy.act_and_lyapunov(new)  # plain eager
        ref = policy.evaluate(new)
        assert torch.equal(qdd, ref.qdd) and torch.equal(V, ref.V)
