"""Ctrl-C, SIGKILL of the driver and concurrent runs of ``rmp-bench run`` (subprocess-based).

A driver script wraps :func:`benchmarks.pipeline.cell.run_cell` so that the ``mlp`` cell sleeps (the spawned
workers re-import the driver script as ``__mp_main__``, so they run the same wrapper); the
``expert`` cell finishes at once. Processes are inspected through ``/proc`` (Linux only).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from benchmarks.cli import main
from benchmarks.pipeline.runner import RunLockedError, output_lock
from benchmarks.protocol.datasets import generate_dataset

pytestmark = pytest.mark.skipif(
    not sys.platform.startswith("linux"), reason="uses /proc, fcntl and signals of Linux"
)

torch.set_num_threads(1)

REPO = Path(__file__).resolve().parents[1]

DRIVER = """
import functools, os, sys, time
from benchmarks.pipeline import cell as runner

_real = runner.run_cell


@functools.wraps(_real)  # same module and name: the function pickles to the workers by reference
def run_cell(cell, *args, **kwargs):
    if cell.method == "mlp":
        time.sleep(float(os.environ["SLOW_CELL_S"]))
    return _real(cell, *args, **kwargs)


runner.run_cell = run_cell
if __name__ == "__main__":
    from benchmarks.cli import main

    sys.exit(main())
"""


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    for split in ("train", "test"):
        generate_dataset("2d1level", split, d, size="quick")
    return d


def _run_args(out: Path, data_dir: Path, *extra: str) -> list[str]:
    return [
        "run", "--suite", "quick", "--env", "2d1level", "--method", "expert", "mlp", "--seeds", "0",
        "--out", str(out), "--data-dir", str(data_dir), "--no-plots", *extra,
    ]  # fmt: skip


def _default_sigint() -> None:  # the shell may start us with SIGINT ignored; a terminal does not
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(tmp_path: Path, out: Path, data_dir: Path) -> subprocess.Popen:
    """The slow run in its own process group, with 2 workers; returns once the expert cell is done."""
    script = tmp_path / "slow_driver.py"
    script.write_text(DRIVER)
    env = {**os.environ, "PYTHONPATH": str(REPO), "SLOW_CELL_S": "120"}
    env.pop("RMP_BENCH_TRACEBACK", None)
    proc = subprocess.Popen(
        [sys.executable, str(script), *_run_args(out, data_dir, "--workers", "2")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        start_new_session=True,
        preexec_fn=_default_sigint,
    )
    deadline = time.monotonic() + 120
    while not list(out.glob("cells/2d1level__expert__*/row.json")):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise AssertionError(f"the run did not get going: {proc.communicate()}")
        time.sleep(0.2)
    return proc


def _stat(pid: int) -> tuple[str, int] | None:
    """(state, ppid) of a process from /proc, None if it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    fields = text.rsplit(")", 1)[1].split()
    return fields[0], int(fields[1])


def _descendants(pid: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for p in Path("/proc").iterdir():
        if p.name.isdigit() and (st := _stat(int(p.name))) is not None:
            children.setdefault(st[1], []).append(int(p.name))
    out, todo = set(), [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.add(c)
            todo.append(c)
    return out


def _alive(pids: set[int]) -> set[int]:
    return {p for p in pids if (st := _stat(p)) is not None and st[0] != "Z"}  # zombies are dead


def _wait_gone(pids: set[int], seconds: float = 10.0) -> set[int]:
    deadline = time.monotonic() + seconds
    while _alive(pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    return _alive(pids)


def _workers(pid: int) -> set[int]:
    return {
        p for p in _descendants(pid) if b"spawn_main" in Path(f"/proc/{p}/cmdline").read_bytes()
    }


def test_ctrl_c_stops_within_seconds_with_one_line_and_resumes(tmp_path, data_dir):
    out = tmp_path / "out"
    proc = _start(tmp_path, out, data_dir)
    kids = _descendants(proc.pid)
    assert len(_workers(proc.pid)) == 2
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does: the whole group
    stdout, stderr = proc.communicate(timeout=20)  # the slow cell would take 120 s
    assert proc.returncode == 130
    assert "Traceback" not in stderr + stdout and "KeyboardInterrupt" not in stderr + stdout
    message = (
        f"rmp-bench run: interrupted: 1 of 2 cells finished (1 in this run, kept in {out}/cells); "
        "the cells in progress were stopped. Rerun the same command to resume: finished cells "
        "are skipped"
    )
    assert [line for line in stderr.splitlines() if "interrupted" in line] == [message]
    assert stderr.splitlines()[-1] == message  # the last word, below the closed progress bar
    assert _wait_gone(kids) == set()  # workers and multiprocessing's resource tracker
    assert not list(out.glob("cells/2d1level__mlp__*/row.json"))
    # resume: the finished cell is skipped, the stopped one runs (here without the slow wrapper)
    assert main(_run_args(out, data_dir, "--workers", "1")) == 0
    assert len(list(out.glob("cells/*/row.json"))) == 2


@pytest.mark.parametrize("delay", [0.3, 1.0, 2.0, 3.5])
def test_ctrl_c_at_any_moment_is_one_line_and_exit_130(tmp_path, delay):
    """Ctrl-C while Python imports, tyro parses, torch loads or the data stage runs: exit 130 and
    ONE line on stderr (besides a progress bar), no traceback."""
    out = tmp_path / "out"
    args = _run_args(out, out / "data", "--workers", "1")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("RMP_BENCH_TRACEBACK", None)
    proc = subprocess.Popen(
        [sys.executable, "-m", "benchmarks.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        start_new_session=True,
        preexec_fn=_default_sigint,
    )
    time.sleep(delay)
    assert proc.poll() is None, proc.communicate()  # still running: the signal meets it mid-way
    os.killpg(proc.pid, signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, (stdout, stderr)
    assert "Traceback" not in stderr + stdout and "KeyboardInterrupt" not in stderr + stdout
    lines = [ln for ln in stderr.splitlines() if "cells/s" not in ln and ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("rmp-bench run: interrupted: "), stderr


SIGINT_AT_NUMPY_IMPORT = """
import importlib.abc, os, signal, sys


class _SigintAtNumpyImport(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name == "numpy._core":  # the first import of numpy, wherever it comes from
            sys.meta_path.remove(self)
            os.kill(os.getpid(), signal.SIGINT)
        return None


sys.meta_path.insert(0, _SigintAtNumpyImport())
if __name__ == "__main__":
    from benchmarks.cli import main

    sys.exit(main())
"""


def test_ctrl_c_while_numpy_loads_is_not_lost(tmp_path):
    """torch's C extension imports numpy while it loads and drops that import's errors: an interrupt
    that lands there must still end the run (exit 130, one line), not be lost."""
    script = tmp_path / "sigint_at_numpy_import.py"
    script.write_text(SIGINT_AT_NUMPY_IMPORT)
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("RMP_BENCH_TRACEBACK", None)
    proc = subprocess.run(
        [sys.executable, str(script), *_run_args(out, out / "data", "--workers", "1")],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
        preexec_fn=_default_sigint,
    )
    assert proc.returncode == 130, (proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr + proc.stdout
    assert proc.stderr.strip().splitlines() == [
        f"rmp-bench run: interrupted: stopped by Ctrl-C; 0 finished cells are kept in {out}/cells. "
        "Rerun the same command to resume: finished cells are skipped"
    ]
    assert not (out / "data").exists()  # stopped before the data stage


def test_workers_die_with_a_sigkilled_driver(tmp_path, data_dir):
    out = tmp_path / "out"
    proc = _start(tmp_path, out, data_dir)
    workers = _workers(proc.pid)
    assert len(workers) == 2
    proc.kill()  # SIGKILL: the driver cannot clean up
    proc.wait(timeout=10)
    try:
        assert _wait_gone(workers) == set()  # no orphan goes on computing
    finally:
        for pid in _alive(workers):  # (only if the test failed) do not leave them behind
            os.kill(pid, signal.SIGKILL)
        proc.stdout.close()  # the orphans would hold these pipes open
        proc.stderr.close()


def test_second_run_on_the_same_out_is_refused_and_a_dead_run_frees_it(tmp_path, data_dir, capsys):
    out = tmp_path / "out"
    proc = _start(tmp_path, out, data_dir)
    try:
        capsys.readouterr()
        assert main(_run_args(out, data_dir, "--workers", "1")) == 1
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith(
            f"rmp-bench run: error: {out} is in use by another rmp-bench run (pid {proc.pid}: "
        )
        assert err.endswith("); wait for it to finish, stop it, or use another --out\n")
        with (
            pytest.raises(RunLockedError, match="is in use by another rmp-bench run"),
            output_lock(out),
        ):
            pass
    finally:
        proc.kill()
        proc.wait(timeout=10)
        proc.stdout.close()
        proc.stderr.close()
    with output_lock(out), output_lock(out):  # free again (and re-entrant in one process)
        assert (out / ".lock").read_text().startswith(f"pid {os.getpid()}: ")


def test_watchdog_alone_ends_a_worker_whose_parent_died(tmp_path):
    """The fallback where prctl is missing: the watchdog thread notices the re-parenting."""
    worker = (
        "import os, sys, time\n"
        "from benchmarks.pipeline.runner import _die_with_parent\n"
        "sys.platform = 'no-prctl'  # skip PR_SET_PDEATHSIG: only the watchdog is left\n"
        "_die_with_parent(os.getppid())\n"
        "print('ready', flush=True)\n"
        "time.sleep(120)\n"
    )
    parent = (
        "import subprocess, sys, time\n"
        f"p = subprocess.Popen([sys.executable, '-c', {worker!r}])\n"
        "print(p.pid, flush=True)\n"
        "time.sleep(120)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-c", parent], stdout=subprocess.PIPE, text=True, env=env
    )
    child = -1
    try:
        child = int(proc.stdout.readline())
        assert proc.stdout.readline() == "ready\n"
        proc.kill()
        proc.wait(timeout=10)
        assert _wait_gone({child}) == set()
    finally:
        proc.kill()
        if _alive({child}):
            os.kill(child, signal.SIGKILL)
        proc.stdout.close()
