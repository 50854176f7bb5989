"""The configurations of the ``rmp-bench`` commands, one frozen dataclass each (tyro parses them).

:class:`SuiteConfig` (``run``, ``train``, ``evaluate``), :class:`FinetuneConfig` (``finetune``),
:class:`TuneConfig` (``tune``), :class:`VideoConfig` (``video``). This module imports the standard
library and tyro only (the registries it resolves against are imported when a method needs them),
so ``rmp-bench --help`` starts without torch.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

__all__ = [
    "SCRATCH",
    "DataCommand",
    "EvaluateCommand",
    "FinetuneCommand",
    "FinetuneConfig",
    "GeneralizeCommand",
    "LeaderboardCommand",
    "PlotCommand",
    "RunCommand",
    "SuiteConfig",
    "TrainCommand",
    "TuneCommand",
    "TuneConfig",
    "VideoCommand",
    "VideoConfig",
    "default_envs",
    "default_methods",
]

SCRATCH = "ppo"
"""The method name of PPO from scratch (the other methods are fine-tuned from their BC cells)."""


def default_envs() -> tuple[str, ...]:
    """Every env with a registered protocol."""
    from benchmarks.protocol.tasks import protocol_ids

    return protocol_ids()


def default_methods() -> tuple[str, ...]:
    """Every registered method of the default suite (``register_method(..., default=True)``)."""
    from benchmarks.protocol.methods import get_method, method_names

    return tuple(m for m in method_names() if get_method(m).default)


@dataclass(frozen=True)
class SuiteConfig:
    """What ``rmp-bench run`` runs.

    Attributes:
        suite: ``"paper"`` (the paper protocol) or ``"quick"`` (every size shrunk: a smoke run).
        envs: Env ids or short names (default: every registered task).
        methods: Registered method names or module.path:function factories (default: every method of the default suite, each on the envs it is defined on).
        seeds: Train seeds (default 0 1 2; the quick suite: 0).
        out: Results directory (leaderboard, cells, plots).
        data_dir: Dataset directory; default ``data`` for the paper suite, ``OUT/data`` for quick.
        workers: Local worker processes for independent cells (backend local; 0: one per CPU, at most the number of cells); with backend ray and no address, the CPUs of the local Ray instance (0 or 1: all).
        plots: Whether to draw the plots at the end.
        backend: Where cells run: local (processes, see workers) or ray (Ray tasks; needs the ray extra).
        address: Ray cluster address for backend ray (auto, HOST:6379 or ray://HOST:10001); unset: start a local Ray instance.
        scenes: Training scenes of the multi-scene (2-D) tasks at the protocol's number of trajectories and samples (default: the paper's 20 scenes x 50 trajectories; 200 gives 200 x 5); the datasets of another number are generated on demand. Rows carry it in the scenes column.
        iterations: Training iterations of every learner cell instead of the protocol's (a smoke run of the paper protocol; rows record train_iterations).
        algo: Training algorithm of the learner cells: bc (behaviour cloning), dagger (rows <method>+dagger), any registered with benchmarks.algorithms.bc.register_algorithm, or ppo: the BC cells, then PPO fine-tuning from them (rows <method>+ppo) and PPO from scratch (rows ppo), as rmp-bench finetune (default envs: the tasks whose fine-tuning protocol sets by_default).
        compile: Train the RMP learners through torch.compile where it pays (long runs); --no-compile: eager throughout (no C++ compiler needed).
    """

    suite: Literal["paper", "quick"] = "paper"
    envs: Annotated[tuple[str, ...] | None, tyro.conf.arg(name="env")] = None
    methods: Annotated[tuple[str, ...] | None, tyro.conf.arg(name="method")] = None
    seeds: tuple[int, ...] | None = None
    out: str = "results"
    data_dir: str | None = None
    workers: int = 0
    plots: bool = True
    backend: Literal["local", "ray"] = "local"
    address: str | None = None
    algo: str = "bc"
    compile: bool = True
    scenes: int | None = None
    iterations: int | None = None

    def resolved_workers(self, n_cells: int) -> int:
        if self.workers > 0 or self.backend == "ray":
            return self.workers
        return max(1, min(os.cpu_count() or 1, n_cells))

    def resolved_envs(self) -> tuple[str, ...]:
        return tuple(self.envs) if self.envs else default_envs()

    def resolved_methods(self) -> tuple[str, ...]:
        return tuple(self.methods) if self.methods else default_methods()

    def resolved_seeds(self) -> tuple[int, ...]:
        if self.seeds is not None:
            return tuple(self.seeds)
        return (0, 1, 2) if self.suite == "paper" else (0,)

    def resolved_data_dir(self) -> Path:
        if self.data_dir is not None:
            return Path(self.data_dir)
        return Path("data") if self.suite == "paper" else Path(self.out) / "data"


_SETTINGS = (
    "n_envs",
    "n_steps",
    "batch_size",
    "n_epochs",
    "learning_rate",
    "lr_schedule",
    "gamma",
    "gae_lambda",
    "time_cost",
    "log_std_init",
    "eval_every",
    "n_eval_episodes",
    "lyapunov_margin",
    "projection_steps",
    "select",
    "n_select_episodes",
    "env_kwargs",
    "tasks",
    "tasks_seed",
    "trainable",
    "clip_mean",
)
"""The PPO settings a :class:`FinetuneConfig` can override (fields of ``FinetuneProtocol``)."""


@dataclass(frozen=True)
class FinetuneConfig:
    """What ``rmp-bench finetune`` runs.

    Every PPO setting left unset (``None``; ``timesteps`` 0) is the task protocol's
    (:class:`benchmarks.protocol.tasks.FinetuneProtocol`, see the module docstring for the values and why).

    Attributes:
        envs: Env ids or short names (default: the tasks whose protocol sets by_default).
        methods: BC methods to fine-tune (registered, trainable: rmpfusion, mlp, ...) and/or ppo (from scratch).
        seeds: Seeds (BC train seed of the checkpoint, and PPO seed).
        timesteps: PPO budget in env steps (0: the task protocol's).
        n_envs: Envs collected in lockstep (SB3 DummyVecEnv).
        n_steps: Steps per env per PPO update.
        batch_size: PPO minibatch size.
        n_epochs: PPO epochs per update.
        learning_rate: Adam learning rate (all parameters).
        lr_schedule: constant, or linear (to 0 over the budget).
        gamma: Discount factor per control step.
        gae_lambda: GAE parameter.
        time_cost: Reward per second subtracted during training (rmp_envs.wrappers.TimeCost).
        log_std_init: Initial log standard deviation of the Gaussian (action units).
        eval_every: Evaluate every this many PPO updates.
        n_eval_episodes: Test episodes per evaluation during training (evenly spread over the test split).
        lyapunov_margin: Lyapunov projection after each update of RMP policies: the predicted V rise per step bounded by this share of the evaluation allowance (0: plain PPO).
        projection_steps: Most gradient steps of the projection per update.
        select: Which policy a cell keeps: last (after the last update) or train (the best on n_select_episodes fixed training episodes at the evaluations: fewest collisions, failures, non-monotone V, then lowest time ratio).
        n_select_episodes: Training episodes of the train selection.
        env_kwargs: Keyword arguments of the PPO training envs, e.g. --env-kwargs layout random (Franka: randomly placed cylinders).
        tasks: module:function of tasks(seed, n, env_kwargs) sampling the training envs' tasks for the projection and the selection (e.g. benchmarks.protocol.generate:franka_random_tasks); unset: the train split.
        tasks_seed: Seed of those tasks.
        trainable: fnmatch patterns of the fine-tuned policies' parameter names that PPO trains, for every method of this run (the rest frozen at the BC values; e.g. 'tree.weights.ee->attractor.*'); unset: the task protocol's (all parameters where it names none).
        clip_mean: Clip the Gaussian mean of the fine-tuned policies to the action box (policies.sb3.RMPActorCriticPolicy); unset: the task protocol's.
        suite: The evaluation protocol's suite (its rollout horizon, benchmarks.protocol.tasks.EvalProtocol).
        bc_dir: Where the BC cells are (BC_DIR/cells/<env>__<method>__s<seed>__*/policy.pt).
        out: Output directory (OUT/finetune/<env>__<method>__s<seed>/).
        data_dir: Dataset directory (test episodes; train statistics for the critic).
        verbose: SB3 verbosity (0 silent).
        workers: Local worker processes for the cells (1: in this process); with backend ray and no address, the CPUs of the local Ray instance (0 or 1: all).
        backend: Where cells run: local (processes) or ray (Ray tasks, the BC checkpoint and the dataset shipped to each; needs the ray extra).
        address: Ray cluster address for backend ray (auto, HOST:6379 or ray://HOST:10001); unset: start a local Ray instance.
    """

    envs: Annotated[tuple[str, ...] | None, tyro.conf.arg(name="env")] = None
    methods: Annotated[tuple[str, ...], tyro.conf.arg(name="method")] = ("rmpfusion", "mlp", "ppo")
    seeds: tuple[int, ...] = (0,)
    timesteps: int = 0
    n_envs: int | None = None
    n_steps: int | None = None
    batch_size: int | None = None
    n_epochs: int | None = None
    learning_rate: float | None = None
    lr_schedule: Literal["constant", "linear"] | None = None
    gamma: float | None = None
    gae_lambda: float | None = None
    time_cost: float | None = None
    log_std_init: float | None = None
    eval_every: int | None = None
    n_eval_episodes: int | None = None
    lyapunov_margin: float | None = None
    projection_steps: int | None = None
    select: Literal["last", "train"] | None = None
    n_select_episodes: int | None = None
    env_kwargs: dict[str, str] | None = None
    tasks: str | None = None
    tasks_seed: int | None = None
    trainable: tuple[str, ...] | None = None
    clip_mean: bool | None = None
    suite: Literal["paper", "quick"] = "paper"
    bc_dir: str = "results"
    out: str = "results"
    data_dir: str = "data"
    verbose: int = 0
    workers: int = 1
    backend: Literal["local", "ray"] = "local"
    address: str | None = None
    ppo_kwargs: tyro.conf.Suppress[dict] = field(default_factory=dict)

    def resolved_envs(self) -> tuple[str, ...]:
        from benchmarks.protocol.tasks import get_protocol, protocol_ids

        if self.envs:
            return tuple(self.envs)
        return tuple(e for e in protocol_ids() if get_protocol(e).finetune.by_default)

    def budget(self, env: str) -> int:
        return self.settings(env).timesteps

    def settings(self, env: str):
        """The task's :class:`~benchmarks.protocol.tasks.FinetuneProtocol` with this config's overrides
        (without the per-method settings: :meth:`cell_settings` adds them).

        Raises:
            ValueError: a setting is out of range (says which and what it must be).
        """
        from benchmarks.protocol.tasks import get_protocol

        ft = get_protocol(env).finetune
        return self._checked(dataclasses.replace(ft, **self._changes()))

    def _changes(self) -> dict[str, Any]:
        """The settings this config sets (``None`` / 0: the protocol's)."""
        changes = {k: getattr(self, k) for k in _SETTINGS if getattr(self, k) is not None}
        if self.timesteps:
            changes["timesteps"] = int(self.timesteps)
        return changes

    def cell_settings(self, env: str, method: str):
        """The settings of one cell: the task protocol's, then its per-method settings
        (``FinetuneProtocol.methods[method]``), then this config's.

        The result's ``methods`` is empty: a cell's configuration holds its resolved values, so
        another method's settings are no part of it (nor of its config hash).

        Raises:
            ValueError: a setting is out of range, or a per-method setting is not one of
                :data:`_SETTINGS`.
        """
        from benchmarks.protocol.tasks import get_protocol

        ft = get_protocol(env).finetune
        own = dict(ft.methods.get(method, {}))
        unknown = sorted(set(own) - set(_SETTINGS) - {"timesteps"})
        if unknown:
            raise ValueError(
                f"finetune protocol of {env}: per-method settings {unknown} of {method!r} are not "
                f"fine-tuning settings; use some of {sorted(_SETTINGS)}"
            )
        if "trainable" in own:
            own["trainable"] = tuple(own["trainable"])
        ft = dataclasses.replace(ft, methods={}, **own)
        changes = self._changes()
        if method == SCRATCH:  # SB3's own policy: no BC parameters to choose from
            changes.pop("trainable", None)
            changes.pop("clip_mean", None)
            ft = dataclasses.replace(ft, trainable=(), clip_mean=False)
        return self._checked(dataclasses.replace(ft, **changes))

    @staticmethod
    def _checked(ft):
        positive = ("timesteps", "n_envs", "n_steps", "batch_size", "n_epochs", "learning_rate")
        for k in (*positive, "eval_every", "n_eval_episodes", "n_select_episodes"):
            if not getattr(ft, k) > 0:
                raise ValueError(f"finetune {k} must be > 0, got {getattr(ft, k)!r}")
        if not (0 < ft.gamma <= 1 and 0 < ft.gae_lambda <= 1):
            raise ValueError(
                f"finetune gamma and gae_lambda must be in (0, 1], got {ft.gamma!r}, {ft.gae_lambda!r}"
            )
        if ft.lr_schedule not in ("constant", "linear"):
            raise ValueError(
                f"finetune lr_schedule must be 'constant' or 'linear', got {ft.lr_schedule!r}"
            )
        if not ft.time_cost >= 0:
            raise ValueError(f"finetune time_cost must be >= 0, got {ft.time_cost!r}")
        if not 0 <= ft.lyapunov_margin <= 1:
            raise ValueError(
                f"finetune lyapunov_margin must be in [0, 1] (0: no projection), got {ft.lyapunov_margin!r}"
            )
        if ft.select not in ("last", "train"):
            raise ValueError(f"finetune select must be 'last' or 'train', got {ft.select!r}")
        if not ft.projection_steps >= 0:
            raise ValueError(f"finetune projection_steps must be >= 0, got {ft.projection_steps!r}")
        return ft


@dataclass(frozen=True)
class TuneConfig:
    """What ``python -m benchmarks.algorithms.tuning`` searches.

    Attributes:
        envs: Env short names or ids.
        methods: Baselines (``mlp``, ``mlp-large``).
        trials: Optuna trials per study (the first is the untuned ``v1`` setting).
        iteration_fraction: Share of the protocol's iterations one trial trains for.
        iterations: Iterations per trial (overrides ``iteration_fraction``; tests).
        full_iterations: Iterations of the full-budget re-check (default: the protocol's).
        recheck: Best finished trials re-trained with the full budget (plus the ``v1`` trial).
        n_reports: Validation-loss reports per trial (pruning points).
        val_fraction: Share of the training groups (environments or trajectories) held out.
        seed: Seed of the split, the sampler and every trial's training.
        suite: Protocol suite whose training protocol and datasets are used.
        data_dir: Dataset directory.
        out: Output directory of the study files.
    """

    envs: tuple[str, ...] = ("2d1level", "2d2level", "FrankaObstacle")
    methods: tuple[str, ...] = ("mlp", "mlp-large")
    trials: int = 20
    iteration_fraction: float = 0.25
    iterations: int | None = None
    full_iterations: int | None = None
    recheck: int = 2
    n_reports: int = 5
    val_fraction: float = 0.2
    seed: int = 0
    suite: str = "paper"
    data_dir: str = "data"
    out: str = "results/tuning"


@dataclass(frozen=True)
class VideoConfig:
    """Render one test task per env with several policies side by side.

    Attributes:
        out: Results directory holding ``cells/`` (and ``finetune/``, ``leaderboard.csv``).
        envs: Env ids or short names (default: every registered task).
        policies: Panels, left to right: registered method names (BC checkpoints of ``seed``),
            ``expert``, ``<method>+ppo`` / ``<method>+dagger``, ``best-finetuned`` or policy-file
            paths (default: expert rmpfusion mlp best-finetuned).
        task: Index of the test split's episode.
        seed: Train seed of the checkpoints.
        video_dir: Where the videos go (default ``OUT/videos``).
        formats: File formats (gif, mp4).
        fps: Frames per second of the video.
        speed: Simulated seconds per video second.
        size: Panel width and height in pixels (even, 64..480).
        max_seconds: Cut the episodes after this many simulated seconds (0: the task's horizon).
        hold_seconds: How long the final frame stays.
        data_dir: Dataset directory (default ``OUT/data`` if it has the env's data, else ``data``).
    """

    out: str = "results"
    envs: Annotated[tuple[str, ...] | None, tyro.conf.arg(name="env")] = None
    policies: tuple[str, ...] | None = None
    task: int = 0
    seed: int = 0
    video_dir: str | None = None
    formats: Annotated[tuple[Literal["gif", "mp4"], ...], tyro.conf.arg(name="format")] = ("gif",)
    fps: float = 12.0
    speed: float = 1.0
    size: int = 320
    max_seconds: float = 0.0
    hold_seconds: float = 1.0
    data_dir: str | None = None

    def check(self) -> None:
        """Raises ``ValueError`` naming the bad option and its valid range."""
        if not (math.isfinite(self.fps) and 1 <= self.fps <= 60):
            raise ValueError(f"--fps must be in 1..60, got {self.fps}")
        if not (math.isfinite(self.speed) and self.speed > 0):
            raise ValueError(f"--speed must be > 0 (simulated s per video s), got {self.speed}")
        if not (64 <= self.size <= 480 and self.size % 2 == 0):
            raise ValueError(f"--size must be an even number of pixels in 64..480, got {self.size}")
        if not (math.isfinite(self.max_seconds) and self.max_seconds >= 0):
            raise ValueError(f"--max-seconds must be >= 0 (0: the horizon), got {self.max_seconds}")
        if not (math.isfinite(self.hold_seconds) and self.hold_seconds >= 0):
            raise ValueError(f"--hold-seconds must be >= 0, got {self.hold_seconds}")
        if self.task < 0:
            raise ValueError(f"--task must be >= 0, got {self.task}")
        if not self.formats:
            raise ValueError("--format needs at least one of gif, mp4")


# --------------------------------------------------------------------------------------------------
# The subcommands of rmp-bench (benchmarks.cli)


@dataclass(frozen=True)
class RunCommand(SuiteConfig):
    """Data -> train -> evaluate -> leaderboard -> plots."""


@dataclass(frozen=True)
class FinetuneCommand(FinetuneConfig):
    """PPO (SB3) from the BC checkpoints (<method>+ppo), and from scratch (ppo)."""


@dataclass(frozen=True)
class TuneCommand(TuneConfig):
    """Optuna search of the MLP baselines on a validation split of the training data."""


@dataclass(frozen=True)
class TrainCommand(SuiteConfig):
    """Train the selected cells (checkpoints, learning curves)."""


@dataclass(frozen=True)
class EvaluateCommand(SuiteConfig):
    """Evaluate the trained cells (leaderboard rows)."""


@dataclass(frozen=True)
class DataCommand:
    """Generate, verify or export (Minari) the datasets.

    Attributes:
        action: generate, verify or export-minari.
        envs: Env ids or short names (default: every registered task).
        data_dir: Dataset directory.
        size: Protocol sizes (paper or quick).
        split: Splits to act on.
        minari_root: export-minari: Minari datasets root (default $MINARI_DATASETS_PATH).
    """

    action: tyro.conf.Positional[Literal["generate", "verify", "export-minari"]]
    envs: Annotated[tuple[str, ...] | None, tyro.conf.arg(name="env")] = None
    data_dir: str = "data"
    size: Literal["paper", "quick"] = "paper"
    split: tuple[Literal["train", "test"], ...] = ("train", "test")
    minari_root: str | None = None


@dataclass(frozen=True)
class GeneralizeCommand:
    """Evaluate trained cells on their task's variants (Franka: 2 and 3 cylinders), no retraining.

    Attributes:
        out: Results directory.
        n_obstacles: Numbers of obstacles of the variants (default: the task protocol's).
        suite: Sizes of the generalisation protocol.
        workers: Local worker processes, one (task, variant) each (1: this process).
    """

    out: str = "results"
    n_obstacles: tuple[int, ...] | None = None
    suite: Literal["paper", "quick"] = "paper"
    workers: int = 1


@dataclass(frozen=True)
class LeaderboardCommand:
    """Print the aggregated leaderboard.

    Attributes:
        out: Results directory.
        methods: Only rows whose method matches one of these (shell patterns: '*+ppo' ppo).
        metrics: Columns to show (default: the standard set of benchmarks.report.summary).
        update: Markdown files whose generated blocks (<!-- results:start [view] --> ...
            <!-- results:end -->) are rewritten from OUT, e.g. README.md results/README.md
            docs/results.md.
    """

    out: str = "results"
    methods: Annotated[tuple[str, ...] | None, tyro.conf.arg(name="method")] = None
    metrics: tuple[str, ...] | None = None
    update: tuple[str, ...] = ()


@dataclass(frozen=True)
class PlotCommand:
    """Redraw the plots from the cells' saved rollouts.

    Attributes:
        out: Results directory.
    """

    out: str = "results"


@dataclass(frozen=True)
class VideoCommand(VideoConfig):
    """One test task per env, several policies side by side in one GIF / MP4 (needs the video extra)."""
