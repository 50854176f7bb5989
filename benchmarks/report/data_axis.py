"""The data axis: test loss and collision rate against the number of training scenes.

The rows of ``rmp-bench run --scenes N`` (the same number of trajectories and samples spread over
``N`` scenes, :func:`benchmarks.protocol.datasets.scenes_spec`) carry ``N`` in their ``scenes`` column;
cells of different ``N`` have different hashes, so the runs of a sweep share one ``--out``
directory, and :func:`benchmarks.report.plots.plot_all` draws ``<env>_scenes.png`` once an env's rows
hold two or more scene counts. The committed sweep (2d2level; rmpfusion, mlp, mlp-ego; 3 seeds)::

    for n in 20 50 200; do
        rmp-bench run --env 2d2level --method rmpfusion mlp mlp-ego --seeds 0 1 2 \\
            --scenes $n --out results/scenes
    done
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["SWEEP_METRICS", "plot_scenes", "scene_counts", "scenes_table"]

SWEEP_METRICS = (
    ("batch_loss", "test batch loss (MSE)", True),
    ("collision_rate", "collision rate", False),
)
"""``(column, axis label, log scale)`` of the panels of :func:`plot_scenes`."""


def _f(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def scene_counts(rows: Sequence[Mapping[str, Any]]) -> list[int]:
    """The distinct ``scenes`` values of ``rows`` (sorted; rows without one are skipped)."""
    return sorted({int(_f(r["scenes"])) for r in rows if math.isfinite(_f(r.get("scenes")))})


def scenes_table(
    rows: Sequence[Mapping[str, Any]], metric: str
) -> dict[str, dict[int, list[float]]]:
    """``method -> scenes -> [metric of every seed]`` of the trained rows (fixed methods skipped:
    they see no training data)."""
    out: dict[str, dict[int, list[float]]] = {}
    for r in rows:
        n, v = _f(r.get("scenes")), _f(r.get(metric))
        if not math.isfinite(n) or not math.isfinite(v) or not _f(r.get("train_iterations")) > 0:
            continue
        out.setdefault(str(r["method"]), {}).setdefault(int(n), []).append(v)
    return out


def plot_scenes(
    path: str | os.PathLike, rows: Sequence[Mapping[str, Any]], title: str = ""
) -> Path:
    """Test batch loss (log) and collision rate against training scenes (log x), one line per
    method: mean over seeds with the seeds' range as error bars.

    Args:
        path: Target PNG.
        rows: Leaderboard rows of one env (and no ``env_kwargs``), several scene counts.
        title: Figure title.
    """
    from matplotlib.ticker import NullLocator

    from benchmarks.report.figures import _new_figure, _save

    counts = scene_counts(rows)
    fig, axes = _new_figure(ncols=len(SWEEP_METRICS), size=(10.0, 4.0))
    for ax, (metric, label, log) in zip(axes[0], SWEEP_METRICS, strict=True):
        for k, (method, by_n) in enumerate(sorted(scenes_table(rows, metric).items())):
            ns = sorted(by_n)
            v = [np.asarray(by_n[n]) for n in ns]
            mean = np.array([x.mean() for x in v])
            lo, hi = np.array([x.min() for x in v]), np.array([x.max() for x in v])
            err = np.stack([mean - lo, hi - mean])
            ax.errorbar(ns, mean, yerr=err, marker="o", capsize=3, color=f"C{k % 10}", label=method)
        ax.set_xscale("log")
        ax.set_xticks(counts, [str(n) for n in counts])
        ax.xaxis.set_minor_locator(NullLocator())
        if log:
            ax.set_yscale("log")
        ax.set_xlabel("training scenes (same samples)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, which="both")
    if axes[0, 0].get_legend_handles_labels()[0]:
        axes[0, 0].legend(fontsize="small")
    fig.suptitle(title)
    return _save(fig, path)
