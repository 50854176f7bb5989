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
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from benchmarks.datasets import Dataset
from benchmarks.io import OMIT_DEFAULT
from policies.base import BasePolicy

__all__ = [
    "TrainConfig",
    "TrainResult",
    "batch_loss",
    "get_algorithm",
    "register_algorithm",
    "train_policy",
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


@dataclass
class TrainResult:
    policy: BasePolicy
    curve: list[dict]
    seconds: float
    snapshots: dict[int, dict[str, torch.Tensor]]


def _tensors(ds: Dataset, dtype: torch.dtype) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    obs = {k: torch.as_tensor(v, dtype=dtype) for k, v in ds.observations().items()}
    return obs, torch.as_tensor(ds.actions, dtype=dtype)


def batch_loss(policy: BasePolicy, ds: Dataset, chunk: int = 4096) -> float:
    """Mean squared error (over samples and action dims) on a whole dataset."""
    obs, act = _tensors(ds, policy.dtype)
    n = act.shape[0]
    total = 0.0
    with torch.no_grad():
        for s in range(0, n, chunk):
            o = {k: v[s : s + chunk] for k, v in obs.items()}
            total += float(((policy.act(o) - act[s : s + chunk]) ** 2).sum())
    return total / (n * act.shape[1])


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
        :class:`TrainResult` with the learning curve (iteration, train_loss, test_loss) and the
        state dicts at ``cfg.snapshots``.
    """
    dtype = getattr(torch, cfg.dtype)
    policy.to(dtype)
    if hasattr(policy, "fit_normalizer"):
        policy.fit_normalizer(train.observations(), train.actions)
    obs, act = _tensors(train, dtype)
    n = act.shape[0]
    g = torch.Generator().manual_seed(cfg.seed)
    params = [p for p in policy.parameters() if p.requires_grad]
    opt_cls = {"rmsprop": torch.optim.RMSprop, "adam": torch.optim.Adam}[cfg.optimizer]
    opt = opt_cls(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt,
        lambda it: (
            cfg.lr_final_fraction
            + (1 - cfg.lr_final_fraction)
            * 0.5
            * (1 + math.cos(math.pi * min(it, cfg.iterations) / max(cfg.iterations, 1)))
        ),
    )
    snapshots: dict[int, dict[str, torch.Tensor]] = {}
    curve: list[dict] = []
    running: list[float] = []

    def snap(it: int) -> None:
        if it in cfg.snapshots:
            snapshots[it] = {k: v.detach().clone() for k, v in policy.state_dict().items()}

    def record(it: int) -> None:
        tr = float(np.mean(running)) if running else batch_loss(policy, train)
        curve.append({"iteration": it, "train_loss": tr, "test_loss": batch_loss(policy, test)})
        running.clear()

    t0 = time.perf_counter()
    snap(0)
    record(0)
    for it in range(1, cfg.iterations + 1):
        idx = torch.randint(0, n, (cfg.batch_size,), generator=g)
        o = {k: v[idx] for k, v in obs.items()}
        loss = ((policy.act(o) - act[idx]) ** 2).mean()
        if not torch.isfinite(loss):
            raise FloatingPointError(
                f"{cfg.method} on {cfg.env_id} seed {cfg.seed}: loss {float(loss)} at iteration {it}"
            )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        running.append(float(loss.detach()))
        snap(it)
        if it % cfg.eval_every == 0 or it == cfg.iterations:
            record(it)
        if progress is not None:
            progress(it)
    return TrainResult(policy, curve, time.perf_counter() - t0, snapshots)


def save_curve(path: Path, curve: list[dict]) -> None:
    from benchmarks.io import atomic_write_text

    lines = ["iteration,train_loss,test_loss"] + [
        f"{r['iteration']},{r['train_loss']!r},{r['test_loss']!r}" for r in curve
    ]
    atomic_write_text(path, "\n".join(lines) + "\n")


_ALGORITHMS: dict[str, Callable[..., TrainResult]] = {"bc": train_policy}


def register_algorithm(name: str, fn: Callable[..., TrainResult], *, overwrite: bool = False):
    """Register a training algorithm ``fn(cfg, policy, train, test) -> TrainResult``.

    Behaviour cloning (``"bc"``, :func:`train_policy`) is the built-in one; a task protocol's
    ``TrainProtocol.algorithm`` names the one its cells use (room for DAgger and friends: same
    cells, checkpoints, curves and rows).

    Raises:
        ValueError: ``name`` is registered already (``overwrite=True`` replaces it).
    """
    if name in _ALGORITHMS and not overwrite:
        raise ValueError(f"training algorithm {name!r} is already registered")
    _ALGORITHMS[name] = fn


def get_algorithm(name: str) -> Callable[..., TrainResult]:
    """The registered training algorithm ``name``.

    Raises:
        ValueError: unknown name (the message lists the registered ones).
    """
    if name not in _ALGORITHMS:
        raise ValueError(f"unknown training algorithm {name!r}; registered: {list(_ALGORITHMS)}")
    return _ALGORITHMS[name]
