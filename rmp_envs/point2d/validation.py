"""Checks of what users hand the 2-D envs: ``num_obstacles``, ``reset`` options and actions.

Nothing is clipped: a bad value raises ``ValueError`` saying what was wrong and how to fix it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rmp_envs.point2d.dynamics import ACTION_BOUND, POSITION_LIMIT, VELOCITY_LIMIT, clearances

__all__ = [
    "MAX_OBSTACLES",
    "RESET_OPTION_KEYS",
    "check_num_obstacles",
    "check_outside",
    "check_reset_options",
    "validate_action",
    "validate_obstacles",
    "validate_point",
]

MAX_OBSTACLES: int = 3
"""Largest ``num_obstacles`` the base class accepts (K = 3 rejects ~99 % of draws: ~25 ms a reset)."""

RESET_OPTION_KEYS: tuple[str, ...] = ("goal", "obstacles", "q", "qd")
"""Keys ``reset(options=...)`` accepts; each fixes that part of the task / initial state."""


def check_num_obstacles(num_obstacles: Any) -> int:
    if (
        isinstance(num_obstacles, bool)
        or not isinstance(num_obstacles, (int, np.integer))
        or not 1 <= int(num_obstacles) <= MAX_OBSTACLES
    ):
        raise ValueError(
            f"num_obstacles must be an int in [1, {MAX_OBSTACLES}], got {num_obstacles!r}"
        )
    return int(num_obstacles)


def check_reset_options(options: Any, num_obstacles: int) -> dict[str, np.ndarray | None]:
    """Validate one env's ``reset`` options (keys :data:`RESET_OPTION_KEYS`, ``None`` = sample).

    Returns:
        The four keys, each a validated float64 array or ``None``.

    Raises:
        ValueError: not a dict, an unknown key, or a value of the wrong shape / out of range.
    """
    if options is None:
        options = {}
    if not isinstance(options, dict):
        raise ValueError(
            f"options must be a dict with keys among {list(RESET_OPTION_KEYS)} or None, "
            f"got {type(options).__name__}"
        )
    unknown = sorted(set(options) - set(RESET_OPTION_KEYS), key=str)
    if unknown:
        raise ValueError(
            f"unknown reset option(s) {unknown}; valid keys are {list(RESET_OPTION_KEYS)}"
        )
    out: dict[str, np.ndarray | None] = dict.fromkeys(RESET_OPTION_KEYS)
    if options.get("goal") is not None:
        out["goal"] = validate_point(options["goal"], "options['goal']", POSITION_LIMIT, "m")
    if options.get("obstacles") is not None:
        out["obstacles"] = validate_obstacles(
            options["obstacles"], "options['obstacles']", num_obstacles
        )
    if options.get("q") is not None:
        out["q"] = validate_point(options["q"], "options['q']", POSITION_LIMIT, "m")
    if options.get("qd") is not None:
        out["qd"] = validate_point(options["qd"], "options['qd']", VELOCITY_LIMIT, "m/s")
    return out


def validate_action(action: Any, shape: tuple[int, ...]) -> np.ndarray:
    """The action as float64 of ``shape`` (``(2,)`` or ``(N, 2)``), checked, never clipped.

    Raises:
        ValueError: not numeric, wrong shape, non-finite or outside ``+-ACTION_BOUND``.
    """
    try:
        raw = np.asarray(action)
    except (TypeError, ValueError) as e:
        raise ValueError(f"action must be a numeric array of shape {shape}, got {action!r}") from e
    if raw.dtype.kind not in "iuf":
        raise ValueError(
            f"action must be a numeric (float32/float64) array of shape {shape}, got dtype {raw.dtype}"
        )
    if raw.shape != shape:
        raise ValueError(f"action must have shape {shape}, got {raw.shape}")
    a = raw.astype(np.float64)
    if not np.all(np.isfinite(a)):
        bad = a if a.ndim == 1 else a[~np.isfinite(a).all(-1)][0]
        raise ValueError(f"action must be finite, got {bad.tolist()}")
    if np.any(np.abs(a) > ACTION_BOUND):
        bad = a if a.ndim == 1 else a[(np.abs(a) > ACTION_BOUND).any(-1)][0]
        raise ValueError(
            f"action must lie within [-{ACTION_BOUND}, {ACTION_BOUND}] m/s^2 per axis, got "
            f"{bad.tolist()}; nothing is clipped, so scale or clip it before step()"
        )
    return a


def _as_float_array(value: Any, name: str, shape: tuple[int, ...], hint: str) -> np.ndarray:
    """Convert to a float64 array of ``shape``; ValueError naming ``name`` otherwise."""
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError) as e:
        raise ValueError(
            f"{name} must be a numeric array of shape {shape} ({hint}), got {value!r}"
        ) from e
    if raw.dtype.kind not in "iuf":
        raise ValueError(
            f"{name} must be a numeric array of shape {shape} ({hint}), got dtype {raw.dtype}"
        )
    if raw.shape != shape:
        raise ValueError(f"{name} must have shape {shape} ({hint}), got {raw.shape}")
    arr = raw.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def validate_point(value: Any, name: str, limit: float, unit: str) -> np.ndarray:
    arr = _as_float_array(value, name, (2,), f"x, y in {unit}")
    if np.any(np.abs(arr) > limit):
        raise ValueError(f"{name} must lie within +-{limit} {unit} per axis, got {arr.tolist()}")
    return arr


def validate_obstacles(value: Any, name: str, k: int) -> np.ndarray:
    arr = _as_float_array(value, name, (k, 3), f"one row (cx, cy, r) in m per obstacle, K={k}")
    if np.any(arr[:, 2] <= 0.0):
        raise ValueError(
            f"{name} radius must be positive, got radii {arr[:, 2].tolist()}; "
            "put a radius > 0 m in column 2 of every row"
        )
    if np.any(arr[:, 2] > POSITION_LIMIT) or np.any(np.abs(arr[:, :2]) > POSITION_LIMIT):
        raise ValueError(
            f"{name} centres and radii must lie within +-{POSITION_LIMIT} m, got {arr.tolist()}"
        )
    return arr


def check_outside(point: np.ndarray, obstacles: np.ndarray, what: str, fix: str) -> None:
    c = clearances(point, obstacles)
    bad = np.flatnonzero(c <= 0.0)
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"{what} {point.tolist()} lies inside obstacle {i} {obstacles[i].tolist()} "
            f"(clearance {c[i]:.4g} m <= 0); {fix}"
        )
