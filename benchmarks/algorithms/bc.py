"""Behaviour cloning (paper Sec. 4): MSE between the learner's and the expert's acceleration.

The protocol of each task (:mod:`benchmarks.protocol.tasks`): 2-D: RMSprop, minibatch 200, 20,000
iterations. Franka: Adam, minibatch 200, 1,500 iterations with snapshots at 0, 300 and 1,200
(learner-0/300/1200). Learning rates (per method and env,
``register_method(..., lr=)`` in :mod:`benchmarks.protocol.methods`) decay with a cosine schedule to 1 % of
their initial value; the optimizer's weight decay (``weight_decay=``, default 0) comes from the same
registration. Every random choice (initialisation, minibatches) flows from the seed.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.protocol.datasets import Dataset
from benchmarks.protocol.evaluate import batch_loss, dataset_tensors
from policies.base import BasePolicy
from policies.rmp_policy import RMPPolicy

__all__ = [
    "COMPILE_MIN_ITERATIONS",
    "Fitter",
    "SelectingFitter",
    "TrainConfig",
    "TrainResult",
    "get_algorithm",
    "register_algorithm",
    "train_config",
    "train_policy",
    "train_selected",
]


@dataclass(frozen=True)
class TrainConfig:
    """Resolved training configuration of one cell (saved with every result)."""

    method: str
    env_id: str
    seed: int
    iterations: int
    batch_size: int = 200
    optimizer: str = "rmsprop"
    lr: float = 1e-3
    lr_final_fraction: float = 0.01
    snapshots: tuple[int, ...] = ()
    eval_every: int = 500
    dtype: str = "float32"
    extra: dict = field(default_factory=dict)
    algorithm: str = "bc"
    compile: bool = False
    """Train through :meth:`RMPPolicy.compile <policies.rmp_policy.RMPPolicy.compile>`
    (``torch.compile`` of the forward and backward): set by
    :func:`train_config` for runs of at least
    :data:`COMPILE_MIN_ITERATIONS` iterations unless ``--no-compile``."""
    weight_decay: float = 0.0
    """The optimizer's weight decay (0: none)."""
    validation: float = 0.0
    """Share of the training scenes (or trajectories) held out for model selection
    (:mod:`benchmarks.protocol.validation`); 0: none, the last iteration's policy is kept."""


@dataclass
class TrainResult:
    """What a training algorithm returns.

    Attributes:
        policy: The trained policy (trained in place).
        curve: Learning curve rows (iteration, train_loss, test_loss).
        seconds: Wall time of the training.
        snapshots: Iteration -> state dict of the protocol's snapshots.
        row: Values added to the cell's leaderboard rows (``expert_labels``: the number of
            expert-labelled samples the learner was trained on; DAgger adds ``dagger_rounds``).
        tables: ``name -> rows`` written as ``<name>.csv`` into the cell directory (DAgger's
            per-round table ``dagger``).
        snapshot_labels: Snapshot iteration -> samples in the training data at that iteration
            (the ``expert_labels`` of a snapshot's row; DAgger's data grows between snapshots).
    """

    policy: BasePolicy
    curve: list[dict]
    seconds: float
    snapshots: dict[int, dict[str, torch.Tensor]]
    row: dict = field(default_factory=dict)
    tables: dict[str, list[dict]] = field(default_factory=dict)
    snapshot_labels: dict[int, int] = field(default_factory=dict)


COMPILE_MIN_ITERATIONS = 2000
"""Shortest training that compiles the learner: compiling costs tens of seconds once per worker
process and tree structure (later learners of the structure reuse the graphs), a compiled
2d2level ``rmpfusion`` BC step about a quarter of an eager one (``tools/perf/bench_rmp.py``)."""

_OPTIMIZERS = {"rmsprop": torch.optim.RMSprop, "adam": torch.optim.Adam}


class Fitter:
    """The behaviour-cloning loop, resumable: :func:`train_policy` runs it once; DAgger
    (:mod:`benchmarks.algorithms.dagger`) runs it in phases and grows its data in between (warm start: the same
    optimizer state, minibatch generator and one cosine schedule over ``cfg.iterations``).

    The learner's input normalisation (``fit_normalizer``) is fitted once, on ``train``.

    Args:
        cfg: The training configuration.
        policy: A fresh policy from ``make_policy`` (seeded); trained in place.
        train: The initial data (the expert demonstrations).
        test: Gives the test curve.
        progress: Called with the number of finished iterations.
    """

    def __init__(
        self,
        cfg: TrainConfig,
        policy: BasePolicy,
        train: Dataset,
        test: Dataset,
        progress: Callable[[int], None] | None = None,
    ):
        self.cfg, self.policy, self.train, self.test = cfg, policy, train, test
        self.progress = progress
        self.dtype = getattr(torch, cfg.dtype)
        policy.to(self.dtype)
        if cfg.compile and isinstance(policy, RMPPolicy):
            policy.compile()
        if hasattr(policy, "fit_normalizer"):
            policy.fit_normalizer(train.observations(), train.actions)
        self.obs, self.act = dataset_tensors(train, self.dtype)
        self.g = torch.Generator().manual_seed(cfg.seed)
        if cfg.optimizer not in _OPTIMIZERS:
            raise ValueError(f"unknown optimizer {cfg.optimizer!r}; valid: {sorted(_OPTIMIZERS)}")
        self.optim = _OPTIMIZERS[cfg.optimizer](
            [p for p in policy.parameters() if p.requires_grad],
            lr=cfg.lr,
            weight_decay=cfg.weight_decay,
            foreach=True,
        )
        # cosine decay from lr to lr_final_fraction * lr over the iterations
        self.sched = torch.optim.lr_scheduler.LambdaLR(
            self.optim,
            lambda it: (
                cfg.lr_final_fraction
                + (1 - cfg.lr_final_fraction)
                * 0.5
                * (1 + math.cos(math.pi * min(it, cfg.iterations) / max(cfg.iterations, 1)))
            ),
        )
        self.snapshots: dict[int, dict[str, torch.Tensor]] = {}
        self.snapshot_labels: dict[int, int] = {}
        self.curve: list[dict] = []
        self.running: list[float] = []
        self.it = 0
        self.seconds = 0.0
        t0 = time.perf_counter()
        self._snap(0)
        self._record(0)
        self.seconds += time.perf_counter() - t0

    @property
    def n_samples(self) -> int:
        """Samples in the training data now."""
        return int(self.act.shape[0])

    def add(self, obs: dict[str, np.ndarray], actions: np.ndarray) -> None:
        """Aggregate samples (the same observation keys as the initial data) into the data.

        Raises:
            ValueError: the keys or the sample counts do not match.
        """
        if set(obs) != set(self.obs):
            raise ValueError(
                f"aggregated samples have observation keys {sorted(obs)}, the training data "
                f"{sorted(self.obs)}; build them with the same keys"
            )
        n = len(actions)
        for k, v in obs.items():
            if len(v) != n or v.shape[1:] != tuple(self.obs[k].shape[1:]):
                raise ValueError(
                    f"aggregated samples: {k!r} has shape {v.shape}, expected ({n}, "
                    f"{', '.join(map(str, self.obs[k].shape[1:]))})"
                )
        self.obs = {
            k: torch.cat([v, torch.as_tensor(obs[k], dtype=self.dtype)])
            for k, v in self.obs.items()
        }
        self.act = torch.cat([self.act, torch.as_tensor(actions, dtype=self.dtype)])

    def _snap(self, it: int) -> None:
        if it in self.cfg.snapshots:
            sd = self.policy.state_dict()
            self.snapshots[it] = {k: v.detach().clone() for k, v in sd.items()}
            self.snapshot_labels[it] = self.n_samples

    def _record(self, it: int) -> None:
        p = self.policy
        tr = float(np.mean(self.running)) if self.running else batch_loss(p, self.train)
        self.curve.append(
            {"iteration": it, "train_loss": tr, "test_loss": batch_loss(p, self.test)}
        )
        self.running.clear()

    def run(self, stop: int) -> None:
        """Train up to iteration ``stop`` (at most ``cfg.iterations``)."""
        cfg, policy = self.cfg, self.policy
        stop = min(stop, cfg.iterations)
        t0 = time.perf_counter()
        n = self.n_samples
        for it in range(self.it + 1, stop + 1):
            idx = torch.randint(0, n, (cfg.batch_size,), generator=self.g)
            pred = policy.act({k: v.index_select(0, idx) for k, v in self.obs.items()})
            loss = ((pred - self.act.index_select(0, idx)) ** 2).mean()
            value = float(loss.detach())
            if not math.isfinite(value):
                raise FloatingPointError(
                    f"{cfg.method} on {cfg.env_id} seed {cfg.seed}: loss {value} at iteration {it}"
                )
            self.optim.zero_grad(set_to_none=True)
            loss.backward()
            self.optim.step()
            self.sched.step()
            self.running.append(value)
            self._snap(it)
            if it % cfg.eval_every == 0 or it == stop:
                self._record(it)
            if self.progress is not None:
                self.progress(it)
        self.it = max(self.it, stop)
        self.seconds += time.perf_counter() - t0

    def result(self, **kw) -> TrainResult:
        kw.setdefault("snapshot_labels", dict(self.snapshot_labels))
        return TrainResult(self.policy, self.curve, self.seconds, self.snapshots, **kw)


def train_policy(
    cfg: TrainConfig,
    policy: BasePolicy,
    train: Dataset,
    test: Dataset,
    *,
    progress: Callable[[int], None] | None = None,
) -> TrainResult:
    """Train ``policy`` in place by behaviour cloning.

    Args:
        cfg: The training configuration.
        policy: A fresh policy from ``make_policy`` (seeded).
        train, test: Datasets; ``test`` gives the test curve.
        progress: Called with the number of finished iterations (progress bars).

    Returns:
        :class:`TrainResult` with the learning curve (iteration, train_loss, test_loss), the
        state dicts at ``cfg.snapshots`` and ``row = {"expert_labels": len(train)}``.
    """
    if cfg.validation > 0:
        return train_selected(cfg, policy, train, test, progress=progress)
    fit = Fitter(cfg, policy, train, test, progress)
    fit.run(cfg.iterations)
    return fit.result(row={"expert_labels": fit.n_samples})


class SelectingFitter(Fitter):
    """:class:`Fitter` that keeps the policy with the lowest validation MSE (model selection,
    :mod:`benchmarks.protocol.validation`); a snapshot at ``s`` is the best policy up to ``s``.

    Args:
        cfg, policy, train, test, progress: As :class:`Fitter` (``train`` is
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
    (:func:`benchmarks.protocol.validation.holdout_split`), the policy of the lowest validation MSE
    returned (what :func:`train_policy` runs when ``cfg.validation > 0``)."""
    from benchmarks.protocol.validation import holdout_split

    fit_part, val = holdout_split(train, cfg.validation)
    fit = SelectingFitter(cfg, policy, fit_part, test, val, progress)
    fit.run(cfg.iterations)
    return fit.result(row={"expert_labels": len(train)})


def save_curve(path: Path, curve: list[dict]) -> None:
    from benchmarks.io import atomic_write_text

    cols = ["iteration", "train_loss", "test_loss"] + (
        ["val_loss"] if "val_loss" in curve[0] else []
    )
    lines = [",".join(cols)] + [",".join(repr(r[c]) for c in cols) for r in curve]
    atomic_write_text(path, "\n".join(lines) + "\n")


_ALGORITHMS: dict[str, Callable[..., TrainResult]] = {"bc": train_policy}
_SETTINGS: dict[str, Callable[[Any, str], dict]] = {}


def register_algorithm(
    name: str,
    fn: Callable[..., TrainResult],
    *,
    settings: Callable[[Any, str], dict] | None = None,
    overwrite: bool = False,
):
    """Register a training algorithm ``fn(cfg, policy, train, test) -> TrainResult``.

    Behaviour cloning (``"bc"``, :func:`train_policy`) is the built-in one; DAgger (``"dagger"``,
    :mod:`benchmarks.algorithms.dagger`) registers itself on import of the pipeline. ``rmp-bench run --algo
    NAME`` trains every cell with it; a task protocol's ``TrainProtocol.algorithm`` is the default.

    Args:
        name: The algorithm's name (``--algo``); rows of cells trained with it are named
            ``<method>+<name>`` (BC rows keep the method's name).
        fn: The algorithm.
        settings: ``settings(task_protocol, suite) -> dict`` of JSON values: the algorithm's
            settings of a task and suite, stored as ``TrainConfig.extra[name]`` (so they are hashed
            into the cell's directory name and saved in its ``config.json``).
        overwrite: Replace a registered algorithm.

    Raises:
        ValueError: ``name`` is registered already (``overwrite=True`` replaces it).
    """
    if name in _ALGORITHMS and not overwrite:
        raise ValueError(f"training algorithm {name!r} is already registered")
    _ALGORITHMS[name] = fn
    if settings is not None:
        _SETTINGS[name] = settings
    else:
        _SETTINGS.pop(name, None)


def train_config(
    protocol: Any,
    spec: Any,
    seed: int,
    suite: str,
    algo: str | None = None,
    compile: bool = True,
) -> TrainConfig:
    """The training configuration of a learner (env, method, seed) for ``suite``: the ONE place
    where a method's settings for a task are resolved.

    From the task's :class:`~benchmarks.protocol.tasks.TrainProtocol` of ``suite`` (iterations,
    batch size, optimizer, snapshots, evaluation period, the default learning rate, the
    algorithm), the method's registration (:class:`~benchmarks.protocol.methods.MethodSpec`: its
    learning rate, weight decay and build settings on this env, e.g. an MLP preset, hashed into
    ``extra["settings"]``) and the algorithm's settings for the task (``register_algorithm(...,
    settings=...)``, e.g. DAgger's rounds, in ``extra[algo]``).

    Args:
        protocol: The task's :class:`~benchmarks.protocol.tasks.TaskProtocol`.
        spec: The method's :class:`~benchmarks.protocol.methods.MethodSpec` (trainable).
        seed: Train seed.
        suite: ``"paper"`` or ``"quick"``.
        algo: Training algorithm; ``None``: the protocol's (``"bc"``).
        compile: Train through ``torch.compile`` where it pays (runs of at least
            :data:`COMPILE_MIN_ITERATIONS` iterations); ``--no-compile``.

    Raises:
        ValueError: unknown algorithm.
    """
    tp = protocol.train_for(suite)
    snapshots = tp.snapshots_for(spec.name)
    algo = tp.algorithm if algo is None else algo
    get_algorithm(algo)
    extra = {algo: _SETTINGS[algo](protocol, suite)} if algo in _SETTINGS else {}
    lr, weight_decay, build = spec.on_env(protocol.env_id)
    if build:
        extra["settings"] = build
    return TrainConfig(
        spec.name,
        protocol.env_id,
        seed,
        tp.iterations,
        batch_size=tp.batch_size,
        optimizer=tp.optimizer,
        lr=tp.default_lr if lr is None else lr,
        weight_decay=weight_decay,
        snapshots=snapshots,
        eval_every=tp.eval_every,
        extra=extra,
        algorithm=algo,
        compile=compile and tp.iterations >= COMPILE_MIN_ITERATIONS,
        validation=spec.validation if algo == "bc" else 0.0,  # model selection of BC cells
    )


def get_algorithm(name: str) -> Callable[..., TrainResult]:
    """The registered training algorithm ``name``.

    Raises:
        ValueError: unknown name (the message lists the registered ones).
    """
    if name not in _ALGORITHMS:
        raise ValueError(f"unknown training algorithm {name!r}; registered: {list(_ALGORITHMS)}")
    return _ALGORITHMS[name]
