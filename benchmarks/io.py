"""Atomic, deterministic file output of the benchmark.

Every artifact the benchmark writes (``config.json``, ``row.json``, ``curve.csv``, ``rollouts.npz``,
``leaderboard.csv``, plots) goes through these helpers so that

- a reader never sees a half-written file: data goes to a temporary file in the *same* directory,
  is flushed and ``fsync``-ed, then ``os.replace``-d onto the target (atomic on POSIX and Windows);
- the same content gives the same bytes: JSON with sorted keys, ``.npz`` archives built with fixed
  zip timestamps (``numpy.savez`` stamps the current time into each member).

Also here: :func:`sha256_file` (dataset checksums) and :func:`config_hash` (the ``<hash8>`` of a
cell directory and the ``config_hash`` leaderboard column).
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
    "atomic_savez",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "canonical_json",
    "config_hash",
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

    Dataclasses go through :func:`dataclasses.asdict`, mappings become dicts with ``str`` keys,
    tuples/lists/sets become lists (sets sorted), numpy scalars and arrays become Python numbers and
    lists, ``Path`` becomes ``str``. Non-finite floats are kept (``json`` writes ``NaN``/``Infinity``).

    Raises:
        TypeError: for an object of another type (the message names the type).
    """
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_jsonable(dataclasses.asdict(obj))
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
