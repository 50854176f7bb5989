"""Model selection of behaviour cloning on a validation split of the TRAINING data.

The test split is for reporting only; a learner that chooses when to stop training chooses on
held-out training data (:func:`holdout_split`): whole scenes when the training data has several
(2-D: the validation scenes are layouts and goals the learner never saw, as the test scenes are),
else whole trajectories (FrankaObstacle: one obstacle placement; its validation trajectories
share the training layout, so they measure interpolation between demonstrations, not the shift to
the test placement). The groups are drawn with their own seed (:data:`SPLIT_SEED`), independent
of the training seed, so every seed of a method validates on the same data.

:class:`benchmarks.algorithms.bc.SelectingFitter` trains on the rest and evaluates the validation MSE at every
learning-curve point (``eval_every``); the policy it returns is the one with the lowest
validation MSE so far (early stopping with the patience of the whole budget), and a snapshot at
iteration ``s`` is the best policy among the evaluations up to ``s`` (FrankaObstacle's
learner-0/300/1200 rows: the selection within that budget).
"""

from __future__ import annotations

import numpy as np

from benchmarks.protocol.datasets import Dataset

__all__ = ["SPLIT_SEED", "holdout_groups", "holdout_split"]

SPLIT_SEED = 4242
"""Seed of the draw of the validation groups (not a training seed)."""


def holdout_groups(ds: Dataset) -> tuple[str, np.ndarray]:
    """What the validation split holds out: ``("env", scene index per sample)`` when the data has
    several scenes, else ``("episode", trajectory index per sample)``."""
    env = np.asarray(ds.arrays["env"])
    if len(np.unique(env)) > 1:
        return "env", env
    return "episode", np.asarray(ds.arrays["episode"])


def _subset(ds: Dataset, mask: np.ndarray, part: str) -> Dataset:
    n = len(ds)
    arrays = {
        k: (v[mask] if not k.startswith("episode_") and v.shape[:1] == (n,) else v)
        for k, v in ds.arrays.items()
    }
    return Dataset(arrays, ds.manifest, f"{ds.sha256}:{part}", ds.path)


def holdout_split(ds: Dataset, fraction: float, seed: int = SPLIT_SEED) -> tuple[Dataset, Dataset]:
    """``(fit, validation)``: ``round(fraction * groups)`` (at least 1) whole groups of
    :func:`holdout_groups` held out, drawn with ``seed``.

    Raises:
        ValueError: ``fraction`` outside (0, 1) or fewer than 2 groups.
    """
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"validation fraction must lie in (0, 1), got {fraction!r}")
    kind, groups = holdout_groups(ds)
    unique = np.unique(groups)
    if len(unique) < 2:
        raise ValueError(
            f"a validation split needs at least 2 {kind}s in the training data, got "
            f"{len(unique)}; train without validation (fraction 0)"
        )
    n_val = min(len(unique) - 1, max(1, round(fraction * len(unique))))
    held = np.random.default_rng(seed).choice(unique, n_val, replace=False)
    mask = np.isin(groups, held)
    return _subset(ds, ~mask, "fit"), _subset(ds, mask, "validation")
