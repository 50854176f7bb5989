"""The one timing helper of the perf scripts: variants timed in turns in one process.

A machine whose speed drifts (other processes, a shared host) slows every variant of one repeat
alike, so the ratios of :func:`interleaved_medians` are what to compare across runs and machines.
"""

from __future__ import annotations

import resource
import statistics
import time
from collections.abc import Callable

__all__ = ["interleaved_medians", "ratio_line"]


def interleaved_medians(
    fns: dict[str, Callable[[], object]],
    repeats: int,
    warmup: int = 2,
    min_time: float = 0.0,
    faults: dict[str, float] | None = None,
) -> dict[str, float]:
    """Median seconds per call of each variant; each repeat times every variant once.

    Args:
        fns: Variant name -> the call to time.
        repeats: Timed repeats per variant.
        warmup: Untimed calls per variant first.
        min_time: For fast calls, each sample loops the call until about this many seconds.
        faults: If given, filled with each variant's minor page faults per timed call: the
            pages the allocator took fresh from the system, which a call pays for on top of its
            arithmetic.
    """
    inner = {}
    for name, fn in fns.items():
        for _ in range(warmup):
            fn()
        t0 = time.perf_counter()
        fn()
        inner[name] = max(1, int(min_time / max(time.perf_counter() - t0, 1e-7)))
    samples: dict[str, list[float]] = {name: [] for name in fns}
    faulted = dict.fromkeys(fns, 0)
    for _ in range(repeats):
        for name, fn in fns.items():
            f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            t0 = time.perf_counter()
            for _ in range(inner[name]):
                fn()
            samples[name].append((time.perf_counter() - t0) / inner[name])
            faulted[name] += resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0
    if faults is not None:
        faults.update({name: faulted[name] / (repeats * inner[name]) for name in fns})
    return {name: statistics.median(v) for name, v in samples.items()}


def ratio_line(figure: str, value: float, target: str | None) -> str:
    """One printed figure: ``figure  value  (target ...)``; ``target=None`` for a figure printed
    for comparison only."""
    return f"{figure:<62} {value:6.2f}x   " + (
        "(no target)" if target is None else f"(target {target})"
    )
