"""The policy protocol shared by experts, RMPfusion learners and MLP baselines.

Every policy is a torch module that maps a (batched or single) observation dict to an
acceleration. :class:`BasePolicy` writes the conversion, stable-baselines3's ``predict`` protocol,
``save``/``load`` and the parameter count once; subclasses implement :meth:`act`.

Actions: :meth:`BasePolicy.act`, :meth:`~BasePolicy.forward` (and ``evaluate`` of the RMP
policies) return the policy's **raw** acceleration. :meth:`BasePolicy.predict` returns what an
SB3 loop executes: the action clipped to the task's action box, exactly as stable-baselines3's
``BasePolicy.predict`` clips a non-squashed ``Box`` action (``np.clip(actions, low, high)`` in
float32). The box comes from the task spec of the policy's env id in the policies layer
(:func:`policies.registry.action_bounds`: +-100 m/s^2 per axis for the 2-D tasks,
:data:`policies.robots.panda.ACCELERATION_LIMITS` for FrankaObstacle), the same numbers as the env's
``action_space``.

Observations given to ``forward``/``predict``/``evaluate`` are checked: a NaN or inf anywhere
raises :class:`ObservationError` naming the key and the index (one ``isfinite`` per key).

Policy files (:meth:`BasePolicy.save`) are data, never code: a ``torch.save`` zip holding only a
dict with a format tag, a JSON header string and a flat ``{name: tensor}`` state dict, read with
``torch.load(weights_only=True)`` (no arbitrary unpickling) and validated before use
(:func:`read_policy_file`); anything else raises :class:`CheckpointError` saying what a valid file
is.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "VALID_FILE",
    "BasePolicy",
    "CheckpointError",
    "ObsDict",
    "ObservationError",
    "PolicyFile",
    "check_finite_observation",
    "read_policy_file",
]

ObsDict = Mapping[str, Any]

FORMAT = "rmp-envs-policy"
"""The ``"format"`` tag of a policy file written by :meth:`BasePolicy.save`."""
FORMAT_VERSION = 2
"""Current policy file version. Version 1 (a dict ``format=1, name, env_id, config, state_dict``,
written before the JSON header) is still read when its contents load with
``torch.load(weights_only=True)``; re-save it with ``BasePolicy.load(old).save(new)``."""

_HEADER_KEYS = frozenset({"name", "env_id", "config", "dtype", "action_low", "action_high"})
_FLOAT_DTYPES = {"float32": torch.float32, "float64": torch.float64}

VALID_FILE = (
    f"a policy file is a torch.save zip written by policies.base.BasePolicy.save: a dict "
    f"{{'format': {FORMAT!r}, 'version': {FORMAT_VERSION}, 'header': <JSON string with "
    f"{sorted(_HEADER_KEYS)}>, 'state_dict': {{<name>: <tensor>}}}} that loads with "
    "torch.load(weights_only=True)"
)
"""What a valid policy file is (quoted by every :class:`CheckpointError`)."""


_NUMPY_DTYPES = {torch.float32: np.float32, torch.float64: np.float64}
"""Policy dtypes whose numpy observations :meth:`BasePolicy.as_tensors` converts in numpy."""


class ObservationError(ValueError):
    """An observation given to a policy is not usable (non-finite values)."""


class CheckpointError(ValueError):
    """A file is not a valid policy file of this package (or does not fit the policy it names)."""


_SMALL_ARRAY = 64


def _all_finite(a: np.ndarray) -> bool:
    """``np.isfinite(a).all()``; for a small array (an observation or action of one state) as a
    Python loop over its values: 3 against 9 us for a 2-D observation, and measurably cheaper for
    the policy call that follows (40 us less per 2d2level ``predict``: the ufunc machinery evicts
    the policy's code and data from the CPU caches)."""
    if a.size <= _SMALL_ARRAY:
        return all(map(math.isfinite, a.ravel().tolist()))
    return bool(np.isfinite(a).all())


def check_finite_observation(obs: Mapping[str, Tensor], who: str) -> None:
    """Raise :class:`ObservationError` if any tensor of ``obs`` holds a NaN or inf.

    Fast path: one sum per key and one ``isfinite`` of the sums, one host sync (a NaN or inf
    anywhere makes its key's sum non-finite; about 10-20 us for 1 to 10,000 states). Only when a
    sum is not finite (a bad entry, or finite values whose sum overflows) is every key checked
    exactly, and the key and index of the first bad entry are reported.

    Args:
        obs: key -> tensor (any shape; batched ``(B, ...)`` observations give ``(b, ...)`` indices).
        who: Names the policy in the message (e.g. ``"expert policy for rmp_envs/2d1level-v0"``).
    """
    if not obs:
        return
    sums = [v.sum() for v in obs.values()]
    if len({x.dtype for x in sums}) > 1:
        sums = [x.double() for x in sums]
    if bool(torch.isfinite(torch.stack(sums)).all()):
        return
    for k, v in obs.items():
        if not bool(torch.isfinite(v).all()):
            bad = torch.nonzero(~torch.isfinite(v))
            idx = tuple(int(i) for i in bad[0])
            value = float(v[idx])
            raise ObservationError(
                f"{who}: observation[{k!r}] has a non-finite value {value} at index {idx} "
                f"(shape {tuple(v.shape)}, {str(v.dtype).removeprefix('torch.')}; "
                f"{bad.shape[0]} non-finite entries in all); "
                "every observation entry must be finite (check the env or the code that built the "
                "observation)"
            )


def _bounds_array(value: Any, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 1 or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be a finite 1-D sequence, got {value!r}")
    return arr.astype(np.float32)


class BasePolicy(nn.Module, ABC):
    """Base class of all policies of the package.

    Args:
        name: The registry name (``"expert"``, ``"rmpfusion"``, ``"mlp"``, ``"mlp-large"``).
        env_id: The gymnasium id the policy was built for.
        obs_keys: The observation keys the policy reads.
        config: The keyword arguments ``make_policy`` was called with (saved with the weights;
            JSON values only).
        action_bounds: ``(low, high)`` of the action box, each ``(n,)``; ``None`` takes the task
            spec of ``env_id`` (:func:`policies.registry.action_bounds`), or no box for an env id
            the package does not know (then :meth:`predict` returns the raw action).

    Attributes:
        action_low, action_high: float32 ``(n,)`` arrays of the action box (or ``None``).
    """

    def __init__(
        self,
        name: str,
        env_id: str,
        obs_keys: tuple[str, ...],
        config: dict | None = None,
        action_bounds: tuple[Sequence[float], Sequence[float]] | None = None,
    ):
        super().__init__()
        self.name = name
        self.env_id = env_id
        self.obs_keys = obs_keys
        self.config = dict(config or {})
        self.register_buffer("_anchor", torch.zeros(()), persistent=False)
        if action_bounds is None:
            from policies import action_bounds as task_bounds  # lazy package attribute: no cycle

            action_bounds = task_bounds(env_id)
        self.action_low: np.ndarray | None = None
        self.action_high: np.ndarray | None = None
        if action_bounds is not None:
            self.set_action_bounds(*action_bounds)

    def set_action_bounds(self, low: Sequence[float], high: Sequence[float]) -> None:
        """Set the action box ``[low, high]`` (each ``(n,)``, finite, ``low < high``)."""
        lo, hi = _bounds_array(low, "low"), _bounds_array(high, "high")
        if lo.shape != hi.shape or not np.all(lo < hi):
            raise ValueError(
                f"action bounds need low < high of the same shape, got low={lo.tolist()}, "
                f"high={hi.tolist()}"
            )
        self.action_low, self.action_high = lo, hi

    @property
    def dtype(self) -> torch.dtype:
        return self._anchor.dtype

    @property
    def device(self) -> torch.device:
        return self._anchor.device

    def as_tensors(self, obs: ObsDict) -> tuple[dict[str, Tensor], bool]:
        """Convert an observation (numpy or torch, single or batched) to batched tensors.

        Returns:
            ``(obs_tensors, batched)``: every value ``(B, ...)`` in the policy's dtype/device, and
            whether the input was batched (``obs["q"]`` with a leading batch axis).

        Raises:
            KeyError: a key the policy reads is missing.
            ObservationError: a value is NaN or inf (after conversion to the policy's dtype).
        """
        missing = [k for k in self.obs_keys if k not in obs]
        if missing:
            raise KeyError(
                f"{self.name} policy for {self.env_id}: observation is missing keys {missing}; "
                f"it needs {list(self.obs_keys)}"
            )
        q = obs["q"]
        batched = np.ndim(q) == 2
        values = [obs[k] for k in self.obs_keys]
        np_dtype = _NUMPY_DTYPES.get(self.dtype)
        if (
            np_dtype is not None
            and self.device.type == "cpu"
            and all(isinstance(v, np.ndarray) for v in values)
        ):
            # numpy in (an env step): cast and check in numpy, then share the memory. The same
            # values and shapes as torch.as_tensor (IEEE round to nearest; overflow to inf is
            # caught below) at a third of the cost for one Franka observation (28 against 86 us:
            # no per-key torch ops, no host sync). Copied where not C-contiguous (from_numpy
            # rejects negative strides); 0-d entries stay 0-d.
            try:
                with np.errstate(over="ignore"):
                    arrays = [np.asarray(v, dtype=np_dtype) for v in values]
            except (TypeError, ValueError):  # not numeric: torch.as_tensor below raises
                arrays = None
            else:
                arrays = [a if a.flags.c_contiguous else a.copy() for a in arrays]
            if arrays is not None and all(_all_finite(a) for a in arrays):
                out = {
                    k: torch.from_numpy(a if batched else a[None])
                    for k, a in zip(self.obs_keys, arrays, strict=True)
                }
                return out, batched
        out = {
            k: torch.as_tensor(v, dtype=self.dtype, device=self.device)
            for k, v in zip(self.obs_keys, values, strict=True)
        }
        check_finite_observation(out, f"{self.name} policy for {self.env_id}")
        if not batched:
            out = {k: v.unsqueeze(0) for k, v in out.items()}
        return out, batched

    @abstractmethod
    def act(self, obs: dict[str, Tensor]) -> Tensor:
        """The raw acceleration ``(B, n)`` for batched observation tensors (not clipped)."""

    def forward(self, obs: ObsDict) -> Tensor:
        """The raw (unclipped) acceleration for an observation; keeps the input's batching."""
        t, batched = self.as_tensors(obs)
        a = self.act(t)
        return a if batched else a[0]

    def clip_action(self, actions: Tensor) -> Tensor:
        """``actions`` ``(..., n)`` clamped to the action box (unchanged without a box)."""
        if self.action_low is None:
            return actions
        lo = torch.as_tensor(self.action_low, dtype=actions.dtype, device=actions.device)
        hi = torch.as_tensor(self.action_high, dtype=actions.dtype, device=actions.device)
        return torch.clamp(actions, lo, hi)

    def predict(
        self,
        observation: ObsDict,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, None]:
        """stable-baselines3's ``PolicyPredictor`` protocol, with SB3's action semantics.

        The action is the raw output of :meth:`act` cast to float32 and then clipped to the
        action box (:attr:`action_low`, :attr:`action_high`, the env's ``action_space``), as
        SB3's ``BasePolicy.predict`` does for a non-squashed ``Box``; so
        ``env.step(policy.predict(obs)[0])`` never fails the env's bounds check. The raw action
        stays available from :meth:`forward`, :meth:`act` and ``evaluate``.

        Args:
            observation: A single or batched observation dict (numpy or torch).
            state: Unused (the policies are not recurrent).
            episode_start: Unused.
            deterministic: The policies are deterministic; ``False`` is accepted and ignored.

        Returns:
            ``(action, None)``: float32 acceleration ``(n,)`` or ``(B, n)``.

        Raises:
            ObservationError: the observation holds NaN or inf.
            ValueError: the policy produced a non-finite action (it is not clipped away).
        """
        # inference mode: no autograd bookkeeping (version counters, views' metadata) on any op;
        # the same kernels, so the same numbers as under no_grad
        with torch.inference_mode():
            a = self.forward(observation).cpu().numpy().astype(np.float32)
        if not _all_finite(a):
            rows = np.flatnonzero(~np.isfinite(a.reshape(-1, a.shape[-1])).all(-1)).tolist()
            raise ValueError(
                f"{self.name} policy for {self.env_id} produced a non-finite action (rows {rows}) "
                "from a finite observation; this is a bug of the policy (or its weights), not "
                "something predict may clip"
            )
        if self.action_low is not None:
            a = np.clip(a, self.action_low, self.action_high)
        return a, None

    @property
    def n_params(self) -> int:
        """Number of learnable parameters."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    # ------------------------------------------------------------------------------------------
    def header(self) -> dict[str, Any]:
        """The JSON header :meth:`save` writes (name, env id, config, dtype, action box)."""
        return {
            "name": self.name,
            "env_id": self.env_id,
            "config": self.config,
            "dtype": str(self.dtype).removeprefix("torch."),
            "action_low": None if self.action_low is None else self.action_low.tolist(),
            "action_high": None if self.action_high is None else self.action_high.tolist(),
        }

    def save(self, path: str | os.PathLike) -> None:
        """Write the policy atomically to ``path`` (format :data:`FORMAT_VERSION`).

        The file holds ``{"format", "version", "header" (JSON string: :meth:`header`),
        "state_dict" ({name: tensor}, on the CPU)}``, readable with ``torch.load(weights_only=True)``.
        """
        path = Path(path)
        try:
            header = json.dumps(self.header(), allow_nan=False)
        except (TypeError, ValueError) as e:
            raise ValueError(
                f"{self.name} policy: its config {self.config!r} must hold JSON values only "
                f"(str, int, float, bool, None, lists, dicts) to be saved: {e}"
            ) from e
        payload = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "header": header,
            "state_dict": {k: v.detach().cpu().clone() for k, v in self.state_dict().items()},
        }
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        torch.save(payload, tmp)
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> BasePolicy:
        """Rebuild a policy written by :meth:`save`, validated before use.

        Reads the file with :func:`read_policy_file` (``torch.load(weights_only=True)``: no code
        runs), rebuilds the policy with ``make_policy(name, env_id, **config)``, checks the
        tensor names, shapes and dtypes and the action box against the rebuilt policy, then loads
        the weights.

        Raises:
            FileNotFoundError: no file at ``path``.
            CheckpointError: the file is not a policy file of this package, or it does not fit
                the policy it names (the message says what differs).
        """
        f = read_policy_file(path)
        policy = f.build()
        if not isinstance(policy, cls):
            raise CheckpointError(
                f"{path}: holds a {type(policy).__name__} ({f.name!r}), not a {cls.__name__}; "
                "load it with BasePolicy.load"
            )
        return policy


# ----------------------------------------------------------------------------------------------
# Reading policy files
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PolicyFile:
    """The validated contents of a policy file (:func:`read_policy_file`).

    Attributes:
        path: Where it was read from.
        version: Its format version (1 or 2).
        name, env_id, config: The ``make_policy`` arguments.
        dtype: Floating dtype of its tensors.
        action_low, action_high: The action box it was saved with (``None`` for version 1).
        state_dict: name -> CPU tensor.
    """

    path: Path
    version: int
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
        from policies import make_policy  # lazy package attribute: no base <-> registry cycle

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
                f"rmp-envs (it reads versions 1 and {FORMAT_VERSION}); use the rmp-envs version "
                "that wrote it or retrain the policy"
            )
        keys = set(payload) - {"format", "version"}
        if keys != {"header", "state_dict"}:
            raise _not_ours(path, f"keys {sorted(map(str, payload))}")
        if not isinstance(payload["header"], str):
            raise _not_ours(path, "its header is not a JSON string")
        try:
            header = json.loads(payload["header"])
        except json.JSONDecodeError as e:
            raise _not_ours(path, f"its header is not valid JSON: {e}") from None
        return _validated(path, FORMAT_VERSION, header, payload["state_dict"])
    if payload.get("format") == 1:  # the pre-JSON layout: same contents, loaded just as safely
        keys = set(payload) - {"format"}
        # the benchmark's cell checkpoints (benchmarks.protocol.methods.save_checkpoint) add the method
        # name (str) and the train seed (int) to the same layout
        extra = keys - {"name", "env_id", "config", "state_dict"}
        if not {"name", "env_id", "config", "state_dict"} <= keys or not extra <= {
            "method",
            "seed",
        }:
            raise _not_ours(path, f"a version-1 file with keys {sorted(map(str, payload))}")
        if "method" in extra and not isinstance(payload["method"], str):
            raise _not_ours(path, f"its method is a {type(payload['method']).__name__}, not a str")
        if "seed" in extra and (
            isinstance(payload["seed"], bool) or not isinstance(payload["seed"], int)
        ):
            raise _not_ours(path, f"its seed is a {type(payload['seed']).__name__}, not an int")
        header = {k: payload[k] for k in ("name", "env_id", "config")}
        return _validated(path, 1, header, payload["state_dict"])
    if payload and all(isinstance(v, Tensor) for v in payload.values()):
        raise _not_ours(
            path,
            f"it is a bare state dict of {len(payload)} tensors (e.g. a training snapshot or "
            "another library's weights) without the header that says which policy it is",
        )
    raise _not_ours(path, f"a dict with keys {sorted(map(str, payload))[:8]}")


def _validated(path: Path, version: int, header: Any, state_dict: Any) -> PolicyFile:
    def bad(what: str) -> CheckpointError:
        return CheckpointError(f"{path}: invalid policy file header: {what}; {VALID_FILE}")

    if not isinstance(header, dict):
        raise bad(f"expected a JSON object, got {type(header).__name__}")
    need = {"name", "env_id", "config"} if version == 1 else _HEADER_KEYS
    missing, extra = sorted(need - set(header)), sorted(set(header) - need)
    if missing or extra:
        raise bad(f"missing keys {missing}, unknown keys {extra}")
    name, env_id, config = header["name"], header["env_id"], header["config"]
    from policies import POLICY_NAMES, canonical_env_id  # lazy package attributes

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
    if name in ("mlp", "mlp-large") and "preset" not in config:
        config = {**config, "preset": "v1"}  # written before the presets: the untuned network
    low = high = None
    if version != 1:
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
    if version == 1:
        dtype = next(iter(dtypes)) if len(dtypes) == 1 else torch.float32
    else:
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
        version=version,
        name=name,
        env_id=env_id,
        config=dict(config),
        dtype=dtype,
        action_low=low,
        action_high=high,
        state_dict=dict(state_dict),
    )
