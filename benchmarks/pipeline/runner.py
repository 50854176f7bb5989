"""The benchmark pipeline: data -> train -> evaluate -> leaderboard -> plots, cell by cell.

A *cell* is one (env, method, train seed). Its resolved configuration (suite sizes, training
hyper-parameters, dataset checksums) is hashed; the cell's directory
``OUT/cells/<env>__<method>__s<seed>__<hash>/`` holds ``config.json``, the checkpoint(s), the
learning curve, ``row*.json`` (leaderboard rows) and ``rollouts.npz``. Every file is written
atomically and a finished cell is skipped on rerun, so Ctrl-C or a crash loses at most the cell
in progress. Cells run in local worker processes (``workers``); a failing cell is reported and
the others go on.
Interrupts and concurrency:

- Ctrl-C (SIGINT) stops a run within a few seconds: the workers ignore SIGINT and the driver kills
  them (no waiting for the cells in progress), then raises :class:`RunInterrupted` saying how many
  cells finished; ``rmp-bench`` prints that as one line (rerunning resumes).
- Workers die with their driver, even after a SIGKILL of it: on Linux each worker asks the kernel
  for SIGKILL when its parent dies (``prctl(PR_SET_PDEATHSIG)``), and everywhere a watchdog thread
  exits the worker once its parent process is gone.
- One run per output directory: :func:`output_lock` holds ``fcntl.flock`` on ``OUT/.lock`` for the
  whole run (the kernel drops it when the process dies, so a killed run never leaves it stuck); a
  second run on the same directory gets :class:`RunLockedError`.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path

from benchmarks.config import SuiteConfig, default_envs, default_methods
from benchmarks.io import BenchmarkFileError, atomic_write_json, config_hash, read_json
from benchmarks.pipeline.backends import (  # noqa: F401  (_die_with_parent: the workers' initializer)
    BACKENDS,
    _die_with_parent,
    finished,
    run_cells_local,
    run_cells_ray,
)
from benchmarks.pipeline.cell import CellConfig, cell_dir, make_cell, run_cell
from benchmarks.protocol.datasets import dataset_spec, generate_dataset, verify_dataset
from benchmarks.protocol.methods import get_method
from benchmarks.protocol.tasks import get_protocol, protocol_ids

__all__ = [
    "CellConfig",
    "RunInterrupted",
    "RunLockedError",
    "SuiteConfig",
    "cell_configs",
    "cell_dir",
    "default_envs",
    "default_methods",
    "ensure_data",
    "output_lock",
    "run_cell",
    "run_cells",
    "run_suite",
]


def cell_configs(cfg: SuiteConfig, shas: dict[str, dict]) -> list[CellConfig]:
    """Every (env, method, seed) cell of a suite; a fixed method (the expert) runs one seed.

    Learner cells are trained by ``cfg.algo``; the expert's cell is the same for every algorithm.
    """
    cells = []
    for e in cfg.resolved_envs():
        env_id = get_protocol(e).env_id
        for m in cfg.resolved_methods():
            if not cfg.methods and not get_method(m).applies_to(env_id):
                continue  # the default suite skips a method on envs it is not defined on
            seeds = cfg.resolved_seeds()
            for s in seeds if get_method(m).trainable else seeds[:1]:
                cells.append(
                    make_cell(
                        env_id,
                        m,
                        s,
                        cfg.suite,
                        shas[env_id],
                        cfg.algo,
                        cfg.compile,
                        scenes=cfg.scenes,
                        iterations=cfg.iterations,
                    )
                )
    return cells


def ensure_data(
    env_ids, data_dir: Path, size: str, log=print, scenes: int | None = None
) -> dict[str, dict]:
    """Generate missing datasets, verify existing ones; return their sha256 per env and split.

    ``scenes``: the training sets of that many scenes (:func:`benchmarks.protocol.datasets.scenes_spec`;
    ``None``: the protocol's).
    """
    from benchmarks.protocol.datasets import file_name, own_scenes, scenes_spec
    from policies.registry import short_name

    shas = {}
    for e in env_ids:
        env_id = get_protocol(e).env_id
        short = short_name(env_id)
        shas[env_id] = {}
        for split in ("train", "test"):
            n = own_scenes(env_id, split, scenes, size) if split == "train" else None
            name = file_name(split, n)
            try:
                digest = verify_dataset(env_id, split, data_dir, n)
                mpath = data_dir / short / "manifest.json"
                manifest = read_json(mpath, "a dataset manifest", keys={"files": dict})
                entry = manifest["files"].get(name)
                if not isinstance(entry, dict) or not isinstance(entry.get("spec"), dict):
                    raise BenchmarkFileError(
                        f"{mpath}: has no generator spec of {name}; regenerate the dataset "
                        f"with `rmp-bench data generate --env {short}`"
                    )
                want = asdict(scenes_spec(dataset_spec(env_id, split, size), n))
                got = entry["spec"]
                if got != want:
                    raise RuntimeError(
                        f"{data_dir}/{short}/{name} was generated with {got}, but the "
                        f"{size} suite needs {want}; use another --data-dir or regenerate"
                    )
            except FileNotFoundError:
                t0 = time.perf_counter()
                digest = generate_dataset(env_id, split, data_dir, size, n).sha256
                log(f"[data] generated {short}/{name} in {time.perf_counter() - t0:.1f} s")
            shas[env_id][split] = digest
    return shas


class RunLockedError(RuntimeError):
    """Another process holds the output directory's lock (``OUT/.lock``)."""


class RunInterrupted(KeyboardInterrupt):
    """A run stopped by Ctrl-C; the message says what finished and how to resume."""


_HELD_LOCKS: dict[str, list] = {}  # resolved directory -> [open lock file, depth] (re-entrant)


@contextlib.contextmanager
def output_lock(out: str | os.PathLike):
    """Hold the exclusive lock of an output directory for the ``with`` block.

    ``fcntl.flock(LOCK_EX | LOCK_NB)`` on ``out/.lock`` (created; it keeps the holder's pid and
    command line for the message). The kernel releases the lock when the holder's process ends, in
    any way, so a crashed or killed run never leaves the directory locked. Re-entrant within a
    process. Where ``fcntl`` is missing (Windows), no lock is taken.

    Raises:
        RunLockedError: Another process holds the lock; the message names its pid and command.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    key = str(out.resolve())
    try:
        import fcntl
    except ImportError:  # Windows: no advisory locks here
        yield
        return
    held = _HELD_LOCKS.get(key)
    if held is not None:
        held[1] += 1
        try:
            yield
        finally:
            held[1] -= 1
        return
    fh = open(out / ".lock", "a+", encoding="utf-8")  # noqa: SIM115 (held across the yield)
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.seek(0)
        holder = " ".join(fh.read().split()) or "another process"
        fh.close()
        raise RunLockedError(
            f"{out} is in use by another rmp-bench run ({holder}); wait for it to finish, stop "
            "it, or use another --out"
        ) from None
    try:
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()}: {' '.join(sys.argv)}\n")
        fh.flush()
        _HELD_LOCKS[key] = [fh, 1]
        yield
    finally:
        _HELD_LOCKS.pop(key, None)
        fh.close()  # releases the flock


def _interrupted(out: Path, cells: list[CellConfig], stage: str, before: int) -> RunInterrupted:
    target = "policy.pt" if stage == "train" else "row.json"
    done = sum((cell_dir(out, c) / target).exists() for c in cells)
    return RunInterrupted(
        f"{done} of {len(cells)} cells finished ({done - before} in this run, kept in "
        f"{out}/cells); the cells in progress were stopped. Rerun the same command to resume: "
        "finished cells are skipped"
    )


def run_cells(
    cells: list[CellConfig], out: Path, data_dir: Path, *, stage: str = "all", **kwargs
) -> list[tuple[CellConfig, str]]:
    """:func:`_run_cells` (the arguments are documented there); Ctrl-C -> :class:`RunInterrupted`.

    Raises:
        RunInterrupted: On Ctrl-C (SIGINT): the workers are stopped at once and the message says how
            many cells finished and how to resume.
    """
    target = "policy.pt" if stage == "train" else "row.json"
    before = sum((cell_dir(Path(out), c) / target).exists() for c in cells)
    try:
        return _run_cells(cells, out, data_dir, stage=stage, **kwargs)
    except RunInterrupted:
        raise
    except KeyboardInterrupt:
        _close_bars()  # its last state, then a newline: the interrupt message comes below it
        raise _interrupted(Path(out), cells, stage, before) from None


def _run_cells(
    cells: list[CellConfig],
    out: Path,
    data_dir: Path,
    *,
    workers: int = 1,
    stage: str = "all",
    log=print,
    backend: str = "local",
    address: str | None = None,
) -> list[tuple[CellConfig, str]]:
    """Run the unfinished cells; returns the failures ``(cell, traceback)``.

    ``backend="local"``: in this process (``workers <= 1``) or in ``workers`` spawned processes.
    ``backend="ray"``: as Ray tasks (:func:`benchmarks.pipeline.backends.run_cells_ray`) on the cluster at
    ``address``, or on a local Ray instance of ``workers`` CPUs (all CPUs if ``workers <= 1``).
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; valid backends: {list(BACKENDS)}")
    if address is not None and backend != "ray":
        raise ValueError(f"address={address!r} needs backend='ray' (--backend ray --address ...)")
    todo = [c for c in cells if not finished(out, c, stage)]
    done = len(cells) - len(todo)
    if done:
        log(f"[run] {done} of {len(cells)} cells already finished; skipping them")
    bar = _progress(len(todo), "cells")
    t0 = time.perf_counter()
    failures: list[tuple[CellConfig, str]] = []
    if backend == "ray" and todo:
        failures = run_cells_ray(
            todo,
            out,
            data_dir,
            stage,
            address=address,
            num_cpus=workers if workers > 1 else None,
            log=log,
            on_done=bar,
        )
    elif todo:
        failures = run_cells_local(
            todo, out, data_dir, stage, workers=workers, log=log, on_done=bar
        )
    log(f"[run] {len(todo)} cells in {time.perf_counter() - t0:.1f} s, {len(failures)} failed")
    return failures


_OPEN_BARS: list = []  # tqdm bars of run_cells not yet closed (closed before an interrupt message)


def _close_bars() -> None:
    while _OPEN_BARS:
        _OPEN_BARS.pop().close()


def _progress(total: int, unit: str):
    from tqdm import tqdm

    bar = tqdm(total=total, unit=unit, dynamic_ncols=True, disable=total == 0)
    _OPEN_BARS.append(bar)

    def step(c):
        bar.set_postfix_str(f"{c.short}/{c.label}/s{c.seed}")
        bar.update(1)
        if bar.n == total:
            _close_bars()

    return step


def write_results(out: Path, log=print, plots: bool = True) -> Path:
    from benchmarks.pipeline.finetune import collect_finetune_rows
    from benchmarks.report.leaderboard import collect_rows, write_leaderboard

    rows = collect_rows(out) + collect_finetune_rows(out)
    path = write_leaderboard(rows, out / "leaderboard.csv")
    log(f"[leaderboard] {len(rows)} rows -> {path}")
    if plots:
        try:
            from benchmarks.report.plots import plot_all

            written = plot_all(out)
            log(f"[plots] {len(written)} PNGs -> {out / 'plots'}")
        except ImportError as e:
            log(f"[plots] skipped: {e}")
    return path


def run_suite(cfg: SuiteConfig, log=print) -> int:
    """``rmp-bench run``: returns the number of failed cells.

    Raises:
        RunLockedError: Another run holds ``cfg.out`` (:func:`output_lock`).
        RunInterrupted: Ctrl-C during the cells stage (see :func:`run_cells`).
    """
    with output_lock(cfg.out):
        return _run_suite(cfg, log)


QUICK_FINETUNE = {
    "timesteps": 256,
    "n_envs": 2,
    "n_steps": 64,
    "batch_size": 64,
    "n_epochs": 2,
    "eval_every": 1,
    "n_eval_episodes": 2,
}
"""The fine-tuning settings of ``--suite quick --algo ppo`` (every size shrunk, like the rest)."""

FINETUNE_ALGO = "ppo"
"""``--algo`` of the fine-tuning stage (:mod:`benchmarks.pipeline.finetune`): BC cells, then PPO from them."""


def _stage_file(name: str, algo: str) -> str:
    """``suite.json`` / ``timings.json`` of a BC run, ``suite_<algo>.json`` of the others."""
    stem, ext = name.split(".")
    return name if algo == "bc" else f"{stem}_{algo}.{ext}"


def _run_finetune_suite(cfg: SuiteConfig, log=print) -> int:
    """``rmp-bench run --algo ppo``: the BC cells of the trainable methods, then fine-tuning."""
    if cfg.scenes is not None:
        raise ValueError("--scenes applies to the BC and DAgger cells, not to --algo ppo")
    import dataclasses

    from benchmarks.pipeline.finetune import SCRATCH, FinetuneConfig, FinetuneFailed, run_finetune

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    data_dir = cfg.resolved_data_dir()
    envs = cfg.envs or tuple(e for e in protocol_ids() if get_protocol(e).finetune.by_default)
    methods = tuple(m for m in cfg.resolved_methods() if get_method(m).trainable)
    timings = {}
    t = time.perf_counter()
    shas = ensure_data(envs, data_dir, "paper" if cfg.suite == "paper" else "quick", log)
    timings["data_s"] = time.perf_counter() - t
    bc = dataclasses.replace(cfg, envs=envs, methods=methods, algo="bc")
    cells = cell_configs(bc, shas)
    t = time.perf_counter()
    failures = run_cells(
        cells,
        out,
        data_dir,
        workers=cfg.resolved_workers(len(cells)),
        log=log,
        backend=cfg.backend,
        address=cfg.address,
    )
    timings["bc_cells_s"] = time.perf_counter() - t
    quick = QUICK_FINETUNE if cfg.suite == "quick" else {}
    ft = FinetuneConfig(
        envs=envs,
        methods=(*methods, SCRATCH),
        seeds=cfg.resolved_seeds(),
        bc_dir=str(out),
        out=str(out),
        data_dir=str(data_dir),
        workers=max(1, cfg.resolved_workers(len(envs) * (len(methods) + 1))),
        backend=cfg.backend,
        address=cfg.address,
        suite=cfg.suite,
        **quick,
    )
    atomic_write_json(out / _stage_file("suite.json", cfg.algo), {"suite": asdict(cfg)})
    t = time.perf_counter()
    n_failed = len(failures)
    try:
        run_finetune(ft, log=log)
    except FinetuneFailed as err:
        log(str(err))
        n_failed += len(err.failures)
    timings["finetune_s"] = time.perf_counter() - t
    _finish(out, cfg, timings, log)
    return n_failed


def _finish(out: Path, cfg: SuiteConfig, timings: dict, log) -> None:
    """Leaderboard and plots, then ``timings.json`` (per stage) of a run."""
    t = time.perf_counter()
    write_results(out, log, cfg.plots)
    timings["leaderboard_plots_s"] = time.perf_counter() - t
    atomic_write_json(out / _stage_file("timings.json", cfg.algo), timings)
    log("[run] wall time per stage: " + ", ".join(f"{k}={v:.1f}" for k, v in timings.items()))


def _run_suite(cfg: SuiteConfig, log=print) -> int:
    if cfg.algo == FINETUNE_ALGO:
        return _run_finetune_suite(cfg, log)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    data_dir = cfg.resolved_data_dir()
    timings = {}
    t = time.perf_counter()
    size = "paper" if cfg.suite == "paper" else "quick"
    envs = cfg.resolved_envs()
    shas = ensure_data(envs, data_dir, size, log, scenes=cfg.scenes)
    timings["data_s"] = time.perf_counter() - t
    cells = cell_configs(cfg, shas)
    atomic_write_json(
        out / _stage_file("suite.json", cfg.algo),
        {"suite": asdict(cfg), "cells": [config_hash(c) for c in cells]},
    )
    t = time.perf_counter()
    failures = run_cells(
        cells,
        out,
        data_dir,
        workers=cfg.resolved_workers(len(cells)),
        log=log,
        backend=cfg.backend,
        address=cfg.address,
    )
    timings["cells_s"] = time.perf_counter() - t
    if any(get_protocol(e).generalize is not None for e in envs):
        from benchmarks.pipeline.generalize import run_generalization

        t = time.perf_counter()
        workers = cfg.resolved_workers(len(cells)) if cfg.backend == "local" else 1
        run_generalization(out, suite=cfg.suite, envs=envs, workers=workers, log=log)
        timings["generalize_s"] = time.perf_counter() - t
    _finish(out, cfg, timings, log)
    return len(failures)
