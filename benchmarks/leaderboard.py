"""The leaderboard: a long-format CSV, one row per (env, method, train seed[, snapshot]).

Each benchmark cell writes ``OUT/cells/<env>__<method>__s<seed>__<hash8>/row.json`` (a flat
``str -> number | str | bool`` dict; extra rows, e.g. earlier Franka snapshots, in
``row_<tag>.json``); :func:`collect_rows` reads them all and
:func:`write_leaderboard` writes ``OUT/leaderboard.csv``. Aggregates over seeds (:func:`aggregate`,
:func:`to_markdown`) are derived from the CSV rows and never written by hand.

Schema (:data:`COLUMNS`, in this order):

- identity: ``env, method, seed`` (required in every row), ``snapshot`` (training iteration of a
  Franka snapshot, empty for the final policy of a 2-D run);
- size: ``n_params``;
- losses: ``batch_loss`` (MSE on the test set); ``online_loss`` (the paper's online loss on
  EXECUTED actions: learner's and expert's actions, both clipped to the env's action space, compared
  every 1 s along the learner's own rollouts at its states before contact; mean over states of the
  mean over action dims of the squared difference, so at most ``mean_j (2 bound_j)^2``: 4e4 on the
  2-D envs, 893 (rad/s^2)^2 on the Franka), ``online_loss_median`` (its median over the same
  states), ``online_loss_raw`` (the same mean on the unclipped outputs: the learner's raw action vs
  the expert's barrier acceleration, which grows without bound near contact; for diagnosis only);
- rates with Wilson 95 % intervals (:func:`wilson_interval`): ``collision_rate, collision_ci_low,
  collision_ci_high, success_rate, success_ci_low, success_ci_high``;
- stability: ``lyapunov_monotone`` (share of the row's rollouts whose ``V`` never rises by more
  than the env's zero-order-hold allowance between control steps, a fraction of ``|V0|``: 1 % on
  2d1level, 5 % on 2d2level and the Franka, :func:`benchmarks.evaluate.lyapunov_rtol`, measured
  by ``python -m benchmarks.lyapunov_zoh``),
  ``lyapunov_max_increase`` (the largest rise per step over the row's rollouts, relative to
  ``|V0|``), ``action_clip_rate``;
- Franka ratios to the expert (mean, std over test trajectories): ``time_ratio_*``,
  ``conf_length_ratio_*``, ``ee_length_ratio_*``, ``goal_distance_ratio_*``; ``final_goal_distance``;
- cost: ``train_seconds, eval_seconds``;
- protocol: ``episodes, eval_seeds, checkpoint_rule, train_iterations``;
- provenance: ``dataset, dataset_sha256, config_hash, package_version, git_commit, torch_version,
  gymnasium_version, mujoco_version, numpy_version, python_version, timestamp``.

A metric that does not apply (Franka ratios on a 2-D env, Lyapunov for ``mlp``) is empty in the CSV
(``NaN`` when read back; ``None`` for the text columns in :data:`STRING_COLUMNS`). Keys of a row that
are not in :data:`COLUMNS` are *extra columns*: they are written after the schema columns, sorted by
name, so later issues can add columns without touching this module (an extra text column whose
values look like numbers is read back as numbers unless it is added to :data:`STRING_COLUMNS`).

Number format: ``int`` as is, ``float`` by ``repr`` (shortest text that round-trips exactly), bools as
``True``/``False``; :func:`read_leaderboard` restores the same types (``int``, ``float``, ``bool``,
``str``), so ``read_leaderboard(write_leaderboard(rows))`` equals the rows (NaN for missing cells).
Only the standard library ``csv`` module is used: the core benchmark needs no pandas
(``pandas.read_csv`` reads the file as well).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.io import _REGENERATE, BenchmarkFileError, atomic_write_text
from benchmarks.io import _bad as _bad_file

__all__ = [
    "COLUMNS",
    "DEFAULT_MARKDOWN_METRICS",
    "GROUP_KEYS",
    "REQUIRED_KEYS",
    "STRING_COLUMNS",
    "aggregate",
    "build_leaderboard",
    "collect_rows",
    "format_number",
    "read_leaderboard",
    "read_row_file",
    "sort_key",
    "student_t_975",
    "to_markdown",
    "validate_row",
    "wilson_interval",
    "write_leaderboard",
]

COLUMNS: tuple[str, ...] = (
    "env",
    "method",
    "seed",
    "n_params",
    "batch_loss",
    "online_loss",
    "online_loss_median",
    "online_loss_raw",
    "collision_rate",
    "collision_ci_low",
    "collision_ci_high",
    "success_rate",
    "success_ci_low",
    "success_ci_high",
    "lyapunov_monotone",
    "lyapunov_max_increase",
    "action_clip_rate",
    "time_ratio_mean",
    "time_ratio_std",
    "conf_length_ratio_mean",
    "conf_length_ratio_std",
    "ee_length_ratio_mean",
    "ee_length_ratio_std",
    "goal_distance_ratio_mean",
    "goal_distance_ratio_std",
    "final_goal_distance",
    "train_seconds",
    "eval_seconds",
    "episodes",
    "eval_seeds",
    "checkpoint_rule",
    "train_iterations",
    "snapshot",
    "dataset",
    "dataset_sha256",
    "config_hash",
    "package_version",
    "git_commit",
    "torch_version",
    "gymnasium_version",
    "mujoco_version",
    "numpy_version",
    "python_version",
    "timestamp",
)
"""Ordered CSV schema; extra row keys follow, sorted."""

PROVENANCE_COLUMNS: tuple[str, ...] = COLUMNS[COLUMNS.index("dataset") :]
"""The provenance part of the schema (dataset, checksums, config hash, versions, timestamp)."""

REQUIRED_KEYS: tuple[str, ...] = ("env", "method", "seed")
"""Keys every row must have (:func:`validate_row`)."""

GROUP_KEYS: tuple[str, ...] = ("env", "method", "snapshot")
"""What :func:`aggregate` groups by (seeds are aggregated over)."""

STRING_COLUMNS: frozenset[str] = frozenset(
    {"env", "method", "checkpoint_rule", "eval_seeds", "platform", *PROVENANCE_COLUMNS}
)
"""Columns always read back as text (a hash or version may look like a number: ``"1e51234"``)."""

DEFAULT_MARKDOWN_METRICS: tuple[str, ...] = (
    "n_params",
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

# Student t quantiles t(0.975, df) for df = 1..30 (two-sided 95 %); 1.96 beyond (normal limit).
_T975: tuple[float, ...] = (
    12.706204736,
    4.302652730,
    3.182446305,
    2.776445105,
    2.570581836,
    2.446911851,
    2.364624252,
    2.306004135,
    2.262157163,
    2.228138852,
    2.200985160,
    2.178812830,
    2.160368656,
    2.144786688,
    2.131449546,
    2.119905299,
    2.109815578,
    2.100922040,
    2.093024054,
    2.085963447,
    2.079613845,
    2.073873068,
    2.068657610,
    2.063898562,
    2.059538553,
    2.055529439,
    2.051830516,
    2.048407142,
    2.045229642,
    2.042272456,
)

_INT_RE = re.compile(r"^[+-]?\d+$")
_NAN = float("nan")


# --------------------------------------------------------------------------------------------------
# statistics


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion.

    Args:
        successes: number of successes, ``0 <= successes <= n``.
        n: number of trials.
        z: normal quantile (1.96: 95 %).

    Returns:
        ``(low, high)`` within ``[0, 1]``; ``(nan, nan)`` for ``n == 0``.

    Raises:
        ValueError: for ``n < 0`` or ``successes`` outside ``[0, n]``.
    """
    n = int(n)
    successes = int(successes)
    if n < 0:
        raise ValueError(f"wilson_interval: n must be >= 0, got {n}")
    if n == 0:
        return (_NAN, _NAN)
    if not 0 <= successes <= n:
        raise ValueError(f"wilson_interval: successes must be in [0, n={n}], got {successes}")
    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    center = (p + z2 / (2.0 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z2 / (4.0 * n * n)) / denom
    low = 0.0 if successes == 0 else max(0.0, center - half)
    high = 1.0 if successes == n else min(1.0, center + half)
    return (low, high)


def student_t_975(df: int) -> float:
    """Two-sided 95 % Student t quantile ``t(0.975, df)``: a table for df 1..30, 1.96 beyond.

    Raises:
        ValueError: for ``df < 1``.
    """
    if df < 1:
        raise ValueError(f"student_t_975: df must be >= 1, got {df}")
    return _T975[df - 1] if df <= len(_T975) else 1.96


# --------------------------------------------------------------------------------------------------
# rows


def _is_missing(v: Any) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v))


def _plain(v: Any) -> Any:
    """numpy scalars -> Python scalars."""
    if isinstance(v, np.generic):
        return v.item()
    return v


def validate_row(row: Mapping[str, Any], source: str | os.PathLike | None = None) -> None:
    """Check a leaderboard row.

    Args:
        row: the row.
        source: where it comes from (a cell directory or file), used in the messages.

    Raises:
        ValueError: a required key (``env``, ``method``, ``seed``) is missing or empty, or a value is
            not a scalar (number, str, bool, None); the message names the key and the cell.
    """
    where = f"cell {os.fspath(source)!s}" if source is not None else _describe(row)
    if not isinstance(row, Mapping):
        raise ValueError(f"leaderboard row of {where} is a {type(row).__name__}, expected a dict")
    for key in REQUIRED_KEYS:
        if key not in row or _is_missing(row[key]) or row[key] == "":
            raise ValueError(
                f"leaderboard row of {where} is missing required key {key!r} "
                f"(required: {', '.join(REQUIRED_KEYS)}); the cell's row.json must set it"
            )
    for key, types in (("env", str), ("method", str), ("seed", (int, np.integer))):
        value = row[key]
        if isinstance(value, bool) or not isinstance(value, types):
            kind = "an integer" if key == "seed" else "a string"
            raise ValueError(
                f"leaderboard row of {where}: {key!r} is {type(value).__name__} {value!r}, "
                f"expected {kind}"
            )
    for key, value in row.items():
        if not isinstance(key, str):
            raise ValueError(f"leaderboard row of {where}: key {key!r} is not a string")
        value = _plain(value)
        if value is not None and not isinstance(value, (bool, int, float, str)):
            raise ValueError(
                f"leaderboard row of {where}: value of {key!r} is a {type(value).__name__}; "
                "rows are flat dicts of numbers, strings and bools"
            )


def _describe(row: Mapping[str, Any]) -> str:
    if not isinstance(row, Mapping):
        return "<row>"
    parts = [f"{k}={row[k]!r}" for k in REQUIRED_KEYS if k in row]
    return "row(" + ", ".join(parts) + ")" if parts else "row(<no env/method/seed>)"


def _sort_part(v: Any) -> tuple:
    v = _plain(v)
    if _is_missing(v) or v == "":
        return (0,)
    if isinstance(v, (bool, int, float)):
        return (1, float(v), "")
    return (2, 0.0, str(v))


def sort_key(row: Mapping[str, Any]) -> tuple:
    """Leaderboard order: (env, method, seed, snapshot); missing snapshot first, numbers before text."""
    return tuple(_sort_part(row.get(k)) for k in ("env", "method", "seed", "snapshot"))


def _columns_for(rows: Iterable[Mapping[str, Any]]) -> list[str]:
    extra: set[str] = set()
    for r in rows:
        extra.update(k for k in r if k not in COLUMNS)
    return [*COLUMNS, *sorted(extra)]


def _format_cell(v: Any) -> str:
    v = _plain(v)
    if v is None:
        return ""
    if isinstance(v, bool):
        return "True" if v else "False"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return ""
        return repr(v)  # shortest round-trip text; 'inf' / '-inf' for infinities
    return str(v)


def _parse_cell(column: str, text: str) -> Any:
    if column in STRING_COLUMNS:
        return text if text != "" else None
    if text == "":
        return _NAN
    if text in ("True", "False"):
        return text == "True"
    if _INT_RE.match(text):
        return int(text)
    try:
        return float(text)
    except ValueError:
        return text


def write_leaderboard(rows: Sequence[Mapping[str, Any]], path: str | os.PathLike) -> Path:
    """Write the leaderboard CSV atomically.

    Args:
        rows: flat rows (validated by :func:`validate_row`).
        path: target ``.csv``.

    Returns:
        The path. Columns: :data:`COLUMNS` then the extra keys sorted; rows in :func:`sort_key` order;
        ``\\n`` line ends; missing values empty.

    Raises:
        ValueError: for an invalid row.
    """
    for r in rows:
        validate_row(r)
    columns = _columns_for(rows)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for r in sorted(rows, key=sort_key):
        writer.writerow([_format_cell(r.get(c)) for c in columns])
    return atomic_write_text(path, buf.getvalue())


def read_leaderboard(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Read a leaderboard CSV back with its types.

    Returns:
        One dict per row with every column of the file: ``int``/``float``/``bool`` for numbers and
        flags, ``str`` for text, ``nan`` for an empty numeric cell and ``None`` for an empty text
        cell (:data:`STRING_COLUMNS`).
    """
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        try:
            header = next(reader)
        except StopIteration:
            return []
        missing = [k for k in REQUIRED_KEYS if k not in header]
        if missing:
            raise _bad_file(
                path,
                f"has no column(s) {missing}",
                "a leaderboard CSV (header env,method,seed,...)",
            )
        out = []
        for line in reader:
            if not line:
                continue
            if len(line) != len(header):
                raise ValueError(
                    f"{os.fspath(path)}: row {reader.line_num} has {len(line)} fields, "
                    f"header has {len(header)}"
                )
            out.append({c: _parse_cell(c, t) for c, t in zip(header, line, strict=True)})
    return out


def _row_files(cell: Path) -> list[Path]:
    """``row.json`` and ``row_*.json`` of a finished cell (one that has ``row.json``), sorted."""
    if not (cell / "row.json").is_file():
        return []
    return sorted(
        f for f in cell.glob("row*.json") if f.name == "row.json" or f.name.startswith("row_")
    )


def collect_rows(out_dir: str | os.PathLike) -> list[dict[str, Any]]:
    """Read the rows of every finished cell ``out_dir/cells/*/``.

    A cell's rows are in ``row.json`` (written last: it marks the cell finished) and, for extra
    rows such as the earlier Franka snapshots, ``row_<anything>.json``; each file holds one row (an
    object) or a list of rows. Cells without ``row.json`` (unfinished) are skipped.

    Args:
        out_dir: the benchmark output directory (``results/`` by default in ``rmp-bench``).

    Returns:
        The rows in leaderboard order (:func:`sort_key`); ``[]`` when there are no cells. JSON
        ``null`` values become ``nan`` (``None`` in :data:`STRING_COLUMNS`).

    Raises:
        ValueError: a row file that is not valid JSON, not an object (or list of objects), or misses
            a required key; the message names the cell directory.
    """
    rows = []
    cells = (p for p in sorted(Path(out_dir).glob("cells/*")) if p.is_dir())
    for cell in cells:
        for path in _row_files(cell):
            for item in read_row_file(path):
                rows.append(
                    {
                        k: (_NAN if v is None and k not in STRING_COLUMNS else v)
                        for k, v in item.items()
                    }
                )
    rows.sort(key=sort_key)
    return rows


_ROW_FILE = "a leaderboard row file (a JSON object, or a list of them, with env, method, seed)"


def read_row_file(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The rows of one ``row*.json`` file, validated (:func:`validate_row`).

    Raises:
        benchmarks.io.BenchmarkFileError: Not UTF-8 JSON, not an object or a list of objects, or a
            row that :func:`validate_row` refuses; the message names the file.
    """
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except UnicodeDecodeError as err:
        raise _bad_file(path, f"is not UTF-8 text ({err.reason})", _ROW_FILE) from None
    except json.JSONDecodeError as err:
        raise _bad_file(path, f"is not valid JSON ({err})", _ROW_FILE) from None
    items = data if isinstance(data, list) else [data]
    for item in items:
        if not isinstance(item, dict):
            raise _bad_file(path, f"holds a {type(item).__name__}, not an object", _ROW_FILE)
        try:
            validate_row(item, source=path)
        except ValueError as err:
            raise BenchmarkFileError(f"{err}; {_REGENERATE}") from None
    return items


def build_leaderboard(
    out_dir: str | os.PathLike, path: str | os.PathLike | None = None
) -> tuple[Path, list[dict[str, Any]]]:
    """``write_leaderboard(collect_rows(out_dir), path or out_dir/leaderboard.csv)``.

    Returns:
        ``(csv_path, rows)``.
    """
    rows = collect_rows(out_dir)
    target = Path(path) if path is not None else Path(out_dir) / "leaderboard.csv"
    return write_leaderboard(rows, target), rows


# --------------------------------------------------------------------------------------------------
# aggregation


def _numeric(v: Any) -> float | None:
    """Float value of a numeric cell (bools as 0/1), ``None`` for text/missing."""
    v = _plain(v)
    if isinstance(v, bool):
        return float(v)
    if isinstance(v, (int, float)):
        return float(v)
    return None


def aggregate(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Mean, std and 95 % CI over train seeds, per (env, method, snapshot).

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
        One dict per group, in (env, method, snapshot) order, with ``env, method, snapshot,
        n_seeds, seeds`` (e.g. ``"0 1 2"``) and the statistics.
    """
    groups: dict[tuple, list[Mapping[str, Any]]] = {}
    for r in rows:
        validate_row(r)
        snap = _plain(r.get("snapshot"))
        snap = None if _is_missing(snap) or snap == "" else snap
        groups.setdefault((r["env"], r["method"], snap), []).append(r)

    out = []
    for (env, method, snap), members in groups.items():
        members = sorted(members, key=sort_key)
        agg: dict[str, Any] = {
            "env": env,
            "method": method,
            "snapshot": snap if snap is not None else _NAN,
            "n_seeds": len(members),
            "seeds": " ".join(_format_cell(m.get("seed")) for m in members),
        }
        for col in _columns_for(members):
            if col in GROUP_KEYS or col in ("seed", "timestamp"):
                continue
            values = [m.get(col) for m in members]
            nums = [_numeric(v) for v in values]
            is_text = any(isinstance(_plain(v), str) for v in values) or col in STRING_COLUMNS
            if is_text:
                distinct = sorted({str(v) for v in values if not _is_missing(v) and v != ""})
                if distinct:
                    agg[col] = ";".join(distinct)
                continue
            x = np.array([v for v in nums if v is not None and not math.isnan(v)], dtype=float)
            n = x.size
            mean = float(x.mean()) if n else _NAN
            if n >= 2:
                std = float(x.std(ddof=1))
                ci = student_t_975(n - 1) * std / math.sqrt(n)
            else:
                std = ci = _NAN
            agg[f"{col}_mean"] = mean
            agg[f"{col}_std"] = std
            agg[f"{col}_ci"] = ci
        out.append(agg)
    out.sort(key=lambda a: tuple(_sort_part(a.get(k)) for k in GROUP_KEYS))
    return out


# --------------------------------------------------------------------------------------------------
# markdown


def format_number(x: Any, digits: int = 3) -> str:
    """Compact number: ``digits`` significant digits, scientific below 1e-3 or from 1e4.

    ``None``/NaN -> ``"—"``; integers below 1e4 as is; bools as ``True``/``False``.
    """
    x = _plain(x)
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
        ``| env | method | snapshot | n | <metric> ... |`` with ``mean ± ci`` cells (just the mean for a
        single seed, ``—`` where not applicable); the snapshot column only when some row has one.
        Ends with a newline.
    """
    metrics = list(DEFAULT_MARKDOWN_METRICS if metrics is None else metrics)
    metrics = [m for m in metrics if any(f"{m}_mean" in a for a in aggregated)] or metrics
    has_snap = any(not _is_missing(_plain(a.get("snapshot"))) for a in aggregated)
    header = ["env", "method", *(["snapshot"] if has_snap else []), "n", *metrics]
    lines = [
        "| " + " | ".join(header) + " |",
        "|" + "|".join(["---"] * (len(header) - len(metrics)) + ["---:"] * len(metrics)) + "|",
    ]
    for a in aggregated:
        cells = [str(a.get("env", "")), str(a.get("method", ""))]
        if has_snap:
            snap = _plain(a.get("snapshot"))
            if _is_missing(snap):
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
            if not _is_missing(_plain(mean)) and not _is_missing(_plain(ci)):
                text += f" ± {format_number(ci, digits)}"
            cells.append(text)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
