"""The method registry: :class:`MethodSpec`, :func:`register_method`, :func:`get_method`, and
the registrations a fresh process (a spawned worker, a Ray task) re-registers."""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from torch import nn

__all__ = [
    "MethodError",
    "MethodSpec",
    "PerEnv",
    "export_registrations",
    "get_method",
    "import_registrations",
    "method_names",
    "per_env",
    "register_method",
]

_BUILTIN_MODULE = "benchmarks.protocol.methods.builtin"
"""The module of the built-in factories: they re-register on import, so they are not exported."""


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
        name: The method's name (``--method``), non-empty and without ``,``.
        factory: ``factory(env_id, seed=seed) -> torch.nn.Module``.
        trainable: ``False`` for a fixed policy (the expert): evaluated, never trained.
        lr: Learning rate, one number or per env short name; ``None``: the protocol's.
        description: One line for ``rmp-bench`` help and the README.
        scales_to_variants: Its policies grow with an env variant's objects with the same
            learnable parameters (generalisation loads the checkpoint into the variant's policy).
        weight_decay: Weight decay, one number or per env short name.
        envs: The envs the method is defined on (full ids or short names); ``None``: all.
        default: Part of the default suite (``rmp-bench run`` without ``--method``).
        settings: ``env short name -> {name: JSON value}``: what the factory builds on that env
            beyond its name; hashed into the cell's configuration.
        validation: Held-out share for model selection, in [0, 1).
        iterations: BC iterations instead of the protocol's; ``None``: the protocol's.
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
        if spec is None or ":" in name or spec.factory.__module__ == _BUILTIN_MODULE:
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
