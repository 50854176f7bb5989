"""The protocol of a task as data: datasets, training, DAgger, evaluation, fine-tuning and
generalisation settings (frozen dataclasses, one :class:`TaskProtocol` per env id)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "SIZES",
    "SPLITS",
    "DaggerProtocol",
    "DataProtocol",
    "EvalProtocol",
    "FinetuneProtocol",
    "GeneralizeProtocol",
    "TaskProtocol",
    "TrainProtocol",
]

SIZES = ("paper", "quick")
SPLITS = ("train", "test")


@dataclass(frozen=True)
class DataProtocol:
    """Dataset sizes and sampling.

    Attributes:
        generator: ``"module:function"`` of ``generate(spec) -> dict[str, ndarray]``
            (:mod:`benchmarks.protocol.generate`).
        sizes: ``size -> split -> (n_envs, n_traj)`` (environments x trajectories).
        n_samples: Equidistant samples per trajectory (0: every ``sample_period`` s instead).
        sample_period: Seconds between samples (0 with ``n_samples``).
        seeds: Generator seed per split.
        layouts: Obstacle layout per split (FrankaObstacle), ``{}`` for none.
        max_steps: Demonstration horizon per size (0: the env's registered horizon).
        rollout_obs: Observation keys beyond ``q, qd, goal, obstacles`` and the
            :class:`~rmp_envs.rollout.Rollout` ``extras`` array each is read from (FrankaObstacle:
            ``ee``, ``goal_distance``, ``obstacle_distance`` <- ``min_clearance``): how a visited
            state of a rollout becomes a dataset sample (dataset generation, DAgger).
    """

    generator: str
    sizes: Mapping[str, Mapping[str, tuple[int, int]]]
    n_samples: int = 0
    sample_period: float = 0.0
    seeds: Mapping[str, int] = field(default_factory=lambda: {"train": 1000, "test": 2000})
    layouts: Mapping[str, str] = field(default_factory=dict)
    max_steps: Mapping[str, int] = field(default_factory=dict)
    rollout_obs: Mapping[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class DaggerProtocol:
    """DAgger (Ross et al. 2011) of one suite (``rmp-bench run --algo dagger``, :mod:`benchmarks.algorithms.dagger`).

    The learner is first trained by BC on the demonstrations, then ``rounds`` times: the mixture
    policy (per control step the expert's action with probability ``beta_i``, else the learner's)
    is rolled out from ``tasks_per_round`` tasks of the train split, every visited state before
    contact is labelled with the expert's action clipped to the action box, the labels are added
    to the data and training continues. The BC protocol's iterations are split evenly over the
    ``rounds + 1`` training phases (the same optimizer steps as BC).

    Attributes:
        rounds: DAgger rounds ``N`` (rollout + labelling + training), at least 1.
        beta0: Expert probability of round 1, in [0, 1].
        beta_decay: ``beta_i = beta0 * beta_decay ** (i - 1)``, in [0, 1].
        tasks_per_round: Train-split tasks rolled out per round (a seeded random subset, without
            replacement; all of them when the split has fewer).
        horizon: Control steps per rollout (0: the env's registered horizon).
    """

    rounds: int = 4
    beta0: float = 0.5
    beta_decay: float = 0.5
    tasks_per_round: int = 100
    horizon: int = 0

    def __post_init__(self):
        checks = (
            (isinstance(self.rounds, int) and self.rounds >= 1, "rounds must be an integer >= 1"),
            (0.0 <= self.beta0 <= 1.0, "beta0 must lie in [0, 1]"),
            (0.0 <= self.beta_decay <= 1.0, "beta_decay must lie in [0, 1]"),
            (
                isinstance(self.tasks_per_round, int) and self.tasks_per_round >= 1,
                "tasks_per_round must be an integer >= 1",
            ),
            (
                isinstance(self.horizon, int) and self.horizon >= 0,
                "horizon must be an integer >= 0",
            ),
        )
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"DaggerProtocol: {msg}, got {self}")

    def beta(self, i: int) -> float:
        """The expert probability of round ``i`` (1-based)."""
        return float(self.beta0 * self.beta_decay ** (i - 1))


# DAgger sizes (paper suite), chosen so that the paper DAgger suite (3 envs x rmpfusion, mlp,
# mlp-large x 3 seeds = 27 cells, 2 workers) stays within ~12 min on 2 cores: 4 rounds; 2-D: 100
# of the 1,000 train tasks per round, 1,500 steps (15 s: the expert's median train demonstration
# takes ~9-11 s, its slowest 15-21 s; a learner that dawdles is cut there); FrankaObstacle: 3
# rounds of 20 of the 110 train tasks, the env's 500 steps (3 rounds: the phases end at 375, 750,
# 1,125 and 1,500 iterations, so the evaluated snapshot 1,200 has been trained on every round's
# labels; with 4 rounds the last round's labels would only reach iterations 1,200-1,500). A round's rollouts cost what a test evaluation costs
# (one batched rollout, expert and learner evaluated per step); `python -m tools.perf.bench_dagger`
# prints BC's and DAgger's training time of one cell per env in one process.
def _default_dagger() -> dict[str, DaggerProtocol]:
    return {
        "paper": DaggerProtocol(horizon=1500),
        "quick": DaggerProtocol(rounds=2, tasks_per_round=8, horizon=300),
    }


@dataclass(frozen=True)
class TrainProtocol:
    """Behaviour cloning of one suite.

    Attributes:
        optimizer: ``"rmsprop"`` or ``"adam"``.
        iterations: Minibatch iterations.
        snapshots: Iterations whose weights are kept (training stages).
        snapshot_methods: Methods that keep snapshots (``None``: every method).
        snapshot_rows: One leaderboard row per snapshot (FrankaObstacle's learner-0/300/1200) instead
            of one row of the final policy plus the stages' Lyapunov arrays.
        eval_every: Iterations between learning-curve points.
        batch_size: Minibatch size.
        default_lr: Learning rate of a method that registers none.
        algorithm: The training algorithm (:func:`benchmarks.algorithms.bc.register_algorithm`; ``"bc"``).
    """

    optimizer: str
    iterations: int
    snapshots: tuple[int, ...] = ()
    snapshot_methods: tuple[str, ...] | None = None
    snapshot_rows: bool = False
    eval_every: int = 500
    batch_size: int = 200
    default_lr: float = 1e-3
    algorithm: str = "bc"

    def snapshots_for(self, method: str) -> tuple[int, ...]:
        if self.snapshot_methods is None or method in self.snapshot_methods:
            return self.snapshots
        return ()

    def checkpoint_rule(self, method: str) -> str:
        snaps = self.snapshots_for(method)
        if self.snapshot_rows and snaps:
            return (
                f"snapshots {list(snaps)} (learner-{'/'.join(map(str, snaps))}); "
                "the last is the converged one"
            )
        return f"last iteration ({self.iterations})"


@dataclass(frozen=True)
class EvalProtocol:
    """Evaluation on the test split.

    Attributes:
        horizon: Rollout steps per suite (0: the env's registered horizon).
        online_period_s: Seconds between the online-loss checkpoints along a rollout.
        path_metrics: Time to goal, path lengths and final goal distance as ratios to the expert.
        timeout_s: Time counted for a trajectory that never reaches the goal (path metrics).
        lyapunov_rtol: Allowed rise of ``V`` per control step relative to ``|V0|``: what the
            zero-order hold explains (``python -m tools.studies.lyapunov_zoh`` measures the expert's
            largest rise; the allowance is about 1.5 times it or more).
    """

    horizon: Mapping[str, int] = field(default_factory=lambda: {"paper": 0, "quick": 0})
    online_period_s: float = 1.0
    path_metrics: bool = False
    timeout_s: float = 10.0
    lyapunov_rtol: float = 0.05


@dataclass(frozen=True)
class FinetuneProtocol:
    """PPO fine-tuning (``rmp-bench finetune``, stable-baselines3) of one task.

    The same settings serve the three kinds of cell (``<method>+ppo`` from a BC checkpoint and
    ``ppo`` from scratch), so the rows differ only in the initial policy.

    Attributes:
        timesteps: Budget in env steps of PPO data collection (all envs together).
        n_envs: Envs collected in lockstep (SB3 ``DummyVecEnv``, seeds ``seed .. seed + n_envs - 1``).
        n_steps: Steps per env per PPO update (an update sees ``n_envs * n_steps`` transitions).
        batch_size: Minibatch size of the PPO epochs.
        n_epochs: Epochs over each update's data.
        learning_rate: Adam learning rate (actor, log-std and critic).
        lr_schedule: ``"constant"`` or ``"linear"`` (from ``learning_rate`` to 0 over the budget).
        gamma: Discount per control step.
        gae_lambda: GAE parameter.
        time_cost: Reward per second of episode time subtracted during fine-tuning
            (:class:`rmp_envs.wrappers.TimeCost`): the env reward alone is a telescoping progress
            term whose sum is the same for every policy that reaches the goal, so without it a
            policy that already succeeds has nothing left to gain.
        log_std_init: Initial log standard deviation of the Gaussian (action units).
        eval_every: Evaluate every this many updates (1: every PPO update).
        n_eval_episodes: Test episodes per evaluation during training (evenly spread).
        lyapunov_margin: Policies with a Lyapunov function (RMP policies) are trained with
            :class:`benchmarks.algorithms.lyapunov_ppo.LyapunovPPO`: after every update a projection bounds the
            predicted rise of ``V`` per control step on the visited states by this share of the
            evaluation's allowance ``lyapunov_rtol`` (0: plain PPO).
        projection_steps: Most gradient steps of that projection per update (Adam 1e-2); if
            states stay over the bound, the PPO update is rejected.
        select: Which policy a cell keeps: ``"last"`` (after the last update) or ``"train"``
            (model selection on training data: at every evaluation the deterministic policy is
            also rolled out from ``n_select_episodes`` fixed training episodes, and the cell keeps
            the one with the fewest collisions, then failures, then non-monotone ``V``, then the
            lowest mean time ratio to the expert; the initial policy is a candidate). No test
            episode takes part in the choice.
        n_select_episodes: Training episodes of that selection (evenly spread over the train split,
            or the first of ``tasks``).
        env_kwargs: Keyword arguments of the PPO training envs (``gym.make``); e.g. Franka
            ``{"layout": "random"}``: PPO meets randomly placed cylinders (domain randomisation)
            instead of the one training layout of the BC data.
        tasks: ``"module:function"`` of ``tasks(seed, n, env_kwargs) -> episodes`` sampling tasks
            of the training envs' distribution; when set, the projection's rollouts (a pool of
            ``len(train split)`` tasks, seed ``tasks_seed + 1``) and the selection's episodes
            (seed ``tasks_seed``) come from it instead of the train split. ``""``: the train split.
        tasks_seed: Seed of those tasks (distinct from the datasets' split seeds).
        trainable: ``fnmatch`` patterns of the parameter names of the fine-tuned policy that PPO
            trains (:func:`policies.sb3.freeze_parameters`; the others keep their BC values);
            empty: all of them.
        clip_mean: The Gaussian's mean is the policy's action clipped to the action box
            (:class:`policies.sb3.RMPActorCriticPolicy`); off: the raw action.
        methods: Method -> settings of this protocol that differ for its cells (e.g.
            ``{"rmpfusion": {"trainable": (...)}}``); a cell's configuration holds the resolved
            values (:meth:`benchmarks.pipeline.finetune.FinetuneConfig.cell_settings`), not this mapping.
        by_default: Whether ``rmp-bench finetune`` without ``--env`` runs this task.
    """

    timesteps: int
    n_envs: int = 8
    n_steps: int = 128
    batch_size: int = 256
    n_epochs: int = 5
    learning_rate: float = 3e-3
    lr_schedule: str = "constant"
    gamma: float = 0.99
    gae_lambda: float = 0.95
    time_cost: float = 1.0
    log_std_init: float = 0.0
    eval_every: int = 1
    n_eval_episodes: int = 8
    lyapunov_margin: float = 0.5
    projection_steps: int = 100
    select: str = "last"
    n_select_episodes: int = 16
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    tasks: str = ""
    tasks_seed: int = 3000
    trainable: tuple[str, ...] = ()
    clip_mean: bool = False
    methods: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    by_default: bool = False


@dataclass(frozen=True)
class GeneralizeProtocol:
    """Evaluation of the trained policies on variants of the env without retraining.

    Attributes:
        variants: ``env_kwargs`` of each variant (e.g. ``{"n_obstacles": 2}``).
        tasks: ``"module:function"`` of ``tasks(seed, n, env_kwargs) -> episodes``.
        n_tasks: Tasks per variant per suite.
        horizon: Steps per suite.
        seed: Base seed (``seed + n_obstacles``).
    """

    variants: tuple[Mapping[str, Any], ...]
    tasks: str
    n_tasks: Mapping[str, int] = field(default_factory=lambda: {"paper": 20, "quick": 3})
    horizon: Mapping[str, int] = field(default_factory=lambda: {"paper": 500, "quick": 150})
    seed: int = 3000


@dataclass(frozen=True)
class TaskProtocol:
    """The benchmark protocol of one task.

    Attributes:
        env_id: Gymnasium id (registered in :mod:`rmp_envs` or by outside code).
        data: Datasets.
        train: Suite -> training protocol.
        eval: Evaluation protocol.
        finetune: PPO fine-tuning settings of ``rmp-bench finetune``.
        generalize: Variants evaluated without retraining (``None``: none).
        plot_view: ``"plane"`` (2-D positions) or ``"top"`` (end-effector x-y, ``ee`` arrays).
        dagger: Suite -> DAgger settings (:class:`DaggerProtocol`).

    A variant of an env that is benchmarked on its own (trained and evaluated) is its own gymnasium
    registration (``gym.register(id, entry_point, kwargs=...)``) with its own protocol; variants
    evaluated without retraining are :class:`GeneralizeProtocol` ``variants`` (rows carry them in
    the ``env_kwargs`` column).
    """

    env_id: str
    data: DataProtocol
    train: Mapping[str, TrainProtocol]
    eval: EvalProtocol = field(default_factory=EvalProtocol)
    finetune: FinetuneProtocol = field(default_factory=lambda: FinetuneProtocol(200_000))
    generalize: GeneralizeProtocol | None = None
    plot_view: str = "plane"
    dagger: Mapping[str, DaggerProtocol] = field(default_factory=_default_dagger)

    @property
    def short(self) -> str:
        from policies.registry import short_name

        return short_name(self.env_id)

    def train_for(self, suite: str) -> TrainProtocol:
        return self.train[suite]

    def dagger_for(self, suite: str) -> DaggerProtocol:
        """The DAgger settings of ``suite``.

        Raises:
            ValueError: the protocol has none for ``suite``.
        """
        if suite not in self.dagger:
            raise ValueError(
                f"protocol of {self.env_id!r} has no DaggerProtocol for suite {suite!r} "
                f"(it has {sorted(self.dagger)}); add one to TaskProtocol.dagger"
            )
        return self.dagger[suite]

    def replace(self, **changes: Any) -> TaskProtocol:
        return dataclasses.replace(self, **changes)
