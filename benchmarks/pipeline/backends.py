"""Execution backends of the benchmark: where the independent cells of ``rmp-bench run`` run.

- ``local`` (default, :func:`run_cells_local`): the driver process (``--workers 1``) or
  ``--workers N`` spawned local processes that ignore SIGINT (the driver handles Ctrl-C and kills
  them at once) and die with the driver (``prctl(PR_SET_PDEATHSIG)`` and a watchdog thread).
- ``ray`` (:func:`run_cells_ray`): one Ray task per cell on an existing Ray cluster
  (``--backend ray --address ADDR``, ``ADDR`` e.g. ``auto`` or ``ray://head:10001``) or, without an
  address, on a local Ray instance started for the run and shut down after it. Needs the ``ray``
  extra (``pip install "rmp-envs[ray]"``).

The Ray backend needs **no shared file system**: the driver ships each task the files of its env's
dataset (``DATA/<env>/{train,test}.npz, manifest.json``; put once per env into Ray's object store)
and whatever the cell's directory already holds (e.g. a checkpoint from ``rmp-bench train``); the
task runs :func:`benchmarks.pipeline.runner.run_cell` in a task-local temporary directory and returns the
cell directory's files as bytes, which the driver writes atomically into
``OUT/cells/<same directory name>/`` (``row.json`` last: it marks the cell finished). The one path a
row holds (``dataset``, ``DATA/<env>``) is rewritten to the driver's data directory, so a cell's
files are the same whichever backend ran it, except for the timing and provenance-time fields
(``timestamp``, ``train_seconds``, ``eval_seconds``; ``git_commit``/``platform`` of the node that
ran it). Every node must have the same ``rmp-envs`` installed (same Python environment, or
``runtime_env``).

A failing cell is reported (its traceback, from the task) and the others go on; files a failed
cell did produce (e.g. a checkpoint whose evaluation failed) are still written, as the local
backend leaves them on disk. Rerunning skips finished cells.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from benchmarks.io import atomic_write_bytes
from benchmarks.pipeline import cell as _cell

__all__ = ["BACKENDS", "finished", "import_ray", "run_cells_local", "run_cells_ray"]

BACKENDS = ("local", "ray")

_DATA_FILES = ("train.npz", "test.npz", "manifest.json")


def import_ray():
    """Import ray or raise an ImportError that says how to install it."""
    try:
        import ray
    except ImportError as e:
        raise ImportError(
            'the ray backend needs Ray: pip install "rmp-envs[ray]" (or pip install "ray[default]"); '
            "or run with --backend local --workers N"
        ) from e
    return ray


def _read_files(directory: Path, names: Sequence[str] | None = None) -> dict[str, bytes]:
    """Plain files of ``directory`` (only ``names`` if given; hidden temporaries skipped) as bytes."""
    if not directory.is_dir():
        return {}
    if names is not None:
        return {n: (directory / n).read_bytes() for n in names if (directory / n).is_file()}
    return {
        p.name: p.read_bytes()
        for p in sorted(directory.iterdir())
        if p.is_file() and not p.name.startswith(".")
    }


def _write_order(name: str) -> tuple[int, str]:
    # row.json marks a cell finished: write it after everything else (row_s*.json just before).
    return (2 if name == "row.json" else 1 if name.startswith("row") else 0, name)


def _cell_task(
    cell,
    stage: str,
    data_files: dict[str, bytes],
    cell_files: dict[str, bytes],
    driver_data_dir: str,
    registrations: dict | None = None,
    fn: Callable[..., Any] | None = None,
    task_files: dict[str, bytes] | None = None,
) -> dict[str, Any]:
    """Body of one Ray task: run ``cell`` in a temporary directory, return its files as bytes.

    The task root holds ``data/<env>/`` (the dataset), ``task_files`` (the cell's
    ``task_inputs``, paths relative to the root, e.g. a BC checkpoint) and ``out/`` (the cell's
    directory with ``cell_files``); the cell runs as ``cell.for_task(root)`` with ``fn`` (default
    :func:`benchmarks.pipeline.cell.run_cell`) and its files come back with the driver's paths
    (``cell.driver_files``).

    Returns:
        ``{"ok": bool, "error": traceback | None, "files": name -> bytes, "host": str,
        "seconds": float}``; never raises for an error of the cell itself.
    """
    from benchmarks.protocol.methods import import_registrations

    import_registrations(registrations or {})
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="rmp-bench-cell-") as tmp:
        root = Path(tmp)
        data, out = root / "data", root / "out"
        for name, blob in data_files.items():
            p = data / cell.short / name
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(blob)
        for rel, blob in (task_files or {}).items():
            p = root / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(blob)
        task_cell = cell.for_task(root)
        d = task_cell.directory(out)
        d.mkdir(parents=True, exist_ok=True)
        for name, blob in cell_files.items():
            (d / name).write_bytes(blob)
        error = None
        try:
            (fn or _cell.run_cell)(task_cell, str(out), str(data), stage)
        except Exception:
            error = traceback.format_exc()
        files = _read_files(d)
    return {
        "ok": error is None,
        "error": error,
        "files": cell.driver_files(files, root, driver_data_dir),
        "host": socket.gethostname(),
        "seconds": time.perf_counter() - t0,
    }


def finished(out: Path, cell, stage: str) -> bool:
    """Whether ``cell`` has finished ``stage`` (``row.json``; ``policy.pt`` for ``"train"``)."""
    if stage == "train" and getattr(cell, "train", None) is None:
        return True
    return (cell.directory(out) / ("policy.pt" if stage == "train" else "row.json")).exists()


def run_cells_ray(
    cells: Sequence,
    out: str | Path,
    data_dir: str | Path,
    stage: str = "all",
    *,
    address: str | None = None,
    num_cpus_per_task: float = 1,
    num_cpus: int | None = None,
    runtime_env: dict | None = None,
    log: Callable[[str], Any] = print,
    on_done: Callable[[Any], Any] | None = None,
    fn: Callable[..., Any] | None = None,
) -> list[tuple[Any, str]]:
    """Run benchmark cells as Ray tasks; write their files into their directories under ``out``.

    Args:
        cells: :class:`benchmarks.pipeline.runner.CellConfig` list (or fine-tuning cells: anything with
            ``short``, ``label``, ``seed``, ``method``, ``directory(out)``, ``task_inputs(out)``,
            ``for_task(root)`` and ``driver_files(files, root, data_dir)``); finished ones
            (``row.json``, or ``policy.pt`` for ``stage="train"``) are skipped.
        out: Results directory on the driver.
        data_dir: Dataset directory on the driver (its files are shipped to the tasks).
        stage: ``"all"`` (train + evaluate) or ``"train"``.
        address: Address of an existing Ray cluster (``"auto"``, ``"HOST:6379"``,
            ``"ray://HOST:10001"``); ``None`` starts a local instance for this call (shut down at
            the end). If Ray is already initialised in this process, that instance is used as is.
        num_cpus_per_task: CPUs Ray reserves per cell (cells use one torch thread).
        num_cpus: CPUs of the local instance (``None``: all); ignored with ``address``.
        runtime_env: Passed to ``ray.init`` (e.g. ``{"py_modules": [...]}`` on a cluster whose
            nodes lack ``rmp-envs``).
        log: Progress and failure messages.
        on_done: Called with each cell when its task has returned (a progress bar); without it,
            a count / ETA line per cell is logged.
        fn: ``fn(cell, out, data_dir, stage)`` runs one cell in the task (a module-level
            function): :func:`benchmarks.pipeline.cell.run_cell` by default.

    Returns:
        The failures ``[(cell, traceback)]``; the other cells' files are written.

    Raises:
        ImportError: Ray is not installed (the message says how to install it).
    """
    from benchmarks.protocol.methods import export_registrations

    ray = import_ray()
    out, data_dir = Path(out), Path(data_dir)
    todo = [c for c in cells if not finished(out, c, stage)]
    if not todo:
        return []
    started = False
    if not ray.is_initialized():
        kw: dict[str, Any] = {"logging_level": "WARNING", "runtime_env": runtime_env}
        if address is not None:
            ray.init(address=address, **kw)
        else:
            ray.init(num_cpus=num_cpus, include_dashboard=False, **kw)
        started = True
    failures: list[tuple[Any, str]] = []
    try:
        res = ray.cluster_resources()
        log(
            f"[ray] {len(todo)} cells on {int(res.get('CPU', 0))} CPUs "
            f"({len([n for n in ray.nodes() if n.get('Alive')])} nodes)"
        )
        task = ray.remote(_cell_task).options(num_cpus=num_cpus_per_task, max_retries=1)
        data_refs: dict[str, Any] = {}
        futs: dict[Any, Any] = {}
        for c in todo:
            if c.short not in data_refs:  # once per env into the object store
                data_refs[c.short] = ray.put(_read_files(data_dir / c.short, _DATA_FILES))
            existing = _read_files(c.directory(out))
            regs = export_registrations([c.method])
            inputs = c.task_inputs(out)
            futs[
                task.remote(c, stage, data_refs[c.short], existing, str(data_dir), regs, fn, inputs)
            ] = c
        t0, n_done, total = time.perf_counter(), 0, len(futs)
        pending = list(futs)
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                ref = ready[0]
                c = futs[ref]
                name = f"{c.short}/{c.label}/s{c.seed}"
                try:
                    result = ray.get(ref)
                except Exception:  # the worker died (OOM, node lost): the task could not report
                    result = {
                        "ok": False,
                        "error": traceback.format_exc(),
                        "files": {},
                        "host": "?",
                    }
                d = c.directory(out)
                for fname in sorted(result["files"], key=_write_order):
                    atomic_write_bytes(d / fname, result["files"][fname])
                n_done += 1
                el = time.perf_counter() - t0
                eta = el / n_done * (total - n_done)
                if on_done is not None:
                    on_done(c)
                if result["ok"] and on_done is None:
                    log(
                        f"[ray {n_done}/{total}] {name} done on {result['host']} "
                        f"({result['seconds']:.0f} s) elapsed {el:.0f} s ETA {eta:.0f} s"
                    )
                elif not result["ok"]:
                    failures.append((c, result["error"]))
                    log(
                        f"[ray {n_done}/{total}] cell {name} FAILED on {result['host']}:\n{result['error']}"
                    )
        except BaseException:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
    finally:
        if started:
            ray.shutdown()
    return failures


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


def _worker(cell, out: str, data_dir: str, stage: str, registrations: dict, fn=None):
    """A spawned worker: re-register the driver's outside methods, run the cell."""
    from benchmarks.protocol.methods import import_registrations

    import_registrations(registrations)
    return (fn or _cell.run_cell)(cell, out, data_dir, stage)


def run_cells_local(
    cells: Sequence,
    out: str | Path,
    data_dir: str | Path,
    stage: str = "all",
    *,
    workers: int = 1,
    log: Callable[[str], Any] = print,
    on_done: Callable[[Any], Any] | None = None,
    fn: Callable[..., Any] | None = None,
) -> list[tuple[Any, str]]:
    """Run cells in this process (``workers <= 1``) or in ``workers`` spawned processes.

    ``fn(cell, out, data_dir, stage)`` runs one cell (a module-level function, so it pickles to the
    workers): :func:`benchmarks.pipeline.cell.run_cell` by default; fine-tuning passes its own stage.

    Returns:
        The failures ``[(cell, traceback)]``; a failing cell is logged and the others go on.
    """
    from concurrent.futures import as_completed

    failures: list[tuple[Any, str]] = []

    def done(c, error: str | None) -> None:
        if error is not None:
            failures.append((c, error))
            log(f"[run] cell {c.short}/{c.label}/s{c.seed} FAILED:\n{error}")
        if on_done is not None:
            on_done(c)

    if workers <= 1:
        for c in cells:
            try:
                (fn or _cell.run_cell)(c, str(out), str(data_dir), stage)
                done(c, None)
            except KeyboardInterrupt:
                raise
            except Exception:
                done(c, traceback.format_exc())
        return failures
    from benchmarks.protocol.methods import export_registrations

    regs = export_registrations({c.method for c in cells})
    with _worker_pool(workers) as submit:
        futs = {submit(_worker, c, str(out), str(data_dir), stage, regs, fn): c for c in cells}
        for f in as_completed(futs):
            try:
                f.result()
                done(futs[f], None)
            except Exception:
                done(futs[f], traceback.format_exc())
    return failures
