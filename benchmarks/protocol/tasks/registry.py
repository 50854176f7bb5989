"""The task registry: env id -> its :class:`~benchmarks.protocol.tasks.protocols.TaskProtocol`."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from benchmarks.protocol.tasks.protocols import SIZES, TaskProtocol

__all__ = ["get_protocol", "protocol_ids", "register_protocol", "resolve"]


_PROTOCOLS: dict[str, TaskProtocol] = {}


def register_protocol(protocol: TaskProtocol, *, overwrite: bool = False) -> TaskProtocol:
    """Register the benchmark protocol of a task (keyed by its env id).

    Raises:
        ValueError: the id is already registered (``overwrite=True`` replaces it), or a suite of
            :data:`SIZES` lacks a training protocol or dataset sizes.
    """
    if protocol.env_id in _PROTOCOLS and not overwrite:
        raise ValueError(f"a protocol for {protocol.env_id!r} is already registered")
    for size in SIZES:
        if size not in protocol.train or size not in protocol.data.sizes:
            raise ValueError(
                f"protocol of {protocol.env_id!r}: suite {size!r} needs a TrainProtocol and "
                "dataset sizes (train/test)"
            )
    _PROTOCOLS[protocol.env_id] = protocol
    return protocol


def get_protocol(env: str) -> TaskProtocol:
    """The protocol of an env id or short name.

    Raises:
        ValueError: no protocol is registered (the message lists the registered envs).
    """
    from policies.registry import short_name

    if env in _PROTOCOLS:
        return _PROTOCOLS[env]
    for p in _PROTOCOLS.values():
        if short_name(p.env_id) == short_name(env):
            return p
    raise ValueError(
        f"unknown env {env!r}; registered envs: {[short_name(e) for e in _PROTOCOLS]} "
        "(outside code: benchmarks.protocol.tasks.register_protocol)"
    )


def protocol_ids() -> tuple[str, ...]:
    """Env ids with a registered protocol (registration order)."""
    return tuple(_PROTOCOLS)


def resolve(ref: str) -> Callable[..., Any]:
    """Import a ``"module:function"`` reference."""
    import importlib

    mod, _, fn = ref.partition(":")
    return getattr(importlib.import_module(mod), fn)
