"""The leaderboard: a long-format CSV, one row per (env, method, train seed[, snapshot]).

Aggregates and the Markdown table are derived views in :mod:`benchmarks.report.summary`.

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
  2d1level, 5 % on 2d2level and the Franka, :func:`benchmarks.protocol.evaluate.lyapunov_rtol`, measured
  by ``python -m tools.studies.lyapunov_zoh``),
  ``lyapunov_max_increase`` (the largest rise per step over the row's rollouts, relative to
  ``|V0|``), ``action_clip_rate``;
- Franka ratios to the expert (mean, std over test trajectories): ``time_ratio_*``,
  ``conf_length_ratio_*``, ``ee_length_ratio_*``, ``goal_distance_ratio_*``; ``final_goal_distance``;
- cost: ``train_seconds, eval_seconds``;
- protocol: ``episodes, eval_seeds, checkpoint_rule, train_iterations``, ``expert_labels`` (the
  expert-labelled samples the learner was trained on: the train split for BC, demonstrations plus
  every DAgger label for ``<method>+dagger``) and ``dagger_rounds``;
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
The CSV is written with the standard library ``csv`` module and read with ``pandas.read_csv``;
:func:`aggregate` groups with pandas and :func:`to_markdown` renders the table.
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
from benchmarks.protocol.stats import student_t_975, wilson_interval

__all__ = [
    "COLUMNS",
    "GROUP_KEYS",
    "REQUIRED_KEYS",
    "STRING_COLUMNS",
    "build_leaderboard",
    "collect_rows",
    "columns_for",
    "format_cell",
    "is_missing",
    "plain_value",
    "read_leaderboard",
    "read_row_file",
    "sort_key",
    "sort_part",
    "student_t_975",
    "validate_row",
    "wilson_interval",
    "write_leaderboard",
]

COLUMNS: tuple[str, ...] = (
    "env",
    "env_kwargs",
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
    "expert_labels",
    "dagger_rounds",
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

GROUP_KEYS: tuple[str, ...] = ("env", "env_kwargs", "method", "snapshot")
"""What :func:`aggregate` groups by (seeds are aggregated over)."""

STRING_COLUMNS: frozenset[str] = frozenset(
    {
        "env",
        "env_kwargs",
        "method",
        "checkpoint_rule",
        "eval_seeds",
        "platform",
        "cpu",
        *PROVENANCE_COLUMNS,
    }
)
"""Columns always read back as text (a hash or version may look like a number: ``"1e51234"``)."""

_INT_RE = re.compile(r"^[+-]?\d+$")
_NAN = float("nan")


# --------------------------------------------------------------------------------------------------
# rows


def is_missing(v: Any) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v))


def plain_value(v: Any) -> Any:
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
        if key not in row or is_missing(row[key]) or row[key] == "":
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
        value = plain_value(value)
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


def sort_part(v: Any) -> tuple:
    v = plain_value(v)
    if is_missing(v) or v == "":
        return (0,)
    if isinstance(v, (bool, int, float)):
        return (1, float(v), "")
    return (2, 0.0, str(v))


def sort_key(row: Mapping[str, Any]) -> tuple:
    """Leaderboard order: (env, env_kwargs, method, seed, snapshot); missing first, numbers first."""
    return tuple(sort_part(row.get(k)) for k in ("env", "env_kwargs", "method", "seed", "snapshot"))


def columns_for(rows: Iterable[Mapping[str, Any]]) -> list[str]:
    extra: set[str] = set()
    for r in rows:
        extra.update(k for k in r if k not in COLUMNS)
    return [*COLUMNS, *sorted(extra)]


def format_cell(v: Any) -> str:
    v = plain_value(v)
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
    columns = columns_for(rows)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for r in sorted(rows, key=sort_key):
        writer.writerow([format_cell(r.get(c)) for c in columns])
    return atomic_write_text(path, buf.getvalue())


def read_leaderboard(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Read a leaderboard CSV back with its types (``pandas.read_csv`` of the text, then typed).

    Returns:
        One dict per row with every column of the file: ``int``/``float``/``bool`` for numbers and
        flags, ``str`` for text, ``nan`` for an empty numeric cell and ``None`` for an empty text
        cell (:data:`STRING_COLUMNS`).

    Raises:
        ValueError: a row with another number of fields than the header (the message names it).
    """
    import pandas as pd

    try:
        df = pd.read_csv(path, dtype=str, keep_default_na=False, na_filter=False)
    except pd.errors.EmptyDataError:
        return []
    except pd.errors.ParserError as err:
        raise ValueError(f"{os.fspath(path)}: {err}") from err
    missing = [k for k in REQUIRED_KEYS if k not in df.columns]
    if missing:
        raise _bad_file(
            path, f"has no column(s) {missing}", "a leaderboard CSV (header env,method,seed,...)"
        )
    return [
        {c: _parse_cell(c, t) for c, t in zip(df.columns, values, strict=True)}
        for values in df.itertuples(index=False, name=None)
    ]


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
