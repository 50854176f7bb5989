"""Model selection of behaviour cloning on a validation split of the TRAINING data.

The test split is for reporting only; a learner that chooses when to stop training chooses on
held-out training data (:func:`holdout_split`): whole scenes when the training data has several
(2-D: the validation scenes are layouts and goals the learner never saw, as the test scenes are),
else whole trajectories (FrankaObstacle: one obstacle placement; its validation trajectories
share the training layout, so they measure interpolation between demonstrations, not the shift to
the test placement). The groups are drawn with their own seed (:data:`SPLIT_SEED`), independent
of the training seed, so every seed of a method validates on the same data.

:class:`SelectingFitter` trains on the rest and evaluates the validation MSE at every
learning-curve point (``eval_every``); the policy it returns is the one with the lowest
validation MSE so far (early stopping with the patience of the whole budget), and a snapshot at
iteration ``s`` is the best policy among the evaluations up to ``s`` (FrankaObstacle's
learner-0/300/1200 rows: the selection within that budget).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch

from benchmarks.datasets import Dataset
from benchmarks.train import Fitter, TrainConfig, TrainResult, batch_loss

__all__ = ["SPLIT_SEED", "SelectingFitter", "holdout_groups", "holdout_split", "train_selected"]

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


class SelectingFitter(Fitter):
    """:class:`~benchmarks.train.Fitter` that keeps the policy with the lowest validation MSE.

    Args:
        cfg, policy, train, test, progress: As :class:`~benchmarks.train.Fitter` (``train`` is
            the fit part: the normaliser is fitted on it).
        val: The validation data (never the test split).
    """

    def __init__(
        self,
        cfg: TrainConfig,
        policy,
        train: Dataset,
        test: Dataset,
        val: Dataset,
        progress: Callable[[int], None] | None = None,
    ):
        self.val = val
        self.best_loss, self.best_iteration = math.inf, 0
        self.best_state: dict[str, torch.Tensor] | None = None
        super().__init__(cfg, policy, train, test, progress)

    def _record(self, it: int) -> None:
        super()._record(it)
        v = batch_loss(self.policy, self.val)
        self.curve[-1]["val_loss"] = v
        if v < self.best_loss:  # the first minimum is kept on ties
            self.best_loss, self.best_iteration = v, it
            sd = self.policy.state_dict()
            self.best_state = {k: t.detach().clone() for k, t in sd.items()}
        if it in self.cfg.snapshots:  # the best policy of the evaluations up to it
            self.snapshots[it] = {k: t.clone() for k, t in self.best_state.items()}
            self.snapshot_labels[it] = self.n_samples

    def _snap(self, it: int) -> None:
        if it in self.cfg.snapshots and it % self.cfg.eval_every and it != self.cfg.iterations:
            raise ValueError(
                f"snapshot {it} is not a learning-curve point (eval_every "
                f"{self.cfg.eval_every}): model selection evaluates the validation loss only there"
            )

    def result(self, **kw) -> TrainResult:
        """The selected policy (loaded into ``policy``); ``row`` gets ``selected_iteration`` and
        ``val_loss``."""
        if self.best_state is not None:
            self.policy.load_state_dict(self.best_state)
        row = {
            **kw.pop("row", {}),
            "selected_iteration": self.best_iteration,
            "val_loss": self.best_loss,
        }
        return super().result(row=row, **kw)


def train_selected(
    cfg: TrainConfig,
    policy,
    train: Dataset,
    test: Dataset,
    *,
    progress: Callable[[int], None] | None = None,
) -> TrainResult:
    """Behaviour cloning with model selection: ``cfg.validation`` of the training groups held out
    (:func:`holdout_split`), the policy of the lowest validation MSE returned (what
    :func:`benchmarks.train.train_policy` runs when ``cfg.validation > 0``)."""
    fit_part, val = holdout_split(train, cfg.validation)
    fit = SelectingFitter(cfg, policy, fit_part, test, val, progress)
    fit.run(cfg.iterations)
    return fit.result(row={"expert_labels": len(train)})
