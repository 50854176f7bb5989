"""Statistics of the benchmark (scipy.stats): Wilson intervals for rates, Student t for seeds."""

from __future__ import annotations

import math

from scipy import stats as _st

__all__ = ["student_t_975", "wilson_interval"]


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (``scipy.stats.binomtest``).

    Args:
        successes: Number of successes, ``0 <= successes <= n``.
        n: Number of trials.
        confidence: Confidence level.

    Returns:
        ``(low, high)`` within ``[0, 1]`` (exactly 0 / 1 at 0 / n successes); ``(nan, nan)`` for
        ``n == 0``.

    Raises:
        ValueError: for ``n < 0`` or ``successes`` outside ``[0, n]``.
    """
    n, successes = int(n), int(successes)
    if n < 0:
        raise ValueError(f"wilson_interval: n must be >= 0, got {n}")
    if n == 0:
        return (math.nan, math.nan)
    if not 0 <= successes <= n:
        raise ValueError(f"wilson_interval: successes must be in [0, n={n}], got {successes}")
    ci = _st.binomtest(successes, n).proportion_ci(confidence_level=confidence, method="wilson")
    low = 0.0 if successes == 0 else max(0.0, float(ci.low))
    high = 1.0 if successes == n else min(1.0, float(ci.high))
    return (low, high)


def student_t_975(df: int) -> float:
    """Two-sided 95 % Student t quantile ``t(0.975, df)`` (``scipy.stats.t.ppf``).

    Raises:
        ValueError: for ``df < 1``.
    """
    if df < 1:
        raise ValueError(f"student_t_975: df must be >= 1, got {df}")
    return float(_st.t.ppf(0.975, df))
