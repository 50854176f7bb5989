"""``rmp-bench`` answers at once: the CLI module and every ``--help`` import no heavy library.

The heavy imports (torch, scipy, stable-baselines3, pandas, matplotlib) happen inside the commands;
checked in a fresh interpreter through ``sys.modules`` (not a time, which depends on the machine).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "scipy", "stable_baselines3", "pandas", "matplotlib", "optuna", "mujoco")
COMMANDS = (
    "run",
    "train",
    "evaluate",
    "data",
    "finetune",
    "generalize",
    "leaderboard",
    "plot",
    "video",
    "tune",
)

PROBE = """
import contextlib, io, json, sys
code = None
if sys.argv[1:]:
    from benchmarks.cli import main
    with contextlib.redirect_stdout(io.StringIO()) as help_text:
        try:
            main(sys.argv[1:])
        except SystemExit as e:
            code = e.code
else:
    import benchmarks.cli  # noqa: F401
    help_text = io.StringIO()
heavy = HEAVY_NAMES
print(json.dumps({"code": code, "help": help_text.getvalue(),
                  "loaded": sorted(m for m in heavy if m in sys.modules)}))
""".replace("HEAVY_NAMES", repr(HEAVY))


def _probe(*args: str) -> dict:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    res = subprocess.run(
        [sys.executable, "-c", PROBE, *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout.splitlines()[-1])


def test_cli_module_imports_no_heavy_library():
    assert _probe()["loaded"] == []


@pytest.mark.parametrize("args", [("--help",), *((c, "--help") for c in COMMANDS)])
def test_help_imports_no_heavy_library(args):
    r = _probe(*args)
    assert r["code"] == 0
    assert r["loaded"] == []
    assert "usage: rmp-bench" in r["help"]
    if args[0] != "--help":
        assert f"usage: rmp-bench {args[0]}" in r["help"]


def test_probe_sees_a_heavy_import():
    """The probe can fail: a command that runs (``leaderboard`` of a missing directory) loads its
    libraries."""
    r = _probe("leaderboard", "--out", str(REPO / "no-such-results-dir"))
    assert r["code"] is None and "torch" in r["loaded"]
