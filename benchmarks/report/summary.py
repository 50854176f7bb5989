"""Derived views of the leaderboard: aggregates over seeds (pandas) and the Markdown table.

Nothing here is written by hand into results: :func:`aggregate` derives mean, std and 95 % CI over
train seeds from the CSV rows, :func:`to_markdown` renders them (what ``rmp-bench leaderboard``
prints).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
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

__all__ = ["DEFAULT_MARKDOWN_METRICS", "aggregate", "format_number", "to_markdown"]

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
