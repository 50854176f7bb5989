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
"""

from __future__ import annotations

import importlib
import io
import json
import math
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from benchmarks.io import atomic_write_bytes
from policies.base import FORMAT, FORMAT_VERSION, BasePolicy
from policies.mlp_presets import DEFAULT_PRESET as DEFAULT_MLP_PRESET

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
    "register_method",
    "save_checkpoint",
]


class MethodError(ValueError):
    """An unknown, unimportable or misbehaving method."""


PerEnv = float | Mapping[str, float]
"""A number for every env, or ``env short name -> number`` (the tuned baselines)."""


@dataclass(frozen=True)
class MethodSpec:
    """A registered method.

    Attributes:
        name: The leaderboard name (``method`` column).
        factory: ``factory(env_id, seed=seed) -> torch.nn.Module``.
        trainable: ``False`` for a fixed policy (the expert): evaluated, never trained.
        lr: Initial learning rate, one for every env or per env short name; ``None`` (or an env
            the mapping lacks): the task protocol's default for new methods.
        description: One line for ``rmp-bench`` help and the README.
        scales_to_variants: Its policies grow with an env variant's objects (more obstacles)
            with the same learnable parameters, so a checkpoint loads into the variant's policy
            (generalisation); otherwise a variant is seen through the first obstacle only.
        weight_decay: The optimizer's weight decay (one number or per env short name; 0: none).
        envs: Env short names the method applies to (``None``: every env); the default suite
            skips the others and asking for them raises.
        default: Part of the default suite (``rmp-bench run`` without ``--method``); ``False``
            for methods run on request only.
        settings: ``env short name -> {name: JSON value}``: what the factory builds on that env
            beyond its name (the MLP baselines' preset, depth and features). Hashed into the
            cell's configuration (``TrainConfig.extra["settings"]``), so a changed preset gives
            new cells instead of reusing checkpoints of another network.
        validation: Share of the training scenes (2-D) or trajectories (one-scene data) held out
            for model selection: the cell keeps the policy of the lowest validation MSE
            (:mod:`benchmarks.protocol.validation`); 0: the last iteration's.
        iterations: BC iterations instead of the protocol's (0: a closed-form fit in
            ``fit_normalizer``, the ``linear`` baseline); ``None``: the protocol's.
    """

    name: str
    factory: Callable[..., nn.Module]
    trainable: bool = True
    lr: PerEnv | None = None
    description: str = ""
    scales_to_variants: bool = False
    weight_decay: PerEnv = 0.0
    envs: tuple[str, ...] | None = None
    default: bool = True
    settings: Mapping[str, Mapping[str, Any]] | None = None
    validation: float = 0.0
    iterations: int | None = None

    def on_env(self, env_id: str) -> tuple[float | None, float, dict[str, Any]]:
        """``(lr, weight_decay, build settings)`` registered for ``env_id``: ``lr`` ``None`` when
        none is (the task protocol's default applies), weight decay 0 and no settings by default."""
        from policies.registry import short_name

        wd = per_env(self.weight_decay, env_id)
        build = dict((self.settings or {}).get(short_name(env_id), {}))
        return per_env(self.lr, env_id), 0.0 if wd is None else wd, build

    def applies_to(self, env_id: str) -> bool:
        """Whether the method is defined on ``env_id`` (see ``envs``)."""
        from policies.registry import short_name

        return self.envs is None or short_name(env_id) in self.envs

    def check_env(self, env_id: str) -> None:
        """Raise :class:`MethodError` when the method is not defined on ``env_id``."""
        from policies.registry import short_name

        if not self.applies_to(env_id):
            raise MethodError(
                f"method {self.name!r} is defined on the envs {list(self.envs or ())} only, not "
                f"on {short_name(env_id)!r}; drop it from --method or pick one of those envs"
            )


def per_env(value: PerEnv | None, env_id: str) -> float | None:
    """A :data:`PerEnv` value on ``env_id`` (``None``: none given for it)."""
    if value is None or isinstance(value, int | float):
        return None if value is None else float(value)
    from policies.registry import short_name

    v = value.get(short_name(env_id))
    return None if v is None else float(v)


def _checkper_env(name: str, what: str, value, allow_zero: bool) -> PerEnv | None:
    if value is None:
        return None
    items = value.items() if isinstance(value, Mapping) else [("", value)]
    for env, v in items:
        ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
        if not ok or not (v >= 0 if allow_zero else v > 0):
            where = f" for env {env!r}" if env else ""
            bound = ">= 0" if allow_zero else "> 0"
            raise MethodError(
                f"method {name!r}: {what}{where} must be a finite number {bound}, got {v!r}"
            )
    return dict(value) if isinstance(value, Mapping) else float(value)


_METHODS: dict[str, MethodSpec] = {}


def register_method(
    name: str,
    factory: Callable[..., nn.Module],
    *,
    trainable: bool = True,
    lr: PerEnv | None = None,
    description: str = "",
    scales_to_variants: bool = False,
    weight_decay: PerEnv = 0.0,
    envs: tuple[str, ...] | list[str] | None = None,
    default: bool = True,
    settings: Mapping[str, Mapping[str, Any]] | None = None,
    validation: float = 0.0,
    iterations: int | None = None,
    overwrite: bool = False,
) -> MethodSpec:
    """Register a method under ``name`` (see the module docstring for the factory contract).

    Args:
        name, factory, trainable, lr, description, scales_to_variants, weight_decay, envs,
            default, settings, validation, iterations: see :class:`MethodSpec` (``envs`` may be
            full ids or short names).
        overwrite: Replace an existing registration.

    Raises:
        MethodError: ``name`` is empty or already registered (pass ``overwrite=True`` to replace
            it), ``factory`` is not callable, ``lr`` is not positive, ``weight_decay`` negative or
            ``envs`` names an unknown env, ``validation`` lies outside [0, 1) or ``iterations``
            is negative.
    """
    if not isinstance(name, str) or not name.strip() or "," in name:
        raise MethodError(f"method name must be a non-empty string without ',', got {name!r}")
    if not callable(factory):
        raise MethodError(
            f"method {name!r}: factory must be callable, got {type(factory).__name__}"
        )
    lr = _checkper_env(name, "lr", lr, allow_zero=False)
    weight_decay = _checkper_env(name, "weight_decay", weight_decay, allow_zero=True)
    if not (isinstance(validation, int | float) and 0.0 <= validation < 1.0):
        raise MethodError(f"method {name!r}: validation must lie in [0, 1), got {validation!r}")
    if iterations is not None and not (isinstance(iterations, int) and iterations >= 0):
        raise MethodError(f"method {name!r}: iterations must be an int >= 0, got {iterations!r}")
    if envs is not None:
        from policies.registry import canonical_env_id, short_name

        try:
            envs = tuple(short_name(canonical_env_id(e)) for e in envs)
        except ValueError as err:
            raise MethodError(f"method {name!r}: envs: {err}") from err
    if name in _METHODS and not overwrite and _METHODS[name].factory is not factory:
        raise MethodError(
            f"method {name!r} is already registered; pick another name or pass overwrite=True"
        )
    spec = MethodSpec(
        name,
        factory,
        trainable,
        lr,
        description,
        scales_to_variants,
        weight_decay,
        envs,
        bool(default),
        None if settings is None else {str(k): dict(v) for k, v in settings.items()},
        float(validation),
        iterations,
    )
    _METHODS[name] = spec
    return spec


def _import_factory(ref: str) -> Callable[..., nn.Module]:
    module_name, _, attr = ref.partition(":")
    if not module_name or not attr:
        raise MethodError(f"method {ref!r}: expected 'module.path:function'")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise MethodError(
            f"method {ref!r}: cannot import module {module_name!r} ({err}); put it on PYTHONPATH "
            "or install its package"
        ) from err
    factory = module
    for part in attr.split("."):
        if not hasattr(factory, part):
            raise MethodError(f"method {ref!r}: module {module_name!r} has no attribute {attr!r}")
        factory = getattr(factory, part)
    return factory


def get_method(name: str) -> MethodSpec:
    """The registered method ``name``; a ``module.path:function`` is imported and registered.

    Raises:
        MethodError: unknown name (the message lists the registered ones) or an import failure.
    """
    spec = _METHODS.get(name)
    if spec is not None:
        return spec
    if ":" in name:
        return register_method(name, _import_factory(name), description=f"outside method {name}")
    raise MethodError(
        f"unknown method {name!r}; registered methods: {method_names()}; outside code: "
        "register_method(...) or --method module.path:function"
    )


def method_names() -> list[str]:
    """Names of the registered methods (built-ins first, in registration order)."""
    return list(_METHODS)


def export_registrations(names) -> dict[str, dict[str, Any]]:
    """What a fresh process (a spawned worker, a Ray task) needs to re-register ``names``.

    Returns:
        ``name -> {"ref": "module:qualname", "trainable", "lr", "description", ...}`` (every
        :class:`MethodSpec` field but the factory) for the methods
        registered in this process by :func:`register_method` (built-ins and ``module:function``
        names re-register themselves on import / first use).
    """
    out = {}
    for name in names:
        spec = _METHODS.get(name)
        if spec is None or ":" in name or spec.factory.__module__ == __name__:
            continue
        ref = f"{spec.factory.__module__}:{spec.factory.__qualname__}"
        out[name] = {
            "ref": ref,
            "trainable": spec.trainable,
            "lr": spec.lr,
            "description": spec.description,
            "scales_to_variants": spec.scales_to_variants,
            "weight_decay": spec.weight_decay,
            "envs": spec.envs,
            "default": spec.default,
            "settings": spec.settings,
            "validation": spec.validation,
            "iterations": spec.iterations,
        }
    return out


_OPTIONAL_FIELDS = ("weight_decay", "envs", "default", "settings", "validation", "iterations")


def import_registrations(registrations: dict[str, dict[str, Any]]) -> None:
    """Register what :func:`export_registrations` gave (names already registered are kept)."""
    for name, r in registrations.items():
        if name not in _METHODS:
            keys = ("trainable", "lr", "description", "scales_to_variants")
            kw = {k: r[k] for k in keys}
            kw.update({k: r[k] for k in _OPTIONAL_FIELDS if k in r})
            register_method(name, _import_factory(r["ref"]), **kw)


class ModulePolicy(BasePolicy):
    """Wraps a plain ``nn.Module`` of an outside method as a :class:`BasePolicy` (``predict``).

    Args:
        module: Maps ``dict[str, Tensor (B, ...)]`` to ``(B, action_dim)``.
        name: The method name.
        env_id: The env id.
        obs_keys: Observation keys handed to the module.
        action_dim: Checked on every call.
        seed: Recorded in the config.
    """

    def __init__(
        self,
        module: nn.Module,
        name: str,
        env_id: str,
        obs_keys: tuple[str, ...],
        action_dim: int,
        seed: int,
    ):
        from policies import action_bounds

        super().__init__(name, env_id, obs_keys, {"seed": seed}, action_bounds(env_id))
        self.module = module
        self.action_dim = action_dim

    def act(self, obs: dict[str, Tensor]) -> Tensor:
        a = self.module({k: obs[k] for k in self.obs_keys})
        b = obs[self.obs_keys[0]].shape[0]
        if not isinstance(a, Tensor) or tuple(a.shape) != (b, self.action_dim):
            got = tuple(a.shape) if isinstance(a, Tensor) else type(a).__name__
            raise MethodError(
                f"method {self.name!r} on {self.env_id}: the module returned {got}, expected a "
                f"tensor of shape (B, action_dim) = ({b}, {self.action_dim})"
            )
        return a

    def fit_normalizer(self, observations, actions) -> None:
        fit = getattr(self.module, "fit_normalizer", None)
        if fit is not None:
            fit(observations, actions)


def build_policy(method: str, env_id: str, seed: int = 0) -> BasePolicy:
    """Call the method's factory and wrap the module for the harness (float32).

    Raises:
        MethodError: the factory did not return a ``torch.nn.Module``.
    """
    from policies.registry import task_info

    spec = get_method(method)
    spec.check_env(env_id)
    module = spec.factory(env_id, seed=seed)
    if isinstance(module, BasePolicy):
        return module
    if not isinstance(module, nn.Module):
        raise MethodError(
            f"method {method!r}: factory({env_id!r}, seed={seed}) returned "
            f"{type(module).__name__}, expected a torch.nn.Module"
        )
    task = task_info(env_id)
    return ModulePolicy(module, method, env_id, tuple(task.obs_dims), task.action_dim, seed).to(
        torch.float32
    )


def save_checkpoint(
    path: str | os.PathLike, policy: BasePolicy, method: str, seed: int, state_dict=None
) -> Path:
    """Write a policy checkpoint atomically (tensors and plain types only: loads without pickle).

    The payload is a :meth:`policies.base.BasePolicy.save` file (``format, version, header,
    state_dict``) plus ``method`` and ``seed``, so built-in checkpoints also load with
    :func:`policies.files.load_policy`. The bytes depend on the contents only.
    """
    sd = policy.state_dict() if state_dict is None else state_dict
    payload = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        # a new str object: pickle's memo (and so the bytes) must not depend on which strings
        # happen to be the same object
        "header": json.dumps(policy.header(), allow_nan=False).encode().decode(),
        "state_dict": {k: v.detach().cpu() for k, v in sd.items()},
        "method": method.encode().decode(),
        "seed": int(seed),
    }
    buf = io.BytesIO()  # in memory: the archive's inner name does not depend on a temporary name
    torch.save(payload, buf)
    return atomic_write_bytes(path, buf.getvalue())


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """The payload of :func:`save_checkpoint` (``torch.load(weights_only=True)``) as
    ``{name, env_id, config, state_dict, method, seed}``; a file of ``BasePolicy.save`` (no
    method, seed) reads as its registry name and its config's seed."""
    try:
        payload = torch.load(Path(path), map_location="cpu", weights_only=True)
    except Exception as err:
        raise MethodError(f"{path}: not a readable checkpoint ({err})") from err
    keys = ("format", "version", "header", "state_dict")
    if not isinstance(payload, dict) or any(k not in payload for k in keys):
        raise MethodError(f"{path}: not a checkpoint written by save_checkpoint (needs {keys})")
    if (payload["format"], payload["version"]) != (FORMAT, FORMAT_VERSION):
        raise MethodError(
            f"{path}: checkpoint format {payload['format']!r} version {payload['version']!r}, "
            f"expected {FORMAT!r} version {FORMAT_VERSION}"
        )
    try:
        header = json.loads(payload["header"])
    except (TypeError, json.JSONDecodeError) as err:
        raise MethodError(f"{path}: its header is not a JSON string ({err})") from err
    if not isinstance(payload["state_dict"], dict) or not isinstance(header.get("config"), dict):
        raise MethodError(f"{path}: state_dict and config must be dicts")
    out = {k: header.get(k) for k in ("name", "env_id", "config")}
    out["state_dict"] = payload["state_dict"]
    # files of BasePolicy.save carry no method/seed: the registry name and the config's seed
    out["method"] = payload.get("method", out["name"])
    out["seed"] = payload.get("seed", int(out["config"].get("seed", 0)))
    return out


def load_checkpoint(path: str | os.PathLike) -> BasePolicy:
    """Rebuild the policy of a checkpoint (or snapshot) through its method's factory."""
    payload = read_checkpoint(path)
    policy = build_policy(payload["method"], payload["env_id"], seed=payload["seed"])
    policy.load_state_dict(payload["state_dict"])
    return policy


def _builtin(name: str, preset: str | None = None) -> Callable[..., nn.Module]:
    def factory(env_id: str, seed: int = 0) -> nn.Module:
        from policies import make_policy

        if preset is None:
            return make_policy(name, env_id, seed=seed)
        return make_policy(name, env_id, seed=seed, preset=preset)

    factory.__qualname__ = f"builtin[{name}]" if preset is None else f"builtin[{name}-{preset}]"
    return factory


VALIDATION_FRACTION = 0.2
"""Share of the training scenes (trajectories on one-scene data) the MLP baselines validate on."""


def _mlp_envs(name: str, preset: str) -> tuple[str, ...]:
    """The envs the preset has a setting for (``mlp-ego``: the planar tasks)."""
    from policies.mlp_presets import PRESETS

    return tuple(env for (env, n) in PRESETS[preset] if n == name)


def _zero(env_id: str, seed: int = 0) -> nn.Module:
    from policies.linear import ZeroPolicy
    from policies.registry import task_info

    task = task_info(env_id)
    return ZeroPolicy(task.env_id, tuple(task.obs_dims), task.action_dim, seed=seed)


def _linear(env_id: str, seed: int = 0) -> nn.Module:
    """Least squares on the features of the ``mlp`` baseline's preset on the env."""
    from policies.linear import LinearPolicy
    from policies.mlp_presets import DEFAULT_PRESET, get_preset
    from policies.registry import short_name, task_info

    task = task_info(env_id)
    setting = get_preset(DEFAULT_PRESET, short_name(task.env_id), "mlp")
    features = setting.features if setting is not None else "raw"
    return LinearPolicy(task.env_id, task.obs_dims, task.action_dim, features=features, seed=seed)


def _mlp_setting(name: str, what: str, preset: str = DEFAULT_MLP_PRESET) -> dict[str, float]:
    from policies.mlp_presets import PRESETS

    return {env: getattr(p, what) for (env, n), p in PRESETS[preset].items() if n == name}


def _mlp_settings(name: str, preset: str) -> dict[str, dict[str, Any]]:
    from policies.mlp_presets import PRESETS

    return {
        env: {"preset": preset, "depth": p.depth, "features": p.features}
        for (env, n), p in PRESETS[preset].items()
        if n == name
    }


# Built-in methods: registered exactly as outside code would. rmpfusion's learning rate from
# `python -m tools.studies.sweep_lr` on the 2d2level paper data (RMSprop, 5,000 iterations, seed 0),
# final test batch loss: 1e-3: 9.9e-4, 3e-3: 7.4e-4, 1e-2: 1.9e-3. The MLP baselines' learning
# rate, weight decay, depth and input features per env come from the optuna search of
# `python -m benchmarks.algorithms.tuning` (policies.mlp_presets, "v3"); `zero` and `linear` are
# the floors every learner must clear.
register_method(
    "expert",
    _builtin("expert"),
    trainable=False,
    description="the task's expert",
    scales_to_variants=True,
)
register_method(
    "rmpfusion",
    _builtin("rmpfusion"),
    lr=3e-3,
    description="learnable RMP-tree*",
    scales_to_variants=True,
)
for _name, _what in (
    ("mlp", "MLP, as many params as rmpfusion (tuned, early-stopped)"),
    ("mlp-large", "MLP, 5.8x the params (tuned, early-stopped)"),
    ("mlp-ego", "MLP in the goal-aligned frame (symmetry prior), rmpfusion's budget; 2-D"),
):
    register_method(
        _name,
        _builtin(_name),
        lr=_mlp_setting(_name, "lr", DEFAULT_MLP_PRESET),
        weight_decay=_mlp_setting(_name, "weight_decay", DEFAULT_MLP_PRESET),
        settings=_mlp_settings(_name, DEFAULT_MLP_PRESET),
        description=_what,
        envs=_mlp_envs(_name, DEFAULT_MLP_PRESET) if _name == "mlp-ego" else None,
        validation=VALIDATION_FRACTION,
    )
register_method(
    "zero",
    _zero,
    trainable=False,
    description="predicts zero acceleration (the floor of the batch loss)",
)
register_method(
    "linear",
    _linear,
    iterations=0,
    description="least squares on the mlp features (closed form)",
)
register_method(
    "rmpflow",
    _builtin("rmpflow"),
    trainable=False,
    description="RMPflow: rmpfusion's tree with unit weights, untrained",
    scales_to_variants=True,
)
