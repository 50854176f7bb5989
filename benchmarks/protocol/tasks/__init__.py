"""The task registry of the benchmark layer: one :class:`TaskProtocol` per env id.

A protocol says everything the benchmark does with a task: dataset sizes and sampling
(:class:`DataProtocol`), the training protocol per suite (:class:`TrainProtocol`: optimizer,
iterations, snapshots, learning rate per method), the evaluation protocol (:class:`EvalProtocol`:
horizon, control period, online-loss period, which metrics apply), the fine-tuning budget, the
multi-obstacle generalisation variants and plot hints. Every other module reads it; nothing
branches on env-id strings. The env itself is registered in :mod:`rmp_envs` (gymnasium) and its
trees in :mod:`policies.registry` (``register_task``); outside code adds a task with one call per
layer (``gym.register``, ``policies.registry.register_task``, :func:`register_protocol`).

The built-in protocols are the paper's (DESIGN.md section 6); ``quick`` shrinks every size.
The dataclasses are :mod:`~benchmarks.protocol.tasks.protocols`, the registry
:mod:`~benchmarks.protocol.tasks.registry` and the built-in protocols
:mod:`~benchmarks.protocol.tasks.builtin` (registered on import of this package).
"""

from __future__ import annotations

from benchmarks.protocol.tasks import builtin  # noqa: F401  (registers the built-in protocols)
from benchmarks.protocol.tasks.protocols import (
    SIZES,
    SPLITS,
    DaggerProtocol,
    DataProtocol,
    EvalProtocol,
    FinetuneProtocol,
    GeneralizeProtocol,
    TaskProtocol,
    TrainProtocol,
)
from benchmarks.protocol.tasks.registry import (
    get_protocol,
    protocol_ids,
    register_protocol,
    resolve,
)

__all__ = [
    "SIZES",
    "SPLITS",
    "DaggerProtocol",
    "DataProtocol",
    "EvalProtocol",
    "FinetuneProtocol",
    "GeneralizeProtocol",
    "TaskProtocol",
    "TrainProtocol",
    "get_protocol",
    "protocol_ids",
    "register_protocol",
    "resolve",
]
