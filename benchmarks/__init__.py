"""The rmp-envs benchmark protocol: datasets, training, evaluation, metrics, leaderboard, plots.

Outside code extends it: :func:`register_method` (a policy factory) and
:func:`register_protocol` (a task's protocol); :func:`run_suite` runs a :class:`SuiteConfig`.
"""

from __future__ import annotations

__all__ = ["SuiteConfig", "register_method", "register_protocol", "run_suite"]


def __getattr__(name: str):
    if name == "register_method":
        from benchmarks.protocol.methods import register_method

        return register_method
    if name == "register_protocol":
        from benchmarks.protocol.tasks import register_protocol

        return register_protocol
    if name in ("SuiteConfig", "run_suite"):
        from benchmarks.pipeline import runner

        return getattr(runner, name)
    raise AttributeError(f"module 'benchmarks' has no attribute {name!r}")
