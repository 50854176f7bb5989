"""Reading policy files: validated before use, no code from them ever runs.

:func:`read_policy_file` reads a file written by :meth:`policies.base.BasePolicy.save`
(``torch.load(weights_only=True)``, then the structure checked) into a :class:`PolicyFile`;
:func:`load_policy` rebuilds the policy it names with :func:`policies.make_policy` and loads its
weights. Anything else raises :class:`~policies.base.CheckpointError` saying what a valid file is
(:data:`~policies.base.VALID_FILE`).
"""

from __future__ import annotations

import json
import math
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from policies.base import (
    FORMAT,
    FORMAT_VERSION,
    HEADER_KEYS,
    VALID_FILE,
    BasePolicy,
    CheckpointError,
)
from policies.registry import POLICY_NAMES, canonical_env_id, make_policy

__all__ = ["PolicyFile", "load_policy", "read_policy_file"]

_FLOAT_DTYPES = {"float32": torch.float32, "float64": torch.float64}


def load_policy(path: str | os.PathLike, cls: type[BasePolicy] = BasePolicy) -> BasePolicy:
    """Rebuild a policy written by :meth:`~policies.base.BasePolicy.save`, validated before use.

    Reads the file with :func:`read_policy_file` (``torch.load(weights_only=True)``: no code
    runs), rebuilds the policy with ``make_policy(name, env_id, **config)``, checks the tensor
    names, shapes and dtypes and the action box against the rebuilt policy, then loads the
    weights.

    Args:
        path: The file.
        cls: The policy class the file must hold (e.g. :class:`~policies.mlp.MLPPolicy`).

    Raises:
        FileNotFoundError: no file at ``path``.
        CheckpointError: the file is not a policy file of this package, or it does not fit
            the policy it names (the message says what differs), or it holds no ``cls``.
    """
    f = read_policy_file(path)
    policy = f.build()
    if not isinstance(policy, cls):
        raise CheckpointError(
            f"{path}: holds a {type(policy).__name__} ({f.name!r}), not a {cls.__name__}; "
            "load it with load_policy(path)"
        )
    return policy


@dataclass(frozen=True)
class PolicyFile:
    """The validated contents of a policy file (:func:`read_policy_file`).

    Attributes:
        path: Where it was read from.
        name, env_id, config: The ``make_policy`` arguments.
        dtype: Floating dtype of its tensors.
        action_low, action_high: The action box it was saved with (``None``: none).
        state_dict: name -> CPU tensor.
    """

    path: Path
    name: str
    env_id: str
    config: dict[str, Any]
    dtype: torch.dtype
    action_low: tuple[float, ...] | None
    action_high: tuple[float, ...] | None
    state_dict: dict[str, Tensor]

    def error(self, what: str) -> CheckpointError:
        return CheckpointError(f"{self.path}: {what}")

    def check_against(self, policy: BasePolicy, *, strict: bool = True) -> None:
        """Compare tensor names/shapes/dtypes and the action box with a built ``policy``.

        Args:
            policy: The policy the file should fit (built by :meth:`build` or by the caller).
            strict: Also refuse tensors the policy lacks and tensors the file lacks (``False``:
                only the common names are compared, e.g. a one-obstacle file in a bigger tree).

        Raises:
            CheckpointError: naming the first differences and what the policy expects.
        """
        own = policy.state_dict()
        if strict:
            missing = sorted(set(own) - set(self.state_dict))
            unexpected = sorted(set(self.state_dict) - set(own))
            if missing or unexpected:
                raise self.error(
                    f"its tensors do not match the {self.name!r} policy for {self.env_id} built "
                    f"from its config {self.config}: missing {missing[:5]}"
                    f"{' ...' if len(missing) > 5 else ''}, unexpected {unexpected[:5]}"
                    f"{' ...' if len(unexpected) > 5 else ''} ({len(own)} expected); the file was "
                    "written by a different version of the policy: retrain it (rmp-bench run "
                    "regenerates missing cells)"
                )
        bad = [
            f"{k}: file {tuple(v.shape)} vs policy {tuple(own[k].shape)}"
            for k, v in self.state_dict.items()
            if k in own and tuple(v.shape) != tuple(own[k].shape)
        ]
        bad += [
            f"{k}: file {v.dtype} vs policy {own[k].dtype}"
            for k, v in self.state_dict.items()
            if k in own and _dtype_kind_differs(v, own[k])
        ]
        if bad:
            raise self.error(
                f"tensor shapes/dtypes do not match the {self.name!r} policy for {self.env_id}: "
                f"{bad[:5]}; the file was written for a different policy size: retrain it"
            )
        if self.action_low is not None and policy.action_low is not None:
            same = np.array_equal(
                np.float32(self.action_low), policy.action_low
            ) and np.array_equal(np.float32(self.action_high), policy.action_high)
            if not same:
                raise self.error(
                    f"it was saved with the action box low={list(self.action_low)}, "
                    f"high={list(self.action_high)}, but the task spec of {self.env_id} is now "
                    f"low={policy.action_low.tolist()}, high={policy.action_high.tolist()}; it "
                    "was trained for a different version of the task: retrain it"
                )

    def build(self) -> BasePolicy:
        """``make_policy(name, env_id, **config)`` in the file's dtype with its weights loaded."""
        try:
            policy = make_policy(self.name, self.env_id, **self.config)
        except (TypeError, ValueError) as e:
            raise self.error(
                f"its header does not build a policy: make_policy({self.name!r}, "
                f"{self.env_id!r}, **{self.config}) failed: {e}"
            ) from e
        self.check_against(policy)
        policy.to(self.dtype)
        policy.load_state_dict(self.state_dict)
        return policy


def _load_failure(e: Exception) -> str:
    """The informative part of a ``torch.load(weights_only=True)`` failure (no advice to unpickle)."""
    text = str(e)
    if "WeightsUnpickler error:" in text:
        rest = text.split("WeightsUnpickler error:", 1)[1]
        line = next((ln.strip() for ln in rest.splitlines() if ln.strip()), "")
        line = line.split(" Please use `torch.serialization", 1)[0]
    else:
        line = f"{type(e).__name__}: {text.strip()[:200] or 'unreadable'}"
    return f"it is not a torch.save file of tensors and plain containers ({line[:200]})"


def _dtype_kind_differs(a: Tensor, b: Tensor) -> bool:
    """Floating vs not, or two different non-floating dtypes (floats are cast to one dtype)."""
    if a.is_floating_point() or b.is_floating_point():
        return a.is_floating_point() != b.is_floating_point()
    return a.dtype != b.dtype


def _not_ours(path: Path, why: str) -> CheckpointError:
    return CheckpointError(f"{path}: not a policy file of rmp-envs ({why}); {VALID_FILE}")


def read_policy_file(path: str | os.PathLike) -> PolicyFile:
    """Read and validate a policy file without running any code from it.

    ``torch.load(path, map_location="cpu", weights_only=True)`` (PyTorch's restricted unpickler:
    tensors and plain containers only; a file that needs anything else, e.g. a crafted pickle,
    is refused before any of it executes), then the structure is checked: the format tag and
    version, the JSON header (name, env id, config, dtype, action box; types), the state dict
    (str -> tensor, one floating dtype, finite values).

    Args:
        path: The file.

    Returns:
        A :class:`PolicyFile`; :meth:`PolicyFile.build` turns it into the policy.

    Raises:
        FileNotFoundError: no file at ``path``.
        CheckpointError: anything else is wrong; the message says what and what a valid file is.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such policy file ({VALID_FILE})")
    try:
        with warnings.catch_warnings():  # e.g. "Detected pickle protocol 4": it is refused anyway
            warnings.simplefilter("ignore")
            payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # any failure of the restricted loader means "not ours"
        raise _not_ours(path, f"the restricted loader refused it: {_load_failure(e)}") from None
    if not isinstance(payload, dict):
        raise _not_ours(path, f"it holds a {type(payload).__name__}, not a dict")
    if payload.get("format") == FORMAT:
        version = payload.get("version")
        if version != FORMAT_VERSION:
            raise CheckpointError(
                f"{path}: policy file version {version!r} is not supported by this version of "
                f"rmp-envs (it reads version {FORMAT_VERSION}); use the rmp-envs version that "
                "wrote it or retrain the policy"
            )
        keys = set(payload) - {"format", "version"}
        # the benchmark's cell checkpoints (benchmarks.protocol.methods.save_checkpoint) add the
        # method name (str) and the train seed (int)
        if not {"header", "state_dict"} <= keys or not keys - {"header", "state_dict"} <= {
            "method",
            "seed",
        }:
            raise _not_ours(path, f"keys {sorted(map(str, payload))}")
        if "method" in keys and not isinstance(payload["method"], str):
            raise _not_ours(path, f"its method is a {type(payload['method']).__name__}, not a str")
        if "seed" in keys and (
            isinstance(payload["seed"], bool) or not isinstance(payload["seed"], int)
        ):
            raise _not_ours(path, f"its seed is a {type(payload['seed']).__name__}, not an int")
        if not isinstance(payload["header"], str):
            raise _not_ours(path, "its header is not a JSON string")
        try:
            header = json.loads(payload["header"])
        except json.JSONDecodeError as e:
            raise _not_ours(path, f"its header is not valid JSON: {e}") from None
        return _validated(path, header, payload["state_dict"])
    if payload and all(isinstance(v, Tensor) for v in payload.values()):
        raise _not_ours(
            path,
            f"it is a bare state dict of {len(payload)} tensors (e.g. a training snapshot or "
            "another library's weights) without the header that says which policy it is",
        )
    raise _not_ours(path, f"a dict with keys {sorted(map(str, payload))[:8]}")


def _validated(path: Path, header: Any, state_dict: Any) -> PolicyFile:
    def bad(what: str) -> CheckpointError:
        return CheckpointError(f"{path}: invalid policy file header: {what}; {VALID_FILE}")

    if not isinstance(header, dict):
        raise bad(f"expected a JSON object, got {type(header).__name__}")
    missing, extra = sorted(HEADER_KEYS - set(header)), sorted(set(header) - HEADER_KEYS)
    if missing or extra:
        raise bad(f"missing keys {missing}, unknown keys {extra}")
    name, env_id, config = header["name"], header["env_id"], header["config"]
    if not isinstance(name, str) or name not in POLICY_NAMES:
        raise bad(f"name {name!r} is not one of {list(POLICY_NAMES)}")
    try:
        env_id = canonical_env_id(env_id) if isinstance(env_id, str) else None
    except ValueError as e:
        raise bad(str(e)) from None
    if env_id is None:
        raise bad(f"env_id must be a string, got {header['env_id']!r}")
    if not isinstance(config, dict) or not all(isinstance(k, str) for k in config):
        raise bad(f"config must be an object with string keys, got {config!r}")
    low, high = header["action_low"], header["action_high"]
    for k, v in (("action_low", low), ("action_high", high)):
        if v is not None and (
            not isinstance(v, list)
            or not all(isinstance(x, int | float) and math.isfinite(x) for x in v)
        ):
            raise bad(f"{k} must be a list of finite numbers or null, got {v!r}")
    low = None if low is None else tuple(float(x) for x in low)
    high = None if high is None else tuple(float(x) for x in high)
    if not isinstance(state_dict, dict) or not all(
        isinstance(k, str) and isinstance(v, Tensor) for k, v in state_dict.items()
    ):
        raise CheckpointError(
            f"{path}: its state_dict must map parameter names to tensors; {VALID_FILE}"
        )
    dtypes = {v.dtype for v in state_dict.values() if v.is_floating_point()}
    dtype = _FLOAT_DTYPES.get(header["dtype"])
    if dtype is None:
        raise bad(f"dtype {header['dtype']!r} is not one of {sorted(_FLOAT_DTYPES)}")
    if dtypes - {dtype}:
        raise CheckpointError(
            f"{path}: its tensors have dtypes {sorted(map(str, dtypes))} but the header says "
            f"{dtype}; a policy file holds one floating dtype"
        )
    for k, v in state_dict.items():
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise CheckpointError(
                f"{path}: tensor {k!r} holds NaN or inf; the weights are broken (retrain)"
            )
    return PolicyFile(
        path=path,
        name=name,
        env_id=env_id,
        config=dict(config),
        dtype=dtype,
        action_low=low,
        action_high=high,
        state_dict=dict(state_dict),
    )
