"""Hyper-parameter search of the MLP baselines (optuna), behind :mod:`policies.mlp_presets`.

``python -m benchmarks.algorithms.tuning`` (or ``rmp-bench tune``) runs one optuna study per (env, baseline
in ``mlp``, ``mlp-large``) and writes ``results/tuning/<env>__<method>.json`` (atomically).

Search space (per study):

- ``lr``: initial learning rate, log-uniform in [1e-4, 3e-2] (the task's optimizer and cosine
  schedule, :mod:`benchmarks.algorithms.bc`);
- ``depth``: 1 to 4 hidden layers; the equal widths are derived so the parameter count stays at
  the baseline's budget (``rmpfusion``'s count for ``mlp``, 5.8 times it for ``mlp-large``;
  within 10 %, :func:`policies.mlp.derive_hidden`);
- ``weight_decay``: 0 (``use_weight_decay=False``) or log-uniform in [1e-6, 1e-2], the task
  optimizer's own ``weight_decay``;
- ``features``: ``raw`` (the flattened observation), ``relative`` (raw plus goal and obstacle
  centres relative to the controlled point) or ``egocentric`` (the task positions replaced by
  those offsets), :mod:`policies.mlp`.

Objective: the mean squared acceleration error (``batch_loss``) on a VALIDATION split of the
TRAINING data, split by whole groups so no trajectory is on both sides: by environment (scene) where
the dataset has at least 5 (2-D: 4 of 20 environments), else by trajectory (Franka: 22 of 110
trajectories of its one layout); drawn with :data:`benchmarks.protocol.validation.SPLIT_SEED`, the same
split the benchmark's model selection holds out. The test split is never read. A trial's value
is the lowest validation MSE over its learning-curve points: the benchmark keeps that policy
(:class:`benchmarks.protocol.validation.SelectingFitter`), so the search tunes what the benchmark trains. Each trial trains with the
task's protocol (optimizer, minibatch, cosine schedule) for ``iteration_fraction`` of its
iterations on the rest of the training data, reporting the validation loss ``n_reports`` times to
a :class:`optuna.pruners.MedianPruner`; the sampler is a seeded
:class:`optuna.samplers.TPESampler` and the first trial is the untuned setting (``v1``: 2 layers,
raw inputs, lr 1e-3, no weight decay), so the study's record says how much tuning gained. The
``recheck`` best finished trials (and the ``v1`` trial) are then trained again with the full
protocol budget; the best of them at the full budget is the study's ``best`` (both values are
reported).

Every random choice flows from ``seed``: the split, the sampler, each trial's initialisation and
minibatches (the trial's training seed is ``seed``), so a study is reproducible (wall times aside).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.algorithms.bc import TrainConfig
from benchmarks.config import TuneConfig
from benchmarks.io import atomic_write_json
from benchmarks.protocol.datasets import Dataset, load_dataset
from benchmarks.protocol.validation import SPLIT_SEED

__all__ = ["TuneConfig", "run_study", "split_by_group", "trial_policy", "tune"]

FORMAT = 1
LR_RANGE = (1e-4, 3e-2)
WEIGHT_DECAY_RANGE = (1e-6, 1e-2)
DEPTHS = (1, 2, 3, 4)
V1_PARAMS = {"lr": 1e-3, "depth": 2, "use_weight_decay": False, "features": "raw"}
MIN_GROUPS = 5
FEATURES = ("raw", "relative", "egocentric")


def _optuna():
    try:
        import optuna
    except ImportError as err:  # pragma: no cover - the benchmark extra installs it
        raise ImportError(
            "benchmarks.algorithms.tuning needs optuna; install it with pip install 'rmp-envs[benchmark]'"
        ) from err
    return optuna


def _subset(ds: Dataset, mask: np.ndarray, tag: str) -> Dataset:
    """The samples under ``mask`` (per-sample arrays only; per-episode arrays are dropped)."""
    n = len(ds)
    arrays = {
        k: v[mask]
        for k, v in ds.arrays.items()
        if not k.startswith(("episode_", "rejected_")) and v.shape[:1] == (n,)
    }
    return Dataset(arrays, ds.manifest, f"{ds.sha256}:{tag}", ds.path)


def split_by_group(
    ds: Dataset, val_fraction: float = 0.2, seed: int = 0
) -> tuple[Dataset, Dataset, dict]:
    """Hold out whole environments (or whole trajectories) of a training set for validation.

    Args:
        ds: The training dataset (``env`` and ``episode`` index arrays).
        val_fraction: Share of the groups held out (at least one group on each side).
        seed: Seed of the choice.

    Returns:
        ``(train, val, info)``; ``info`` says the grouping (``"env"`` when the data have at
        least 5 environments, else ``"episode"``) and the held-out group ids.

    Raises:
        ValueError: ``val_fraction`` outside (0, 1) or fewer than 2 groups.
    """
    if not 0 < val_fraction < 1:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction!r}")
    by = "env" if len(np.unique(ds.arrays["env"])) >= MIN_GROUPS else "episode"
    groups = ds.arrays[by]
    ids = np.unique(groups)
    if len(ids) < 2:
        raise ValueError(f"need at least 2 {by}s to split off a validation set, got {len(ids)}")
    n_val = min(len(ids) - 1, max(1, round(val_fraction * len(ids))))
    rng = np.random.default_rng(seed)
    val_ids = np.sort(rng.choice(ids, n_val, replace=False))
    val = np.isin(groups, val_ids)
    info = {
        "by": by,
        "val_fraction": val_fraction,
        "seed": seed,
        "n_groups": len(ids),
        "val_groups": [int(i) for i in val_ids],
        "n_train_samples": int((~val).sum()),
        "n_val_samples": int(val.sum()),
    }
    return _subset(ds, ~val, "train"), _subset(ds, val, "val"), info


def trial_policy(method: str, env_id: str, params: dict, seed: int = 0):
    """The baseline of one trial: ``depth`` and ``features`` of ``params``, widths at the budget."""
    from policies.mlp import build_mlp
    from policies.registry import task_info

    return build_mlp(
        method, task_info(env_id), seed=seed, depth=params["depth"], features=params["features"]
    )


def _weight_decay(params: dict) -> float:
    return float(params["weight_decay"]) if params.get("use_weight_decay") else 0.0


def _train(cfg: TuneConfig, env_id, method, params, iterations, train, val, report=None):
    from benchmarks.algorithms.bc import SelectingFitter
    from benchmarks.protocol.tasks import get_protocol

    tp = get_protocol(env_id).train_for(cfg.suite)
    policy = trial_policy(method, env_id, params, seed=cfg.seed)
    tc = TrainConfig(
        method,
        env_id,
        cfg.seed,
        iterations,
        batch_size=tp.batch_size,
        optimizer=tp.optimizer,
        lr=float(params["lr"]),
        eval_every=max(1, min(tp.eval_every, iterations // max(1, cfg.n_reports))),
        weight_decay=_weight_decay(params),
    )
    fits = []

    def progress(it: int) -> None:
        if report is not None and it % tc.eval_every == 0 and it < iterations:
            report(it, fits[0].curve[-1]["val_loss"])

    t0 = time.perf_counter()
    # the validation data stands in for the test curve: the tuner never reads the test split
    fits.append(SelectingFitter(tc, policy, train, val, val, progress))
    fits[0].run(iterations)
    fits[0].result()
    return fits[0].best_loss, policy, time.perf_counter() - t0


def search_features(ds: Dataset) -> tuple[str, ...]:
    """The feature sets a study searches: all of :data:`FEATURES` on multi-scene data; on data of
    one scene (FrankaObstacle: one obstacle placement) ``egocentric`` only, a prior: trajectories
    of the one placement cannot tell features that carry over to a new placement (the test
    split's) from features that memorise it, and absolute obstacle coordinates are constant there."""
    return FEATURES if len(np.unique(ds.arrays["env"])) > 1 else ("egocentric",)


def _suggest(trial, features: tuple[str, ...] = FEATURES) -> dict:
    params = {
        "lr": trial.suggest_float("lr", *LR_RANGE, log=True),
        "depth": trial.suggest_int("depth", DEPTHS[0], DEPTHS[-1]),
        "use_weight_decay": trial.suggest_categorical("use_weight_decay", [False, True]),
        "features": trial.suggest_categorical("features", list(features)),
    }
    if params["use_weight_decay"]:
        params["weight_decay"] = trial.suggest_float("weight_decay", *WEIGHT_DECAY_RANGE, log=True)
    return params


def _setting(params: dict, policy) -> dict:
    return {
        "depth": int(params["depth"]),
        "features": params["features"],
        "lr": float(params["lr"]),
        "weight_decay": _weight_decay(params),
        "hidden": list(policy.hidden),
        "n_params": int(policy.n_params),
    }


def run_study(cfg: TuneConfig, env: str, method: str, log=print) -> dict:
    """One study: search, full-budget re-check, JSON written to ``cfg.out``; returns the record."""
    from benchmarks.protocol.tasks import get_protocol
    from benchmarks.provenance import provenance
    from policies.mlp import param_budget
    from policies.registry import task_info

    optuna = _optuna()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    if method not in ("mlp", "mlp-large"):
        raise ValueError(f"method must be 'mlp' or 'mlp-large', got {method!r}")
    if cfg.trials < 1 or cfg.recheck < 0:
        raise ValueError(f"trials must be >= 1 and recheck >= 0, got {cfg.trials}, {cfg.recheck}")
    protocol = get_protocol(env)
    env_id, short = protocol.env_id, protocol.short
    tp = protocol.train_for(cfg.suite)
    full = cfg.full_iterations or tp.iterations
    short_its = cfg.iterations or max(1, round(cfg.iteration_fraction * tp.iterations))
    data = load_dataset(env_id, "train", cfg.data_dir)
    train, val, split = split_by_group(data, cfg.val_fraction, SPLIT_SEED)
    torch.set_num_threads(1)

    features = search_features(data)

    def objective(trial) -> float:
        params = _suggest(trial, features)

        def report(step: int, value: float) -> None:
            trial.report(value, step)
            if trial.should_prune():
                raise optuna.TrialPruned()

        value, policy, seconds = _train(cfg, env_id, method, params, short_its, train, val, report)
        trial.set_user_attr("seconds", seconds)
        trial.set_user_attr("hidden", list(policy.hidden))
        trial.set_user_attr("n_params", int(policy.n_params))
        return value

    t0 = time.perf_counter()
    study = optuna.create_study(
        direction="minimize",
        sampler=optuna.samplers.TPESampler(seed=cfg.seed),
        pruner=optuna.pruners.MedianPruner(n_startup_trials=5, n_warmup_steps=0),
        study_name=f"{short}__{method}",
    )
    study.enqueue_trial({**V1_PARAMS, "features": "raw" if "raw" in features else features[0]})
    study.optimize(objective, n_trials=cfg.trials, catch=(FloatingPointError,))
    search_s = time.perf_counter() - t0

    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    done.sort(key=lambda t: (t.value, t.number))
    picks = done[: cfg.recheck]
    if done and not any(t.number == 0 for t in picks) and study.trials[0] in done:
        picks.append(study.trials[0])  # the v1 setting, for the record
    t1 = time.perf_counter()
    recheck = []
    for t in picks:
        params = _full_params(t.params)
        value, policy, seconds = _train(cfg, env_id, method, params, full, train, val)
        recheck.append(
            {
                "trial": t.number,
                "params": params,
                "value_short": t.value,
                "value_full": value,
                "seconds": seconds,
                **_setting(params, policy),
            }
        )
        log(f"[tune] {short} {method} trial {t.number}: val {t.value:.4g} -> full {value:.4g}")
    recheck_s = time.perf_counter() - t1
    best = min(recheck, key=lambda r: (r["value_full"], r["trial"])) if recheck else None
    record = {
        "format": FORMAT,
        "env": short,
        "env_id": env_id,
        "method": method,
        "seed": cfg.seed,
        "objective": "MSE of the acceleration (batch_loss) on the validation split",
        "search_space": {
            "lr": {"log_uniform": list(LR_RANGE)},
            "depth": list(DEPTHS),
            "weight_decay": {"zero_or_log_uniform": list(WEIGHT_DECAY_RANGE)},
            "features": list(features),
            "width": "derived: parameter count at the budget (+-10 %)",
            "budget_n_params": int(param_budget(method, task_info(env_id))),
        },
        "sampler": f"TPESampler(seed={cfg.seed})",
        "pruner": "MedianPruner(n_startup_trials=5, n_warmup_steps=0)",
        "budget": {
            "trials": cfg.trials,
            "iterations_per_trial": short_its,
            "reports_per_trial": cfg.n_reports,
            "full_iterations": full,
            "recheck": cfg.recheck,
            "optimizer": tp.optimizer,
            "batch_size": tp.batch_size,
            "n_complete": len(done),
            "n_pruned": sum(t.state == optuna.trial.TrialState.PRUNED for t in study.trials),
            "n_failed": sum(t.state == optuna.trial.TrialState.FAIL for t in study.trials),
            "search_seconds": search_s,
            "recheck_seconds": recheck_s,
        },
        "split": split,
        "trials": [
            {
                "number": t.number,
                "state": t.state.name,
                "params": _full_params(t.params),
                "value": t.value,
                "intermediate": {str(k): v for k, v in sorted(t.intermediate_values.items())},
                "hidden": t.user_attrs.get("hidden"),
                "n_params": t.user_attrs.get("n_params"),
                "seconds": t.user_attrs.get("seconds"),
            }
            for t in study.trials
        ],
        "recheck": recheck,
        "best": best,
        "v1": next((r for r in recheck if r["trial"] == 0), None),
        "provenance": {
            **provenance(data.sha256),
            "optuna_version": optuna.__version__,
            "config": dataclasses.asdict(cfg),
        },
    }
    path = Path(cfg.out) / f"{short}__{method}.json"
    atomic_write_json(path, record)
    if best is not None:
        log(
            f"[tune] {short} {method}: best trial {best['trial']} depth {best['depth']} "
            f"{best['features']} lr {best['lr']:.3g} wd {best['weight_decay']:.3g}: val "
            f"{best['value_short']:.4g} ({short_its} its) / {best['value_full']:.4g} ({full} its); "
            f"{search_s + recheck_s:.0f} s -> {path}"
        )
    return record


def _full_params(params: dict) -> dict:
    out = dict(params)
    out.setdefault("weight_decay", 0.0)
    if not out.get("use_weight_decay"):
        out["weight_decay"] = 0.0
    return out


def tune(cfg: TuneConfig, log=print) -> list[dict]:
    """Every (env, method) study of ``cfg`` (see the module docstring)."""
    return [run_study(cfg, env, m, log) for env in cfg.envs for m in cfg.methods]


def main(argv: list[str] | None = None) -> int:
    import tyro

    cfg = tyro.cli(TuneConfig, args=argv, description=__doc__.split("\n\n")[0])
    t0 = time.perf_counter()
    tune(cfg)
    print(f"[tune] all studies: {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
