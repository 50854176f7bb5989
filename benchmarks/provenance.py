"""Provenance of a benchmark result: code version, data checksum, library versions, time.

:func:`provenance` gives the values of the leaderboard's provenance columns (``package_version``,
``git_commit``, ``dataset_sha256``, ``torch_version``, ``gymnasium_version``, ``mujoco_version``,
``numpy_version``, ``python_version``, ``timestamp``) plus ``platform`` and ``cpu`` (the processor
and the SIMD level torch dispatches to: float32 results differ between CPUs in their last digits,
and training and chaotic rollouts amplify that). It never imports mujoco
(the version comes from the installed distribution's metadata) and never fails: what cannot be
determined is ``"unknown"`` (``"none"`` for a library that is not installed).
"""

from __future__ import annotations

import datetime as _dt
import importlib.metadata as _md
import platform as _platform
import subprocess
import sys
from pathlib import Path

__all__ = ["cpu_description", "git_commit", "library_version", "package_version", "provenance"]

_REPO_DIR = Path(__file__).resolve().parent


def package_version() -> str:
    """Installed version of the ``rmp-envs`` distribution, else ``rmp_envs.__version__``."""
    try:
        return _md.version("rmp-envs")
    except _md.PackageNotFoundError:
        pass
    try:
        import rmp_envs

        return str(rmp_envs.__version__)
    except Exception:  # provenance must not fail
        return "unknown"


def library_version(dist: str, module: str | None = None) -> str:
    """Version of an installed distribution (``"none"`` if it is not installed).

    Falls back to ``module.__version__`` when ``module`` is already imported but has no metadata.
    """
    try:
        return _md.version(dist)
    except _md.PackageNotFoundError:
        mod = sys.modules.get(module or dist)
        version = getattr(mod, "__version__", None)
        return str(version) if version is not None else "none"


def _git(args: list[str], cwd: Path) -> str | None:
    try:
        res = subprocess.run(
            ["git", *args],
            cwd=cwd,
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    if res.returncode != 0:
        return None
    return res.stdout


def git_commit(path: str | Path | None = None) -> str:
    """``git rev-parse HEAD`` of the repository holding ``path`` (default: this package's source).

    Returns:
        The 40-hex commit, with ``"-dirty"`` appended when tracked files have uncommitted changes
        (``git status --porcelain --untracked-files=no`` non-empty); ``"unknown"`` outside a git
        repository or without git.
    """
    cwd = Path(path) if path is not None else _REPO_DIR
    if cwd.is_file():
        cwd = cwd.parent
    head = _git(["rev-parse", "HEAD"], cwd)
    if head is None or not head.strip():
        return "unknown"
    commit = head.strip()
    status = _git(["status", "--porcelain", "--untracked-files=no"], cwd)
    if status is not None and status.strip():
        commit += "-dirty"
    return commit


def cpu_description() -> str:
    """The processor model and torch's CPU capability, e.g. ``"AMD EPYC (torch AVX2)"``.

    The model comes from ``/proc/cpuinfo`` (Linux) or :func:`platform.processor`; the capability
    from ``torch.backends.cpu.get_cpu_capability()`` (the vector kernels torch uses: ``AVX2``,
    ``AVX512``, ``DEFAULT``). Never fails: ``"unknown"`` for what cannot be determined.
    """
    model = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    model = model or _platform.processor() or "unknown"
    try:
        import torch

        capability = torch.backends.cpu.get_cpu_capability()
    except Exception:  # provenance must not fail
        capability = "unknown"
    return f"{model} (torch {capability})"


def provenance(dataset_sha256: str | None = None) -> dict[str, str | None]:
    """Where a result comes from.

    Args:
        dataset_sha256: checksum of the dataset the result was trained/evaluated on (passed through).

    Returns:
        ``{"package_version", "git_commit", "dataset_sha256", "torch_version", "gymnasium_version",
        "mujoco_version", "numpy_version", "python_version", "platform", "cpu", "timestamp"}``; the
        timestamp is UTC ISO 8601 with seconds (``2024-01-31T12:00:00+00:00``).
    """
    return {
        "package_version": package_version(),
        "git_commit": git_commit(),
        "dataset_sha256": dataset_sha256,
        "torch_version": library_version("torch"),
        "gymnasium_version": library_version("gymnasium"),
        "mujoco_version": library_version("mujoco"),
        "numpy_version": library_version("numpy"),
        "python_version": _platform.python_version(),
        "platform": _platform.platform(),
        "cpu": cpu_description(),
        "timestamp": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
