"""stable-baselines3 adapter: any policy of the package as an SB3 ``ActorCriticPolicy``.

:class:`RMPActorCriticPolicy` wraps a :class:`~policies.base.BasePolicy` (``rmpfusion``, ``mlp``,
``mlp-large``, also ``expert``) so SB3's on-policy algorithms (PPO, A2C) can fine-tune it:

- actor: a diagonal Gaussian whose **mean is the wrapped policy's acceleration itself**
  (``base.act(obs)``, no extra layer), in the physical units of the action (m/s^2 or rad/s^2);
  its state-independent ``log_std`` is an ``nn.Parameter`` (one per action dimension) initialised
  to ``log_std_init``. The deterministic action (``predict(..., deterministic=True)``) is therefore
  exactly the wrapped policy's action (same float32 numbers; SB3 then clips it to the action space,
  as it does for every Box action, and so does the wrapped policy's own ``predict``; the raw
  action is ``base.act``).
- critic: a small MLP (``critic_arch``, default 64x64 tanh, orthogonal init as SB3) on the
  flattened, standardised observation (every key of the observation space, in its order). The
  standardisation is a fixed buffer: from ``critic_obs_stats`` (e.g. :func:`observation_stats` of
  the training dataset), else the MLP baseline's own input statistics, else the observation
  space's finite bounds (centre, half-width).

SB3 constructs the policy class itself, so the wrapped module is described in ``policy_kwargs``.
The preferred way (what :func:`from_bc_checkpoint` does) is by name: ``base_name``, ``base_env_id``,
``base_config`` (the ``make_policy`` arguments) and optionally ``bc_checkpoint`` (a file written by
``BasePolicy.save`` whose weights initialise the module). These are plain values, so ``PPO.save`` /
``PPO.load`` round-trip: load re-creates the module from the registry and SB3's state_dict then
restores the fine-tuned weights (a moved or deleted ``bc_checkpoint`` is not needed for loading).
Passing a module as ``base_policy`` also works, but then SB3 pickles the whole module.
``bc_checkpoint`` files are read with ``torch.load(weights_only=True)`` and validated
(:func:`policies.files.read_policy_file`); note that ``PPO.load`` itself is SB3's format, whose
``data`` entry is cloudpickled: load only ``model.zip`` files you trust.

Observations: SB3 hands the policy a dict of batched tensors (the rollout buffer keeps the
observation space's float64); the actor converts the keys the wrapped policy reads directly to its
dtype (exactly what ``BasePolicy.predict`` does), the critic uses SB3's float32 preprocessing.

Plain ``ppo`` from scratch uses SB3's own ``"MultiInputPolicy"`` (``make_ppo(..., base=None)``).

Requires the ``sb3`` extra: ``pip install "rmp-envs[sb3]"``.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

try:
    from stable_baselines3 import PPO
    from stable_baselines3.common.distributions import DiagGaussianDistribution, Distribution
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.common.torch_layers import CombinedExtractor
except ImportError as err:  # pragma: no cover - exercised only without the extra
    raise ImportError(
        "policies.sb3 needs stable-baselines3, which is not installed; "
        'install the extra with: pip install "rmp-envs[sb3]"'
    ) from err

from policies.base import BasePolicy, check_finite_observation
from policies.files import load_policy, read_policy_file

__all__ = [
    "RMPActorCriticPolicy",
    "SB3ActAdapter",
    "base_policy_kwargs",
    "freeze_parameters",
    "from_bc_checkpoint",
    "observation_stats",
]

DEFAULT_LOG_STD_INIT = 0.0
"""Initial log standard deviation of the Gaussian (std 1 in action units), SB3's default, so the
fine-tuned policies and PPO from scratch explore with the same noise."""


def observation_stats(observations: Mapping[str, np.ndarray]) -> dict[str, tuple[list, list]]:
    """Per-key mean and std (``std`` 1 where constant) of batched observations, for the critic.

    Args:
        observations: key -> ``(N, *shape)`` arrays (e.g. ``Dataset.observations()``).

    Returns:
        key -> ``(mean, std)`` as nested lists of shape ``shape`` (picklable ``policy_kwargs``).
    """
    out = {}
    for k, v in observations.items():
        x = np.asarray(v, np.float64)
        m, s = x.mean(0), x.std(0)
        s = np.where(s > 1e-8, s, 1.0)
        out[k] = (m.tolist(), s.tolist())
    return out


def _bound_stats(space) -> tuple[np.ndarray, np.ndarray]:
    lo = np.asarray(space.low, np.float64).reshape(-1)
    hi = np.asarray(space.high, np.float64).reshape(-1)
    finite = np.isfinite(lo) & np.isfinite(hi) & (hi > lo)
    mean = np.where(finite, 0.5 * (lo + hi), 0.0)
    std = np.where(finite, 0.5 * (hi - lo), 1.0)
    return mean, std


class RMPActorCriticPolicy(ActorCriticPolicy):
    """An SB3 actor-critic whose Gaussian mean is a package policy's action.

    Args:
        observation_space, action_space, lr_schedule: as for SB3's ``ActorCriticPolicy`` (SB3
            passes them).
        base_policy: The wrapped :class:`~policies.base.BasePolicy` (an in-memory module).
        base_name: Registry name of the wrapped policy (used when ``base_policy`` is ``None``).
        base_env_id: Env id for ``make_policy``.
        base_config: Further ``make_policy`` keyword arguments (``seed``, task options).
        bc_checkpoint: Optional ``BasePolicy.save`` file whose weights initialise the module (its
            name/env/config are used when ``base_name`` is not given). Ignored with a warning-free
            fallback to the registry when the file is gone (``PPO.load`` restores the weights).
        log_std_init: Initial ``log_std`` (natural log of the std in action units).
        critic_arch: Hidden widths of the critic MLP.
        critic_activation: Its activation.
        critic_obs_stats: key -> ``(mean, std)`` for the critic's input standardisation
            (:func:`observation_stats`); missing keys fall back as described in the module doc.
        trainable: ``fnmatch`` patterns of the wrapped policy's parameter names
            (``base.named_parameters()``, e.g. ``"tree.weights.ee->attractor.*"``) that the
            optimiser trains; the others get ``requires_grad=False`` and stay at their initial
            (BC) values. Empty (default): all of them. The log-std and the critic always train.
        clip_mean: Clip the Gaussian mean to the action box (the action the env executes for
            the deterministic policy, which ``predict`` clips too). Off (default): the mean is the
            raw action. Why: on states that exploration reaches near a barrier the raw RMP
            acceleration can be 1000x the box (Franka: up to 1.5e4 rad/s^2 against bounds of
            7.5-20); the log-likelihood gradient ``(a - mean) / std^2`` of those few samples then
            sets PPO's step and ``approx_kl`` reaches 7e14. Clipped, a dimension outside the box
            has no gradient.
        **kwargs: Passed to ``ActorCriticPolicy`` (``optimizer_class``, ``optimizer_kwargs``,
            ``ortho_init`` ...; ``use_sde``/``squash_output`` are not supported).
    """

    def __init__(
        self,
        observation_space,
        action_space,
        lr_schedule,
        base_policy: BasePolicy | None = None,
        base_name: str | None = None,
        base_env_id: str | None = None,
        base_config: dict | None = None,
        bc_checkpoint: str | None = None,
        log_std_init: float = DEFAULT_LOG_STD_INIT,
        critic_arch: Sequence[int] = (64, 64),
        critic_activation: type[nn.Module] = nn.Tanh,
        critic_obs_stats: Mapping[str, tuple[Any, Any]] | None = None,
        trainable: Sequence[str] = (),
        clip_mean: bool = False,
        **kwargs: Any,
    ):
        if kwargs.get("use_sde") or kwargs.get("squash_output"):
            raise ValueError(
                "RMPActorCriticPolicy supports only the diagonal Gaussian (use_sde=False)"
            )
        for k in ("net_arch", "features_extractor_class"):
            kwargs.pop(k, None)
        base = _resolve_base(base_policy, base_name, base_env_id, base_config, bc_checkpoint)
        trainable = tuple(str(t) for t in trainable)
        freeze_parameters(base, trainable)
        # nn.Module attributes cannot be set before nn.Module.__init__; _build picks these up.
        object.__setattr__(
            self,
            "_pending",
            (base, tuple(int(h) for h in critic_arch), critic_activation, critic_obs_stats),
        )
        object.__setattr__(
            self,
            "_base_kwargs",
            dict(
                base_name=base.name,
                base_env_id=base.env_id,
                base_config=dict(base.config),
                bc_checkpoint=None if bc_checkpoint is None else os.fspath(bc_checkpoint),
                critic_arch=tuple(int(h) for h in critic_arch),
                critic_activation=critic_activation,
                critic_obs_stats=None if critic_obs_stats is None else dict(critic_obs_stats),
                trainable=trainable,
                clip_mean=bool(clip_mean),
            ),
        )
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=[],
            activation_fn=critic_activation,
            log_std_init=log_std_init,
            features_extractor_class=CombinedExtractor,
            **kwargs,
        )
        if not isinstance(self.action_dist, DiagGaussianDistribution):
            raise ValueError(f"RMPActorCriticPolicy needs a Box action space, got {action_space}")

    # ------------------------------------------------------------------------------------------
    def _build(self, lr_schedule) -> None:
        base, arch, act, stats = self.__dict__.pop("_pending")
        self.base = base
        missing = [k for k in base.obs_keys if k not in self.observation_space.spaces]
        if missing:
            raise ValueError(
                f"{base.name} policy for {base.env_id} reads observation keys {missing} that the "
                f"env's observation space {list(self.observation_space.spaces)} does not have"
            )
        n_act = int(np.prod(self.action_space.shape))
        if base.action_low is not None and not (
            np.array_equal(base.action_low, np.asarray(self.action_space.low, np.float32).ravel())
            and np.array_equal(
                base.action_high, np.asarray(self.action_space.high, np.float32).ravel()
            )
        ):
            raise ValueError(
                f"{base.name} policy for {base.env_id} has the action box "
                f"low={base.action_low.tolist()}, high={base.action_high.tolist()}, but the env's "
                f"action space is {self.action_space}; wrap the policy for the env it was built for"
            )
        self.clip_mean = bool(self._base_kwargs["clip_mean"])
        # not persistent: the bounds come from the action space, and model.zip files written
        # before clip_mean existed must still load (SB3 loads state dicts strictly)
        for name, bound in (
            ("action_low", self.action_space.low),
            ("action_high", self.action_space.high),
        ):
            t = torch.as_tensor(bound, dtype=torch.float32).reshape(-1)
            self.register_buffer(name, t, persistent=False)
        mean, std = self._critic_stats(stats)
        self.register_buffer("critic_in_mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("critic_in_std", torch.as_tensor(std, dtype=torch.float32))
        layers: list[nn.Module] = []
        sizes = [self.features_dim, *arch]
        for a, b in itertools.pairwise(sizes):
            layers += [nn.Linear(a, b), act()]
        self.critic = nn.Sequential(*layers)
        self.value_net = nn.Linear(sizes[-1], 1)
        self.log_std = nn.Parameter(torch.full((n_act,), float(self.log_std_init)))
        if self.ortho_init:
            self.critic.apply(lambda m: self.init_weights(m, gain=float(np.sqrt(2))))
            self.value_net.apply(lambda m: self.init_weights(m, gain=1.0))
        self.optimizer = self.optimizer_class(
            [p for p in self.parameters() if p.requires_grad],
            lr=lr_schedule(1),
            **self.optimizer_kwargs,
        )

    def _critic_stats(self, stats) -> tuple[np.ndarray, np.ndarray]:
        from policies.mlp import MLPPolicy

        stats = dict(stats or {})
        mlp_stats: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        if isinstance(self.base, MLPPolicy) and self.base.features in ("raw", "relative"):
            i = 0  # these features start with the flattened observation
            m, s = self.base.in_mean.double().numpy(), self.base.in_std.double().numpy()
            for k, shape in self.base.obs_dims.items():
                n = int(np.prod(shape))
                mlp_stats[k] = (m[i : i + n], s[i : i + n])
                i += n
        means, stds = [], []
        for k, space in self.observation_space.spaces.items():
            n = int(np.prod(space.shape))
            if k in stats:
                m, s = (np.asarray(x, np.float64).reshape(-1) for x in stats[k])
            elif k in mlp_stats:
                m, s = mlp_stats[k]
            else:
                m, s = _bound_stats(space)
            if m.shape != (n,) or s.shape != (n,):
                raise ValueError(
                    f"critic_obs_stats[{k!r}] must have {n} entries, got {m.shape}/{s.shape}"
                )
            means.append(m)
            stds.append(np.where(s > 1e-8, s, 1.0))
        return np.concatenate(means), np.concatenate(stds)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        for k in (
            "net_arch",
            "activation_fn",
            "features_extractor_class",
            "features_extractor_kwargs",
        ):
            data.pop(k, None)
        data.update(self._base_kwargs)
        return data

    # ------------------------------------------------------------------------------------------
    def base_obs(self, obs: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """SB3's batched observation tensors -> the wrapped policy's obs dict (its dtype/device)."""
        b = self.base
        out = {k: torch.as_tensor(obs[k], dtype=b.dtype, device=b.device) for k in b.obs_keys}
        check_finite_observation(out, f"{b.name} policy for {b.env_id} (SB3 actor)")
        return out

    def mean_actions(self, obs: Mapping[str, Tensor]) -> Tensor:
        """The Gaussian mean ``(B, n)``: the wrapped policy's action (float32), clipped to the
        action box with ``clip_mean``."""
        base_obs = self.base_obs(obs)
        if torch.is_grad_enabled():
            a = self.base.act(base_obs)
        else:  # SB3's rollouts and predict: without autograd's bookkeeping, the same numbers
            with torch.inference_mode():
                a = self.base.act(base_obs)
            a = a.clone()  # a normal tensor again: callers may update what they get in place
        a = a.to(self.log_std.dtype)
        if self.clip_mean:
            a = torch.clamp(a, self.action_low, self.action_high)
        return a

    def _distribution(self, obs) -> Distribution:
        return self.action_dist.proba_distribution(self.mean_actions(obs), self.log_std)

    def _values(self, obs) -> Tensor:
        x = self.extract_features(obs, self.vf_features_extractor)
        x = (x - self.critic_in_mean) / self.critic_in_std
        return self.value_net(self.critic(x))

    def forward(self, obs, deterministic: bool = False) -> tuple[Tensor, Tensor, Tensor]:
        distribution = self._distribution(obs)
        actions = distribution.get_actions(deterministic=deterministic)
        log_prob = distribution.log_prob(actions)
        return actions.reshape((-1, *self.action_space.shape)), self._values(obs), log_prob

    def evaluate_actions(self, obs, actions: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        distribution = self._distribution(obs)
        return self._values(obs), distribution.log_prob(actions), distribution.entropy()

    def get_distribution(self, obs) -> Distribution:
        return self._distribution(obs)

    def predict_values(self, obs) -> Tensor:
        return self._values(obs)

    def _predict(self, observation, deterministic: bool = False) -> Tensor:
        return self._distribution(observation).get_actions(deterministic=deterministic)


def freeze_parameters(module: nn.Module, trainable: Sequence[str]) -> list[str]:
    """Keep only the parameters whose names match one of the ``fnmatch`` patterns trainable.

    Args:
        module: The policy (``named_parameters()`` names, e.g. ``tree.cp_weights.weight0``).
        trainable: Patterns; empty: every parameter stays trainable (nothing is changed).

    Returns:
        The names of the trainable parameters.

    Raises:
        ValueError: a pattern matches no parameter (the message lists the names).
    """
    from fnmatch import fnmatchcase

    names = [n for n, _ in module.named_parameters()]
    if not trainable:
        return names
    for pat in trainable:
        if not any(fnmatchcase(n, pat) for n in names):
            raise ValueError(
                f"trainable pattern {pat!r} matches none of the policy's parameters {names}; "
                "give fnmatch patterns of those names (e.g. 'tree.weights.*')"
            )
    kept = []
    for n, p in module.named_parameters():
        train = any(fnmatchcase(n, pat) for pat in trainable)
        p.requires_grad_(train)
        if train:
            kept.append(n)
    return kept


def _resolve_base(base_policy, base_name, base_env_id, base_config, bc_checkpoint) -> BasePolicy:
    from policies.registry import make_policy

    if base_policy is not None:
        base = base_policy
    elif base_name is not None:
        if base_env_id is None:
            raise ValueError(
                "RMPActorCriticPolicy: base_name needs base_env_id (the env id for make_policy)"
            )
        cfg = dict(base_config or {})
        base = make_policy(base_name, base_env_id, **cfg)
        if bc_checkpoint is not None and Path(bc_checkpoint).is_file():
            loaded = load_policy(bc_checkpoint)
            base.to(loaded.dtype)
            base.load_state_dict(loaded.state_dict())
    elif bc_checkpoint is not None:
        base = load_policy(bc_checkpoint)
    else:
        raise ValueError(
            "RMPActorCriticPolicy needs policy_kwargs base_policy=<BasePolicy>, or "
            "base_name=<registry name> + base_env_id=<env id>, or bc_checkpoint=<policy.pt>"
        )
    if not isinstance(base, BasePolicy):
        raise TypeError(
            f"base_policy must be a policies.base.BasePolicy, got {type(base).__name__}"
        )
    return base


def base_policy_kwargs(path: str | os.PathLike, **extra: Any) -> dict[str, Any]:
    """``policy_kwargs`` that re-create a BC checkpoint by name (picklable; PPO.save/load-safe).

    The file is read and validated by :func:`policies.files.read_policy_file`
    (``torch.load(weights_only=True)``; nothing in it runs) and must build the policy it names.

    Raises:
        FileNotFoundError: no file at ``path``.
        policies.base.CheckpointError: not a policy file of this package (says what one is).
    """
    f = read_policy_file(path)
    f.build()  # the names, shapes and dtypes must fit the policy the header names
    return {
        "base_name": f.name,
        "base_env_id": f.env_id,
        "base_config": dict(f.config),
        "bc_checkpoint": os.fspath(path),
        **extra,
    }


def from_bc_checkpoint(
    path: str | os.PathLike, env, *, policy_kwargs: dict | None = None, **ppo_kwargs: Any
) -> PPO:
    """A PPO learner whose actor is the BC checkpoint at ``path``.

    Args:
        path: A ``policy.pt`` written by ``BasePolicy.save`` (e.g. a benchmark cell's checkpoint).
        env: The env (id, gymnasium env or SB3 VecEnv) as ``PPO`` accepts it.
        policy_kwargs: Further :class:`RMPActorCriticPolicy` arguments (``log_std_init``,
            ``critic_obs_stats`` ...).
        **ppo_kwargs: ``PPO`` arguments (``n_steps``, ``batch_size``, ``learning_rate``, ``seed`` ...).

    Returns:
        ``PPO(RMPActorCriticPolicy, env, policy_kwargs=...)``; its deterministic actions equal the
        checkpoint's ``predict`` (clipped to the action space).
    """
    kw = base_policy_kwargs(path, **(policy_kwargs or {}))
    return PPO(RMPActorCriticPolicy, env, policy_kwargs=kw, **ppo_kwargs)


class SB3ActAdapter:
    """A batched ``act`` view of any SB3 policy's deterministic action, for the rollout engines.

    The rollout engine (:func:`rmp_envs.rollout.rollout`) calls ``policy.act(obs)`` on
    ``(B, ...)`` tensors, ``policy.dtype`` and
    ``policy.to(dtype)``; this adapter runs the SB3 policy's ``_predict`` (deterministic mean) in
    float32 and returns float32 tensors (the rollout converts).
    """

    def __init__(self, policy, name: str = "ppo"):
        self.policy = policy
        self.name = name
        self.dtype = torch.float32
        self.device = torch.device("cpu")

    def to(self, *args, **kwargs) -> SB3ActAdapter:
        return self

    def act(self, obs: Mapping[str, Tensor]) -> Tensor:
        space = self.policy.observation_space
        t = {
            k: torch.as_tensor(np.asarray(obs[k]), device=self.policy.device) for k in space.spaces
        }
        with torch.no_grad():
            return self.policy._predict(t, deterministic=True).float()

    def __call__(self, obs: Mapping[str, Tensor]) -> Tensor:
        """The same as :meth:`act` (the MuJoCo backend calls the policy as a module)."""
        return self.act(obs)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        return self.policy.predict(observation, deterministic=True)
