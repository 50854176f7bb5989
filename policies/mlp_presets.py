"""Hyper-parameter presets of the MLP baselines (``mlp``, ``mlp-large``) per task.

A preset fixes what the optuna search of ``python -m benchmarks.tune_mlp`` chose per (env,
baseline): the number of hidden layers (the equal widths are derived from the parameter budget,
:func:`policies.mlp.derive_hidden`), the input features (``"raw"`` / ``"relative"``, see
:mod:`policies.mlp`), and the behaviour-cloning learning rate and weight decay (used by the
benchmark's method registrations, :mod:`benchmarks.methods`). The numbers are copied here from
``results/tuning/<env>__<name>.json`` (nothing reads ``results/`` at run time).

- ``"v1"``: the baselines before tuning (two hidden layers, raw features, lr 1e-3, no weight
  decay; the widths of :func:`policies.mlp.matched_hidden`). ``make_policy("mlp", env,
  preset="v1")`` and the benchmark methods ``mlp-v1`` / ``mlp-large-v1`` rebuild them.
- ``"v2"``: the tuned baselines (the default, :data:`DEFAULT_PRESET`).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["DEFAULT_PRESET", "PRESETS", "MLPPreset", "get_preset"]


@dataclass(frozen=True)
class MLPPreset:
    """One baseline's setting on one task.

    Attributes:
        depth: Hidden layers (equal widths at the parameter budget).
        features: ``"raw"`` or ``"relative"``.
        lr: Initial behaviour-cloning learning rate (cosine decay, task optimizer).
        weight_decay: The optimizer's weight decay (L2 coefficient; 0: none).
    """

    depth: int = 2
    features: str = "raw"
    lr: float = 1e-3
    weight_decay: float = 0.0


DEFAULT_PRESET = "v2"

_V1 = MLPPreset(2, "raw", 1e-3, 0.0)
_ENVS = ("2d1level", "2d2level", "FrankaObstacle")
_NAMES = ("mlp", "mlp-large")

PRESETS: dict[str, dict[tuple[str, str], MLPPreset]] = {
    "v1": {(e, n): _V1 for e in _ENVS for n in _NAMES},
    # python -m benchmarks.tune_mlp (results/tuning/<env>__<name>.json, "best" after the
    # full-budget re-check)
    "v2": {
        ("2d1level", "mlp"): _V1,
        ("2d1level", "mlp-large"): _V1,
        ("2d2level", "mlp"): _V1,
        ("2d2level", "mlp-large"): _V1,
        ("FrankaObstacle", "mlp"): _V1,
        ("FrankaObstacle", "mlp-large"): _V1,
    },
}


def get_preset(preset: str, env: str, name: str) -> MLPPreset | None:
    """The preset of baseline ``name`` on task ``env`` (short name); ``None`` for a task it has none.

    Raises:
        ValueError: unknown ``preset`` (the message lists the known ones).
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown MLP preset {preset!r}; known presets: {list(PRESETS)}")
    return PRESETS[preset].get((env, name))
