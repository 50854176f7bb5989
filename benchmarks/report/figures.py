"""Single figures of the benchmark (the paper's Fig. 3, 4 and 5b) from arrays.

Every function writes one PNG atomically (rendered to a temporary file in the target directory, then
``os.replace``-d) and returns its path. matplotlib is imported lazily (the ``benchmark`` extra:
``pip install "rmp-envs[benchmark]"``). Figures are drawn on the Agg canvas through the object API
(``matplotlib.figure.Figure`` + ``FigureCanvasAgg``): headless, thread-safe, and without switching
the global pyplot backend of a caller's interactive session (which ``matplotlib.use("Agg")`` would).
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.io import atomic_write

__all__ = [
    "plot_dagger_online_loss",
    "plot_finetune_curves",
    "plot_franka_ratios",
    "plot_learning_curves",
    "plot_lyapunov",
    "plot_trajectories_2d",
    "ratio_groups",
]

_INSTALL_HINT = 'plots need matplotlib: pip install "rmp-envs[benchmark]"'
_DPI = 120
#: Control period (s) when neither rollouts.npz (``dt``, written by every evaluation) nor
#: config.json give one.
_FALLBACK_DT = 0.01
_RATIO_METRICS = (
    ("time_ratio", "time to 0.05 m"),
    ("conf_length_ratio", "C-space length"),
    ("ee_length_ratio", "EE length"),
    ("goal_distance_ratio", "final goal distance"),
)


def _new_figure(ncols: int = 1, nrows: int = 1, size: tuple[float, float] = (6.0, 5.0), **kw):
    """A figure on an Agg canvas and its axes (``squeeze=False`` array)."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError(_INSTALL_HINT) from err
    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False, **kw)
    return fig, axes


def _save(fig, path: str | os.PathLike) -> Path:
    def _w(tmp: str) -> None:
        fig.savefig(tmp, format="png", dpi=_DPI)

    return atomic_write(path, _w)


def _valid(traj: np.ndarray, length: int | None) -> np.ndarray:
    """States ``0..length`` of a padded trajectory (``length`` = steps taken), finite rows only."""
    traj = np.asarray(traj, dtype=float)
    if length is not None:
        traj = traj[: max(int(length), 0) + 1]
    if traj.ndim == 1:
        return traj[np.isfinite(traj)]
    return traj[np.all(np.isfinite(traj), axis=-1)]


# --------------------------------------------------------------------------------------------------
# single figures


def plot_trajectories_2d(
    path: str | os.PathLike,
    goal: np.ndarray,
    obstacles: np.ndarray,
    learner_q: np.ndarray,
    learner_len: np.ndarray | None = None,
    expert_q: np.ndarray | None = None,
    expert_len: np.ndarray | None = None,
    title: str = "",
    learner_qd0: np.ndarray | None = None,
    learner_label: str = "learner",
    xlabel: str = "x [m]",
    ylabel: str = "y [m]",
) -> Path:
    """Paper Fig. 3a-b/3e: trajectories of one scene in the plane.

    Args:
        path: target PNG.
        goal: ``(2,)`` or ``(G, 2)`` (several goals, e.g. one per Franka trajectory); more entries
            per goal are ignored (a 3-D goal seen from the top).
        obstacles: ``(K, >=3)`` rows starting ``(cx, cy, r)`` (m), drawn as grey circles.
        learner_q: ``(N, T+1, >=2)`` learner positions (first two coordinates are plotted), solid.
        learner_len: ``(N,)`` steps taken per trajectory (states ``0..len`` are drawn); None: all.
        expert_q: ``(M, T'+1, >=2)`` expert positions from the same starts, dashed; optional.
        expert_len: ``(M,)`` like ``learner_len``.
        title: axes title.
        learner_qd0: ``(N, 2)`` initial velocities, drawn as arrows at the start points; optional.
        learner_label: legend entry of the learner.
        xlabel, ylabel: axis labels.

    Returns:
        The PNG path. Start points are black dots, the goal an orange square.
    """
    goal = np.asarray(goal, dtype=float)
    goal = goal.reshape(-1, goal.shape[-1]) if goal.ndim > 1 else goal.reshape(1, -1)
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, np.asarray(obstacles).shape[-1])
    learner_q = np.asarray(learner_q, dtype=float)
    if learner_q.ndim != 3 or learner_q.shape[-1] < 2:
        raise ValueError(f"learner_q must have shape (N, T+1, >=2), got {learner_q.shape}")
    n = learner_q.shape[0]
    lens = [None] * n if learner_len is None else [int(v) for v in np.asarray(learner_len)]

    from matplotlib.patches import Circle

    fig, axes = _new_figure(size=(6.0, 6.0))
    ax = axes[0, 0]
    for k, ob in enumerate(obstacles):
        ax.add_patch(
            Circle(
                (ob[0], ob[1]),
                ob[2],
                facecolor="0.75",
                edgecolor="0.3",
                zorder=1,
                label="obstacle" if k == 0 else None,
            )
        )
    pts: list[np.ndarray] = [
        obstacles[:, :2] - obstacles[:, 2:3],
        obstacles[:, :2] + obstacles[:, 2:3],
    ]
    for i in range(n):
        tr = _valid(learner_q[i, :, :2], lens[i])
        if tr.size:
            ax.plot(
                tr[:, 0],
                tr[:, 1],
                "-",
                color="C0",
                lw=1.2,
                zorder=3,
                label=learner_label if i == 0 else None,
            )
            pts.append(tr)
    if expert_q is not None:
        expert_q = np.asarray(expert_q, dtype=float)
        elens = [None] * len(expert_q) if expert_len is None else list(np.asarray(expert_len))
        for i in range(len(expert_q)):
            tr = _valid(expert_q[i, :, :2], elens[i])
            if tr.size:
                ax.plot(
                    tr[:, 0],
                    tr[:, 1],
                    "--",
                    color="C3",
                    lw=1.0,
                    zorder=2,
                    label="expert" if i == 0 else None,
                )
                pts.append(tr)
    starts = learner_q[:, 0, :2]
    ax.plot(starts[:, 0], starts[:, 1], "o", color="k", ms=4, zorder=5, label="start")
    if goal.shape[-1] >= 2 and goal.size:
        ax.plot(goal[:, 0], goal[:, 1], "s", color="orange", mec="k", ms=9, zorder=6, label="goal")
        pts.append(goal[:, :2])
    allpts = np.concatenate([p.reshape(-1, 2) for p in pts if p.size], axis=0)
    allpts = allpts[np.all(np.isfinite(allpts), axis=1)]
    if learner_qd0 is not None and allpts.size:
        qd0 = np.asarray(learner_qd0, dtype=float).reshape(n, -1)[:, :2]
        extent = float(np.max(np.ptp(allpts, axis=0))) or 1.0
        vmax = float(np.max(np.linalg.norm(qd0, axis=1))) if n else 0.0
        if vmax > 0:
            s = 0.1 * extent / vmax  # longest arrow: 10 % of the plot
            ax.quiver(
                starts[:, 0],
                starts[:, 1],
                qd0[:, 0] * s,
                qd0[:, 1] * s,
                angles="xy",
                scale_units="xy",
                scale=1.0,
                color="k",
                width=0.004,
                zorder=5,
            )
    if allpts.size:
        lo, hi = allpts.min(axis=0), allpts.max(axis=0)
        pad = 0.05 * float(np.max(hi - lo) or 1.0)
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
    # equal axes by shrinking the box: the limits just set stay as they are ("datalim" would have
    # to move them, which matplotlib refuses with an "Ignoring fixed y limits" warning)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(loc="best", fontsize="small")
    return _save(fig, path)


def _stage_sort_key(name: str) -> tuple:
    m = re.search(r"-?\d+", str(name))
    return (0, int(m.group()), str(name)) if m else (1, 0, str(name))


def plot_lyapunov(
    path: str | os.PathLike,
    stages: Mapping[str, tuple[np.ndarray, np.ndarray | None]],
    dt: float,
    title: str = "",
) -> Path:
    """Paper Fig. 3c/4: the Lyapunov value V(t) along rollouts, one subplot per training stage.

    Args:
        path: target PNG.
        stages: stage label (e.g. ``"iteration 300"``) -> ``(V (N, T+1), length (N,) | None)``;
            subplots left to right in the order given (insertion order).
        dt: control period (s) for the time axis.
        title: figure title.

    Returns:
        The PNG path. Each trajectory is drawn up to its length; the y axis is shared.
    """
    if not stages:
        raise ValueError("plot_lyapunov: no stages given")
    fig, axes = _new_figure(ncols=len(stages), size=(3.2 * len(stages) + 0.8, 3.6), sharey=True)
    for ax, (label, (V, length)) in zip(axes[0], stages.items(), strict=True):
        V = np.asarray(V, dtype=float)
        if V.ndim == 1:
            V = V[None]
        lens = [None] * len(V) if length is None else [int(v) for v in np.asarray(length)]
        for i in range(len(V)):
            v = _valid(V[i], lens[i])
            ax.plot(np.arange(v.size) * dt, v, lw=0.8, alpha=0.7)
        ax.set_title(str(label))
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("V")
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def _seed_band(
    ax, tables, x_key: str, y_key: str, color: str, style: str, label: str | None
) -> None:
    """One method's line over its seeds: the mean of ``y_key`` per ``x_key`` (seeds without that
    x or with a NaN / non-positive value left out), the seeds' range shaded; nothing without
    such values."""
    per_x: dict[float, list[float]] = {}
    for rows in tables:
        for r in rows:
            x, y = _f(r.get(x_key)), _f(r.get(y_key))
            if math.isfinite(x) and math.isfinite(y) and y > 0:
                per_x.setdefault(x, []).append(y)
    if not per_x:
        return
    x = np.array(sorted(per_x))
    vals = [np.asarray(per_x[i]) for i in x]
    style += "o" if len(x) == 1 and "o" not in style else ""  # one point (a closed-form fit)
    ax.plot(x, [v.mean() for v in vals], style, color=color, lw=1.3, label=label)
    if len(tables) > 1:
        lo, hi = [v.min() for v in vals], [v.max() for v in vals]
        ax.fill_between(x, lo, hi, color=color, alpha=0.15, lw=0)


def plot_learning_curves(
    path: str | os.PathLike,
    curves: Mapping[str, Sequence[Sequence[Mapping[str, Any]]]],
    title: str = "",
) -> Path:
    """Paper Fig. 3d: train (solid) and test (dashed) loss against iteration, log-scale y.

    Args:
        path: target PNG.
        curves: label (method) -> one ``curve.csv`` table per seed (rows with ``iteration``,
            ``train_loss``, ``test_loss``, as read by :func:`read_curve_csv`); one colour per
            method, the mean over seeds per iteration (NaN / non-positive losses left out), the
            seeds' range shaded; the legend beside the axes.
        title: axes title.

    Returns:
        The PNG path.
    """
    from matplotlib.lines import Line2D

    fig, axes = _new_figure(size=(8.0, 4.5))
    ax = axes[0, 0]
    for k, (label, tables) in enumerate(curves.items()):
        color, n = f"C{k % 10}", len(tables)
        name = f"{label} ({n} seed{'s' if n > 1 else ''})"
        _seed_band(ax, tables, "iteration", "train_loss", color, "-", name)
        _seed_band(ax, tables, "iteration", "test_loss", color, "--", None)
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("MSE loss")
    ax.set_title(title)
    ax.grid(alpha=0.3, which="both")
    if handles := ax.get_legend_handles_labels()[0]:
        handles += [
            Line2D([], [], color="0.3", ls=s, label=t) for s, t in (("-", "train"), ("--", "test"))
        ]
        ax.legend(handles=handles, fontsize="small", loc="center left", bbox_to_anchor=(1.02, 0.5))
    return _save(fig, path)


def plot_dagger_online_loss(
    path: str | os.PathLike,
    curves: Mapping[str, Sequence[Sequence[Mapping[str, Any]]]],
    title: str = "",
) -> Path:
    """DAgger: the learner's online loss on its own steps of each round, log-scale y.

    Args:
        path: target PNG.
        curves: label (method) -> one ``dagger.csv`` table per seed (rows with ``round`` and
            ``online_loss``); one line per method, the mean over seeds per round (seeds without
            that round or with a NaN loss left out), the seeds' range shaded.
        title: axes title.

    Returns:
        The PNG path.
    """
    fig, axes = _new_figure(size=(6.5, 4.5))
    ax = axes[0, 0]
    for k, (label, tables) in enumerate(curves.items()):
        name = f"{label} (mean of {len(tables)} seeds)"
        _seed_band(ax, tables, "round", "online_loss", f"C{k % 10}", "o-", name)
    ax.set_yscale("log")
    ax.set_xlabel("DAgger round")
    ax.set_ylabel("online loss on the learner's own steps")
    ax.set_title(title)
    ax.grid(alpha=0.3, which="both")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize="small")
    return _save(fig, path)


def _f(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def ratio_groups(rows: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, tuple[float, float]]]:
    """label -> metric -> (mean, std) pooled over seeds (std: sqrt(mean var + var of means))."""
    grouped: dict[str, list[Mapping[str, Any]]] = {}
    for r in rows:
        if str(r.get("method")) == "expert":
            continue
        snap = r.get("snapshot")
        label = str(r.get("method"))
        if snap is not None and snap != "" and not (isinstance(snap, float) and math.isnan(snap)):
            label += f" @{int(snap) if _f(snap).is_integer() else snap}"
        grouped.setdefault(label, []).append(r)
    out: dict[str, dict[str, tuple[float, float]]] = {}
    for label, members in sorted(grouped.items(), key=lambda kv: _label_key(kv[0])):
        stats = {}
        for key, _ in _RATIO_METRICS:
            means = np.array([_f(m.get(f"{key}_mean")) for m in members])
            stds = np.array([_f(m.get(f"{key}_std")) for m in members])
            ok = np.isfinite(means)
            if not ok.any():
                stats[key] = (math.nan, math.nan)
                continue
            mu = float(means[ok].mean())
            s2 = np.where(np.isfinite(stds[ok]), stds[ok], 0.0) ** 2
            stats[key] = (mu, float(np.sqrt(s2.mean() + means[ok].var())))
        out[label] = stats
    return out


def _label_key(label: str) -> tuple:
    method, _, snap = label.partition(" @")
    return (method, *_stage_sort_key(snap)) if snap else (method, -1, 0, "")


def plot_franka_ratios(
    path: str | os.PathLike, rows: Sequence[Mapping[str, Any]], title: str = ""
) -> Path:
    """Paper Fig. 5b: learner / expert ratios on FrankaObstacle, grouped bars with std error bars.

    Args:
        path: target PNG.
        rows: leaderboard rows (``time_ratio_mean``/``_std``, ``conf_length_ratio_*``,
            ``ee_length_ratio_*``, ``goal_distance_ratio_*``); one bar per method (and snapshot),
            seeds pooled; ``expert`` rows are the baseline (dotted line at 1), not bars.
        title: axes title.

    Returns:
        The PNG path.

    Raises:
        ValueError: no non-expert rows.
    """
    groups = ratio_groups(rows)
    if not groups:
        raise ValueError(
            "plot_franka_ratios: no learner rows (rows of method 'expert' are skipped)"
        )
    fig, axes = _new_figure(size=(8.0, 4.5))
    ax = axes[0, 0]
    x = np.arange(len(_RATIO_METRICS), dtype=float)
    width = 0.8 / len(groups)
    for k, (label, stats) in enumerate(groups.items()):
        mean = np.array([stats[m][0] for m, _ in _RATIO_METRICS])
        std = np.array([stats[m][1] for m, _ in _RATIO_METRICS])
        ax.bar(
            x - 0.4 + (k + 0.5) * width,
            mean,
            width,
            yerr=std,
            capsize=3,
            label=label,
            color=f"C{k % 10}",
        )
    ax.axhline(1.0, color="k", ls=":", lw=1.2, label="expert")
    ax.set_xticks(x, [name for _, name in _RATIO_METRICS])
    ax.set_ylabel("ratio to expert")
    ax.set_title(title or "FrankaObstacle: learner / expert")
    ax.legend(fontsize="small")
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, path)


#: Panels of :func:`plot_finetune_curves`: curve.csv column, y label.
FINETUNE_PANELS = (
    ("return_mean", "env return"),
    ("objective_mean", "return - time cost"),
    ("time_ratio_mean", "time to goal / expert's"),
    ("success_rate", "success rate"),
    ("lyapunov_monotone", "V-monotone share"),
    ("projection_violations_before", "visited states over the V bound"),
)


def plot_finetune_curves(
    path: str | os.PathLike,
    curves: Mapping[str, Sequence[Sequence[Mapping[str, Any]]]],
    title: str = "",
) -> Path:
    """PPO fine-tuning over its updates: return, objective, time ratio, success, V-monotone share,
    and the share of the update's states over the Lyapunov projection's bound (before it acts).

    Args:
        path: target PNG.
        curves: label (method) -> one curve per seed, each the rows of a fine-tuning
            ``curve.csv`` (``timesteps`` and the :data:`FINETUNE_PANELS` columns); the mean over
            seeds is drawn as a line, each seed thinly. Missing (NaN) values are skipped (the
            V-monotone share of a policy without ``V``).
        title: figure title.

    Returns:
        The PNG path.
    """
    fig, axes = _new_figure(ncols=len(FINETUNE_PANELS), size=(4.0 * len(FINETUNE_PANELS), 3.6))
    for k, (label, seeds) in enumerate(curves.items()):
        color = f"C{k % 10}"
        for j, (key, ylabel) in enumerate(FINETUNE_PANELS):
            ax = axes[0, j]
            ys = []
            for rows in seeds:
                t = np.array([_f(r.get("timesteps")) for r in rows], dtype=float)
                y = np.array([_f(r.get(key)) for r in rows], dtype=float)
                ok = np.isfinite(t) & np.isfinite(y)
                if ok.any():
                    ax.plot(t[ok], y[ok], "-", color=color, lw=0.5, alpha=0.35)
                    ys.append((t, y))
            if ys:
                n = min(len(t) for t, _ in ys)
                t0 = ys[0][0][:n]
                y = np.stack([y[:n] for _, y in ys])
                ok = np.isfinite(y).all(0)
                if ok.any():
                    ax.plot(
                        t0[ok],
                        y[:, ok].mean(0),
                        "-",
                        color=color,
                        lw=1.6,
                        label=f"{label} (n={len(ys)})",
                    )
            ax.set_xlabel("PPO env steps")
            ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3)
    if axes[0, 0].get_legend_handles_labels()[0]:
        axes[0, 0].legend(fontsize="small")
    if title:
        fig.suptitle(title)
    return _save(fig, path)
