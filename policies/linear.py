"""Sanity baselines: the floor every learner must clear.

- :class:`ZeroPolicy` (``zero``): predicts the zero acceleration; its batch loss is the mean
  square of the targets.
- :class:`LinearPolicy` (``linear``): an affine map of the MLP baselines' input features
  (:func:`policies.mlp.feature_vector`), fitted in closed form by least squares on the training
  data (:meth:`LinearPolicy.fit_normalizer`, ``torch.linalg.lstsq`` in float64). On the ``raw``
  and ``relative`` features it is the same predictor (the relative vectors are linear in the raw
  ones); on ``egocentric`` features it cannot use absolute positions.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor, nn

from policies.base import BasePolicy
from policies.mlp import feature_vector, n_features

__all__ = ["LinearPolicy", "ZeroPolicy", "lstsq_fit"]


class ZeroPolicy(BasePolicy):
    """Predicts ``0`` ``(B, action_dim)`` for every state (no parameters)."""

    def __init__(self, env_id: str, obs_keys: tuple[str, ...], action_dim: int, seed: int = 0):
        super().__init__("zero", env_id, tuple(obs_keys), {"seed": seed})
        self.action_dim = int(action_dim)

    def act(self, obs: dict[str, Tensor]) -> Tensor:
        q = obs[self.obs_keys[0]]
        return torch.zeros(q.shape[0], self.action_dim, dtype=self.dtype, device=self.device)


def lstsq_fit(x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
    """``(W, b)`` minimising ``||x W^T + b - y||^2`` (``x`` ``(N, n)``, ``y`` ``(N, m)``), by
    ``torch.linalg.lstsq`` on ``[x, 1]`` (the minimum-norm solution where ``x`` is rank
    deficient: ``gelsd``)."""
    a = torch.cat([x, torch.ones(x.shape[0], 1, dtype=x.dtype)], -1)
    sol = torch.linalg.lstsq(a, y, driver="gelsd").solution  # (n + 1, m)
    return sol[:-1].T.contiguous(), sol[-1].contiguous()


class LinearPolicy(BasePolicy):
    """An affine policy on the MLP features, fitted by least squares.

    Args:
        env_id: The env id.
        obs_dims: Observation key -> per-sample shape (flattening order).
        action_dim: Action dimension.
        features: One of :data:`policies.mlp.FEATURES` except ``"goal-frame"``.
        seed: Recorded in the config (the fit is deterministic).
    """

    def __init__(
        self,
        env_id: str,
        obs_dims: Mapping[str, tuple[int, ...]],
        action_dim: int,
        *,
        features: str = "raw",
        seed: int = 0,
    ):
        if features == "goal-frame":
            raise ValueError(
                "LinearPolicy: 'goal-frame' rotates the output; use another feature set"
            )
        super().__init__("linear", env_id, tuple(obs_dims), {"seed": seed, "features": features})
        self.obs_dims = {k: tuple(v) for k, v in obs_dims.items()}
        self.features = features
        self.linear = nn.Linear(n_features(self.obs_dims, features), action_dim)
        with torch.no_grad():
            self.linear.weight.zero_()
            self.linear.bias.zero_()

    def flatten(self, obs: Mapping[str, Tensor]) -> Tensor:
        return feature_vector(obs, tuple(self.obs_dims), self.features)

    def fit_normalizer(self, obs: Mapping[str, np.ndarray], actions: np.ndarray) -> None:
        """The least-squares fit on the training data (the benchmark calls this hook once)."""
        t, _ = self.as_tensors(obs)
        x = self.flatten({k: v.to(torch.float64) for k, v in t.items()})
        w, b = lstsq_fit(x, torch.as_tensor(actions, dtype=torch.float64))
        with torch.no_grad():
            self.linear.weight.copy_(w)
            self.linear.bias.copy_(b)

    def act(self, obs: dict[str, Tensor]) -> Tensor:
        return self.linear(self.flatten(obs))
