"""One cell of the pipeline: (env, method, train seed) -> checkpoint(s), curve, rows, rollouts.

A cell's resolved configuration (:class:`CellConfig`: suite sizes, training hyper-parameters,
dataset checksums) is hashed; the cell's directory ``OUT/cells/<env>__<method>__s<seed>__<hash8>/``
holds ``config.json``, the checkpoint(s), the learning curve, ``row*.json`` (leaderboard rows) and
``rollouts.npz`` (and the algorithm's tables, e.g. DAgger's ``dagger.csv``). A cell trained by an
algorithm other than BC (``make_cell(..., algo="dagger")``) has its settings in
``TrainConfig.extra`` and rows named ``<method>+<algo>`` (:attr:`CellConfig.label`), so its
directory differs from the BC cell's, whose configuration (and hash) is what it was before
algorithms existed. Every file is written atomically (:mod:`benchmarks.io`, checkpoints included) and
``row.json`` is written last: it marks the cell finished.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.algorithms import dagger as _dagger  # noqa: F401  (registers the "dagger" algorithm)
from benchmarks.algorithms.bc import (
    COMPILE_MIN_ITERATIONS,
    TrainConfig,
    get_algorithm,
    save_curve,
    train_config,
)
from benchmarks.io import (
    NUMBER,
    BenchmarkFileError,
    atomic_savez,
    atomic_write_json,
    atomic_write_text,
    canonical_json,
    config_hash,
    path_safe,
    read_json,
)
from benchmarks.protocol.datasets import load_dataset
from benchmarks.protocol.evaluate import evaluate
from benchmarks.protocol.methods import build_policy, get_method, load_checkpoint, save_checkpoint
from benchmarks.protocol.tasks import get_protocol

__all__ = [
    "CellConfig",
    "cell_dir",
    "make_cell",
    "map_path_prefix",
    "rewrite_row_paths",
    "run_cell",
]


@dataclass(frozen=True)
class CellConfig:
    """The resolved configuration of one cell (hashed into its directory name)."""

    env_id: str
    method: str
    seed: int
    suite: str
    train: TrainConfig | None
    stages: tuple[int, ...] = ()
    checkpoint_rule: str = "last iteration"
    dataset_sha256: dict = field(default_factory=dict)
    eval_max_steps: int = 0
    compile: bool = False
    """Evaluate the RMP policies through ``torch.compile`` (fixed-batch rollouts reuse one graph
    per structure and batch size); set by :func:`make_cell` where training compiles too."""
    scenes: int | None = None
    """Training scenes when not the protocol's (``train_scenes<N>.npz``); ``None``: the protocol's."""

    @property
    def n_scenes(self) -> int:
        """The number of scenes of the training data (the ``scenes`` column of the rows)."""
        from benchmarks.protocol.datasets import dataset_spec

        size = "paper" if self.suite == "paper" else "quick"
        return self.scenes or dataset_spec(self.env_id, "train", size).n_envs

    @property
    def short(self) -> str:
        from policies.registry import short_name

        return short_name(self.env_id)

    @property
    def algorithm(self) -> str:
        """The training algorithm (``"bc"``; ``""`` for a fixed method such as the expert)."""
        return self.train.algorithm if self.train is not None else ""

    @property
    def label(self) -> str:
        """The method's name in rows and directory names: ``method`` for BC and the expert,
        ``<method>+<algorithm>`` otherwise (``mlp+dagger``)."""
        if self.algorithm in ("", "bc"):
            return self.method
        return f"{self.method}+{self.algorithm}"

    # What the Ray backend (benchmarks.pipeline.backends.run_cells_ray) asks of a cell; the fine-tuning
    # cells (benchmarks.pipeline.finetune.FinetuneCell) answer the same questions.
    def directory(self, out: str | Path) -> Path:
        """The cell's directory under ``out`` (:func:`cell_dir`)."""
        return cell_dir(Path(out), self)

    def task_inputs(self, out: str | Path) -> dict[str, bytes]:
        """Files a remote task needs besides the dataset and the cell's directory (none)."""
        return {}

    def for_task(self, root: str | Path) -> CellConfig:
        """The cell as a task rooted at ``root`` runs it (a BC cell holds no paths: itself)."""
        return self

    def driver_files(
        self, files: dict[str, bytes], root: str | Path, driver_data_dir: str | Path
    ) -> dict[str, bytes]:
        """A task's files with its paths turned into the driver's: the ``dataset`` of rows."""
        return rewrite_row_paths(
            files, {f"{Path(root) / 'data'}/{self.short}": f"{Path(driver_data_dir)}/{self.short}"}
        )


def map_path_prefix(value, paths: dict[str, str]):
    """``value`` with a leading directory of ``paths`` replaced by its mapping (``value`` equal
    to one, or starting with it and ``/``); anything else unchanged."""
    if isinstance(value, str):
        for old, new in paths.items():
            if value == old or value.startswith(old + "/"):
                return new + value[len(old) :]
    return value


def rewrite_row_paths(
    files: dict[str, bytes], paths: dict[str, str], keys: tuple[str, ...] = ("dataset",)
) -> dict[str, bytes]:
    """``files`` with the values of ``keys`` in its ``row*.json`` files mapped by
    :func:`map_path_prefix`."""
    out = dict(files)
    for name in [n for n in files if n.startswith("row") and n.endswith(".json")]:
        row = json.loads(files[name])
        mapped = {k: map_path_prefix(row[k], paths) for k in keys if k in row}
        if any(mapped[k] != row[k] for k in mapped):
            row.update(mapped)
            out[name] = (canonical_json(row, indent=2) + "\n").encode("utf-8")
    return out


def make_cell(
    env: str,
    method: str,
    seed: int,
    suite: str,
    shas: dict,
    algo: str | None = None,
    compile: bool = True,
    scenes: int | None = None,
    iterations: int | None = None,
) -> CellConfig:
    """The cell of (env, method, seed) under the task's protocol for ``suite``.

    Args:
        algo: Training algorithm (:func:`benchmarks.algorithms.bc.register_algorithm`); ``None``: the
            protocol's ``TrainProtocol.algorithm`` (``"bc"``). A fixed method (the expert) ignores
            it: its cell is the same for every algorithm.
        compile: Train through ``torch.compile`` where it pays (runs of at least
            :data:`benchmarks.algorithms.bc.COMPILE_MIN_ITERATIONS` iterations); ``--no-compile``.
        scenes: Training scenes (:func:`benchmarks.protocol.datasets.scenes_spec`); ``None`` or the
            protocol's own number: the default data (the cell's hash is unchanged).
        iterations: Training iterations instead of the protocol's (smoke runs of a protocol;
            a method's own count, the closed-form ``linear``'s 0, wins); snapshots past it are
            dropped and a final-iteration snapshot moves to it.

    Raises:
        ValueError: unknown algorithm.
    """
    protocol = get_protocol(env)
    tp = protocol.train_for(suite)
    rule = tp.checkpoint_rule(method)
    compile = compile and tp.iterations >= COMPILE_MIN_ITERATIONS  # where it pays: long runs
    horizon = protocol.eval.horizon.get(suite, 0)
    spec = get_method(method)
    spec.check_env(protocol.env_id)
    from benchmarks.protocol.datasets import own_scenes

    scenes = own_scenes(protocol.env_id, "train", scenes, "paper" if suite == "paper" else "quick")
    if not spec.trainable:
        get_algorithm(tp.algorithm if algo is None else algo)
        return CellConfig(
            protocol.env_id,
            method,
            seed,
            suite,
            None,
            (),
            "fixed expert (no training)" if method == "expert" else "fixed, untrained (snapshot 0)",
            shas,
            horizon,
            compile,
            scenes,
        )
    train = train_config(protocol, spec, seed, suite, algo, compile)
    if iterations is not None and (not isinstance(iterations, int) or iterations < 1):
        raise ValueError(f"iterations must be an int >= 1, got {iterations!r}")
    its = tp.iterations if iterations is None else iterations
    its = its if spec.iterations is None else spec.iterations
    stages = tuple(s for s in train.snapshots if s <= its)
    if its not in stages and tp.iterations in train.snapshots and its:
        stages = (*(s for s in stages if s < its), its)
    if its != train.iterations:
        train = dataclasses.replace(
            train,
            iterations=its,
            snapshots=stages,
            compile=train.compile and its >= COMPILE_MIN_ITERATIONS,
        )
    validation = train.validation
    if its == 0:
        rule = "closed-form fit (0 iterations)"
    elif its != tp.iterations and not (tp.snapshot_rows and stages):
        rule = f"last iteration ({its})"
    if validation > 0:
        held = f"{validation:.0%} of the training scenes (or trajectories) held out"
        if tp.snapshot_rows and stages:
            rule = f"snapshots {list(stages)}, each the lowest validation MSE up to it ({held})"
        else:
            rule = f"lowest validation MSE within {its} iterations ({held})"
    compile = compile and train.compile  # evaluation compiles where training does
    return CellConfig(
        protocol.env_id, method, seed, suite, train, stages, rule, shas, horizon, compile, scenes
    )


def save_table(path: Path, rows: list[dict]) -> None:
    """Write rows (dicts with the same keys) as CSV atomically (floats by ``repr``)."""
    cols = list(rows[0]) if rows else []
    lines = [",".join(cols)] + [
        ",".join(repr(r[c]) if isinstance(r[c], float) else str(r[c]) for c in cols) for r in rows
    ]
    atomic_write_text(path, "\n".join(lines) + "\n")


def cell_dir(out: Path, cell: CellConfig) -> Path:
    name = f"{cell.short}__{path_safe(cell.label)}__s{cell.seed}__{config_hash(cell)[:8]}"
    return Path(out) / "cells" / name


def _row_base(cell: CellConfig, policy, data_dir: Path) -> dict:
    from benchmarks.provenance import provenance

    prov = provenance(cell.dataset_sha256.get("train"))
    row = {
        "env": cell.short,
        "env_kwargs": "",
        "method": cell.label,
        "seed": cell.seed,
        "n_params": policy.n_params,
        "checkpoint_rule": cell.checkpoint_rule,
        "eval_seeds": f"test split (seed {get_protocol(cell.env_id).data.seeds['test']})",
        "dataset": f"{data_dir}/{cell.short}",
        "config_hash": config_hash(cell),
        "train_iterations": cell.train.iterations if cell.train else 0,
        "scenes": cell.n_scenes,
        "dataset_sha256": f"train:{cell.dataset_sha256.get('train')} test:{cell.dataset_sha256.get('test')}",
    }
    row.update({k: v for k, v in prov.items() if k != "dataset_sha256"})
    return row


def _train(cell: CellConfig, d: Path, data_dir: Path, test) -> None:
    train = load_dataset(cell.env_id, "train", data_dir, cell.scenes)
    policy = build_policy(cell.method, cell.env_id, seed=cell.seed)
    res = get_algorithm(cell.train.algorithm)(cell.train, policy, train, test)
    for it, sd in res.snapshots.items():
        save_checkpoint(d / f"snapshot_{it}.pt", policy, cell.method, cell.seed, state_dict=sd)
    save_curve(d / "curve.csv", res.curve)
    for name, table in res.tables.items():
        save_table(d / f"{name}.csv", table)
    snap_rows = {str(it): {"expert_labels": n} for it, n in res.snapshot_labels.items()}
    info = {"train_seconds": res.seconds, "row": res.row, "snapshot_rows": snap_rows}
    atomic_write_json(d / "train.json", info)
    save_checkpoint(d / "policy.pt", policy, cell.method, cell.seed)


_EXPERT_ROLLOUTS: dict[tuple, Any] = {}
"""The expert's rollout on a test set, ``(env_id, test sha256, horizon) -> Rollout``, kept by the
process across the cells it runs. The expert is fixed and a rollout deterministic, so every cell of
a task would compute the same one (path metrics need it: ~1 s per Franka cell)."""


def _for_eval(cell: CellConfig, policy):
    """``policy``, compiled for the rollouts where the cell says so (RMP policies only)."""
    from policies.rmp_policy import RMPPolicy

    if cell.compile and isinstance(policy, RMPPolicy):
        policy.compile()
    return policy


def run_cell(cell: CellConfig, out: str, data_dir: str, stage: str = "all") -> str:
    """Train and/or evaluate one cell; returns its directory. Skips finished work."""
    torch.set_num_threads(1)
    # one graph per (tree structure, batch size, dtype, grad mode): a worker's cells need more
    # than dynamo's default budget of 8 per compiled function
    torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
    out_p, data_p = Path(out), Path(data_dir)
    protocol = get_protocol(cell.env_id)
    d = cell_dir(out_p, cell)
    d.mkdir(parents=True, exist_ok=True)
    atomic_write_json(d / "config.json", asdict(cell))
    ckpt = d / "policy.pt"
    test = load_dataset(cell.env_id, "test", data_p)
    if cell.train is not None and not ckpt.exists() and stage in ("all", "train"):
        _train(cell, d, data_p, test)
    if stage == "train" or (d / "row.json").exists():
        return str(d)
    if cell.train is not None and not ckpt.exists():
        raise FileNotFoundError(f"{d}: no checkpoint; run `rmp-bench train` first")
    train_seconds, train_row, snap_rows = 0.0, {}, {}
    if (d / "train.json").exists():
        info = read_json(d / "train.json", "a cell's train.json", keys={"train_seconds": NUMBER})
        train_seconds = info["train_seconds"]
        train_row, snap_rows = info.get("row", {}), info.get("snapshot_rows", {})
        for key, value in (("row", train_row), ("snapshot_rows", snap_rows)):
            if not isinstance(value, dict):
                raise BenchmarkFileError(
                    f"{d / 'train.json'}: {key!r} is a {type(value).__name__}, expected an "
                    "object; delete the cell directory and rerun to regenerate it"
                )
    if cell.train is not None and "expert_labels" not in train_row and cell.algorithm == "bc":
        n = len(load_dataset(cell.env_id, "train", data_p, cell.scenes))
        train_row = {"expert_labels": n}
    expert = _for_eval(cell, build_policy("expert", cell.env_id).double())
    if cell.train is not None:
        policy = _for_eval(cell, load_checkpoint(ckpt))
    elif cell.method == "expert":
        policy = expert
    else:  # a fixed policy other than the expert (rmpflow): built, never trained
        policy = _for_eval(cell, build_policy(cell.method, cell.env_id, seed=cell.seed).double())
    base = {**_row_base(cell, policy, data_p), **train_row}
    ep = test.episodes()
    arrays: dict[str, np.ndarray] = {"goal": ep["goal"], "obstacles": ep["obstacles"]}
    rows = []
    kw = {"max_steps": cell.eval_max_steps}
    tp = protocol.train_for(cell.suite)
    # the expert's test rollout, shared by the cells a worker runs (not the expert's own cell:
    # its rollout is the evaluated one, clipped to the action box)
    key = (cell.env_id, test.sha256, cell.eval_max_steps)
    shared = policy is not expert
    expert_roll = _EXPERT_ROLLOUTS.get(key) if shared else None
    if cell.train is not None and tp.snapshot_rows and cell.stages:
        for it in cell.stages:
            snap = _for_eval(cell, load_checkpoint(d / f"snapshot_{it}.pt"))
            r, a, expert_roll = evaluate(
                snap, expert, test, protocol.eval, expert_rollout=expert_roll, **kw
            )
            at = snap_rows.get(str(it), {})  # what the snapshot was trained on
            at = at if isinstance(at, dict) else {}
            rows.append({**base, **r, **at, "snapshot": it, "train_seconds": train_seconds})
            arrays.update({f"stage_{it}_{k}": v for k, v in a.items()})
            if it == cell.stages[-1]:
                arrays.update(a)
    else:
        r, a, expert_roll = evaluate(
            policy, expert, test, protocol.eval, expert_rollout=expert_roll, **kw
        )
        arrays.update(a)
        snapshot = cell.train.iterations if cell.train else "" if cell.method == "expert" else 0
        rows.append({**base, **r, "snapshot": snapshot, "train_seconds": train_seconds})
        if cell.stages and "V" in a:
            last = cell.stages[-1]  # the last stage is the final policy
            arrays[f"stage_{last}_V"], arrays[f"stage_{last}_length"] = a["V"], a["length"]
            for it in cell.stages[:-1]:
                snap = _for_eval(cell, load_checkpoint(d / f"snapshot_{it}.pt"))
                _, a, _ = evaluate(
                    snap, expert, test, protocol.eval, expert_rollout=expert_roll, **kw
                )
                arrays[f"stage_{it}_V"], arrays[f"stage_{it}_length"] = a["V"], a["length"]
    if shared and expert_roll is not None:
        _EXPERT_ROLLOUTS.clear()  # one task per worker at a time: keep the latest only
        _EXPERT_ROLLOUTS[key] = expert_roll
    atomic_savez(d / "rollouts.npz", **arrays)
    for r in rows[:-1]:
        atomic_write_json(d / f"row_s{r['snapshot']}.json", r)
    atomic_write_json(d / "row.json", rows[-1])  # last: marks the cell finished
    return str(d)
