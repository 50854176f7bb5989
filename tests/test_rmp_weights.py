"""Weight functions: closed-form / torch.func gradients against autograd, positivity, coercion.

Weights take the core's dims-first tensors: ``x (n, B)``, aux values ``(*s, B)``; they return
``w (B,)`` and ``grad_x w (n, B)``. User callables (FunctionWeight, ModuleWeight's module) are
batch-first."""

from __future__ import annotations

import pytest
import torch

from policies.rmp import (
    ConstantWeight,
    Features,
    FunctionWeight,
    GainError,
    MLPWeight,
    ModuleWeight,
    Weight,
    as_weight,
)

torch.set_num_threads(1)
DT = torch.float64
B = 9
SIZES = {"goal": 2, "c1": 2, "r1": 1, "c3": 3}


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _inputs(n, seed, scale=2.0):
    """Dims-first inputs: ``x (n, B)``, aux values ``(*s, B)``."""
    g = _gen(seed)
    x = torch.randn(n, B, generator=g, dtype=DT) * scale
    aux = {
        "goal": torch.randn(2, B, generator=g, dtype=DT),
        "c1": torch.randn(2, B, generator=g, dtype=DT) * 0.1,
        "r1": torch.rand(B, generator=g, dtype=DT) * 0.3,
        "c3": torch.randn(3, B, generator=g, dtype=DT),
    }
    return x, aux


def _batch_first(aux):
    return {k: v.movedim(-1, 0) for k, v in aux.items()}


def _autograd_grad(weight: Weight, x, aux):
    xr = x.clone().requires_grad_(True)
    w = weight.value_and_grad(xr, aux)[0]
    (g,) = torch.autograd.grad(w.sum(), xr)
    return w.detach(), g


FEATURES = {  # (n, feature class) -> features
    "x_only": lambda n, cls=Features: cls(n),
    "aux_only_dist": lambda n, cls=Features: cls(
        n, include_x=False, distances=[("c1", "r1", (0, 1))]
    ),
    "x_goal_dists": lambda n, cls=Features: cls(
        n,
        aux_keys=["goal"],
        distances=[("c1", "r1", (0, 1)), ("c3", None, None)] if n == 3 else [("c1", "r1", None)],
        aux_sizes=SIZES,
    ),
}


@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("feat", list(FEATURES))
def test_mlp_weight_gradient_equals_autograd(n, feat):
    w = MLPWeight(FEATURES[feat](n), hidden=(16, 8), generator=_gen(n)).double()
    x, aux = _inputs(n, 5)
    val, grad = w.value_and_grad(x, aux)
    val_ad, grad_ad = _autograd_grad(w, x, aux)
    assert val.shape == (B,) and grad.shape == (n, B) and grad.dtype == DT
    torch.testing.assert_close(val, val_ad, rtol=0, atol=0)
    torch.testing.assert_close(grad, grad_ad, rtol=1e-12, atol=1e-13)
    assert grad.abs().max() > 1e-4  # not vacuous
    assert torch.all(val >= w.floor)


class _JacobianFeatures(Features):
    """Plain features through an overridden ``__call__``: MLPWeight's generic (Jacobian) path."""

    def __call__(self, x, aux):
        return super().__call__(x, aux)


@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("feat", list(FEATURES))
def test_mlp_weight_generic_path_equals_closed_form_and_autograd(n, feat):
    w = MLPWeight(FEATURES[feat](n), hidden=(16, 8), generator=_gen(n)).double()
    wg = MLPWeight(FEATURES[feat](n, _JacobianFeatures), hidden=(16, 8), generator=_gen(n)).double()
    x, aux = _inputs(n, 6)
    val, grad = wg.value_and_grad(x, aux)
    assert val.shape == (B,) and grad.shape == (n, B)
    val_cf, grad_cf = w.value_and_grad(x, aux)
    torch.testing.assert_close(val, val_cf, rtol=1e-14, atol=1e-14)
    torch.testing.assert_close(grad, grad_cf, rtol=1e-12, atol=1e-13)
    _, grad_ad = _autograd_grad(wg, x, aux)
    torch.testing.assert_close(grad, grad_ad, rtol=1e-12, atol=1e-13)
    assert grad.abs().max() > 1e-4


def test_features_values_and_jacobian():
    f = Features(
        3, aux_keys=["goal"], distances=[("c1", "r1", (0, 1)), ("c3", None, None)], aux_sizes=SIZES
    )
    assert f.size == 3 + 2 + 2 and set(f.aux_keys) == {"goal", "c1", "r1", "c3"}
    x, aux = _inputs(3, 1)
    z, Jz = f(x, aux)
    assert z.shape == (7, B) and Jz.shape == (7, 3, B)
    d1 = (x[:2] - aux["c1"]).norm(dim=0) - aux["r1"]
    d2 = (x - aux["c3"]).norm(dim=0)
    torch.testing.assert_close(z, torch.cat([x, aux["goal"], d1[None], d2[None]], 0))
    # per sample (the batch axis mapped over, last), the Jacobian (k, n) by forward mode
    Jad = torch.func.vmap(
        torch.func.jacfwd(
            lambda xx, a: f(xx[:, None], {k: v[..., None] for k, v in a.items()})[0][:, 0]
        ),
        in_dims=-1,
        out_dims=-1,
    )(x, aux)
    torch.testing.assert_close(Jz, Jad, rtol=1e-12, atol=1e-12)
    # the MLP weight's feature rows (no Jacobian) are the same features
    zr, _ = f._rows(x, aux)
    torch.testing.assert_close(zr, z, rtol=1e-15, atol=1e-15)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_mlp_weight_floor_for_extreme_inputs(dtype):
    w = MLPWeight(
        Features(2, aux_keys=["goal"], aux_sizes=SIZES), generator=_gen(0), floor=0.05
    ).to(dtype)
    with torch.no_grad():
        w.layers[-1].weight.mul_(50.0)  # push the raw output to both tails
    x, aux = _inputs(2, 3, scale=1e3)
    x = torch.cat([x, -x, torch.full((2, 1), 1e3, dtype=DT)], -1).to(dtype)
    aux = {k: torch.cat([v, v, v[..., :1]], -1).to(dtype) for k, v in aux.items()}
    val, grad = w.value_and_grad(x, aux)
    assert val.dtype == dtype
    assert torch.all(torch.isfinite(val)) and torch.all(torch.isfinite(grad))
    assert torch.all(val >= 0.05)
    assert val.max() > 1.0  # the upper tail is reached too


def test_function_weight_gradient_and_value():
    a = torch.tensor([0.7, -1.2], dtype=DT)

    def fn(x, aux):  # batch-first: x (B, 2), goal (B, 2)
        assert x.shape == (B, 2) and aux["goal"].shape == (B, 2)
        return torch.nn.functional.softplus(x @ a) * (1 + (x - aux["goal"]).pow(2).sum(-1))

    w = FunctionWeight(fn, aux_keys=["goal"])
    assert w.aux_keys == ("goal",)
    x, aux = _inputs(2, 7)
    val, grad = w.value_and_grad(x, aux)
    assert val.shape == (B,) and grad.shape == (2, B)
    val_ad, grad_ad = _autograd_grad(w, x, aux)
    torch.testing.assert_close(val, fn(x.t(), _batch_first(aux)))
    torch.testing.assert_close(val_ad, val)
    torch.testing.assert_close(grad, grad_ad, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(w(x, aux), val)


def test_module_weight_gradient_equals_autograd():
    torch.manual_seed(0)
    feats = Features(2, aux_keys=["goal"], distances=[("c1", "r1", None)], aux_sizes=SIZES)
    net = torch.nn.Sequential(
        torch.nn.Linear(feats.size, 6), torch.nn.Softplus(), torch.nn.Linear(6, 1)
    )
    w = ModuleWeight(net, feats, floor=0.1).double()
    x, aux = _inputs(2, 8)
    val, grad = w.value_and_grad(x, aux)
    assert val.shape == (B,) and grad.shape == (2, B)
    # the module sees batch-first features (B, k)
    z = feats(x, aux)[0]
    torch.testing.assert_close(val, 0.1 + torch.nn.functional.softplus(net(z.t())[:, 0]))
    val_ad, grad_ad = _autograd_grad(w, x, aux)
    torch.testing.assert_close(val, val_ad)
    torch.testing.assert_close(grad, grad_ad, rtol=1e-12, atol=1e-12)
    assert torch.all(val >= 0.1)
    assert len(list(w.parameters())) == 4


def test_mlp_weight_gradient_is_differentiable_in_parameters():
    """grad_x w itself has a gradient w.r.t. the network parameters (the training path)."""
    w = MLPWeight(Features(2), hidden=(8,), generator=_gen(1)).double()
    x, aux = _inputs(2, 2)
    p = w.layers[0].weight
    loss = lambda: w.value_and_grad(x, aux)[1].pow(2).sum()  # noqa: E731
    (g,) = torch.autograd.grad(loss(), p)
    h = 1e-6
    with torch.no_grad():
        p[0, 1] += h
        lp = loss()
        p[0, 1] -= 2 * h
        lm = loss()
        p[0, 1] += h
    torch.testing.assert_close(g[0, 1], (lp - lm) / (2 * h), rtol=1e-6, atol=1e-9)


def test_constant_weight():
    w = ConstantWeight(2.5)
    x = torch.zeros(3, 4, dtype=torch.float32)  # (n, B)
    val, grad = w.value_and_grad(x, {})
    assert grad is None and val.dtype == torch.float32
    torch.testing.assert_close(val, torch.full((4,), 2.5))


def test_as_weight_coercions():
    assert as_weight(None) is None
    cw = ConstantWeight(1.0)
    assert as_weight(cw) is cw
    w = as_weight(3)
    assert isinstance(w, ConstantWeight) and w.value == 3.0
    assert isinstance(as_weight(0.5), ConstantWeight)

    def my_weight(x, aux):
        return x.pow(2).sum(-1)

    fw = as_weight(my_weight)
    assert isinstance(fw, FunctionWeight) and fw.label == "my_weight"
    with pytest.raises(TypeError, match="weight must be None, a number, a callable"):
        as_weight("heavy")
    with pytest.raises(GainError):
        as_weight(-1.0)
