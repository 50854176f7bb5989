"""The MLP feature options (policies.mlp): egocentric offsets, the goal-aligned frame, presets."""

from __future__ import annotations

import math

import pytest
import torch

from benchmarks.pipeline.cell import make_cell
from benchmarks.protocol.methods import build_policy
from policies import make_policy
from policies.mlp import FEATURES, build_mlp, feature_vector, goal_frame, n_features
from policies.mlp_presets import DEFAULT_PRESET, get_preset
from policies.registry import task_info

torch.set_num_threads(1)


def _obs(env: str, n: int = 16, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    obs = {
        k: torch.randn(n, *s, generator=g, dtype=torch.float64)
        for k, s in task_info(env).obs_dims.items()
    }
    obs["obstacles"][..., 2] = obs["obstacles"][..., 2].abs() + 0.1  # radii
    return obs


def _shifted(obs, d):
    """The whole planar scene translated by ``d`` (2,)."""
    out = dict(obs)
    out["q"], out["goal"] = obs["q"] + d, obs["goal"] + d
    ob = obs["obstacles"].clone()
    ob[..., :2] += d
    out["obstacles"] = ob
    return out


def _rotated(obs, c, s):
    R = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    out = {k: v @ R.T for k, v in obs.items() if k != "obstacles"}
    ob = obs["obstacles"].clone()
    ob[..., :2] = obs["obstacles"][..., :2] @ R.T
    out["obstacles"] = ob
    return out, R


@pytest.mark.parametrize("env", ["2d1level", "2d2level", "FrankaObstacle"])
def test_feature_widths_and_egocentric_columns(env):
    dims = task_info(env).obs_dims
    obs = _obs(env)
    keys = tuple(dims)
    for f in ("raw", "relative", "egocentric"):
        assert feature_vector(obs, keys, f).shape == (16, n_features(dims, f))
    p = obs["ee"] if "ee" in obs else obs["q"]
    ego = feature_vector(obs, keys, "egocentric")
    k = obs["obstacles"].shape[1]
    tail = ego[:, -(dims["goal"][0] + k * dims["obstacles"][1]) :]
    assert torch.equal(tail[:, : dims["goal"][0]], obs["goal"] - p)
    first = tail[:, dims["goal"][0] : dims["goal"][0] + 2]
    assert torch.equal(first, obs["obstacles"][:, 0, :2] - p[:, :2])
    with pytest.raises(ValueError, match=r"features must be one of \['raw', 'relative'"):
        n_features(dims, "polar")


@pytest.mark.parametrize("env", ["2d1level", "2d2level"])
def test_egocentric_features_are_translation_invariant_raw_are_not(env):
    obs = _obs(env)
    moved = _shifted(obs, torch.tensor([3.0, -2.0], dtype=torch.float64))
    keys = tuple(task_info(env).obs_dims)
    ego = feature_vector(obs, keys, "egocentric"), feature_vector(moved, keys, "egocentric")
    torch.testing.assert_close(ego[0], ego[1], rtol=0, atol=1e-12)
    assert not torch.allclose(feature_vector(obs, keys, "raw"), feature_vector(moved, keys, "raw"))
    pol = build_mlp("mlp", task_info(env), features="egocentric").double()
    with torch.no_grad():
        torch.testing.assert_close(pol.act(obs), pol.act(moved), rtol=0, atol=1e-10)


@pytest.mark.parametrize("env", ["2d1level", "2d2level"])
def test_goal_frame_policy_is_rotation_equivariant(env):
    """``mlp-ego``: the action of the rotated scene is the rotated action (and translations of
    the whole scene change nothing)."""
    pol = build_policy("mlp-ego", env).double()
    assert pol.features == "goal-frame"
    obs = _obs(env)
    rot, R = _rotated(obs, math.cos(0.7), math.sin(0.7))
    with torch.no_grad():
        a, a_rot = pol.act(obs), pol.act(rot)
        torch.testing.assert_close(a_rot, a @ R.T, rtol=1e-9, atol=1e-9)
        moved = _shifted(obs, torch.tensor([-1.0, 4.0], dtype=torch.float64))
        torch.testing.assert_close(pol.act(moved), a, rtol=1e-9, atol=1e-9)
    # the frame: x axis from q to the goal
    e = goal_frame(obs) @ (obs["goal"] - obs["q"])[..., None]
    torch.testing.assert_close(e[:, 1, 0], torch.zeros(16, dtype=torch.float64), atol=1e-12, rtol=0)
    assert bool((e[:, 0, 0] > 0).all())
    # an MLP on egocentric features is not equivariant: the option is not a relabelling
    plain = build_mlp("mlp", task_info(env), features="egocentric").double()
    with torch.no_grad():
        assert not torch.allclose(plain.act(rot), plain.act(obs) @ R.T, atol=1e-3)


def test_goal_frame_needs_a_planar_task():
    with pytest.raises(ValueError, match="features 'goal-frame' apply to planar tasks"):
        build_mlp("mlp", task_info("FrankaObstacle"), features="goal-frame")


def test_goal_frame_normaliser_is_fitted_in_the_frame():
    pol = build_policy("mlp-ego", "2d2level").double()
    obs = _obs("2d2level", 500, seed=3)
    actions = 5 * (obs["goal"] - obs["q"])  # along the frame's x axis: (|5 d|, 0) in the frame
    pol.fit_normalizer({k: v.numpy() for k, v in obs.items()}, actions.numpy())
    dist = (obs["goal"] - obs["q"]).norm(dim=-1)
    assert pol.out_mean[0] == pytest.approx(float(5 * dist.mean()), rel=1e-9)
    assert abs(float(pol.out_mean[1])) < 1e-9


@pytest.mark.parametrize("env", ["2d1level", "2d2level", "FrankaObstacle"])
@pytest.mark.parametrize("name", ["mlp", "mlp-large"])
def test_baselines_are_built_with_their_preset_features(env, name):
    p = get_preset(DEFAULT_PRESET, env, name)
    assert p.features in FEATURES
    pol = make_policy(name, env)
    assert pol.features == p.features and len(pol.hidden) == p.depth
    assert pol.n_in == n_features(task_info(env).obs_dims, p.features)
    cell = make_cell(env, name, 0, "paper", {})
    assert cell.train.extra["settings"]["features"] == p.features
    other = "raw" if p.features != "raw" else "egocentric"
    assert build_mlp(name, task_info(env), features=other).n_in != pol.n_in
