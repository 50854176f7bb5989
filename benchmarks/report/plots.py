"""Figures of the benchmark (the paper's Fig. 3, 4 and 5b) from arrays or from a results directory.

Every function writes one PNG atomically (rendered to a temporary file in the target directory, then
``os.replace``-d) and returns its path. matplotlib is imported lazily (the ``benchmark`` extra:
``pip install "rmp-envs[benchmark]"``). Figures are drawn on the Agg canvas through the object API
(``matplotlib.figure.Figure`` + ``FigureCanvasAgg``): headless, thread-safe, and without switching
the global pyplot backend of a caller's interactive session (which ``matplotlib.use("Agg")`` would).

:func:`plot_all` reads ``OUT/cells/*/{config.json,row.json,curve.csv,rollouts.npz}`` and writes
``OUT/plots/``:

- ``<env>_trajectories_<method>.png``: learner (solid) vs expert (dashed) in test environment 0;
  2-D envs in the plane, ``FrankaObstacle`` as a top view (x-y) of the end-effector paths;
- ``<env>_lyapunov.png``: V(t) of the ``rmpfusion`` training stages (``stage_<iter>_V``);
- ``<env>_learning_curves.png``: train/test loss against iteration, one colour per method (mean
  over seeds, their range shaded);
- ``FrankaObstacle_ratios.png``: ratios to the expert (Fig. 5b);
- ``<env>_scenes.png``: test loss and collision rate against the number of training scenes, when
  the rows hold several (:mod:`benchmarks.report.data_axis`);
- ``<env>_dagger_online_loss.png``: the online loss over DAgger rounds (``dagger.csv`` of the
  ``<method>+dagger`` cells), one line per method, mean over seeds, log y.

Whatever a cell lacks is skipped; with several train seeds the plots of trajectories and Lyapunov
values use the lowest seed.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.algorithms.dagger import DAGGER_COLUMNS
from benchmarks.io import read_csv_numbers, read_json, read_npz
from benchmarks.report.data_axis import plot_scenes, scene_counts
from benchmarks.report.figures import (
    plot_dagger_online_loss,
    plot_franka_ratios,
    plot_learning_curves,
    plot_lyapunov,
    plot_trajectories_2d,
    ratio_groups,
)
from benchmarks.report.leaderboard import read_row_file

__all__ = [
    "plot_all",
    "plot_dagger_online_loss",
    "plot_franka_ratios",
    "plot_learning_curves",
    "plot_lyapunov",
    "plot_trajectories_2d",
    "read_curve_csv",
]

#: Control period (s) when neither rollouts.npz (``dt``, written by every evaluation) nor
#: config.json give one.
_FALLBACK_DT = 0.01


def _stage_sort_key(name: str) -> tuple:
    m = re.search(r"-?\d+", str(name))
    return (0, int(m.group()), str(name)) if m else (1, 0, str(name))


def _f(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


# --------------------------------------------------------------------------------------------------
# a results directory


CURVE_COLUMNS = ("iteration", "train_loss", "test_loss")
FINETUNE_CURVE_COLUMNS = ("timesteps", "return_mean", "objective_mean", "time_ratio_mean")
"""The first columns of a fine-tuning cell's ``curve.csv`` (:mod:`benchmarks.pipeline.finetune`)."""


def read_curve_csv(path: str | os.PathLike) -> list[dict[str, float]]:
    """Rows of a cell's ``curve.csv`` (``iteration, train_loss, test_loss``) as floats (NaN if empty).

    Raises:
        benchmarks.io.BenchmarkFileError: Another header or a value that is not a number.
    """
    return read_csv_numbers(path, "a cell's learning curve", columns=CURVE_COLUMNS)


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", str(name)).strip("-") or "x"


def _read_rollouts(path: Path) -> dict[str, np.ndarray]:
    return read_npz(path, "a cell's rollouts (numeric arrays)", required=("goal", "obstacles"))


def _read_rows(cell: Path) -> list[dict[str, Any]]:
    """Rows of a cell: ``row.json`` and ``row_*.json`` (e.g. one per snapshot); lists are flattened."""
    rows: list[dict[str, Any]] = []
    for f in sorted(cell.glob("row*.json")):
        if f.name != "row.json" and not f.name.startswith("row_"):
            continue
        rows.extend(read_row_file(f))
    return rows


def _read_cells(out_dir: Path) -> list[dict[str, Any]]:
    cells = []
    for cell in sorted(p for p in (out_dir / "cells").glob("*") if p.is_dir()):
        cfg: dict[str, Any] = {}
        if (cell / "config.json").exists():
            cfg = read_json(cell / "config.json", "a cell's configuration")
        rows = _read_rows(cell)
        # the cell's own row (row.json); rows of evaluation variants such as the multi-obstacle
        # generalisation (env_kwargs "n_obstacles=3") do not rename the cell
        own = [r for r in rows if not r.get("env_kwargs")]
        row = own[-1] if own else (rows[-1] if rows else {})
        parts = cell.name.split("__")
        seed = row.get("seed", cfg.get("seed"))
        if seed is None and len(parts) > 2 and parts[2][1:].isdigit():
            seed = int(parts[2][1:])
        cells.append(
            {
                "dir": cell,
                "config": cfg,
                "rows": rows,
                "env": str(
                    row.get("env") or cfg.get("short") or (parts[0] if parts else cell.name)
                ),
                "method": str(
                    row.get("method") or cfg.get("method") or (parts[1] if len(parts) > 1 else "?")
                ),
                "seed": int(seed) if seed is not None else 0,
            }
        )
    return cells


def _dt(env: str, npz: Mapping[str, np.ndarray], cfg: Mapping[str, Any]) -> float:
    if "dt" in npz:
        return float(np.asarray(npz["dt"]).reshape(-1)[0])
    for key in ("dt", "control_dt"):
        if isinstance(cfg.get(key), (int, float)):
            return float(cfg[key])
    return _FALLBACK_DT


def _scene0(npz: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(goals (G, d), obstacles (K, c), mask of the trajectories in test environment 0).

    ``goal``/``obstacles`` may be per test environment (``(E, d)``, ``(E, K, c)``) or per trajectory
    (``(N, d)``, ``(N, K, c)``, N = number of trajectories): then those of the environment-0
    trajectories are used (Franka goals differ per trajectory: all of them are returned).
    """
    goal = np.asarray(npz["goal"], dtype=float)
    obstacles = np.asarray(npz["obstacles"], dtype=float)
    n = len(npz["q"]) if "q" in npz else len(npz["ee"])
    idx = np.asarray(npz["env_index"]).reshape(-1) if "env_index" in npz else np.zeros(n, int)
    mask = idx == 0
    first = int(np.argmax(mask)) if mask.any() else 0
    if goal.ndim == 2:
        if goal.shape[0] == n and n > 1:
            goal = np.unique(goal[mask] if mask.any() else goal[:1], axis=0)
        else:
            goal = goal[:1]
    if obstacles.ndim == 3:
        obstacles = obstacles[first] if obstacles.shape[0] == n and n > 1 else obstacles[0]
    return goal.reshape(-1, goal.shape[-1]), obstacles, mask


def _plot_view(env: str, npz: Mapping[str, np.ndarray]) -> str:
    """The task protocol's plot hint; for an env without a protocol, ``"top"`` when it has ``ee``."""
    from benchmarks.protocol.tasks import get_protocol

    try:
        return get_protocol(env).plot_view
    except ValueError:
        return "top" if "ee" in npz else "plane"


def _trajectory_plot(
    cell: Mapping[str, Any], npz: Mapping[str, np.ndarray], target: Path
) -> Path | None:
    env, method = cell["env"], cell["method"]
    franka = _plot_view(env, npz) == "top"  # end-effector paths seen from above
    key, ekey = ("ee", "expert_ee") if franka else ("q", "expert_q")
    if key not in npz or "goal" not in npz or "obstacles" not in npz:
        return None
    if not franka and np.asarray(npz["q"]).shape[-1] != 2:
        return None
    goal, obstacles, mask = _scene0(npz)
    traj = np.asarray(npz[key])
    length = np.asarray(npz["length"]) if "length" in npz else None
    expert = np.asarray(npz[ekey]) if ekey in npz else None
    elen = np.asarray(npz["expert_length"]) if "expert_length" in npz else None
    if expert is not None and len(expert) == len(traj):
        expert = expert[mask]
        elen = elen[mask] if elen is not None and len(elen) == len(mask) else None
    qd0 = None
    if not franka and "qd" in npz:
        qd0 = np.asarray(npz["qd"])[mask][:, 0, :2]
    return plot_trajectories_2d(
        target,
        goal[:, :2],
        obstacles,
        traj[mask],
        length[mask] if length is not None else None,
        expert,
        elen,
        title=f"{env}: {method} vs expert" + (" (end effector, top view)" if franka else ""),
        learner_qd0=qd0,
        learner_label=method,
    )


def _lyapunov_stages(npz: Mapping[str, np.ndarray]) -> dict[str, tuple[np.ndarray, Any]]:
    names = [
        k[len("stage_") : -len("_V")] for k in npz if k.startswith("stage_") and k.endswith("_V")
    ]
    stages = {}
    for name in sorted(names, key=_stage_sort_key):
        length = npz.get(f"stage_{name}_length")
        stages[f"iteration {name}"] = (np.asarray(npz[f"stage_{name}_V"]), length)
    if not stages and "V" in npz:
        stages["final"] = (np.asarray(npz["V"]), npz.get("length"))
    return stages


def plot_all(out_dir: str | os.PathLike) -> list[Path]:
    """All figures of a results directory into ``out_dir/plots/`` (see the module docstring).

    Args:
        out_dir: the benchmark output directory holding ``cells/``.

    Returns:
        The PNG paths written (empty when there is nothing to plot).
    """
    out_dir = Path(out_dir)
    plots = out_dir / "plots"
    cells = _read_cells(out_dir)
    written: list[Path] = []

    by_env: dict[str, list[dict[str, Any]]] = {}
    for c in cells:
        by_env.setdefault(c["env"], []).append(c)

    for env, env_cells in sorted(by_env.items()):
        env_cells.sort(key=lambda c: (c["method"], c["seed"]))
        # lowest seed per method for trajectories / Lyapunov
        first: dict[str, dict[str, Any]] = {}
        for c in env_cells:
            if (c["dir"] / "rollouts.npz").exists():
                first.setdefault(c["method"], c)
        expert_npz: dict[str, np.ndarray] = {}
        if "expert" in first:  # 2-D learner cells do not repeat the expert's rollouts
            expert_npz = _read_rollouts(first["expert"]["dir"] / "rollouts.npz")
        for method, c in first.items():
            npz = _read_rollouts(c["dir"] / "rollouts.npz")
            if method != "expert" and "expert_q" not in npz and "q" in expert_npz:
                npz["expert_q"], npz["expert_length"] = expert_npz["q"], expert_npz["length"]
            target = plots / f"{_safe(env)}_trajectories_{_safe(method)}.png"
            p = _trajectory_plot(c, npz, target)
            if p is not None:
                written.append(p)
            if method == "rmpfusion":
                stages = _lyapunov_stages(npz)
                if stages:
                    written.append(
                        plot_lyapunov(
                            plots / f"{_safe(env)}_lyapunov.png",
                            stages,
                            _dt(env, npz, c["config"]),
                            title=f"{env}: rmpfusion Lyapunov value (seed {c['seed']})",
                        )
                    )
        curves: dict[str, list[list[dict[str, float]]]] = {}
        for c in env_cells:
            f = c["dir"] / "curve.csv"
            rows = read_curve_csv(f) if f.exists() else []
            if rows:
                curves.setdefault(c["method"], []).append(rows)
        if curves:
            written.append(
                plot_learning_curves(
                    plots / f"{_safe(env)}_learning_curves.png",
                    curves,
                    title=f"{env}: learning curves",
                )
            )
        dagger: dict[str, list[list[dict[str, float]]]] = {}
        for c in env_cells:
            f = c["dir"] / "dagger.csv"
            if f.exists():
                table = read_csv_numbers(f, "a cell's DAgger rounds", columns=DAGGER_COLUMNS)
                dagger.setdefault(c["method"], []).append(table)
        if dagger:
            written.append(
                plot_dagger_online_loss(
                    plots / f"{_safe(env)}_dagger_online_loss.png",
                    dagger,
                    title=f"{env}: DAgger online loss per round",
                )
            )
        rows = [
            r
            for c in env_cells
            for r in c["rows"]
            if r.get("env") == env and not r.get("env_kwargs")
        ]
        if len(scene_counts(rows)) > 1:
            written.append(
                plot_scenes(
                    plots / f"{_safe(env)}_scenes.png", rows, title=f"{env}: training scenes"
                )
            )
        if ratio_groups(rows) and any(math.isfinite(_f(r.get("time_ratio_mean"))) for r in rows):
            written.append(
                plot_franka_ratios(
                    plots / f"{_safe(env)}_ratios.png", rows, title=f"{env}: learner / expert"
                )
            )
    written += _finetune_plots(out_dir, plots)
    return written


def _finetune_plots(out_dir: Path, plots: Path) -> list[Path]:
    """``<env>_finetune.png`` from the fine-tuning cells' ``curve.csv`` (one line per method)."""
    from benchmarks.report.figures import plot_finetune_curves

    by_env: dict[str, dict[str, list[list[dict[str, float]]]]] = {}
    for f in sorted(out_dir.glob("finetune/*__*__s*/curve.csv")):
        env, method, _ = f.parent.name.split("__")
        rows = read_csv_numbers(f, "a fine-tuning curve", columns=FINETUNE_CURVE_COLUMNS)
        if rows:
            by_env.setdefault(env, {}).setdefault(method, []).append(rows)
    return [
        plot_finetune_curves(
            plots / f"{_safe(env)}_finetune.png",
            curves,
            title=f"{env}: PPO fine-tuning (test episodes)",
        )
        for env, curves in sorted(by_env.items())
    ]
