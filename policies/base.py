"""The policy protocol shared by experts, RMPfusion learners and MLP baselines.

Every policy is a torch module that maps a (batched or single) observation dict to an
acceleration. :class:`BasePolicy` writes the conversion, stable-baselines3's ``predict`` protocol,
``save``/``load`` and the parameter count once; subclasses implement :meth:`act`.
"""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

__all__ = ["BasePolicy", "ObsDict"]

ObsDict = Mapping[str, Any]


class BasePolicy(nn.Module, ABC):
    """Base class of all policies of the package.

    Args:
        name: The registry name (``"expert"``, ``"rmpfusion"``, ``"mlp"``, ``"mlp-large"``).
        env_id: The gymnasium id the policy was built for.
        obs_keys: The observation keys the policy reads.
        config: The keyword arguments ``make_policy`` was called with (saved with the weights).
    """

    def __init__(
        self, name: str, env_id: str, obs_keys: tuple[str, ...], config: dict | None = None
    ):
        super().__init__()
        self.name = name
        self.env_id = env_id
        self.obs_keys = obs_keys
        self.config = dict(config or {})
        self.register_buffer("_anchor", torch.zeros(()), persistent=False)

    @property
    def dtype(self) -> torch.dtype:
        return self._anchor.dtype

    @property
    def device(self) -> torch.device:
        return self._anchor.device

    def as_tensors(self, obs: ObsDict) -> tuple[dict[str, Tensor], bool]:
        """Convert an observation (numpy or torch, single or batched) to batched tensors.

        Returns:
            ``(obs_tensors, batched)``: every value ``(B, ...)`` in the policy's dtype/device, and
            whether the input was batched (``obs["q"]`` with a leading batch axis).
        """
        missing = [k for k in self.obs_keys if k not in obs]
        if missing:
            raise KeyError(
                f"{self.name} policy for {self.env_id}: observation is missing keys {missing}; "
                f"it needs {list(self.obs_keys)}"
            )
        q = obs["q"]
        batched = np.ndim(q) == 2
        out = {}
        for k in self.obs_keys:
            v = torch.as_tensor(obs[k], dtype=self.dtype, device=self.device)
            out[k] = v if batched else v.unsqueeze(0)
        return out, batched

    @abstractmethod
    def act(self, obs: dict[str, Tensor]) -> Tensor:
        """The acceleration ``(B, n)`` for batched observation tensors."""

    def forward(self, obs: ObsDict) -> Tensor:
        """The acceleration for an observation; keeps the input's batching."""
        t, batched = self.as_tensors(obs)
        a = self.act(t)
        return a if batched else a[0]

    def predict(
        self,
        observation: ObsDict,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, None]:
        """stable-baselines3's ``PolicyPredictor`` protocol.

        Args:
            observation: A single or batched observation dict.
            state: Unused (the policies are not recurrent).
            episode_start: Unused.
            deterministic: The policies are deterministic; ``False`` is accepted and ignored.

        Returns:
            ``(action, None)``: float32 acceleration ``(n,)`` or ``(B, n)``.
        """
        with torch.no_grad():
            a = self.forward(observation)
        return a.detach().cpu().numpy().astype(np.float32), None

    @property
    def n_params(self) -> int:
        """Number of learnable parameters."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def save(self, path: str | os.PathLike) -> None:
        """Write the policy (registry name, env id, config, weights) atomically to ``path``."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        payload = {
            "format": 1,
            "name": self.name,
            "env_id": self.env_id,
            "config": self.config,
            "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
        }
        torch.save(payload, tmp)
        os.replace(tmp, path)

    @staticmethod
    def load(path: str | os.PathLike) -> BasePolicy:
        """Rebuild a policy written by :meth:`save`."""
        from policies import make_policy  # the package's lazy attribute: no base <-> registry cycle

        payload = torch.load(Path(path), map_location="cpu", weights_only=True)
        if not isinstance(payload, dict) or payload.get("format") != 1:
            raise ValueError(f"{path}: not a policy file written by BasePolicy.save")
        policy = make_policy(payload["name"], payload["env_id"], **payload["config"])
        sd = payload["state_dict"]
        dtype = next(iter(sd.values())).dtype if sd else torch.float32
        policy.to(dtype)
        policy.load_state_dict(sd)
        return policy
