"""Derived views of the leaderboard: aggregates over seeds (pandas) and the Markdown table.

Nothing here is written by hand into results: :func:`aggregate` derives mean, std and 95 % CI over
train seeds from the CSV rows, :func:`to_markdown` renders them (what ``rmp-bench leaderboard``
prints), and :func:`update_results_docs` rewrites the generated blocks of the Markdown docs.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.report.leaderboard import (
    GROUP_KEYS,
    STRING_COLUMNS,
    columns_for,
    format_cell,
    is_missing,
    plain_value,
    sort_key,
    sort_part,
    validate_row,
)

_NAN = float("nan")

__all__ = [
    "DEFAULT_MARKDOWN_METRICS",
    "RESULTS_VIEWS",
    "aggregate",
    "format_number",
    "headline_sentence",
    "results_block",
    "to_markdown",
    "update_markdown",
    "update_results_docs",
]

DEFAULT_MARKDOWN_METRICS: tuple[str, ...] = (
    "n_params",
    "expert_labels",
    "batch_loss",
    "online_loss",
    "online_loss_median",
    "collision_rate",
    "success_rate",
    "lyapunov_monotone",
    "lyapunov_max_increase",
    "time_ratio_mean",
    "goal_distance_ratio_mean",
)
"""Metrics :func:`to_markdown` shows by default."""


def _numeric(v: Any) -> float | None:
    """Float value of a numeric cell (bools as 0/1), ``None`` for text/missing."""
    v = plain_value(v)
    if isinstance(v, bool):
        return float(v)
    if isinstance(v, (int, float)):
        return float(v)
    return None


def aggregate(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Mean, std and 95 % CI over train seeds, per (env, env_kwargs, method, snapshot) (pandas).

    For every numeric column ``m`` other than ``seed`` (bools count as 0/1, so
    ``lyapunov_monotone_mean`` is the fraction of seeds with a monotone V), over the seeds where
    ``m`` is not NaN:

    - ``m_mean``; ``m_std`` (ddof=1, NaN for a single seed);
    - ``m_ci``: the 95 % CI half-width ``t(0.975, n-1) * std / sqrt(n)`` (:func:`student_t_975`),
      NaN for a single seed.

    A column that is NaN for every seed gives NaN statistics. Text columns that agree across the
    group are carried over (``dataset``, ``git_commit``, ...); where they differ the distinct values
    are joined with ``";"``. ``timestamp`` is dropped.

    Returns:
        One dict per group, in leaderboard order, with ``env, env_kwargs, method, snapshot,
        n_seeds, seeds`` (e.g. ``"0 1 2"``) and the statistics.
    """
    import pandas as pd
    from scipy import stats

    for r in rows:
        validate_row(r)
    if not rows:
        return []
    ordered = sorted(rows, key=sort_key)
    df = pd.DataFrame([{k: plain_value(v) for k, v in r.items()} for r in ordered])
    df["env_kwargs"] = df.get("env_kwargs", pd.Series([None] * len(df))).fillna("")
    df["_snap"] = [
        None if is_missing(v) or v == "" else v for v in df.get("snapshot", [None] * len(df))
    ]
    df["_snap_key"] = df["_snap"].map(lambda v: "" if v is None else repr(v))
    # rows of another number of training scenes (the data axis) are other groups
    scenes = df.get("scenes", pd.Series([None] * len(df)))
    df["_scenes_key"] = scenes.map(lambda v: "" if is_missing(v) else repr(plain_value(v)))
    columns = [c for c in columns_for(ordered) if c not in (*GROUP_KEYS, "seed", "timestamp")]
    df = df.reindex(columns=[*df.columns, *(c for c in columns if c not in df.columns)])
    text = [
        c
        for c in columns
        if c in STRING_COLUMNS or any(isinstance(v, str) for v in df[c] if not is_missing(v))
    ]
    numeric = [c for c in columns if c not in text]
    values = df[numeric].apply(lambda col: pd.to_numeric(col.map(_numeric), errors="coerce"))
    keys = ["env", "env_kwargs", "method", "_snap_key", "_scenes_key"]
    out = []
    for _, idx in df.groupby(keys, sort=False, dropna=False).groups.items():
        members = df.loc[idx]
        first = members.iloc[0]
        snap = first["_snap"]
        agg: dict[str, Any] = {
            "env": first["env"],
            "env_kwargs": first["env_kwargs"],
            "method": first["method"],
            "snapshot": snap if snap is not None else _NAN,
            "n_seeds": len(members),
            "seeds": " ".join(format_cell(v) for v in members["seed"]),
        }
        v = values.loc[idx]
        n = v.count()
        mean, std = v.mean(), v.std(ddof=1)
        t = pd.Series(stats.t.ppf(0.975, (n - 1).clip(lower=1)), index=n.index)
        ci = (t * std / np.sqrt(n)).where(n >= 2)
        for c in numeric:
            agg[f"{c}_mean"] = float(mean[c]) if n[c] else _NAN
            agg[f"{c}_std"] = float(std[c]) if n[c] >= 2 else _NAN
            agg[f"{c}_ci"] = float(ci[c]) if n[c] >= 2 else _NAN
        for c in text:
            distinct = sorted({str(x) for x in members[c] if not is_missing(x) and x != ""})
            if distinct:
                agg[c] = ";".join(distinct)
        out.append(agg)
    out.sort(key=lambda a: tuple(sort_part(a.get(k)) for k in GROUP_KEYS))
    return out


# --------------------------------------------------------------------------------------------------
# markdown


def format_number(x: Any, digits: int = 3) -> str:
    """Compact number: ``digits`` significant digits, scientific below 1e-3 or from 1e4.

    ``None``/NaN -> ``"—"``; integers below 1e4 as is; bools as ``True``/``False``.
    """
    x = plain_value(x)
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "—"
    if isinstance(x, bool):
        return str(x)
    if isinstance(x, str):
        return x
    if isinstance(x, int) and abs(x) < 10_000:
        return str(x)
    x = float(x)
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    if x != 0.0 and (abs(x) < 1e-3 or abs(x) >= 1e4):
        return f"{x:.{digits - 1}e}"
    return f"{x:.{digits}g}"


def to_markdown(
    aggregated: Sequence[Mapping[str, Any]],
    metrics: Sequence[str] | None = None,
    digits: int = 3,
) -> str:
    """Compact markdown table of :func:`aggregate`'s output (what ``rmp-bench leaderboard`` prints).

    Args:
        aggregated: rows of :func:`aggregate`.
        metrics: base metric names (``"batch_loss"``, ...), default :data:`DEFAULT_MARKDOWN_METRICS`;
            a metric absent from every row is left out.
        digits: significant digits (:func:`format_number`).

    Returns:
        ``| env | env_kwargs | method | snapshot | n | <metric> ... |`` with ``mean ± ci`` cells (just
        the mean for a single seed, ``—`` where not applicable); the env_kwargs and snapshot columns
        only when some row has one.
        Ends with a newline.
    """
    metrics = list(DEFAULT_MARKDOWN_METRICS if metrics is None else metrics)
    metrics = [m for m in metrics if any(f"{m}_mean" in a for a in aggregated)] or metrics
    has_snap = any(not is_missing(plain_value(a.get("snapshot"))) for a in aggregated)

    def variant(a: Mapping[str, Any]) -> str:
        kw = plain_value(a.get("env_kwargs"))
        return "" if is_missing(kw) else str(kw)

    has_kw = any(variant(a) for a in aggregated)
    header = ["env", *(["env_kwargs"] if has_kw else []), "method"]
    header += [*(["snapshot"] if has_snap else []), "n", *metrics]
    lines = [
        "| " + " | ".join(header) + " |",
        "|" + "|".join(["---"] * (len(header) - len(metrics)) + ["---:"] * len(metrics)) + "|",
    ]
    for a in aggregated:
        cells = [str(a.get("env", ""))]
        if has_kw:  # a variant of the env (e.g. n_obstacles=3), part of the row's identity
            cells.append(variant(a))
        cells.append(str(a.get("method", "")))
        if has_snap:
            snap = plain_value(a.get("snapshot"))
            if is_missing(snap):
                cells.append("")
            elif isinstance(snap, float) and snap.is_integer():
                cells.append(str(int(snap)))  # an iteration count, not a measurement
            else:
                cells.append(str(snap) if isinstance(snap, int) else format_number(snap, digits))
        cells.append(str(a.get("n_seeds", "")))
        for m in metrics:
            mean = a.get(f"{m}_mean")
            ci = a.get(f"{m}_ci")
            text = format_number(mean, digits)
            if not is_missing(plain_value(mean)) and not is_missing(plain_value(ci)):
                text += f" ± {format_number(ci, digits)}"
            cells.append(text)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------------
# generated blocks of the Markdown docs

_BLOCK_RE = re.compile(r"(<!-- results:start(?: ([\w-]+))? -->\n).*?(<!-- results:end -->)", re.S)

_HEADLINE_METRICS = (
    "n_params",
    "batch_loss",
    "online_loss",
    "collision_rate",
    "success_rate",
    "lyapunov_monotone",
    "time_ratio_mean",
)
_FINETUNE_METRICS = (
    "timesteps",
    "time_ratio_mean_before",
    "time_ratio_mean",
    "success_rate_before",
    "success_rate",
    "collision_rate",
    "lyapunov_monotone",
    "lyapunov_monotone_training_min",
    "projection_rejected_updates",
    "objective_before",
    "objective_after",
)


def _is_bc(row: Mapping[str, Any]) -> bool:
    """A row of the default suite: a behaviour-cloned (or fixed) method on the env as registered."""
    method = str(row["method"])
    return not any(c in method for c in "+[") and method != "ppo" and not row.get("env_kwargs")


RESULTS_VIEWS: dict[str, tuple[Any, tuple[str, ...], bool]] = {
    "headline": (_is_bc, _HEADLINE_METRICS, True),
    "suite": (_is_bc, DEFAULT_MARKDOWN_METRICS, False),
    "generalize": (lambda r: bool(r.get("env_kwargs")), DEFAULT_MARKDOWN_METRICS, False),
    "dagger": (
        lambda r: str(r["method"]).endswith("+dagger") and not r.get("env_kwargs"),
        DEFAULT_MARKDOWN_METRICS,
        False,
    ),
    "finetune": (
        lambda r: str(r["method"]).endswith("+ppo") or r["method"] == "ppo",
        _FINETUNE_METRICS,
        False,
    ),
}
"""Block name -> (row filter, metrics, last snapshot only) of :func:`update_markdown`."""


def _last_snapshots(aggregated: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """Per (env, env_kwargs, method) the aggregate of the largest snapshot (the final policy)."""

    def snap(a: Mapping[str, Any]) -> float:
        v = _numeric(a.get("snapshot"))
        return -math.inf if v is None or math.isnan(v) else v

    last: dict[tuple, Mapping[str, Any]] = {}
    for a in aggregated:
        key = (a["env"], a["env_kwargs"], a["method"])
        if key not in last or snap(a) > snap(last[key]):
            last[key] = a
    kept = {id(a) for a in last.values()}
    return [a for a in aggregated if id(a) in kept]


def _percent_range(values: Sequence[float]) -> str:
    lo, hi = (round(100 * v) for v in (min(values), max(values)))
    return f"{lo} %" if lo == hi else f"{lo}-{hi} %"


def headline_sentence(final: Sequence[Mapping[str, Any]]) -> str:
    """One sentence comparing ``rmpfusion`` with the MLP baselines on the final policies.

    Args:
        final: aggregates of the headline view (last snapshots of the default suite).

    Returns:
        The sentence, or ``""`` when the rows hold no ``rmpfusion`` or no ``mlp*`` aggregate.
    """

    def rates(pred, metric):
        return [
            float(a[f"{metric}_mean"])
            for a in final
            if pred(str(a["method"])) and not is_missing(plain_value(a.get(f"{metric}_mean")))
        ]

    fusion, mlp = (lambda m: m == "rmpfusion"), (lambda m: m.startswith("mlp"))
    if not rates(fusion, "success_rate") or not rates(mlp, "success_rate"):
        return ""
    envs = list(dict.fromkeys(str(a["env"]) for a in final))
    return (
        f"On the test tasks of every env ({', '.join(envs)}), `rmpfusion` (the expert's tree with learned "
        f"weights) succeeds in {_percent_range(rates(fusion, 'success_rate'))} of the episodes with "
        f"{_percent_range(rates(fusion, 'collision_rate'))} collisions; the MLP baselines succeed "
        f"in {_percent_range(rates(mlp, 'success_rate'))} with "
        f"{_percent_range(rates(mlp, 'collision_rate'))} collisions (mean over train seeds, final "
        "policies)."
    )


def _machine_line(
    rows: Sequence[Mapping[str, Any]], timings: Mapping[str, float] | None, workers: int | None
) -> str:
    """Which command on which machine made these rows, and how long its stages took."""
    cpus = sorted({str(r["cpu"]) for r in rows if not is_missing(plain_value(r.get("cpu")))})
    torch_versions = sorted({str(r["torch_version"]) for r in rows if r.get("torch_version")})
    line = "Made by `rmp-bench run`"
    if cpus:
        line += f" on {' / '.join(cpus)}"
    if torch_versions:
        line += f" with torch {' / '.join(torch_versions)}"
    if workers:
        line += f" in {workers} worker processes"
    if timings:
        total = sum(float(v) for v in timings.values())
        line += f"; its stages took {int(total // 60)} min {round(total % 60)} s"
        line += " (`results/timings.json`)"
    return line + "."


def results_block(
    rows: Sequence[Mapping[str, Any]],
    view: str,
    timings: Mapping[str, float] | None = None,
    workers: int | None = None,
) -> str:
    """The Markdown of one generated block (:data:`RESULTS_VIEWS`) from leaderboard rows.

    Args:
        rows: leaderboard rows (:func:`benchmarks.report.leaderboard.read_leaderboard`).
        view: a key of :data:`RESULTS_VIEWS`, or ``"fidelity"``: the paper's figures beside ours
            (:func:`benchmarks.report.fidelity.fidelity_table`).
        timings: the run's stage times in s (``OUT/timings.json``), named in the headline.
        workers: the run's local worker processes (``OUT/suite.json``), named in the headline.

    Raises:
        ValueError: ``view`` is unknown.
    """
    if view == "fidelity":  # the paper's figures beside the default protocol's rows
        from benchmarks.report.fidelity import fidelity_table

        return fidelity_table(aggregate(list(rows)))
    if view not in RESULTS_VIEWS:
        known = ", ".join([*RESULTS_VIEWS, "fidelity"])
        raise ValueError(f"unknown results block {view!r}; known: {known}")
    keep, metrics, last_only = RESULTS_VIEWS[view]
    picked = [r for r in rows if keep(r)]
    aggregated = aggregate(picked)
    if last_only:
        aggregated = _last_snapshots(aggregated)
    parts = [to_markdown(aggregated, metrics)] if aggregated else ["(no rows)\n"]
    if view == "headline":
        sentence = headline_sentence(aggregated)
        parts = [
            f"{sentence}\n\n" if sentence else "",
            *parts,
            f"\n{_machine_line(picked, timings, workers)}\n",
        ]
    return "".join(parts)


def update_markdown(
    text: str,
    rows: Sequence[Mapping[str, Any]],
    timings: Mapping[str, float] | None = None,
    workers: int | None = None,
) -> str:
    """Rewrite every ``<!-- results:start [view] -->`` ... ``<!-- results:end -->`` block of ``text``.

    A start marker without a view name is the ``headline`` block; the markers stay, what lies
    between them is replaced by :func:`results_block`.
    """
    return _BLOCK_RE.sub(
        lambda m: (
            m.group(1)
            + results_block(rows, m.group(2) or "headline", timings, workers)
            + m.group(3)
        ),
        text,
    )


def update_results_docs(
    out: str | Path, paths: Sequence[str | Path], *, write: bool = True
) -> list[Path]:
    """Regenerate the marked blocks of the Markdown files ``paths`` from ``OUT/leaderboard.csv``.

    What ``rmp-bench leaderboard --update README.md results/README.md docs/results.md`` runs. The
    headline names the run's machine (``cpu``, ``torch_version`` of the rows), its workers
    (``OUT/suite.json``) and stage times (``OUT/timings.json``).

    Args:
        out: Results directory.
        paths: Markdown files with ``<!-- results:start [view] -->`` blocks.
        write: ``False``: only report which files are stale.

    Raises:
        FileNotFoundError: a file of ``paths`` does not exist.
        ValueError: a file has no marked block, or a block names an unknown view.

    Returns:
        The paths whose text changed (or would change).
    """
    import json

    from benchmarks.report.leaderboard import read_leaderboard

    out = Path(out)
    rows = read_leaderboard(out / "leaderboard.csv")
    timing_file = out / "timings.json"
    timings = json.loads(timing_file.read_text()) if timing_file.exists() else None
    suite_file = out / "suite.json"
    suite = json.loads(suite_file.read_text()).get("suite", {}) if suite_file.exists() else {}
    workers = suite.get("workers") if suite.get("backend", "local") == "local" else None
    changed = []
    for p in map(Path, paths):
        text = p.read_text(encoding="utf-8")
        if not _BLOCK_RE.search(text):
            raise ValueError(f"{p} has no <!-- results:start --> ... <!-- results:end --> block")
        new = update_markdown(text, rows, timings, workers)
        if new != text:
            if write:
                p.write_text(new, encoding="utf-8")
            changed.append(p)
    return changed
