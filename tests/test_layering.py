"""Layering and dependency hygiene, checked by tools (import-linter, deptry) in the test command."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _tool(name: str) -> str:
    exe = Path(sys.executable).with_name(name)
    path = str(exe) if exe.exists() else shutil.which(name)
    if path is None:
        pytest.skip(f"{name} is not installed (pip install 'rmp-envs[dev]')")
    return path


def test_import_contracts_hold():
    """benchmarks -> rmp_envs -> policies, policies.rmp standalone, no sibling import cycles."""
    res = subprocess.run(
        [_tool("lint-imports"), "--config", str(ROOT / "pyproject.toml")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
        timeout=300,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    assert "4 kept, 0 broken" in res.stdout


def test_declared_dependencies_match_imports():
    """deptry: nothing imported but undeclared, nothing declared but unused."""
    res = subprocess.run(
        [_tool("deptry"), "."],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stdout + res.stderr
