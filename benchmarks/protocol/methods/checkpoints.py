"""Policy checkpoints of the benchmark's cells: tensors and plain types, loaded without pickle."""

from __future__ import annotations

import io
import json
import os
from pathlib import Path
from typing import Any

import torch

from benchmarks.io import atomic_write_bytes
from benchmarks.protocol.methods.policy import build_policy
from benchmarks.protocol.methods.registry import MethodError
from policies.base import FORMAT, FORMAT_VERSION, BasePolicy

__all__ = ["load_checkpoint", "read_checkpoint", "save_checkpoint"]


def save_checkpoint(
    path: str | os.PathLike, policy: BasePolicy, method: str, seed: int, state_dict=None
) -> Path:
    """Write a policy checkpoint atomically (tensors and plain types only: loads without pickle).

    The payload is a :meth:`policies.base.BasePolicy.save` file (``format, version, header,
    state_dict``) plus ``method`` and ``seed``, so built-in checkpoints also load with
    :func:`policies.files.load_policy`. The bytes depend on the contents only.
    """
    sd = policy.state_dict() if state_dict is None else state_dict
    payload = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        # a new str object: pickle's memo (and so the bytes) must not depend on which strings
        # happen to be the same object
        "header": json.dumps(policy.header(), allow_nan=False).encode().decode(),
        "state_dict": {k: v.detach().cpu() for k, v in sd.items()},
        "method": method.encode().decode(),
        "seed": int(seed),
    }
    buf = io.BytesIO()  # in memory: the archive's inner name does not depend on a temporary name
    torch.save(payload, buf)
    return atomic_write_bytes(path, buf.getvalue())


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """The payload of :func:`save_checkpoint` (``torch.load(weights_only=True)``) as
    ``{name, env_id, config, state_dict, method, seed}``; a file of ``BasePolicy.save`` (no
    method, seed) reads as its registry name and its config's seed."""
    try:
        payload = torch.load(Path(path), map_location="cpu", weights_only=True)
    except Exception as err:
        raise MethodError(f"{path}: not a readable checkpoint ({err})") from err
    keys = ("format", "version", "header", "state_dict")
    if not isinstance(payload, dict) or any(k not in payload for k in keys):
        raise MethodError(f"{path}: not a checkpoint written by save_checkpoint (needs {keys})")
    if (payload["format"], payload["version"]) != (FORMAT, FORMAT_VERSION):
        raise MethodError(
            f"{path}: checkpoint format {payload['format']!r} version {payload['version']!r}, "
            f"expected {FORMAT!r} version {FORMAT_VERSION}"
        )
    try:
        header = json.loads(payload["header"])
    except (TypeError, json.JSONDecodeError) as err:
        raise MethodError(f"{path}: its header is not a JSON string ({err})") from err
    if not isinstance(payload["state_dict"], dict) or not isinstance(header.get("config"), dict):
        raise MethodError(f"{path}: state_dict and config must be dicts")
    out = {k: header.get(k) for k in ("name", "env_id", "config")}
    out["state_dict"] = payload["state_dict"]
    # files of BasePolicy.save carry no method/seed: the registry name and the config's seed
    out["method"] = payload.get("method", out["name"])
    out["seed"] = payload.get("seed", int(out["config"].get("seed", 0)))
    return out


def load_checkpoint(path: str | os.PathLike) -> BasePolicy:
    """Rebuild the policy of a checkpoint (or snapshot) through its method's factory."""
    payload = read_checkpoint(path)
    policy = build_policy(payload["method"], payload["env_id"], seed=payload["seed"])
    policy.load_state_dict(payload["state_dict"])
    return policy
