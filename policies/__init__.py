"""rmp-envs policy library: the RMP core (:mod:`policies.rmp`), task trees, experts and learners.

The core imports torch only. ``make_policy(name, env_id, *, seed)`` builds every policy of the
benchmark.
"""

from __future__ import annotations

__all__ = ["POLICY_NAMES", "action_bounds", "canonical_env_id", "make_policy"]


def __getattr__(name: str):
    if name in __all__:
        from policies import registry

        return getattr(registry, name)
    raise AttributeError(f"module 'policies' has no attribute {name!r}")
