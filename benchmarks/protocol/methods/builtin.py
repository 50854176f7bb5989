"""The built-in methods (expert, rmpfusion, rmpflow, the MLP baselines, zero, linear),
registered exactly as outside code registers its own."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from benchmarks.protocol.methods.registry import register_method
from policies.mlp_presets import DEFAULT_PRESET as DEFAULT_MLP_PRESET

if TYPE_CHECKING:
    from torch import nn

__all__ = ["VALIDATION_FRACTION"]


def _builtin(name: str, preset: str | None = None) -> Callable[..., nn.Module]:
    def factory(env_id: str, seed: int = 0) -> nn.Module:
        from policies import make_policy

        if preset is None:
            return make_policy(name, env_id, seed=seed)
        return make_policy(name, env_id, seed=seed, preset=preset)

    factory.__qualname__ = f"builtin[{name}]" if preset is None else f"builtin[{name}-{preset}]"
    return factory


VALIDATION_FRACTION = 0.2
"""Share of the training scenes (trajectories on one-scene data) the MLP baselines validate on."""


def _mlp_envs(name: str, preset: str) -> tuple[str, ...]:
    """The envs the preset has a setting for (``mlp-ego``: the planar tasks)."""
    from policies.mlp_presets import PRESETS

    return tuple(env for (env, n) in PRESETS[preset] if n == name)


def _zero(env_id: str, seed: int = 0) -> nn.Module:
    from policies.linear import ZeroPolicy
    from policies.registry import task_info

    task = task_info(env_id)
    return ZeroPolicy(task.env_id, tuple(task.obs_dims), task.action_dim, seed=seed)


def _linear(env_id: str, seed: int = 0) -> nn.Module:
    """Least squares on the features of the ``mlp`` baseline's preset on the env."""
    from policies.linear import LinearPolicy
    from policies.mlp_presets import DEFAULT_PRESET, get_preset
    from policies.registry import short_name, task_info

    task = task_info(env_id)
    setting = get_preset(DEFAULT_PRESET, short_name(task.env_id), "mlp")
    features = setting.features if setting is not None else "raw"
    return LinearPolicy(task.env_id, task.obs_dims, task.action_dim, features=features, seed=seed)


def _mlp_setting(name: str, what: str, preset: str = DEFAULT_MLP_PRESET) -> dict[str, float]:
    from policies.mlp_presets import PRESETS

    return {env: getattr(p, what) for (env, n), p in PRESETS[preset].items() if n == name}


def _mlp_settings(name: str, preset: str) -> dict[str, dict[str, Any]]:
    from policies.mlp_presets import PRESETS

    return {
        env: {"preset": preset, "depth": p.depth, "features": p.features}
        for (env, n), p in PRESETS[preset].items()
        if n == name
    }


# Built-in methods: registered exactly as outside code would. rmpfusion's learning rate from
# `python -m tools.studies.sweep_lr` on the 2d2level paper data (RMSprop, 5,000 iterations, seed 0),
# final test batch loss: 1e-3: 9.9e-4, 3e-3: 7.4e-4, 1e-2: 1.9e-3. The MLP baselines' learning
# rate, weight decay, depth and input features per env come from the optuna search of
# `python -m benchmarks.algorithms.tuning` (policies.mlp_presets, "v3"); `zero` and `linear` are
# the floors every learner must clear.
register_method(
    "expert",
    _builtin("expert"),
    trainable=False,
    description="the task's expert",
    scales_to_variants=True,
)
register_method(
    "rmpfusion",
    _builtin("rmpfusion"),
    lr=3e-3,
    description="learnable RMP-tree*",
    scales_to_variants=True,
)
for _name, _what in (
    ("mlp", "MLP, as many params as rmpfusion (tuned, early-stopped)"),
    ("mlp-large", "MLP, 5.8x the params (tuned, early-stopped)"),
    ("mlp-ego", "MLP in the goal-aligned frame (symmetry prior), rmpfusion's budget; 2-D"),
):
    register_method(
        _name,
        _builtin(_name),
        lr=_mlp_setting(_name, "lr", DEFAULT_MLP_PRESET),
        weight_decay=_mlp_setting(_name, "weight_decay", DEFAULT_MLP_PRESET),
        settings=_mlp_settings(_name, DEFAULT_MLP_PRESET),
        description=_what,
        envs=_mlp_envs(_name, DEFAULT_MLP_PRESET) if _name == "mlp-ego" else None,
        validation=VALIDATION_FRACTION,
    )
register_method(
    "zero",
    _zero,
    trainable=False,
    description="predicts zero acceleration (the floor of the batch loss)",
)
register_method(
    "linear",
    _linear,
    iterations=0,
    description="least squares on the mlp features (closed form)",
)
register_method(
    "rmpflow",
    _builtin("rmpflow"),
    trainable=False,
    description="RMPflow: rmpfusion's tree with unit weights, untrained",
    scales_to_variants=True,
)
