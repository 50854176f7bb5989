"""Record the quick-suite reference rows of ``tests/test_protocol.py`` (re-runnable script).

Runs the two quick suites the tests run (2d1level: expert, rmpfusion, mlp; FrankaObstacle:
expert, mlp, with its generalisation variants) into a temporary directory and writes, next to this
file, ``quick_2d1level_reference.csv`` and ``quick_franka_reference.csv`` (the reference columns
of their leaderboards) and ``quick_2d1level_datasets.json`` (shape, float64 sum and sum of |x| of
every array of the quick 2d1level datasets: the generator's float64 rollouts differ between CPUs
in their last bits, so the test compares these to 1e-9 relative instead of the file checksum).

Usage (from the repository root)::

    MUJOCO_GL=egl python -m tests.data.record_quick_references

Re-record after an intended change of a quick-suite figure, and say so in the commit.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).parent
SUITES = {
    "quick_2d1level_reference.csv": ["--env", "2d1level", "--method", "expert", "rmpfusion", "mlp"],
    "quick_franka_reference.csv": ["--env", "FrankaObstacle", "--method", "expert", "mlp"],
}


def _fingerprints(data: Path) -> dict:
    out = {}
    for split in ("train", "test"):
        with np.load(data / f"{split}.npz", allow_pickle=False) as z:
            out[split] = {
                k: {
                    "shape": list(z[k].shape),
                    "sum": float(z[k].astype(np.float64).sum()),
                    "abs_sum": float(np.abs(z[k].astype(np.float64)).sum()),
                }
                for k in sorted(z.files)
            }
    return out


def main() -> None:
    from benchmarks.cli import main as cli

    for name, sel in SUITES.items():
        columns = list(pd.read_csv(HERE / name, nrows=0).columns)
        with tempfile.TemporaryDirectory() as tmp:
            args = ["run", "--suite", "quick", *sel, "--seeds", "0", "--out", tmp, "--workers", "1"]
            assert cli([*args, "--no-plots"]) == 0
            board = pd.read_csv(Path(tmp) / "leaderboard.csv")
            board[[c for c in columns if c in board]].to_csv(HERE / name, index=False)
            if name.startswith("quick_2d1level"):
                about = json.loads((HERE / "quick_2d1level_datasets.json").read_text())["about"]
                doc = {"about": about, "datasets": _fingerprints(Path(tmp) / "data" / "2d1level")}
                (HERE / "quick_2d1level_datasets.json").write_text(json.dumps(doc, indent=1) + "\n")
        print(f"wrote {HERE / name}")


if __name__ == "__main__":
    main()
