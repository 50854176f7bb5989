"""Unstructured baselines (paper's learner-un): an MLP from the flattened observation to the action.

``mlp`` has about as many learnable parameters as ``rmpfusion`` on the same task (within 10 %),
``mlp-large`` about 5.8 times as many (paper Sec. 4.1, Appendix D.1). Inputs are standardised and
outputs de-standardised with statistics of the training data (buffers, saved with the weights;
:meth:`MLPPolicy.fit_normalizer`), so the baselines are trained on an equal footing.

The network is ``features -> Linear -> SiLU -> Linear -> SiLU -> Linear(action)``, the same shape
as stable-baselines3's ``ActorCriticPolicy`` actor (``mlp_extractor.policy_net`` + ``action_net``),
so its weights load into an SB3 policy for fine-tuning (:mod:`policies.sb3`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from itertools import pairwise

import numpy as np
import torch
from torch import Tensor, nn

from policies.base import BasePolicy

__all__ = ["MLPPolicy", "matched_hidden", "mlp_param_count"]

LARGE_FACTOR = 5.8


def mlp_param_count(n_in: int, hidden: tuple[int, ...], n_out: int) -> int:
    sizes = [n_in, *hidden, n_out]
    return sum(a * b + b for a, b in pairwise(sizes))


def matched_hidden(name: str, task, seed: int = 0, **kwargs) -> tuple[int, int]:
    """Two equal hidden widths whose MLP matches ``rmpfusion``'s parameter count (x5.8 for large)."""
    target = task.build_rmp("rmpfusion", seed=seed, **kwargs).n_params
    if name == "mlp-large":
        target = round(target * LARGE_FACTOR)
    n_in = sum(int(np.prod(s)) for s in task.obs_dims.values())
    n_out = task.action_dim
    # h^2 + (n_in + n_out + 2) h + n_out = target
    b = n_in + n_out + 2
    h = (-b + math.sqrt(b * b + 4 * (target - n_out))) / 2
    best = min(
        (max(1, int(h) + d) for d in (-1, 0, 1, 2)),
        key=lambda w: abs(mlp_param_count(n_in, (w, w), n_out) - target),
    )
    return (best, best)


class MLPPolicy(BasePolicy):
    """An MLP policy on the flattened observation.

    Args:
        name: ``"mlp"`` or ``"mlp-large"``.
        env_id: The env id.
        obs_dims: Observation key -> per-sample shape; the keys are flattened in this order.
        action_dim: Action dimension.
        hidden: Hidden widths.
        seed: Seed of the initialisation.
        config: Saved with the weights.
    """

    def __init__(
        self,
        name: str,
        env_id: str,
        obs_dims: Mapping[str, tuple[int, ...]],
        action_dim: int,
        *,
        hidden: tuple[int, ...] = (64, 64),
        seed: int = 0,
        config: dict | None = None,
    ):
        super().__init__(name, env_id, tuple(obs_dims), config)
        self.obs_dims = {k: tuple(v) for k, v in obs_dims.items()}
        self.n_in = sum(int(np.prod(s)) for s in self.obs_dims.values())
        self.hidden = tuple(hidden)
        g = torch.Generator().manual_seed(seed)
        layers: list[nn.Module] = []
        sizes = [self.n_in, *self.hidden]
        for a, b in pairwise(sizes):
            layers += [nn.Linear(a, b), nn.SiLU()]
        self.policy_net = nn.Sequential(*layers)
        self.action_net = nn.Linear(sizes[-1], action_dim)
        with torch.no_grad():
            for m in [*self.policy_net, self.action_net]:
                if isinstance(m, nn.Linear):
                    bound = 1.0 / math.sqrt(m.in_features)
                    m.weight.uniform_(-bound, bound, generator=g)
                    m.bias.uniform_(-bound, bound, generator=g)
        self.register_buffer("in_mean", torch.zeros(self.n_in))
        self.register_buffer("in_std", torch.ones(self.n_in))
        self.register_buffer("out_mean", torch.zeros(action_dim))
        self.register_buffer("out_std", torch.ones(action_dim))

    def flatten(self, obs: Mapping[str, Tensor]) -> Tensor:
        """Batched observation tensors -> ``(B, n_in)`` in the order of ``obs_dims``."""
        B = obs["q"].shape[0]
        return torch.cat([obs[k].reshape(B, -1) for k in self.obs_dims], -1)

    def fit_normalizer(self, obs: Mapping[str, np.ndarray], actions: np.ndarray) -> None:
        """Set input/output standardisation from training data (constant inputs keep std 1)."""
        t, _ = self.as_tensors(obs)
        x = self.flatten(t).to(torch.float64)
        a = torch.as_tensor(actions, dtype=torch.float64)
        std = x.std(0)
        self.in_mean.copy_(x.mean(0))
        self.in_std.copy_(torch.where(std > 1e-8, std, torch.ones_like(std)))
        self.out_mean.copy_(a.mean(0))
        self.out_std.copy_(a.std(0).clamp_min(1e-8))

    def act(self, obs: dict[str, Tensor]) -> Tensor:
        z = (self.flatten(obs) - self.in_mean) / self.in_std
        return self.action_net(self.policy_net(z)) * self.out_std + self.out_mean
