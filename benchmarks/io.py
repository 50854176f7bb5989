"""Atomic, deterministic file output of the benchmark.

Every artifact the benchmark writes (``config.json``, ``row.json``, ``curve.csv``, ``rollouts.npz``,
``leaderboard.csv``, plots) goes through these helpers so that

- a reader never sees a half-written file: data goes to a temporary file in the *same* directory,
  is flushed and ``fsync``-ed, then ``os.replace``-d onto the target (atomic on POSIX and Windows);
- the same content gives the same bytes: JSON with sorted keys, ``.npz`` archives built with fixed
  zip timestamps (``numpy.savez`` stamps the current time into each member).

Also here: :func:`sha256_file` (dataset checksums) and :func:`config_hash` (the ``<hash8>`` of a
cell directory and the ``config_hash`` leaderboard column).

Reading back: every file the benchmark reads again (cell files, curves, rows) is *data*, parsed and
validated before use: :func:`read_json` (JSON, an object with the expected keys and types),
:func:`read_npz` (``numpy.load(allow_pickle=False)``: a pickled or object array is refused, never
unpickled), :func:`read_csv_numbers` (a CSV of numbers with the expected header). A file that is not
what ``rmp-bench`` writes raises :class:`BenchmarkFileError` naming the file, what was wrong and how
to regenerate it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import json
import os
import tempfile
import zipfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "NUMBER",
    "BenchmarkFileError",
    "atomic_savez",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "canonical_json",
    "check_value",
    "config_hash",
    "path_safe",
    "read_csv_numbers",
    "read_json",
    "read_npz",
    "sha256_bytes",
    "sha256_file",
    "to_jsonable",
]

_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)


def atomic_write(path: str | os.PathLike, writer: Callable[[str], Any]) -> Path:
    """Write a file atomically through a callback that writes to a temporary path.

    The temporary file lives in the target's directory (``os.replace`` must not cross file
    systems) and is named ``.<name>.<random>.tmp``; it is removed if ``writer`` raises.

    Args:
        path: the target file; parent directories are created.
        writer: ``writer(tmp_path)`` writes the complete content to ``tmp_path`` (str) and closes it.

    Returns:
        The target path.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        writer(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give what open() would
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _fsync_dir(directory: Path) -> None:
    """Best-effort fsync of a directory so the rename itself is durable (no-op on Windows)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (tmp file in the same dir, fsync, ``os.replace``)."""

    def _w(tmp: str) -> None:
        with open(tmp, "wb") as fh:
            fh.write(data)

    return atomic_write(path, _w)


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically; newlines are written as given (no translation)."""
    return atomic_write_bytes(path, text.encode(encoding))


def to_jsonable(obj: Any) -> Any:
    """Convert ``obj`` to plain JSON types.

    Dataclasses become dicts of their fields (like :func:`dataclasses.asdict`), mappings become
    dicts with ``str`` keys,
    tuples/lists/sets become lists (sets sorted), numpy scalars and arrays become Python numbers and
    lists, ``Path`` becomes ``str``. Non-finite floats are kept (``json`` writes ``NaN``/``Infinity``).

    Raises:
        TypeError: for an object of another type (the message names the type).
    """
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, (set, frozenset)):
        return sorted(to_jsonable(v) for v in obj)
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(
        f"cannot convert {type(obj).__name__} to JSON; pass plain types, numpy values or dataclasses"
    )


def canonical_json(obj: Any, indent: int | None = None) -> str:
    """JSON text of ``obj`` with sorted keys (see :func:`to_jsonable` for the accepted types).

    With ``indent=None`` the separators are compact (``","`` and ``":"``): the canonical form hashed by
    :func:`config_hash`.
    """
    separators = (",", ":") if indent is None else (",", ": ")
    return json.dumps(
        to_jsonable(obj), sort_keys=True, indent=indent, separators=separators, ensure_ascii=False
    )


def atomic_write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as JSON (sorted keys, indent 2, trailing newline) atomically."""
    return atomic_write_text(path, canonical_json(obj, indent=2) + "\n")


def atomic_savez(path: str | os.PathLike, **arrays: Any) -> Path:
    """Deterministic, atomic ``numpy.savez``: the same arrays give the same bytes.

    Members are ``<name>.npy`` (as ``np.load`` expects), in sorted name order, with a fixed timestamp
    (1980-01-01) and fixed permissions, stored uncompressed like ``np.savez``. Object arrays are
    refused (they would need pickle).

    Args:
        path: target file (``.npz`` is *not* appended).
        **arrays: name -> array-like.

    Returns:
        The target path.
    """
    buf = io.BytesIO()
    method = zipfile.ZIP_STORED  # like np.savez; np.load reads it memory-cheaply
    with zipfile.ZipFile(buf, "w", compression=method) as zf:
        for name in sorted(arrays):
            arr = np.asarray(arrays[name])
            if arr.dtype == object:
                raise TypeError(
                    f"atomic_savez: array {name!r} has dtype object; pickle is not allowed"
                )
            member = io.BytesIO()
            np.save(member, arr, allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_EPOCH)
            info.compress_type = method
            info.external_attr = 0o644 << 16
            info.create_system = 3
            zf.writestr(info, member.getvalue())
    return atomic_write_bytes(path, buf.getvalue())


def sha256_bytes(data: bytes) -> str:
    """Hex sha256 of ``data``."""
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | os.PathLike, chunk_size: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(chunk_size), b""):
            h.update(chunk)
    return h.hexdigest()


def config_hash(obj: Any, length: int = 12) -> str:
    """Short content hash of a configuration.

    sha256 of :func:`canonical_json` (dataclasses via :func:`dataclasses.asdict`, sorted keys, compact
    separators), first ``length`` hex characters (12 by default; cell directories use the first 8).
    Floats hash by their ``repr``, so ``1`` and ``1.0`` differ; NaN is allowed.
    """
    text = canonical_json(obj)
    return sha256_bytes(text.encode("utf-8"))[:length]


# --------------------------------------------------------------------------------------------------
# reading back (validated)


class BenchmarkFileError(ValueError):
    """A file the benchmark reads back is not what ``rmp-bench`` writes (the message names it)."""


NUMBER: tuple[type, ...] = (int, float)
"""Expected type of a numeric JSON value (a bool is not a number here)."""

_REGENERATE = "delete it (or its cell directory) and rerun the command to regenerate it"


def _bad(path: str | os.PathLike, problem: str, expected: str) -> BenchmarkFileError:
    return BenchmarkFileError(f"{os.fspath(path)}: {problem}; expected {expected}; {_REGENERATE}")


_TYPE_NAMES = {"str": "a string", "dict": "an object", "list": "a list", "bool": "a bool"}


def _type_names(types: type | tuple[type, ...]) -> str:
    types = types if isinstance(types, tuple) else (types,)
    if types == NUMBER:
        return "a number"
    return " or ".join(_TYPE_NAMES.get(t.__name__, t.__name__) for t in types)


def check_value(path, key: str, value: Any, types: type | tuple[type, ...], expected: str) -> None:
    """Raise :class:`BenchmarkFileError` unless ``value`` is of ``types`` (bools only if listed)."""
    types_t = types if isinstance(types, tuple) else (types,)
    if (isinstance(value, bool) and bool not in types_t) or not isinstance(value, types_t):
        raise _bad(
            path,
            f"{key!r} is {type(value).__name__} {value!r:.40}, not {_type_names(types)}",
            expected,
        )


def read_json(
    path: str | os.PathLike,
    expected: str,
    *,
    keys: Mapping[str, type | tuple[type, ...]] | None = None,
) -> dict[str, Any]:
    """Read a JSON object written by the benchmark and check its keys.

    Args:
        path: The file.
        expected: What the file should be (for the message), e.g. ``"a cell's train.json"``.
        keys: Required keys and their types (:data:`NUMBER` for numbers); other keys are allowed.

    Returns:
        The object.

    Raises:
        FileNotFoundError: The file does not exist.
        BenchmarkFileError: Not UTF-8 JSON, not an object, a key missing or of the wrong type.
    """
    try:
        text = Path(path).read_text(encoding="utf-8")
        data = json.loads(text)
    except UnicodeDecodeError as err:
        raise _bad(path, f"is not UTF-8 text ({err.reason})", expected) from None
    except json.JSONDecodeError as err:
        raise _bad(path, f"is not valid JSON ({err})", expected) from None
    if not isinstance(data, dict):
        raise _bad(path, f"holds a JSON {type(data).__name__}, not an object", expected)
    for key, types in (keys or {}).items():
        if key not in data:
            raise _bad(path, f"has no {key!r}", expected)
        check_value(path, key, data[key], types, expected)
    return data


def read_npz(
    path: str | os.PathLike, expected: str, *, required: tuple[str, ...] = ()
) -> dict[str, np.ndarray]:
    """Read a ``.npz`` of numeric arrays without pickle.

    Args:
        path: The file.
        expected: What the file should be (for the message).
        required: Array names that must be present.

    Returns:
        name -> array (bool, integer or float dtype).

    Raises:
        FileNotFoundError: The file does not exist.
        BenchmarkFileError: Not an ``.npz`` archive, a pickled / object / text array (refused, never
            unpickled), or a required array missing.
    """
    try:
        with np.load(path, allow_pickle=False) as z:
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise _bad(path, "is a single .npy array, not an .npz archive", expected)
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise
    except BenchmarkFileError:
        raise
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        raise _bad(
            path, f"cannot be read as numeric arrays without pickle ({err})", expected
        ) from None
    for name, arr in arrays.items():
        if arr.dtype.kind not in "biuf":
            raise _bad(path, f"array {name!r} has dtype {arr.dtype}, not a number type", expected)
    missing = [k for k in required if k not in arrays]
    if missing:
        raise _bad(path, f"has no array(s) {missing}", expected)
    return arrays


def read_csv_numbers(
    path: str | os.PathLike, expected: str, *, columns: tuple[str, ...]
) -> list[dict[str, float]]:
    """Read a CSV of numbers whose header starts with ``columns`` (empty cells -> NaN).

    Raises:
        FileNotFoundError: The file does not exist.
        BenchmarkFileError: Another header, a row with another number of fields, or a cell that is
            not a number (the message names the line).
    """
    import csv

    try:
        with open(path, newline="", encoding="utf-8") as fh:
            lines = list(csv.reader(fh))
    except UnicodeDecodeError as err:
        raise _bad(path, f"is not UTF-8 text ({err.reason})", expected) from None
    except csv.Error as err:
        raise _bad(path, f"is not valid CSV ({err})", expected) from None
    if not lines or tuple(lines[0][: len(columns)]) != columns:
        got = lines[0] if lines else "nothing"
        raise _bad(path, f"has header {got}, not {list(columns)}", expected)
    header = lines[0]
    rows = []
    for lineno, line in enumerate(lines[1:], start=2):
        if not line:
            continue
        if len(line) != len(header):
            raise _bad(
                path, f"line {lineno} has {len(line)} fields, the header {len(header)}", expected
            )
        row = {}
        for name, text in zip(header, line, strict=True):
            try:
                row[name] = float(text) if text != "" else float("nan")
            except ValueError:
                raise _bad(
                    path, f"line {lineno}: {name} = {text!r} is not a number", expected
                ) from None
        rows.append(row)
    return rows


def path_safe(method: str) -> str:
    """A method name as it appears in directory names (``module.path:function`` -> ``...-function``)."""
    return method.replace(":", "-").replace("/", "-")
