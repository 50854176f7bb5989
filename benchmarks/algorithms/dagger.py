"""DAgger (Ross, Gordon and Bagnell 2011) for every method: ``rmp-bench run --algo dagger``.

The training algorithm ``"dagger"`` (:func:`benchmarks.algorithms.bc.register_algorithm`), settings per task
and suite in :class:`benchmarks.protocol.tasks.DaggerProtocol` (``TaskProtocol.dagger``):

1. ``D = D0``, the expert demonstrations (the train split); the learner ``pi_1`` is trained on it
   by the task's BC protocol (loss, optimizer, learning-rate schedule, minibatch size).
2. For round ``i = 1 .. N``: the mixture policy runs from ``tasks_per_round`` tasks of the TRAIN
   split (a random subset per round): at every control step and in every trajectory it executes
   the expert's action with probability ``beta_i = beta0 * beta_decay ** (i - 1)``, else the
   learner's (both clipped to the action box, as the env executes them). Every visited state
   before contact (``t < length``: the state a collision or success ends on is not one) is
   labelled with the expert's action **clipped to the action box**: what the env would execute.
   The 2-D barrier accelerations are unbounded near contact (thousands of m/s^2 where the env
   accepts +-100), and a few such labels would dominate an MSE fit; the clipped label is also
   exactly the target of the online loss. ``D = D u D_i``; training continues on ``D``
   (warm start: same optimizer state and one cosine schedule, see :class:`benchmarks.algorithms.bc.Fitter`).
3. The BC protocol's iterations are split evenly over the ``N + 1`` training phases, so DAgger
   takes the same optimizer steps as BC (the comparison is about data, not compute); snapshots are
   kept at the protocol's (global) iterations as in BC.

All randomness flows from the cell seed: the tasks of round ``i`` and the per-step expert/learner
choices come from ``numpy.random.default_rng([seed, i])``; minibatches from the BC generator.

Outputs (beside BC's): ``dagger.csv`` in the cell directory, one line per round: ``round``,
``beta``, ``tasks``, ``states`` (labelled this round), ``expert_labels`` (demonstrations plus all
DAgger labels so far), ``learner_steps`` (steps of the round where the learner acted),
``online_loss`` (mean over those steps of the mean over action dims of (clipped learner action -
clipped expert label)^2: the learner's online loss on its own steps, free from the labels; NaN
when ``beta = 1``), ``collision_rate`` and ``success_rate`` of the round's rollouts, ``test_loss``
(test batch loss of the policy that rolled out) and ``test_loss_after`` (after training on the
aggregated data), ``iteration`` (at the end of that training), ``rollout_seconds`` (the round's
rollouts and labelling). Rows get ``expert_labels`` and
``dagger_rounds``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from benchmarks.algorithms.bc import Fitter, TrainConfig, TrainResult, register_algorithm
from benchmarks.protocol.datasets import Dataset
from benchmarks.protocol.evaluate import batch_loss
from benchmarks.protocol.generate import rollout_samples
from benchmarks.protocol.tasks import DaggerProtocol, TaskProtocol, get_protocol
from policies.base import BasePolicy

__all__ = [
    "DAGGER_COLUMNS",
    "MixturePolicy",
    "RoundData",
    "collect_round",
    "dagger_settings",
    "phase_ends",
    "train_dagger",
]

DAGGER_COLUMNS = (
    "round",
    "beta",
    "tasks",
    "states",
    "expert_labels",
    "learner_steps",
    "online_loss",
    "collision_rate",
    "success_rate",
    "test_loss",
    "test_loss_after",
    "iteration",
    "rollout_seconds",
)
"""Columns of ``dagger.csv``."""


class MixturePolicy:
    """Per control step and trajectory: the expert's raw action with probability ``beta``, else the
    learner's (the rollout engine clips what it executes to the action box).

    A policy for :func:`rmp_envs.rollout.rollout` (``act`` on batched tensors, ``__call__`` on
    numpy or tensor dicts, ``dtype`` float64, ``to`` a no-op so neither wrapped policy changes its
    dtype). Each call draws one uniform per row from ``rng`` and records the rows' choices in
    :attr:`calls` (``True``: the expert acted); :meth:`expert_steps` maps them to ``(N, T)``.

    Args:
        learner: The learner (evaluated in its own dtype).
        expert: The task's expert (evaluated in float64).
        beta: Expert probability in [0, 1] (1: exactly the expert; 0: exactly the learner).
        rng: The round's generator.
    """

    dtype = torch.float64

    def __init__(self, learner: BasePolicy, expert: BasePolicy, beta: float, rng):
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"MixturePolicy: beta must lie in [0, 1], got {beta}")
        self._learner, self._expert = learner, expert
        self.beta, self.rng = float(beta), rng
        self.name = f"mixture(beta={beta:g})"
        self.calls: list[np.ndarray] = []

    def to(self, *args, **kwargs) -> MixturePolicy:
        return self

    def act(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        n = next(iter(obs.values())).shape[0]
        use_expert = self.rng.random(n) < self.beta
        self.calls.append(use_expert)
        out = None
        if use_expert.any():
            out = self._expert.act({k: torch.as_tensor(v).double() for k, v in obs.items()})
        if not use_expert.all():
            dt = self._learner.dtype
            a_l = self._learner.act({k: torch.as_tensor(v).to(dt) for k, v in obs.items()})
            a_l = a_l.double()
            out = (
                a_l if out is None else torch.where(torch.as_tensor(use_expert)[:, None], out, a_l)
            )
        return out

    def __call__(self, obs: Mapping[str, Any]) -> torch.Tensor:
        return self.act({k: torch.as_tensor(np.asarray(v)) for k, v in obs.items()})

    def expert_steps(self, length: np.ndarray, T: int) -> np.ndarray:
        """``(N, T)`` bool: whether the expert acted at step ``t`` of trajectory ``i``.

        The rollout backends call the policy once per step, on all ``N`` trajectories (2-D, gym
        lockstep) or on the live ones in order (FrankaObstacle: those with ``length > t``).

        Raises:
            RuntimeError: the calls fit neither pattern (a backend that calls otherwise).
        """
        N = len(length)
        out = np.zeros((N, T), bool)
        if len(self.calls) < T:
            raise RuntimeError(
                f"MixturePolicy: {len(self.calls)} policy calls for a rollout of {T} steps; the "
                "rollout backend must call the policy once per step"
            )
        for t in range(T):
            c = self.calls[t]
            live = np.flatnonzero(length > t)
            if len(c) == N:
                out[:, t] = c
            elif len(c) == len(live):
                out[live, t] = c
            else:
                raise RuntimeError(
                    f"MixturePolicy: call {t} had {len(c)} rows, expected {N} (every trajectory) "
                    f"or {len(live)} (the live ones)"
                )
        return out


@dataclass
class RoundData:
    """The labelled states of one DAgger round.

    Attributes:
        obs: The visited states as dataset observations (the train split's keys), ``(S, ...)``.
        labels: ``(S, n)`` the expert's actions there, clipped to the action box.
        expert_step: ``(S,)`` whether the expert acted at that state.
        learner_action: ``(S, n)`` the action the mixture's policy output there (raw, before
            clipping): the learner's where ``~expert_step``.
        rollout: The round's :class:`~rmp_envs.rollout.Rollout`.
        online_loss: Mean over learner steps of the mean over dims of (clipped learner action -
            label)^2 (NaN without learner steps).
    """

    obs: dict[str, np.ndarray]
    labels: np.ndarray
    expert_step: np.ndarray
    learner_action: np.ndarray
    rollout: Any
    online_loss: float

    def __len__(self) -> int:
        return len(self.labels)


def _visited(length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ii = np.concatenate([np.full(int(L), i, np.int64) for i, L in enumerate(length)])
    tt = np.concatenate([np.arange(int(L), dtype=np.int64) for L in length])
    return ii, tt


def collect_round(
    learner: BasePolicy,
    expert: BasePolicy,
    env_id: str,
    episodes: Mapping[str, np.ndarray],
    beta: float,
    rng,
    *,
    horizon: int = 0,
    obs_keys: tuple[str, ...] | None = None,
) -> RoundData:
    """Roll the mixture out and label every visited state before contact.

    Args:
        learner: The current learner.
        expert: The task's expert (float64).
        env_id: The env.
        episodes: The round's tasks (``q0, qd0, goal, obstacles, env``).
        beta: Expert probability per step.
        rng: ``numpy`` generator of the per-step choices.
        horizon: Control steps (0: the env's registered horizon).
        obs_keys: The observation keys of the samples (default: ``q, qd, goal, obstacles`` and the
            task's ``DataProtocol.rollout_obs``).
    """
    from rmp_envs.rollout import rollout

    protocol = get_protocol(env_id)
    mix = MixturePolicy(learner, expert, beta, rng)
    r = rollout(mix, env_id, episodes, max_steps=horizon, action_bounds="clip", record_V=False)
    T = r.action.shape[1]
    expert_at = mix.expert_steps(r.length, T)
    extra = dict(protocol.data.rollout_obs)
    ep = dict(episodes)
    ep.setdefault("env", np.zeros(len(r.length), np.int64))
    samples = rollout_samples(r, ep, lambda i, L: np.arange(L, dtype=np.int64), extra)
    keys = obs_keys or ("q", "qd", "goal", "obstacles", *extra)
    obs = {k: samples[k] for k in keys}
    ii, tt = _visited(r.length)
    with torch.inference_mode():
        ex = expert.double().act(
            {k: torch.as_tensor(obs[k], dtype=torch.float64) for k in expert.obs_keys}
        )
    b = np.asarray(r.action_bound, np.float64)
    labels = np.clip(ex.numpy(), -b, b)
    expert_step = expert_at[ii, tt]
    raw = r.raw_action[ii, tt]
    own = ~expert_step
    loss = (
        float(np.mean(np.mean((np.clip(raw[own], -b, b) - labels[own]) ** 2, axis=-1)))
        if own.any()
        else math.nan
    )
    return RoundData(obs, labels, expert_step, raw, r, loss)


def phase_ends(iterations: int, rounds: int) -> list[int]:
    """The global iteration at the end of each of the ``rounds + 1`` training phases (even split).

    Raises:
        ValueError: fewer iterations than phases.
    """
    if iterations < rounds + 1:
        raise ValueError(
            f"DAgger: {iterations} training iterations cannot be split over {rounds} rounds + the "
            f"initial BC phase; use fewer DaggerProtocol.rounds or more iterations"
        )
    return [round(k * iterations / (rounds + 1)) for k in range(1, rounds + 2)]


def dagger_settings(protocol: TaskProtocol, suite: str) -> dict:
    """``TrainConfig.extra["dagger"]`` of a task and suite (its :class:`DaggerProtocol` as a dict)."""
    return asdict(protocol.dagger_for(suite))


def _settings(cfg: TrainConfig) -> DaggerProtocol:
    raw = cfg.extra.get("dagger")
    if not isinstance(raw, Mapping):
        raise ValueError(
            f"DAgger cell {cfg.method}/{cfg.env_id}/s{cfg.seed}: TrainConfig.extra has no 'dagger' "
            "settings; make the cell with benchmarks.pipeline.cell.make_cell(..., algo='dagger')"
        )
    try:
        return DaggerProtocol(**raw)
    except TypeError as err:
        raise ValueError(f"DAgger settings {dict(raw)}: {err}") from None


def train_dagger(
    cfg: TrainConfig,
    policy: BasePolicy,
    train: Dataset,
    test: Dataset,
    *,
    progress=None,
) -> TrainResult:
    """Train ``policy`` in place by DAgger (module docstring); settings in ``cfg.extra["dagger"]``.

    Returns ``seconds`` of the whole algorithm (training, rollouts and labelling).

    Returns:
        :class:`~benchmarks.algorithms.bc.TrainResult` with BC's curve and snapshots, ``row`` =
        ``{expert_labels, dagger_rounds}`` and ``tables["dagger"]`` (one dict per round,
        :data:`DAGGER_COLUMNS`).
    """
    import time

    from benchmarks.protocol.methods import build_policy

    t0 = time.perf_counter()
    dp = _settings(cfg)
    ends = phase_ends(cfg.iterations, dp.rounds)
    fit = Fitter(cfg, policy, train, test, progress)
    expert = build_policy("expert", cfg.env_id).double()
    episodes = train.episodes()
    n_ep = len(episodes["q0"])
    keys = tuple(train.observations())
    fit.run(ends[0])
    rows = []
    for i in range(1, dp.rounds + 1):
        rng = np.random.default_rng([cfg.seed, i])
        pick = np.sort(rng.choice(n_ep, size=min(dp.tasks_per_round, n_ep), replace=False))
        sub = {k: v[pick] for k, v in episodes.items()}
        beta = dp.beta(i)
        test_before = batch_loss(policy, test)
        t_round = time.perf_counter()
        data = collect_round(
            policy, expert, cfg.env_id, sub, beta, rng, horizon=dp.horizon, obs_keys=keys
        )
        t_round = time.perf_counter() - t_round
        fit.add(data.obs, data.labels)
        fit.run(ends[i])
        r = data.rollout
        rows.append(
            {
                "round": i,
                "beta": beta,
                "tasks": len(pick),
                "states": len(data),
                "expert_labels": fit.n_samples,
                "learner_steps": int((~data.expert_step).sum()),
                "online_loss": data.online_loss,
                "collision_rate": float(np.mean(r.collision)),
                "success_rate": float(np.mean(r.success)),
                "test_loss": test_before,
                "test_loss_after": batch_loss(policy, test),
                "iteration": fit.it,
                "rollout_seconds": t_round,
            }
        )
    res = fit.result(
        row={"expert_labels": fit.n_samples, "dagger_rounds": dp.rounds},
        tables={"dagger": rows},
    )
    res.seconds = time.perf_counter() - t0  # rollouts and labelling included
    return res


register_algorithm("dagger", train_dagger, settings=dagger_settings)
