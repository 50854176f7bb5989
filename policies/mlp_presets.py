"""Hyper-parameter presets of the MLP baselines (``mlp``, ``mlp-large``, ``mlp-ego``) per task.

A preset fixes what the optuna search of ``python -m benchmarks.algorithms.tuning`` chose per (env,
baseline): the number of hidden layers (the equal widths are derived from the parameter budget,
:func:`policies.mlp.derive_hidden`), the input features (:data:`policies.mlp.FEATURES`), and the
behaviour-cloning learning rate and weight decay (used by the benchmark's method registrations,
:mod:`benchmarks.protocol.methods`). The numbers are copied here from
``results/tuning/<env>__<name>.json`` (nothing reads ``results/`` at run time).

- ``"v3"`` (the default and only preset, :data:`DEFAULT_PRESET`): tuned with model selection on
  held-out training scenes (the benchmark keeps the policy of the lowest validation MSE,
  :mod:`benchmarks.protocol.validation`), features ``raw`` / ``relative`` / ``egocentric``
  searched (``egocentric`` only on one-scene data, FrankaObstacle); ``mlp-ego`` takes ``mlp``'s
  setting with ``goal-frame`` features (planar tasks only).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

__all__ = ["DEFAULT_PRESET", "PRESETS", "MLPPreset", "get_preset"]


@dataclass(frozen=True)
class MLPPreset:
    """One baseline's setting on one task.

    Attributes:
        depth: Hidden layers (equal widths at the parameter budget).
        features: One of :data:`policies.mlp.FEATURES`.
        lr: Initial behaviour-cloning learning rate (cosine decay, task optimizer).
        weight_decay: The optimizer's weight decay (L2 coefficient; 0: none).
    """

    depth: int = 2
    features: str = "raw"
    lr: float = 1e-3
    weight_decay: float = 0.0


DEFAULT_PRESET = "v3"

_PLANAR = ("2d1level", "2d2level")

PRESETS: dict[str, dict[tuple[str, str], MLPPreset]] = {
    # python -m benchmarks.algorithms.tuning with model selection (results/tuning/<env>__<name>.json,
    # "best"; 10 trials per study at 1/4 of the iterations, the best and the first re-checked at
    # the full budget; values: validation MSE of the selected policy)
    "v3": {
        # trial 2, hidden (15, 15, 15, 15): val 0.704 at 5,000 its / 0.683 at 20,000 (first trial: 1.241 / 1.243)
        ("2d1level", "mlp"): MLPPreset(4, "egocentric", 0.016181912728325778, 1.92373050965465e-06),
        # trial 2, hidden (40, 40, 40, 40): val 0.442 at 5,000 its / 0.420 at 20,000 (first trial: 1.325 / 1.327)
        ("2d1level", "mlp-large"): MLPPreset(
            4, "egocentric", 0.016181912728325778, 1.92373050965465e-06
        ),
        # trial 2, hidden (24, 24, 24, 24): val 0.910 at 5,000 its / 0.885 at 20,000 (first trial: 1.103 / 1.104)
        ("2d2level", "mlp"): MLPPreset(4, "egocentric", 0.016181912728325778, 1.92373050965465e-06),
        # trial 1, hidden (72, 72, 72): val 0.923 at 5,000 its / 0.930 at 20,000 (first trial: 1.042 / 1.039)
        ("2d2level", "mlp-large"): MLPPreset(3, "relative", 0.0022881136684755237, 0.0),
        # trial 7, hidden (42, 42, 42): val 0.109 at 375 its / 0.111 at 1,500 (first trial: 0.204 / 0.136)
        ("FrankaObstacle", "mlp"): MLPPreset(3, "egocentric", 0.021880611398582373, 0.0),
        # trial 7, hidden (111, 111, 111): val 0.096 at 375 its / 0.097 at 1,500 (first trial: 0.173 / 0.119)
        ("FrankaObstacle", "mlp-large"): MLPPreset(3, "egocentric", 0.021880611398582373, 0.0),
    },
}
# mlp-ego: mlp's tuned setting with the goal-aligned frame's features (not searched: the rows then
# differ from mlp's by the frame alone)
PRESETS["v3"].update(
    {
        (e, "mlp-ego"): dataclasses.replace(PRESETS["v3"][(e, "mlp")], features="goal-frame")
        for e in _PLANAR
    }
)


def get_preset(preset: str, env: str, name: str) -> MLPPreset | None:
    """The preset of baseline ``name`` on task ``env`` (short name); ``None`` for a task it has none.

    Raises:
        ValueError: unknown ``preset`` (the message lists the known ones).
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown MLP preset {preset!r}; known presets: {list(PRESETS)}")
    return PRESETS[preset].get((env, name))
