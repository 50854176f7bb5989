"""A method's policy for the harness: the factory's module wrapped as a :class:`BasePolicy`."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from benchmarks.protocol.methods.registry import MethodError, get_method
from policies.base import BasePolicy

__all__ = ["ModulePolicy", "build_policy"]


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
