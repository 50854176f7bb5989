"""Behaviour cloning (paper Sec. 4): MSE between the learner's and the expert's acceleration.

The protocol of each task (:mod:`benchmarks.tasks`): 2-D: RMSprop, minibatch 200, 20,000
iterations. Franka: Adam, minibatch 200, 1,500 iterations with snapshots at 0, 300 and 1,200
(learner-0/300/1200). Learning rates (per method and env,
``register_method(..., lr=)`` in :mod:`benchmarks.methods`) decay with a cosine schedule to 1 % of
their initial value; the optimizer's weight decay (``weight_decay=``, default 0) comes from the same
registration. Every random choice (initialisation, minibatches) flows from the seed.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.datasets import Dataset
from benchmarks.io import OMIT_DEFAULT
from policies.base import BasePolicy

__all__ = [
    "BCOptimizer",
    "Fitter",
    "SelectingFitter",
    "TrainConfig",
    "TrainResult",
    "algorithm_names",
    "algorithm_settings",
    "batch_loss",
    "get_algorithm",
    "register_algorithm",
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
    weight_decay: float = field(default=0.0, metadata={OMIT_DEFAULT: True})
    """The optimizer's weight decay; left out of the hashed JSON while 0, so configurations
    from before the field existed keep their hash."""
    validation: float = field(default=0.0, metadata={OMIT_DEFAULT: True})
    """Share of the training scenes (or trajectories) held out for model selection
    (:mod:`benchmarks.validation`); 0: none, the last iteration's policy is kept."""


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


def _tensors(ds: Dataset, dtype: torch.dtype) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    obs = {k: torch.as_tensor(v, dtype=dtype) for k, v in ds.observations().items()}
    return obs, torch.as_tensor(ds.actions, dtype=dtype)


def batch_loss(policy: BasePolicy, ds: Dataset, chunk: int = 4096) -> float:
    """Mean squared error (over samples and action dims) on a whole dataset."""
    obs, act = _tensors(ds, policy.dtype)
    n = act.shape[0]
    total = 0.0
    with torch.inference_mode():
        for s in range(0, n, chunk):
            o = {k: v[s : s + chunk] for k, v in obs.items()}
            total += float(((policy.act(o) - act[s : s + chunk]) ** 2).sum())
    return total / (n * act.shape[1])


class _FlatParameters:
    """The trainable parameters as views of one flat buffer while :class:`BCOptimizer` trains.

    The update then runs on ONE tensor (``flat``, its gradient gathered from the parameters'
    gradients by one ``cat``; :class:`_FlatUpdate`) instead of ``torch.optim`` looping over the
    parameters in Python: the same elementwise arithmetic on the same values, so bitwise the same
    updates as the per-parameter optimizer (a test), for ~0.3 ms less per step (Adam or RMSprop on
    the 10-18 parameter tensors of the 2-D learners: about a quarter of an MLP step).

    :meth:`bind` makes the parameters views of ``flat`` (values copied in); :meth:`release` gives
    them their own storage back (the trained policy is saved and used as an ordinary module).
    """

    def __init__(self, params: list[torch.Tensor]):
        self.params = params
        p0 = params[0]
        self.flat = torch.zeros(sum(p.numel() for p in params), dtype=p0.dtype, device=p0.device)
        self.flat.grad = torch.zeros_like(self.flat)
        self.bound = False
        self.bind()

    @staticmethod
    def applies(params: list[torch.Tensor]) -> bool:
        """Whether ``params`` can share one buffer: one dtype and device, all with a gradient."""
        return (
            len(params) > 1
            and len({(p.dtype, p.device) for p in params}) == 1
            and all(p.grad is not None and p.grad.layout == torch.strided for p in params)
        )

    def bind(self) -> None:
        if self.bound:
            return
        off = 0
        with torch.no_grad():
            for p in self.params:
                view = self.flat[off : off + p.numel()].view_as(p)
                view.copy_(p)
                p.data = view
                off += p.numel()
        self.bound = True

    def release(self) -> None:
        if self.bound:
            for p in self.params:
                p.data = p.data.clone()
            self.bound = False

    def gather_grads(self) -> None:
        """``flat.grad`` from the parameters' gradients (a parameter without one: zeros)."""
        grads = [
            (p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1) for p in self.params
        ]
        torch.cat(grads, out=self.flat.grad)


_OPTIMIZERS = {"rmsprop": torch.optim.RMSprop, "adam": torch.optim.Adam}


class _FlatUpdate(ABC):
    """``torch.optim``'s update (defaults of :data:`_OPTIMIZERS`, ``foreach=True``) on the ONE
    tensor of a :class:`_FlatParameters`, written out without ``Optimizer.step``'s per-step Python
    (hooks, param groups, state lookups, device grouping: 110-130 us of a ~0.85 ms MLP iteration
    here).

    The ops are those of ``torch.optim``'s ``_multi_tensor_*`` functions, in their order, with the
    same Python-float scalars: on the CPU a ``_foreach_*`` op over one tensor is a loop over that
    tensor's own in-place kernel, so the updates are bitwise ``torch.optim``'s (the flat-buffer tests
    compare them with the per-parameter optimizer). Subclasses implement :meth:`update`.
    """

    def __init__(self, param: torch.Tensor, weight_decay: float):
        self.param, self.weight_decay = param, weight_decay
        self.steps = 0.0  # torch.optim's float32 step tensor holds the same integers

    def step(self, lr: float) -> None:
        """One update from ``param.grad`` with learning rate ``lr``."""
        with torch.no_grad():
            self.steps += 1.0
            g = self.param.grad
            if self.weight_decay != 0:
                g = g.add(self.param, alpha=self.weight_decay)
            self.update(g, lr)

    @abstractmethod
    def update(self, g: torch.Tensor, lr: float) -> None:
        """The update of ``param`` (in place) from the gradient ``g`` (weight decay added)."""


class _FlatRMSprop(_FlatUpdate):
    """``_multi_tensor_rmsprop``: ``alpha`` 0.99, ``eps`` 1e-8, no momentum, not centred."""

    alpha, eps = 0.99, 1e-8

    def __init__(self, param: torch.Tensor, weight_decay: float):
        super().__init__(param, weight_decay)
        self.square_avg = torch.zeros_like(param, memory_format=torch.preserve_format)

    def update(self, g: torch.Tensor, lr: float) -> None:
        self.square_avg.mul_(self.alpha)
        self.square_avg.addcmul_(g, g, value=1 - self.alpha)
        avg = self.square_avg.sqrt()
        avg.add_(self.eps)
        self.param.addcdiv_(g, avg, value=-lr)


class _FlatAdam(_FlatUpdate):
    """``_multi_tensor_adam``: betas (0.9, 0.999), ``eps`` 1e-8, no amsgrad, coupled decay."""

    beta1, beta2, eps = 0.9, 0.999, 1e-8

    def __init__(self, param: torch.Tensor, weight_decay: float):
        super().__init__(param, weight_decay)
        self.exp_avg = torch.zeros_like(param, memory_format=torch.preserve_format)
        self.exp_avg_sq = torch.zeros_like(param, memory_format=torch.preserve_format)

    def update(self, g: torch.Tensor, lr: float) -> None:
        b1, b2 = self.beta1, self.beta2
        self.exp_avg.lerp_(g, 1 - b1)
        self.exp_avg_sq.mul_(b2)
        self.exp_avg_sq.addcmul_(g, g, value=1 - b2)
        step_size = (lr / (1 - b1**self.steps)) * -1
        denom = self.exp_avg_sq.sqrt()
        denom.div_((1 - b2**self.steps) ** 0.5)
        denom.add_(self.eps)
        self.param.addcdiv_(self.exp_avg, denom, value=step_size)


_FLAT_UPDATES: dict[str, type[_FlatUpdate]] = {"rmsprop": _FlatRMSprop, "adam": _FlatAdam}


class BCOptimizer:
    """The update of behaviour cloning: ``torch.optim``'s RMSprop or Adam (``foreach``), written
    out on one flat buffer of the parameters (:class:`_FlatParameters`, :class:`_FlatUpdate`, the
    learning-rate schedule applied as ``LambdaLR`` applies it), bitwise the per-parameter
    optimizer's updates.

    Per iteration: :meth:`zero_grad`, ``loss.backward()``, :meth:`step`. The optimizer is made at
    the first :meth:`step`, from the first gradients: on the flat buffer when every parameter got
    one, else (a parameter the loss does not reach, which ``torch.optim`` skips) on the parameters;
    on the flat buffer, a later step where a parameter gets no gradient updates it as with a zero
    gradient. :class:`Fitter` trains with it, and so do the BC-step benchmarks.

    Args:
        params: The trainable parameters.
        optimizer: ``"rmsprop"`` or ``"adam"``.
        lr: Learning rate.
        weight_decay: The optimizer's weight decay.
        lr_lambda: Factor of ``lr`` after ``k`` steps (``LambdaLR``); ``None``: constant.
        flat: ``False``: always on the separate parameters (the reference the benchmarks time).

    Raises:
        ValueError: An unknown optimizer.
    """

    def __init__(
        self,
        params: list[torch.Tensor],
        optimizer: str,
        lr: float,
        weight_decay: float = 0.0,
        lr_lambda: Callable[[int], float] | None = None,
        flat: bool = True,
    ):
        if optimizer not in _OPTIMIZERS:
            raise ValueError(f"unknown optimizer {optimizer!r}; valid: {sorted(_OPTIMIZERS)}")
        self.params = list(params)
        self.optimizer, self.lr, self.weight_decay = optimizer, lr, weight_decay
        self.lr_lambda, self.use_flat = lr_lambda, flat
        self.flat: _FlatParameters | None = None
        self.opt: torch.optim.Optimizer | None = None
        self.update: _FlatUpdate | None = None
        self.sched: torch.optim.lr_scheduler.LRScheduler | None = None

    def zero_grad(self) -> None:
        """Drop the parameters' gradients (``set_to_none``)."""
        for p in self.params:
            p.grad = None

    def step(self) -> None:
        """The update on the gradients of the last backward, then the schedule's step."""
        if self.opt is None and self.update is None:
            if self.use_flat and _FlatParameters.applies(self.params):
                self.flat = _FlatParameters(self.params)
                self.update = _FLAT_UPDATES[self.optimizer](self.flat.flat, self.weight_decay)
            else:
                self.opt = _OPTIMIZERS[self.optimizer](
                    self.params, lr=self.lr, weight_decay=self.weight_decay, foreach=True
                )
                if self.lr_lambda is not None:
                    self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, self.lr_lambda)
        elif self.flat is not None:
            self.flat.bind()
        if self.update is not None:
            self.flat.gather_grads()
            # LambdaLR's rule: the k-th update (k = 0, 1, ...) uses lr * lr_lambda(k)
            k = int(self.update.steps)
            self.update.step(self.lr if self.lr_lambda is None else self.lr * self.lr_lambda(k))
            return
        self.opt.step()
        if self.sched is not None:
            self.sched.step()

    def release(self) -> None:
        """Give the parameters their own storage back (training may go on: the next
        :meth:`step` binds them again, with the same optimizer state)."""
        if self.flat is not None:
            self.flat.release()


class Fitter:
    """The behaviour-cloning loop, resumable: :func:`train_policy` runs it once; DAgger
    (:mod:`benchmarks.dagger`) runs it in phases and grows its data in between (warm start: the same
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
        if hasattr(policy, "fit_normalizer"):
            policy.fit_normalizer(train.observations(), train.actions)
        self.obs, self.act = _tensors(train, self.dtype)
        #: Evaluate the policy through its ``dataset_act`` where it has one (bitwise the same
        #: numbers: RMP policies compute their parameter-independent part once for the data,
        #: MLPs their standardised features); set before :meth:`run` (benchmarks compare both).
        self.use_dataset_act = True
        #: Why the last attempt at ``dataset_act`` gave nothing (``None``: it did, or none made).
        self.dataset_act_failure: str | None = None
        self._rows = None
        self._rows_ready = False
        self.g = torch.Generator().manual_seed(cfg.seed)
        self.optim = BCOptimizer(
            [p for p in policy.parameters() if p.requires_grad],
            cfg.optimizer,
            cfg.lr,
            cfg.weight_decay,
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
        self._rows, self._rows_ready = None, False  # made again for the grown data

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

    def _dataset_act(self):
        """The policy's ``dataset_act`` on the training data (made once per data), or ``None``
        (the policy has none, it is switched off, or it cannot split: ``dataset_act_failure``)."""
        if not self._rows_ready:
            self._rows_ready = True
            make = getattr(self.policy, "dataset_act", None)
            if self.use_dataset_act and make is not None:
                from policies.tracing import DatasetActError

                try:
                    self._rows = make(self.obs, self.cfg.batch_size)
                    self.dataset_act_failure = None
                except DatasetActError as e:
                    self._rows, self.dataset_act_failure = None, str(e)
        return self._rows

    def run(self, stop: int) -> None:
        """Train up to iteration ``stop`` (at most ``cfg.iterations``)."""
        cfg, policy = self.cfg, self.policy
        stop = min(stop, cfg.iterations)
        t0 = time.perf_counter()
        n = self.n_samples
        rows = self._dataset_act() if stop > self.it else None
        for it in range(self.it + 1, stop + 1):
            idx = torch.randint(0, n, (cfg.batch_size,), generator=self.g)
            if rows is not None:
                pred = rows(idx)
            else:
                # index_select: the rows of v[idx], without advanced indexing's overhead
                pred = policy.act({k: v.index_select(0, idx) for k, v in self.obs.items()})
            loss = ((pred - self.act.index_select(0, idx)) ** 2).mean()
            value = float(loss.detach())
            if not math.isfinite(value):
                raise FloatingPointError(
                    f"{cfg.method} on {cfg.env_id} seed {cfg.seed}: loss {value} at iteration {it}"
                )
            self.optim.zero_grad()
            loss.backward()
            self.optim.step()
            self.running.append(value)
            self._snap(it)
            if it % cfg.eval_every == 0 or it == stop:
                self._record(it)
            if self.progress is not None:
                self.progress(it)
        self.it = max(self.it, stop)
        self.seconds += time.perf_counter() - t0

    def result(self, **kw) -> TrainResult:
        self.optim.release()  # the trained policy's parameters get their own storage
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
        state dicts at ``cfg.snapshots`` and ``row = {"expert_labels": len(train)}``. With
        ``cfg.validation > 0``: the policy of the lowest validation MSE
        (:func:`benchmarks.validation.train_selected`; the test split only gives the curve).
    """
    if cfg.validation > 0:
        return train_selected(cfg, policy, train, test, progress=progress)
    fit = Fitter(cfg, policy, train, test, progress)
    fit.run(cfg.iterations)
    return fit.result(row={"expert_labels": fit.n_samples})


class SelectingFitter(Fitter):
    """:class:`Fitter` that keeps the policy with the lowest validation MSE (model selection,
    :mod:`benchmarks.validation`); a snapshot at ``s`` is the best policy up to ``s``.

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
    (:func:`benchmarks.validation.holdout_split`), the policy of the lowest validation MSE
    returned (what :func:`train_policy` runs when ``cfg.validation > 0``)."""
    from benchmarks.validation import holdout_split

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
    :mod:`benchmarks.dagger`) registers itself on import of the pipeline. ``rmp-bench run --algo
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


def algorithm_names() -> tuple[str, ...]:
    """The registered training algorithms (registration order)."""
    return tuple(_ALGORITHMS)


def algorithm_settings(name: str, protocol: Any, suite: str) -> dict:
    """``TrainConfig.extra`` of a cell trained by ``name`` (``{}`` for BC: its hash is unchanged)."""
    get_algorithm(name)
    fn = _SETTINGS.get(name)
    return {} if fn is None else {name: fn(protocol, suite)}


def get_algorithm(name: str) -> Callable[..., TrainResult]:
    """The registered training algorithm ``name``.

    Raises:
        ValueError: unknown name (the message lists the registered ones).
    """
    if name not in _ALGORITHMS:
        raise ValueError(f"unknown training algorithm {name!r}; registered: {list(_ALGORITHMS)}")
    return _ALGORITHMS[name]
