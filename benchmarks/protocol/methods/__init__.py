"""The method registry of the benchmark: every method is ONE registered factory.

A method is a factory ``factory(env_id, seed=seed) -> torch.nn.Module``. The module maps a dict of
batched observation tensors (the env's observation keys, batch first, float32) to ``(B, action_dim)``
accelerations. The harness wraps it for ``predict`` (:class:`ModulePolicy`), trains it by behaviour
cloning with the task's protocol (:mod:`benchmarks.protocol.tasks`), evaluates it with the same metrics and
writes its rows (``method`` = the registered name).

Outside code extends the registry in two ways::

    from benchmarks import register_method
    register_method("my-mlp", make_my_mlp)            # then: rmp-bench run --method my-mlp

    rmp-bench run --suite quick --env 2d1level --method my_pkg.my_mod:make_my_mlp

A ``module.path:function`` name is imported on first use and registered under that exact string.
A module may define ``fit_normalizer(observations, actions)`` (numpy dicts of the training set): it
is called once before training (the MLP baselines standardise their inputs and outputs this way).

The registry is :mod:`~benchmarks.protocol.methods.registry`, the wrapping of a factory's module
for the harness :mod:`~benchmarks.protocol.methods.policy`, the cells' policy files
:mod:`~benchmarks.protocol.methods.checkpoints` and the built-in methods
:mod:`~benchmarks.protocol.methods.builtin` (registered on import of this package).
"""

from __future__ import annotations

from benchmarks.protocol.methods import builtin  # noqa: F401  (registers the built-in methods)
from benchmarks.protocol.methods.checkpoints import (
    load_checkpoint,
    read_checkpoint,
    save_checkpoint,
)
from benchmarks.protocol.methods.policy import ModulePolicy, build_policy
from benchmarks.protocol.methods.registry import (
    MethodError,
    MethodSpec,
    export_registrations,
    get_method,
    import_registrations,
    method_names,
    per_env,
    register_method,
)

__all__ = [
    "MethodError",
    "MethodSpec",
    "ModulePolicy",
    "build_policy",
    "export_registrations",
    "get_method",
    "import_registrations",
    "load_checkpoint",
    "method_names",
    "per_env",
    "read_checkpoint",
    "register_method",
    "save_checkpoint",
]
