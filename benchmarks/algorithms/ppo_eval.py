"""PPO fine-tuning helpers: evaluation (an SB3 callback, the one rollout engine), BC checkpoints.

The deterministic policy (the Gaussian mean) is rolled out from test episodes of the test dataset
with :func:`rmp_envs.rollout.rollout` (actions clipped); the metrics are those of
:mod:`benchmarks.protocol.evaluate` (rates, Lyapunov monotonicity) plus the mean env return.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from benchmarks.io import atomic_write_text
from benchmarks.protocol.evaluate import lyapunov_rtol, lyapunov_stats, rate_metrics

__all__ = [
    "RolloutStates",
    "TrainSelection",
    "episode_times",
    "eval_indices",
    "evaluate_actor",
    "evaluate_sb3",
    "find_bc_checkpoint",
    "make_callback",
]


def eval_indices(n_total: int, n: int) -> np.ndarray:
    """Indices of ``n`` of ``n_total`` test episodes, evenly spread (every test scene is used)."""
    n = min(n, n_total)
    return np.unique(np.round(np.linspace(0, n_total - 1, n)).astype(int))


def success_times(success, length, horizon: int, dt: float) -> np.ndarray:
    """Per trajectory: the time to success ``length * dt`` (s), or the horizon ``horizon * dt``
    where it did not succeed (collision, timeout)."""
    return np.where(success, length, horizon) * float(dt)


def episode_times(r) -> np.ndarray:
    """:func:`success_times` of a :class:`rmp_envs.rollout.Rollout` (horizon: its ``T``)."""
    return success_times(r.success, r.length, r.q.shape[1] - 1, r.dt)


def _summary(
    r, record_V: bool, rtol: float, expert_times=None, time_cost: float = 0.0
) -> dict[str, float]:
    rates = rate_metrics(r.success, r.collision)
    mono = rises = None
    if record_V and r.V is not None:
        mono, rises = lyapunov_stats(r.V, r.length, rtol)
    return {
        "return_mean": float(np.mean(r.returns)),
        "objective_mean": float(np.mean(r.returns - time_cost * r.length * r.dt)),
        "time_mean": float(np.mean(episode_times(r))),
        "time_ratio_mean": float(np.mean(episode_times(r) / expert_times))
        if expert_times is not None
        else float("nan"),
        "success_rate": rates["success_rate"],
        "collision_rate": rates["collision_rate"],
        "action_clip_rate": float(r.clipped.sum() / max(r.length.sum(), 1)),
        "lyapunov_monotone": float(np.mean(mono)) if mono is not None else float("nan"),
        "lyapunov_max_increase": float(np.max(rises)) if rises is not None else float("nan"),
        "n_success": int(np.sum(r.success)),
        "n_collision": int(np.sum(r.collision)),
        "episodes": len(r.length),
    }


def evaluate_actor(
    actor,
    env_id: str,
    episodes: dict[str, np.ndarray],
    record_V: bool,
    backend=None,
    expert_times: np.ndarray | None = None,
    time_cost: float = 0.0,
    max_steps: int = 0,
) -> dict[str, float]:
    """Deterministic evaluation of an actor on test episodes (the one rollout engine).

    Args:
        actor: The policy (``act`` on batched observation tensors).
        env_id: Its env.
        episodes: Test episodes (a subset of ``Dataset.episodes()``, :func:`eval_indices`).
        record_V: Record the Lyapunov value (RMP policies).
        backend: Rollout backend (``None``: the env's registered one).
        expert_times: ``(N,)`` the expert's :func:`episode_times` on the same episodes
            (``time_ratio_mean``; NaN without).
        time_cost: Cost per second of the fine-tuning reward (``objective_mean`` = the mean env
            return minus ``time_cost`` times the episode time).
        max_steps: Rollout horizon (0: the env's registered horizon).
    """
    from rmp_envs.rollout import rollout

    r = rollout(
        actor,
        env_id,
        episodes,
        action_bounds="clip",
        record_V=record_V,
        backend=backend,
        max_steps=max_steps,
    )
    return _summary(r, record_V, lyapunov_rtol(env_id), expert_times, time_cost)


def evaluate_sb3(
    model,
    env_id: str,
    episodes: dict[str, np.ndarray],
    expert_times: np.ndarray | None = None,
    time_cost: float = 0.0,
    max_steps: int = 0,
) -> dict[str, float]:
    """Evaluate the deterministic policy of a PPO ``model`` on the given test episodes.

    RMP-wrapped policies are rolled out through their wrapped module (``V`` recorded for RMP
    policies); SB3's own policies through :class:`policies.sb3.SB3ActAdapter`. The PPO training
    statistics of the last update (SB3's logger: approx_kl, clip_fraction, explained_variance,
    value_loss, std) are added where present.
    """
    out = _evaluate_deterministic(model, env_id, episodes, expert_times, time_cost, max_steps)
    logged = getattr(getattr(model, "_logger", None), "name_to_value", {}) or {}
    for k in TRAIN_STATS:
        out[k] = float(logged.get(f"train/{k}", float("nan")))
    for k in PROJECTION_STATS:
        out[f"projection_{k}"] = float(logged.get(f"lyapunov/{k}", float("nan")))
    return out


def _evaluate_deterministic(
    model, env_id: str, episodes, expert_times=None, time_cost: float = 0.0, max_steps: int = 0
) -> dict[str, float]:
    """:func:`evaluate_actor` on the deterministic policy of a PPO ``model`` (eval mode during the
    rollouts, training mode restored after)."""
    from policies.sb3 import RMPActorCriticPolicy, SB3ActAdapter

    policy = model.policy
    policy.set_training_mode(False)
    if isinstance(policy, RMPActorCriticPolicy):
        from rmp_envs.rollout import rmp_output_fn

        actor, record_V = policy.base, rmp_output_fn(policy.base) is not None
    else:
        actor, record_V = SB3ActAdapter(policy), False
    try:
        return evaluate_actor(
            actor, env_id, episodes, record_V, None, expert_times, time_cost, max_steps
        )
    finally:
        policy.set_training_mode(True)


class TrainSelection:
    """Model selection on training data: keeps the PPO policy that does best on fixed training
    episodes over the evaluations of a run (``FinetuneProtocol.select = "train"``).

    At each call the deterministic policy is rolled out (the one rollout engine, actions clipped)
    from the same training episodes; its score is, compared in this order, the number of
    collisions, of failures, of rollouts whose ``V`` is not monotone (0 for policies without
    ``V``), and the mean time ratio to the expert on those episodes. A strictly better score
    replaces the kept state (the whole SB3 policy: actor, log-std and critic); ties keep the
    earlier one. No test episode is involved.

    Args:
        env_id: The env.
        episodes: The training episodes (a subset of the train split's ``Dataset.episodes()``, or
            tasks of the PPO envs' distribution, ``FinetuneProtocol.tasks``).
        expert_times: ``(N,)`` the expert's :func:`episode_times` on them.
        max_steps: Rollout horizon (0: the env's registered one).
    """

    KEYS = ("time_ratio_mean", "success_rate", "collision_rate", "lyapunov_monotone")
    """Figures of each call recorded in the curve as ``select_<key>``."""

    def __init__(
        self,
        env_id: str,
        episodes: dict[str, np.ndarray],
        expert_times: np.ndarray,
        max_steps: int = 0,
    ):
        n = len(episodes["q0"])
        if len(expert_times) != n:
            raise ValueError(
                f"TrainSelection: {len(expert_times)} expert times for {n} episodes; give one per episode"
            )
        self.env_id, self.episodes, self.max_steps = env_id, episodes, int(max_steps)
        self.expert_times = np.asarray(expert_times, dtype=np.float64)
        self.best_score: tuple | None = None
        self.best_state: dict | None = None
        self.best_timesteps: int | None = None

    @staticmethod
    def score(r: dict[str, float]) -> tuple[int, int, int, float]:
        """The score of an evaluation (lower is better; compared as a tuple)."""
        n = int(r["episodes"])
        mono = r["lyapunov_monotone"]
        non_monotone = 0 if np.isnan(mono) else round((1.0 - mono) * n)
        return (int(r["n_collision"]), n - int(r["n_success"]), non_monotone, r["time_ratio_mean"])

    def __call__(self, model) -> dict[str, float]:
        """Evaluate ``model``'s policy, keep it if best so far; returns the ``select_*`` figures."""
        import copy

        r = _evaluate_deterministic(
            model, self.env_id, self.episodes, self.expert_times, 0.0, self.max_steps
        )
        s = self.score(r)
        if self.best_score is None or s < self.best_score:
            self.best_score, self.best_timesteps = s, int(model.num_timesteps)
            self.best_state = copy.deepcopy(model.policy.state_dict())
        out = {f"select_{k}": r[k] for k in self.KEYS}
        out["select_best_timesteps"] = self.best_timesteps
        return out

    def restore(self, model) -> int:
        """Load the kept policy into ``model``; returns the timesteps it was taken at."""
        if self.best_state is None:
            raise RuntimeError("TrainSelection.restore: no policy was evaluated yet")
        model.policy.load_state_dict(self.best_state)
        return int(self.best_timesteps)


TRAIN_STATS = ("approx_kl", "clip_fraction", "explained_variance", "value_loss", "std")
"""SB3's PPO statistics of the last update recorded in the fine-tuning curve."""

PROJECTION_STATS = (
    "states",
    "violations_before",
    "box_violations_before",
    "max_excess_before",
    "violations_after",
    "max_excess_after",
    "projection_steps",
    "rejected",
)
"""Statistics of :class:`benchmarks.algorithms.lyapunov_ppo.LyapunovPPO`'s last projection (``projection_<k>``
in the curve; NaN for plain PPO)."""


class RolloutStates:
    """The states :class:`benchmarks.algorithms.lyapunov_ppo.LyapunovPPO` constrains after each update: the
    actor's deterministic rollouts (the one rollout engine, actions clipped) from the next ``n``
    training episodes, in a seeded order that cycles through the split.

    Args:
        env_id: The env.
        episodes: Training episodes (``Dataset.episodes()`` of the train split: ``q0``, ``qd0`` and
            the task keys the policy reads, e.g. ``goal``, ``obstacles``).
        n: Episodes per update.
        seed: Seed of the order.
        max_steps: Rollout horizon (0: the env's registered one).
    """

    def __init__(
        self, env_id: str, episodes: dict[str, np.ndarray], n: int, seed: int, max_steps: int = 0
    ):
        if n < 1:
            raise ValueError(f"RolloutStates: n must be >= 1, got {n}")
        self.env_id, self.episodes, self.n, self.max_steps = (
            env_id,
            episodes,
            int(n),
            int(max_steps),
        )
        self.order = np.random.default_rng(seed).permutation(len(episodes["q0"]))
        self.pos = 0

    def next_indices(self) -> np.ndarray:
        """The training episodes of the next call (and advances the cycle)."""
        idx = np.take(self.order, np.arange(self.pos, self.pos + self.n), mode="wrap")
        self.pos = (self.pos + self.n) % len(self.order)
        return idx

    def __call__(self, actor) -> tuple[dict[str, np.ndarray], np.ndarray]:
        import torch

        from rmp_envs.rollout import rollout

        idx = self.next_indices()
        sub = {k: v[idx] for k, v in self.episodes.items()}
        with torch.inference_mode():
            r = rollout(
                actor,
                self.env_id,
                sub,
                action_bounds="clip",
                record_V=False,
                max_steps=self.max_steps,
            )
        missing = [k for k in actor.obs_keys if k not in ("q", "qd") and k not in sub]
        if missing:
            raise KeyError(
                f"RolloutStates: the episodes have no {missing} for the policy's observation"
            )
        obs: dict[str, list[np.ndarray]] = {k: [] for k in actor.obs_keys}
        ref: list[np.ndarray] = []
        start = 0
        for i in range(len(idx)):
            L = int(r.length[i])  # the states an action was taken from
            for k in actor.obs_keys:
                if k == "q":
                    obs[k].append(r.q[i, :L])
                elif k == "qd":
                    obs[k].append(r.qd[i, :L])
                else:
                    obs[k].append(np.repeat(np.asarray(sub[k][i])[None], L, 0))
            ref.append(np.full(L, start, dtype=np.int64))
            start += L
        return {k: np.concatenate(v) for k, v in obs.items()}, np.concatenate(ref)


def make_callback(model_eval, eval_every: int, select: TrainSelection | None = None):
    from stable_baselines3.common.callbacks import BaseCallback

    class EvalCallback(BaseCallback):
        """Evaluates before training and at the first rollout start after every ``eval_every`` steps
        (and offers the policy to ``select``, whose figures join the curve row)."""

        def __init__(self):
            super().__init__()
            self.curve: list[dict] = []
            self.eval_seconds = 0.0
            self._last = None

        def evaluate(self):
            t0 = time.perf_counter()
            r = model_eval(self.model)
            if select is not None:
                r.update(select(self.model))
            self.eval_seconds += time.perf_counter() - t0
            r["timesteps"] = int(self.model.num_timesteps)
            log_std = getattr(self.model.policy, "log_std", None)
            r["log_std_mean"] = (
                float(log_std.detach().mean()) if log_std is not None else float("nan")
            )
            self.curve.append(r)
            self._last = self.model.num_timesteps

        def _on_training_start(self) -> None:
            self.evaluate()

        def _on_rollout_start(self) -> None:
            if self._last is not None and self.model.num_timesteps - self._last >= eval_every:
                self.evaluate()

        def _on_step(self) -> bool:
            return True

    return EvalCallback()


def find_bc_checkpoint(bc_dir: str | Path, short: str, method: str, seed: int) -> Path:
    """The BC checkpoint of a cell; raises ``FileNotFoundError`` naming the command that makes it."""
    from benchmarks.io import path_safe

    hits = sorted(Path(bc_dir).glob(f"cells/{short}__{path_safe(method)}__s{seed}__*/policy.pt"))
    if not hits:
        raise FileNotFoundError(
            f"no BC checkpoint {bc_dir}/cells/{short}__{method}__s{seed}__*/policy.pt; create it with "
            f"`rmp-bench run --env {short} --method {method} --seeds {seed} --out {bc_dir}`"
        )
    if len(hits) > 1:  # several configurations of the same cell: take the newest
        hits.sort(key=lambda p: p.stat().st_mtime)
    return hits[-1]


def _critic_stats(env_id: str, data_dir: str | Path) -> dict | None:
    from benchmarks.protocol.datasets import load_dataset
    from policies.sb3 import observation_stats

    try:
        return observation_stats(load_dataset(env_id, "train", data_dir).observations())
    except FileNotFoundError:
        return None


def _n_params(model) -> tuple[int, int]:
    from policies.sb3 import RMPActorCriticPolicy

    p = model.policy
    total = sum(x.numel() for x in p.parameters() if x.requires_grad)
    if isinstance(p, RMPActorCriticPolicy):  # the actor's size, frozen parameters included
        return sum(x.numel() for x in p.base.parameters()), total
    actor = [*p.mlp_extractor.policy_net.parameters(), *p.action_net.parameters()]
    return sum(x.numel() for x in actor), total


def _save_curve(path: Path, curve: list[dict]) -> None:
    cols = [
        "timesteps",
        "return_mean",
        "objective_mean",
        "time_ratio_mean",
        "success_rate",
        "collision_rate",
        "lyapunov_monotone",
        "lyapunov_max_increase",
        "action_clip_rate",
        "log_std_mean",
        *TRAIN_STATS,
        *(f"projection_{k}" for k in PROJECTION_STATS),
    ]
    if curve and "select_best_timesteps" in curve[0]:
        cols += [*(f"select_{k}" for k in TrainSelection.KEYS), "select_best_timesteps"]
    lines = [",".join(cols)] + [
        ",".join(repr(r[c]) if isinstance(r[c], float) else str(r[c]) for c in cols) for r in curve
    ]
    atomic_write_text(path, "\n".join(lines) + "\n")
