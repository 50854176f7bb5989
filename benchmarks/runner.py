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
import signal
import sys
import threading
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from benchmarks.datasets import SHORT, dataset_spec, generate_dataset, load_dataset, verify_dataset
from benchmarks.io import (
    NUMBER,
    BenchmarkFileError,
    atomic_savez,
    atomic_write_json,
    config_hash,
    read_json,
)
from benchmarks.train import LEARNING_RATES, TrainConfig, save_curve, train_policy

__all__ = [
    "CellConfig",
    "RunInterrupted",
    "RunLockedError",
    "SuiteConfig",
    "cell_configs",
    "ensure_data",
    "output_lock",
    "run_cells",
    "run_suite",
]

METHODS = ("expert", "rmpfusion", "mlp", "mlp-large")
ENVS = ("rmp_envs/2d1level-v0", "rmp_envs/2d2level-v0", "rmp_envs/FrankaObstacle-v0")


@dataclass(frozen=True)
class SuiteConfig:
    """What ``rmp-bench run`` runs.

    Attributes:
        suite: ``"paper"`` (the paper protocol) or ``"quick"`` (every size shrunk: a smoke run).
        envs: Env ids or short names.
        methods: Subset of ``expert, rmpfusion, mlp, mlp-large``.
        seeds: Train seeds (default 0 1 2; the quick suite: 0).
        out: Results directory (leaderboard, cells, plots).
        data_dir: Dataset directory; default ``data`` for the paper suite, ``OUT/data`` for quick.
        workers: Local worker processes for independent cells (backend local; 0: one per CPU, at most the number of cells); with backend ray and no address, the CPUs of the local Ray instance (0 or 1: all).
        plots: Whether to draw the plots at the end.
        backend: Where cells run: local (processes, see workers) or ray (Ray tasks; needs the ray extra).
        address: Ray cluster address for backend ray (auto, HOST:6379 or ray://HOST:10001); unset: start a local Ray instance.
    """

    suite: str = "paper"
    envs: tuple[str, ...] = ENVS
    methods: tuple[str, ...] = METHODS
    seeds: tuple[int, ...] | None = None
    out: str = "results"
    data_dir: str | None = None
    workers: int = 0
    plots: bool = True
    backend: str = "local"
    address: str | None = None

    def resolved_workers(self, n_cells: int) -> int:
        if self.workers > 0 or self.backend == "ray":
            return self.workers
        return max(1, min(os.cpu_count() or 1, n_cells))

    def resolved_seeds(self) -> tuple[int, ...]:
        if self.seeds is not None:
            return tuple(self.seeds)
        return (0, 1, 2) if self.suite == "paper" else (0,)

    def resolved_data_dir(self) -> Path:
        if self.data_dir is not None:
            return Path(self.data_dir)
        return Path("data") if self.suite == "paper" else Path(self.out) / "data"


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

    @property
    def short(self) -> str:
        return SHORT[self.env_id]


def _train_config(
    env_id: str, method: str, seed: int, suite: str
) -> tuple[TrainConfig | None, tuple[int, ...], str]:
    if method == "expert":
        return None, (), "fixed expert (no training)"
    quick = suite == "quick"
    lr = LEARNING_RATES[method]
    if "Franka" in env_id:
        its, snaps = (1500, (0, 300, 1200)) if not quick else (30, (0, 30))
        cfg = TrainConfig(
            method,
            env_id,
            seed,
            its,
            optimizer="adam",
            lr=lr,
            snapshots=snaps,
            eval_every=50 if not quick else 10,
        )
        return (
            cfg,
            snaps,
            f"snapshots {list(snaps)} (learner-{'/'.join(map(str, snaps))}); the last is the converged one",
        )
    its = 20_000 if not quick else 300
    stages = (0, 2_000, its) if not quick else (0, its)
    cfg = TrainConfig(
        method,
        env_id,
        seed,
        its,
        optimizer="rmsprop",
        lr=lr,
        snapshots=stages if method == "rmpfusion" else (),
        eval_every=500 if not quick else 50,
    )
    return cfg, stages if method == "rmpfusion" else (), f"last iteration ({its})"


def cell_configs(cfg: SuiteConfig, shas: dict[str, dict]) -> list[CellConfig]:
    from policies.registry import canonical_env_id

    cells = []
    for e in cfg.envs:
        env_id = canonical_env_id(e)
        for m in cfg.methods:
            if m not in METHODS:
                raise ValueError(f"unknown method {m!r}; valid methods: {list(METHODS)}")
            seeds = cfg.resolved_seeds() if m != "expert" else cfg.resolved_seeds()[:1]
            for s in seeds:
                tc, stages, rule = _train_config(env_id, m, s, cfg.suite)
                horizon = 0 if cfg.suite == "paper" else (150 if "Franka" in env_id else 1500)
                cells.append(
                    CellConfig(env_id, m, s, cfg.suite, tc, stages, rule, shas[env_id], horizon)
                )
    return cells


def ensure_data(env_ids, data_dir: Path, size: str, log=print) -> dict[str, dict]:
    """Generate missing datasets, verify existing ones; return their sha256 per env and split."""
    from policies.registry import canonical_env_id

    shas = {}
    for e in env_ids:
        env_id = canonical_env_id(e)
        shas[env_id] = {}
        for split in ("train", "test"):
            try:
                digest = verify_dataset(env_id, split, data_dir)
                mpath = data_dir / SHORT[env_id] / "manifest.json"
                manifest = read_json(mpath, "a dataset manifest", keys={"files": dict})
                entry = manifest["files"].get(f"{split}.npz")
                if not isinstance(entry, dict) or not isinstance(entry.get("spec"), dict):
                    raise BenchmarkFileError(
                        f"{mpath}: has no generator spec of {split}.npz; regenerate the dataset "
                        f"with `rmp-bench data generate --env {SHORT[env_id]}`"
                    )
                want = asdict(dataset_spec(env_id, split, size))
                got = entry["spec"]
                if got != want:
                    raise RuntimeError(
                        f"{data_dir}/{SHORT[env_id]}/{split}.npz was generated with {got}, but the "
                        f"{size} suite needs {want}; use another --data-dir or regenerate"
                    )
            except FileNotFoundError:
                t0 = time.perf_counter()
                digest = generate_dataset(env_id, split, data_dir, size).sha256
                log(f"[data] generated {SHORT[env_id]}/{split} in {time.perf_counter() - t0:.1f} s")
            shas[env_id][split] = digest
    return shas


def cell_dir(out: Path, cell: CellConfig) -> Path:
    return out / "cells" / f"{cell.short}__{cell.method}__s{cell.seed}__{config_hash(cell)[:8]}"


def _row_base(cell: CellConfig, policy, data_dir: Path) -> dict:
    from benchmarks.provenance import provenance

    prov = provenance(cell.dataset_sha256.get("train"))
    row = {
        "env": cell.short,
        "method": cell.method,
        "seed": cell.seed,
        "n_params": policy.n_params,
        "checkpoint_rule": cell.checkpoint_rule,
        "eval_seeds": "test split (seed 2000)",
        "dataset": f"{data_dir}/{cell.short}",
        "config_hash": config_hash(cell),
        "train_iterations": cell.train.iterations if cell.train else 0,
        "dataset_sha256": f"train:{cell.dataset_sha256.get('train')} test:{cell.dataset_sha256.get('test')}",
    }
    row.update({k: v for k, v in prov.items() if k != "dataset_sha256"})
    return row


def run_cell(cell: CellConfig, out: str, data_dir: str, stage: str = "all") -> str:
    """Train and/or evaluate one cell; returns its directory. Skips finished work."""
    from benchmarks.evaluate import evaluate_policy, franka_tasks
    from policies import make_policy
    from policies.base import BasePolicy

    torch.set_num_threads(1)
    out_p, data_p = Path(out), Path(data_dir)
    d = cell_dir(out_p, cell)
    d.mkdir(parents=True, exist_ok=True)
    atomic_write_json(d / "config.json", asdict(cell))
    ckpt = d / "policy.pt"
    train_seconds = 0.0
    test = load_dataset(cell.env_id, "test", data_p)
    if cell.train is not None and not ckpt.exists() and stage in ("all", "train"):
        train = load_dataset(cell.env_id, "train", data_p)
        policy = make_policy(cell.method, cell.env_id, seed=cell.seed)
        res = train_policy(cell.train, policy, train, test)
        for it, sd in res.snapshots.items():
            torch.save(sd, d / f"snapshot_{it}.pt")
        save_curve(d / "curve.csv", res.curve)
        atomic_write_json(d / "train.json", {"train_seconds": res.seconds})
        policy.save(ckpt)
    if stage == "train" or (d / "row.json").exists():
        return str(d)
    if cell.train is not None and not ckpt.exists():
        raise FileNotFoundError(f"{d}: no checkpoint; run `rmp-bench train` first")
    if (d / "train.json").exists():
        train_seconds = read_json(
            d / "train.json", "a cell's train.json", keys={"train_seconds": NUMBER}
        )["train_seconds"]
    expert = make_policy("expert", cell.env_id).double()
    policy = expert if cell.train is None else BasePolicy.load(ckpt)
    base = _row_base(cell, policy, data_p)
    arrays: dict[str, np.ndarray] = {}
    ep = test.episodes()
    arrays["goal"], arrays["obstacles"] = ep["goal"], ep["obstacles"]
    is_franka = "Franka" in cell.env_id
    rows = []
    snaps = cell.stages if is_franka else ()
    if is_franka and cell.train is not None:
        from rmp_envs.franka.rollout import rollout

        tasks = franka_tasks(ep)
        expert_roll = rollout(
            expert,
            tasks,
            n_obstacles=ep["obstacles"].shape[1],
            max_steps=cell.eval_max_steps or 500,
        )
        for it in snaps:
            policy.load_state_dict(torch.load(d / f"snapshot_{it}.pt", weights_only=True))
            r, a = evaluate_policy(
                policy, expert, test, expert_rollout=expert_roll, max_steps=cell.eval_max_steps
            )
            rows.append({**base, **r, "snapshot": it, "train_seconds": train_seconds})
            for k, v in a.items():
                arrays[f"stage_{it}_{k}"] = v
            if it == snaps[-1]:
                arrays.update(a)
    else:
        r, a = evaluate_policy(policy, expert, test, max_steps=cell.eval_max_steps)
        arrays.update(a)
        rows.append(
            {
                **base,
                **r,
                "snapshot": cell.train.iterations if cell.train else "",
                "train_seconds": train_seconds,
            }
        )
        if cell.method == "rmpfusion" and cell.stages:
            arrays[f"stage_{cell.stages[-1]}_V"] = a["V"]  # the last stage is the final policy
            arrays[f"stage_{cell.stages[-1]}_length"] = a["length"]
            for it in cell.stages[:-1]:
                policy.load_state_dict(torch.load(d / f"snapshot_{it}.pt", weights_only=True))
                _, a = evaluate_policy(policy, expert, test, max_steps=cell.eval_max_steps)
                arrays[f"stage_{it}_V"], arrays[f"stage_{it}_length"] = a["V"], a["length"]
    atomic_savez(d / "rollouts.npz", **arrays)
    for r in rows[:-1]:
        atomic_write_json(d / f"row_s{r['snapshot']}.json", r)
    atomic_write_json(d / "row.json", rows[-1])  # last: marks the cell finished
    return str(d)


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


_PR_SET_PDEATHSIG = 1


def _die_with_parent(parent_pid: int) -> None:
    """Worker initializer: ignore SIGINT (the driver handles Ctrl-C) and die with the driver."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):  # no prctl: the watchdog below still works
            pass

    def watchdog() -> None:
        while True:
            if os.getppid() != parent_pid:  # re-parented: the driver is gone
                os._exit(1)
            time.sleep(0.5)

    if os.getppid() != parent_pid:  # the driver died before the worker started
        os._exit(1)
    threading.Thread(target=watchdog, name="rmp-bench-parent-watchdog", daemon=True).start()


@contextlib.contextmanager
def _worker_pool(workers: int):
    """``submit(fn, *args) -> Future`` on spawned workers that ignore SIGINT and die with the driver.

    On an exception in the block (Ctrl-C included) the workers are killed at once instead of being
    waited for; their cells are simply not finished (every file is written atomically).
    """
    import multiprocessing as mp

    ex = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=mp.get_context("spawn"),
        initializer=_die_with_parent,
        initargs=(os.getpid(),),
    )

    def submit(fn, *args):
        # a worker is spawned inside submit: it inherits an ignored SIGINT from its very start
        # (before its initializer runs); the driver's own handler is back right after
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if _main_thread() else None
        try:
            return ex.submit(fn, *args)
        finally:
            if previous is not None:
                signal.signal(signal.SIGINT, previous)

    try:
        yield submit
    except BaseException:
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if _main_thread() else None
        try:  # a second Ctrl-C must not cut the cleanup short
            procs = list((getattr(ex, "_processes", None) or {}).values())
            for p in procs:
                with contextlib.suppress(OSError, ValueError):
                    p.kill()
            ex.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                with contextlib.suppress(OSError, ValueError, AssertionError):
                    p.join(timeout=2)
        finally:
            if previous is not None:
                signal.signal(signal.SIGINT, previous)
        raise
    else:
        ex.shutdown(wait=True)


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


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
    ``backend="ray"``: as Ray tasks (:func:`benchmarks.backends.run_cells_ray`) on the cluster at
    ``address``, or on a local Ray instance of ``workers`` CPUs (all CPUs if ``workers <= 1``).
    """
    from benchmarks.backends import BACKENDS

    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; valid backends: {list(BACKENDS)}")
    if address is not None and backend != "ray":
        raise ValueError(f"address={address!r} needs backend='ray' (--backend ray --address ...)")
    failures = []
    todo = [
        c
        for c in cells
        if not (cell_dir(out, c) / ("policy.pt" if stage == "train" else "row.json")).exists()
        and not (stage == "train" and c.train is None)
    ]
    done = len(cells) - len(todo)
    if done:
        log(f"[run] {done} of {len(cells)} cells already finished; skipping them")
    bar = _progress(len(todo), "cells")
    t0 = time.perf_counter()
    if backend == "ray" and todo:
        from benchmarks.backends import run_cells_ray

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
    elif workers <= 1:
        for c in todo:
            try:
                run_cell(c, str(out), str(data_dir), stage)
            except KeyboardInterrupt:
                raise
            except Exception:
                failures.append((c, traceback.format_exc()))
                log(f"[run] cell {c.short}/{c.method}/s{c.seed} FAILED:\n{failures[-1][1]}")
            bar(c)
    else:
        with _worker_pool(workers) as submit:
            futs = {submit(run_cell, c, str(out), str(data_dir), stage): c for c in todo}
            for f in as_completed(futs):
                c = futs[f]
                try:
                    f.result()
                except Exception:
                    failures.append((c, traceback.format_exc()))
                    log(f"[run] cell {c.short}/{c.method}/s{c.seed} FAILED:\n{failures[-1][1]}")
                bar(c)
    log(f"[run] {len(todo)} cells in {time.perf_counter() - t0:.1f} s, {len(failures)} failed")
    return failures


_OPEN_BARS: list = []  # tqdm bars of run_cells not yet closed (closed before an interrupt message)


def _close_bars() -> None:
    while _OPEN_BARS:
        _OPEN_BARS.pop().close()


def _progress(total: int, unit: str):
    try:
        from tqdm import tqdm
    except ImportError:  # the benchmark extra is optional
        count = [0]
        t0 = time.perf_counter()

        def step(c):
            count[0] += 1
            el = time.perf_counter() - t0
            eta = el / count[0] * (total - count[0])
            print(
                f"[{count[0]}/{total} {unit}] {c.short}/{c.method}/s{c.seed} elapsed {el:.0f}s ETA {eta:.0f}s",
                flush=True,
            )

        return step
    bar = tqdm(total=total, unit=unit, dynamic_ncols=True)
    _OPEN_BARS.append(bar)

    def step(c):
        bar.set_postfix_str(f"{c.short}/{c.method}/s{c.seed}")
        bar.update(1)
        if bar.n == total:
            _close_bars()

    return step


def write_results(out: Path, log=print, plots: bool = True) -> Path:
    from benchmarks.finetune import collect_finetune_rows
    from benchmarks.leaderboard import collect_rows, write_leaderboard

    rows = collect_rows(out) + collect_finetune_rows(out)
    path = write_leaderboard(rows, out / "leaderboard.csv")
    log(f"[leaderboard] {len(rows)} rows -> {path}")
    if plots:
        try:
            from benchmarks.plots import plot_all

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


def _run_suite(cfg: SuiteConfig, log=print) -> int:
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    data_dir = cfg.resolved_data_dir()
    timings = {}
    t = time.perf_counter()
    size = "paper" if cfg.suite == "paper" else "quick"
    shas = ensure_data(cfg.envs, data_dir, size, log)
    timings["data_s"] = time.perf_counter() - t
    cells = cell_configs(cfg, shas)
    atomic_write_json(
        out / "suite.json", {"suite": asdict(cfg), "cells": [config_hash(c) for c in cells]}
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
    if any("Franka" in e for e in cfg.envs):
        from benchmarks.generalize import run_generalization

        t = time.perf_counter()
        quick = cfg.suite == "quick"
        run_generalization(
            out, n_tasks=3 if quick else 20, max_steps=150 if quick else 500, log=log
        )
        timings["generalize_s"] = time.perf_counter() - t
    t = time.perf_counter()
    write_results(out, log, cfg.plots)
    timings["leaderboard_plots_s"] = time.perf_counter() - t
    atomic_write_json(out / "timings.json", timings)
    log("[run] wall time per stage: " + ", ".join(f"{k}={v:.1f}" for k, v in timings.items()))
    return len(failures)
