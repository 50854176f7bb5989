"""The policy protocol shared by experts, RMPfusion learners and MLP baselines.

Every policy is a torch module that maps a (batched or single) observation dict to an
acceleration. :class:`BasePolicy` writes the conversion, stable-baselines3's ``predict`` protocol,
``save`` and the parameter count once; subclasses implement :meth:`act`.

Actions: :meth:`BasePolicy.act`, :meth:`~BasePolicy.forward` (and ``evaluate`` of the RMP
policies) return the policy's **raw** acceleration. :meth:`BasePolicy.predict` returns what an
SB3 loop executes: the action clipped to the task's action box, exactly as stable-baselines3's
``BasePolicy.predict`` clips a non-squashed ``Box`` action (``np.clip(actions, low, high)`` in
float32). The box is the task's (set by its factory and by :func:`policies.make_policy` from the
task spec, :func:`policies.registry.action_bounds`: +-100 m/s^2 per axis for the 2-D tasks,
:data:`policies.robots.panda.ACCELERATION_LIMITS` for FrankaObstacle), the same numbers as the
env's ``action_space``.

Observations given to ``forward``/``predict``/``evaluate`` are checked: a NaN or inf anywhere
raises :class:`ObservationError` naming the key and the index (one ``isfinite`` per key).

Policy files (:meth:`BasePolicy.save`) are data, never code: a ``torch.save`` zip holding only a
dict with a format tag, a JSON header string and a flat ``{name: tensor}`` state dict, read with
``torch.load(weights_only=True)`` (no arbitrary unpickling) and validated before use
(:mod:`policies.files`: :func:`~policies.files.load_policy`); anything else raises
:class:`CheckpointError` saying what a valid file is.
"""

from __future__ import annotations

import json
import math
import os
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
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
    "check_finite_observation",
]

ObsDict = Mapping[str, Any]

FORMAT = "rmp-envs-policy"
"""The ``"format"`` tag of a policy file written by :meth:`BasePolicy.save`."""
FORMAT_VERSION = 2
"""The policy file version :meth:`BasePolicy.save` writes and :mod:`policies.files` reads."""

HEADER_KEYS = frozenset({"name", "env_id", "config", "dtype", "action_low", "action_high"})
"""The keys of a policy file's JSON header (:meth:`BasePolicy.header`)."""

VALID_FILE = (
    f"a policy file is a torch.save zip written by policies.base.BasePolicy.save: a dict "
    f"{{'format': {FORMAT!r}, 'version': {FORMAT_VERSION}, 'header': <JSON string with "
    f"{sorted(HEADER_KEYS)}>, 'state_dict': {{<name>: <tensor>}}}} that loads with "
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
        action_bounds: ``(low, high)`` of the action box, each ``(n,)``, or ``None``: no box
            (then :meth:`predict` returns the raw action) until :meth:`set_action_bounds`.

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
