"""Unstructured baselines (paper's learner-un): an MLP from the observation features to the action.

``mlp`` has about as many learnable parameters as ``rmpfusion`` on the same task (within 10 %),
``mlp-large`` about 5.8 times as many (paper Sec. 4.1, Appendix D.1). Inputs are standardised and
outputs de-standardised with statistics of the training data (buffers, saved with the weights;
:meth:`MLPPolicy.fit_normalizer`), so the baselines are trained on an equal footing.

The network is ``features -> (Linear -> SiLU) x depth -> Linear(action)``, the same shape as
stable-baselines3's ``ActorCriticPolicy`` actor (``mlp_extractor.policy_net`` + ``action_net``),
so its weights load into an SB3 policy for fine-tuning (:mod:`policies.sb3`).

Input features (``features=``):

- ``"raw"``: the flattened observation, every key of ``obs_dims`` in order.
- ``"relative"``: the raw features followed by the task vectors relative to the controlled point
  ``p`` (``p = ee`` when the observation has an ``ee`` key, the Franka end effector, else
  ``p = q``, the 2-D point): ``goal - p`` and, per obstacle k, ``obstacles[:, k, :2] - p[:2]``
  (obstacle centre in the plane; the Franka cylinders are vertical, so their centre is x-y).
  The raw features are kept (added, not replaced) so the first columns are the observation
  itself, as the SB3 critic's standardisation expects.
- ``"egocentric"``: the task positions replaced by their offsets from ``p``: every key but
  ``p``'s own, ``goal`` and ``obstacles``, then ``goal - p`` and, per obstacle,
  ``obstacles[:, k, :2] - p[:2]`` followed by its other columns (radius, height). The network
  never sees where in the workspace the scene lies, only where its parts are from the point it
  controls (the Franka keeps its joint state ``q``, ``qd``: ``p`` is the end effector).
- ``"goal-frame"`` (planar tasks, ``q`` and ``goal`` 2-D): the egocentric features in the
  goal-aligned frame, whose x axis points from ``q`` to the goal: ``|goal - q|``, ``R qd`` and
  per obstacle ``R (centre_k - q)`` and its radius, with ``R`` the rotation onto that frame; the
  network's output is an acceleration in that frame, rotated back (``R^T``). This builds in the
  task's symmetry under rotations and translations of the whole scene (the expert is
  equivariant), a strong prior a generic unstructured learner does not have: the ``mlp-ego``
  baseline.

The hidden sizes of the built-in baselines come from a preset (:mod:`policies.mlp_presets`):
depth and features per (env, name); the equal widths are derived so that the parameter count
hits the budget (:func:`derive_hidden`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from itertools import pairwise

import numpy as np
import torch
from torch import Tensor, nn

from policies.base import BasePolicy

__all__ = [
    "FEATURES",
    "MLPPolicy",
    "build_mlp",
    "derive_hidden",
    "feature_vector",
    "goal_frame",
    "mlp_param_count",
    "param_budget",
    "relative_features",
]

LARGE_FACTOR = 5.8
FEATURES = ("raw", "relative", "egocentric", "goal-frame")
BUDGET_RTOL = 0.10
"""Allowed relative deviation of a baseline's parameter count from its budget."""


def mlp_param_count(n_in: int, hidden: tuple[int, ...], n_out: int) -> int:
    sizes = [n_in, *hidden, n_out]
    return sum(a * b + b for a, b in pairwise(sizes))


def param_budget(name: str, task, seed: int = 0, **kwargs) -> int:
    """The parameter budget of a baseline: ``rmpfusion``'s count (x5.8 for ``mlp-large``)."""
    target = task.build_rmp("rmpfusion", seed=seed, **kwargs).n_params
    return round(target * LARGE_FACTOR) if name == "mlp-large" else target


def _controlled_key(keys) -> str:
    return "ee" if "ee" in keys else "q"


def n_features(obs_dims: Mapping[str, tuple[int, ...]], features: str) -> int:
    """Width of the feature vector of :class:`MLPPolicy` for ``obs_dims`` and ``features``."""
    if features not in FEATURES:
        raise ValueError(f"features must be one of {list(FEATURES)}, got {features!r}")
    n = sum(int(np.prod(s)) for s in obs_dims.values())
    if features == "raw":
        return n
    missing = [k for k in ("q", "goal", "obstacles") if k not in obs_dims]
    if missing:
        raise ValueError(
            f"features {features!r} needs observation keys q, goal and obstacles; missing {missing}"
        )
    n_obstacles, obstacle_cols = (int(c) for c in obs_dims["obstacles"])
    n_goal = int(np.prod(obs_dims["goal"]))
    if features == "relative":
        return n + n_goal + 2 * n_obstacles
    p = _controlled_key(obs_dims)
    if features == "goal-frame":
        planar = set(obs_dims) == {"q", "qd", "goal", "obstacles"} and n_goal == 2
        if not planar or tuple(obs_dims["q"]) != (2,) or obstacle_cols < 2:
            raise ValueError(
                "features 'goal-frame' apply to planar tasks (observation keys q, qd, goal, "
                f"obstacles with 2-D q and goal), got {dict(obs_dims)}; use 'egocentric'"
            )
    # egocentric (and goal-frame: |goal - q| instead of goal - q): the other keys, offsets, rest
    kept = sum(int(np.prod(s)) for k, s in obs_dims.items() if k not in (p, "goal", "obstacles"))
    goal = 1 if features == "goal-frame" else n_goal
    return kept + goal + n_obstacles * obstacle_cols


def goal_frame(obs: Mapping[str, Tensor]) -> Tensor:
    """The rotation ``R`` ``(B, 2, 2)`` onto the goal-aligned frame (x axis from ``q`` to the
    goal; the world frame where ``q`` is at the goal): ``R @ v`` maps a world vector into it."""
    v = obs["goal"] - obs["q"]
    dist = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    at_goal = dist < 1e-12
    e = torch.where(
        at_goal, torch.tensor([1.0, 0.0], dtype=v.dtype), v / torch.where(at_goal, 1, dist)
    )
    c, s = e[:, 0], e[:, 1]
    return torch.stack([torch.stack([c, s], -1), torch.stack([-s, c], -1)], 1)


def feature_vector(
    obs: Mapping[str, Tensor], keys, features: str, frame: Tensor | None = None
) -> Tensor:
    """The features ``(B, n)`` of ``obs`` for ``features`` (module docstring).

    Args:
        obs: Batched observation tensors.
        keys: The observation keys in their flattening order.
        features: One of :data:`FEATURES`.
        frame: ``"goal-frame"`` only: :func:`goal_frame` of ``obs`` (computed when ``None``).
    """
    B = obs["q"].shape[0]
    if features == "raw":
        return torch.cat([obs[k].reshape(B, -1) for k in keys], -1)
    if features == "relative":
        raw = torch.cat([obs[k].reshape(B, -1) for k in keys], -1)
        return torch.cat([raw, relative_features(obs)], -1)
    if features not in FEATURES:
        raise ValueError(f"features must be one of {list(FEATURES)}, got {features!r}")
    pk = _controlled_key(keys)
    p, ob = obs[pk], obs["obstacles"]
    kept = [obs[k].reshape(B, -1) for k in keys if k not in (pk, "goal", "obstacles")]
    goal = obs["goal"] - p
    centres = ob[..., :2] - p[:, None, :2]  # (B, K, 2)
    if features == "goal-frame":
        R = goal_frame(obs) if frame is None else frame
        goal = torch.linalg.vector_norm(goal, dim=-1, keepdim=True)
        kept = [torch.einsum("bij,bj->bi", R, obs["qd"])]
        centres = torch.einsum("bij,bkj->bki", R, centres)
    per_obstacle = torch.cat([centres, ob[..., 2:]], -1).reshape(B, -1)
    return torch.cat([*kept, goal, per_obstacle], -1)


def relative_features(obs: Mapping[str, Tensor]) -> Tensor:
    """``[goal - p, obstacles[:, k, :2] - p[:2] for each k]`` as ``(B, d_goal + 2 K)``.

    ``p`` is ``obs["ee"]`` when present (Franka end effector, 3-D goal) else ``obs["q"]`` (2-D).
    """
    p = obs["ee"] if "ee" in obs else obs["q"]
    goal = obs["goal"]
    if goal.shape[-1] != p.shape[-1]:
        raise ValueError(
            f"relative features: goal has {goal.shape[-1]} coordinates but the controlled point "
            f"has {p.shape[-1]}; they must agree"
        )
    centres = obs["obstacles"][..., :2] - p[:, None, :2]  # (B, K, 2)
    return torch.cat([goal - p, centres.reshape(p.shape[0], -1)], -1)


def derive_hidden(n_in: int, n_out: int, depth: int, budget: int) -> tuple[int, ...]:
    """``depth`` equal hidden widths whose MLP's parameter count is closest to ``budget``.

    Args:
        n_in: Input features.
        n_out: Outputs.
        depth: Hidden layers (>= 1).
        budget: Target number of parameters.

    Returns:
        ``(h,) * depth``.

    Raises:
        ValueError: ``depth < 1`` or no width is within :data:`BUDGET_RTOL` of the budget.
    """
    if not isinstance(depth, int) or depth < 1:
        raise ValueError(f"depth must be an int >= 1, got {depth!r}")
    # (depth - 1) h^2 + (n_in + n_out + depth) h + n_out = budget
    a, b, c = depth - 1, n_in + n_out + depth, n_out - budget
    h = -c / b if a == 0 else (-b + math.sqrt(b * b - 4 * a * c)) / (2 * a)
    cands = range(max(1, int(h) - 2), int(h) + 4)
    best = min(cands, key=lambda w: abs(mlp_param_count(n_in, (w,) * depth, n_out) - budget))
    count = mlp_param_count(n_in, (best,) * depth, n_out)
    if abs(count - budget) > BUDGET_RTOL * budget:
        raise ValueError(
            f"no {depth}-layer width gives {budget} parameters within {BUDGET_RTOL:.0%} "
            f"(best {best} -> {count}); use fewer layers or a larger budget"
        )
    return (best,) * depth


class MLPPolicy(BasePolicy):
    """An MLP policy on the observation features.

    Args:
        name: ``"mlp"`` or ``"mlp-large"``.
        env_id: The env id.
        obs_dims: Observation key -> per-sample shape; the keys are flattened in this order.
        action_dim: Action dimension.
        hidden: Hidden widths (one per layer).
        seed: Seed of the initialisation.
        features: One of :data:`FEATURES` (module docstring); ``"goal-frame"`` also rotates
            the output back from the goal-aligned frame.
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
        features: str = "raw",
        config: dict | None = None,
    ):
        super().__init__(name, env_id, tuple(obs_dims), config)
        self.obs_dims = {k: tuple(v) for k, v in obs_dims.items()}
        self.features = features
        self.n_in = n_features(self.obs_dims, features)
        self.hidden = tuple(int(h) for h in hidden)
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"hidden must be one or more positive widths, got {hidden!r}")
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
        """Batched observation tensors -> the features ``(B, n_in)`` (:func:`feature_vector`)."""
        return feature_vector(obs, tuple(self.obs_dims), self.features)

    def fit_normalizer(self, obs: Mapping[str, np.ndarray], actions: np.ndarray) -> None:
        """Set input/output standardisation from training data (constant inputs keep std 1;
        ``"goal-frame"``: the outputs' statistics in the goal-aligned frame)."""
        t, _ = self.as_tensors(obs)
        t = {k: v.to(torch.float64) for k, v in t.items()}
        x = self.flatten(t)
        a = torch.as_tensor(actions, dtype=torch.float64)
        if self.features == "goal-frame":
            a = torch.einsum("bij,bj->bi", goal_frame(t), a)
        std = x.std(0)
        self.in_mean.copy_(x.mean(0))
        self.in_std.copy_(torch.where(std > 1e-8, std, torch.ones_like(std)))
        self.out_mean.copy_(a.mean(0))
        self.out_std.copy_(a.std(0).clamp_min(1e-8))

    def normalized(self, obs: Mapping[str, Tensor]) -> Tensor:
        """The standardised input features ``(B, n_in)``."""
        return (self.flatten(obs) - self.in_mean) / self.in_std

    def head(self, z: Tensor) -> Tensor:
        """The action ``(B, action_dim)`` from standardised features ``z`` ``(B, n_in)``."""
        return self.action_net(self.policy_net(z)) * self.out_std + self.out_mean

    def act(self, obs: dict[str, Tensor]) -> Tensor:
        if self.features != "goal-frame":
            return self.head(self.normalized(obs))
        R = goal_frame(obs)
        z = (
            feature_vector(obs, tuple(self.obs_dims), self.features, R) - self.in_mean
        ) / self.in_std
        return torch.einsum("bji,bj->bi", R, self.head(z))  # R^T: back to the world frame


def build_mlp(
    name: str,
    task,
    *,
    seed: int = 0,
    preset: str | None = None,
    setting=None,
    depth: int | None = None,
    features: str | None = None,
    **kwargs,
) -> MLPPolicy:
    """The MLP baseline ``name`` of a task (what ``make_policy("mlp", ...)`` builds).

    Args:
        name: ``"mlp"`` or ``"mlp-large"``.
        task: The :class:`~policies.registry.TaskInfo`.
        seed: Seed of the initialisation.
        preset: The :mod:`policies.mlp_presets` name (recorded in the config).
        setting: That preset's :class:`~policies.mlp_presets.MLPPreset` for this task (``None``:
            two layers, raw features).
        depth, features: Override the setting's (the tuning search); the widths follow the budget.
        **kwargs: Task options (passed to the ``rmpfusion`` build of the budget; recorded).

    Raises:
        ValueError: unknown features or a depth whose widths miss the budget.
    """
    depth = depth if depth is not None else (setting.depth if setting is not None else 2)
    if features is None:
        features = setting.features if setting is not None else "raw"
    n_in = n_features(task.obs_dims, features)
    budget = param_budget(name, task, seed, **kwargs)
    hidden = derive_hidden(n_in, task.action_dim, depth, budget)
    config = {"seed": seed, **({} if preset is None else {"preset": preset}), **kwargs}
    if setting is None or depth != setting.depth or features != setting.features:
        config.update(depth=depth, features=features)
    return MLPPolicy(
        name,
        task.env_id,
        task.obs_dims,
        task.action_dim,
        hidden=hidden,
        seed=seed,
        features=features,
        config=config,
    )
