"""``rmp-bench finetune``: PPO (stable-baselines3) from the BC checkpoints, and from scratch.

For every (env, method, seed) cell:

- ``rmpfusion`` / ``mlp`` / any trainable method (leaderboard methods ``<method>+ppo``): the BC
  checkpoint ``BC_DIR/cells/<env>__<method>__s<seed>__*/policy.pt`` (written by ``rmp-bench run``)
  is wrapped in :class:`policies.sb3.RMPActorCriticPolicy` (Gaussian mean = the policy's own
  action, learnable state-independent log-std, 64x64 tanh critic) and fine-tuned with PPO.
- ``ppo``: PPO from scratch with SB3's ``MultiInputPolicy`` (net_arch 64x64 tanh), the same budget
  and settings: the reference.

Reward: the env reward minus ``time_cost`` per second (:class:`rmp_envs.wrappers.TimeCost`);
``objective_*`` in rows and curves is that reward. Settings:
:class:`benchmarks.protocol.tasks.FinetuneProtocol` per task (per method:
``FinetuneProtocol.methods``, resolved by :meth:`benchmarks.config.FinetuneConfig.cell_settings`),
overridable here. RMP learners are trained with :class:`benchmarks.algorithms.lyapunov_ppo.LyapunovPPO` on the
deterministic rollouts of training episodes (:class:`benchmarks.algorithms.ppo_eval.RolloutStates`);
the MLPs and PPO from scratch with plain PPO. Why the settings are what they are, and the
alternatives measured: ``docs/design/finetune.md``.

Model selection (``select``, default ``"last"``): with ``"train"`` every evaluation also rolls the
deterministic policy out from ``n_select_episodes`` fixed training episodes
(:class:`benchmarks.algorithms.ppo_eval.TrainSelection`) and the cell keeps the best policy on them
(the BC policy a candidate); no test episode takes part. ``env_kwargs`` changes the PPO training
envs and ``tasks`` draws the projection's and the selection's tasks from another distribution.

Evaluation (an SB3 callback): before training, after every PPO update (``eval_every``) and after
the last one, the deterministic policy is rolled out from ``n_eval_episodes`` test episodes through
:func:`rmp_envs.rollout.rollout` (return, objective, time ratio to the expert, success, collision
and clip rates, V-monotone share, SB3's and the projection's statistics: ``curve.csv``).

Outputs, per cell ``OUT/finetune/<env>__<method>__s<seed>/``: ``config.json`` (the resolved
settings), ``curve.csv``, ``model.zip`` (``PPO.load``-able; SB3's format, cloudpickled: load only
your own), ``policy.pt`` (the fine-tuned module as a safe checkpoint, not for ``ppo``),
``rollouts.npz`` and ``row.json`` (written last, atomically; a cell with ``row.json`` is skipped on
rerun, one whose ``config.json`` differs from the requested one raises). The row is the fine-tuned
policy on the whole test protocol (:func:`benchmarks.protocol.evaluate.evaluate`) plus the
fine-tuning columns (``docs/protocol.md``). :func:`collect_finetune_rows` reads them (``rmp-bench
run`` and ``leaderboard`` add them to ``OUT/leaderboard.csv``); :func:`write_finetune_leaderboard`
writes ``OUT/finetune/leaderboard.csv``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.algorithms.ppo import (
    BEFORE_KEYS,
    SCRATCH,
    actor,
    leaderboard_method,
    make_model,
    projection_summary,
    test_evaluation,
    train_selection,
)
from benchmarks.algorithms.ppo_eval import (
    _n_params,
    _save_curve,
    episode_times,
    eval_indices,
    evaluate_actor,
    evaluate_sb3,
    find_bc_checkpoint,
    make_callback,
)
from benchmarks.config import FinetuneConfig
from benchmarks.io import (
    atomic_savez,
    atomic_write_json,
    canonical_json,
    config_hash,
    to_jsonable,
)
from benchmarks.report.leaderboard import validate_row, write_leaderboard

__all__ = [
    "FinetuneConfig",
    "FinetuneFailed",
    "collect_finetune_rows",
    "evaluate_actor",
    "evaluate_sb3",
    "find_bc_checkpoint",
    "run_finetune",
    "write_finetune_leaderboard",
]


class FinetuneFailed(RuntimeError):
    """Fine-tuning cells failed; ``failures`` has one ``env/method/s<seed>: <error>`` line each."""

    def __init__(self, failures: list[str]):
        self.failures = list(failures)
        super().__init__("finetune cells failed:\n" + "\n".join(self.failures))


# --------------------------------------------------------------------------------------------------
# cells


def run_cell(cfg: FinetuneConfig, env: str, method: str, seed: int, log=print) -> dict:
    """Fine-tune (or train from scratch) one cell; returns its leaderboard row (skips finished cells)."""
    import rmp_envs  # noqa: F401
    from benchmarks.protocol.datasets import load_dataset
    from benchmarks.protocol.methods import build_policy, get_method, save_checkpoint
    from benchmarks.protocol.tasks import get_protocol
    from benchmarks.provenance import provenance
    from rmp_envs.sb3 import make_sb3_vec_env

    torch.set_num_threads(1)
    if method != SCRATCH and not get_method(method).trainable:
        raise ValueError(
            f"finetune method {method!r} is not trainable; give a BC method or {SCRATCH!r}"
        )
    protocol = get_protocol(env)
    env_id, short = protocol.env_id, protocol.short
    lb_method = leaderboard_method(method)
    d = Path(cfg.out) / "finetune" / f"{short}__{lb_method}__s{seed}"
    ft = cfg.cell_settings(env_id, method)
    bc_ckpt = None if method == SCRATCH else find_bc_checkpoint(cfg.bc_dir, short, method, seed)
    cell_cfg = {
        "env_id": env_id,
        "method": lb_method,
        "seed": seed,
        "finetune": to_jsonable(ft),
        "ppo_kwargs": dict(cfg.ppo_kwargs),
        "reward": f"env reward - {ft.time_cost} per second (rmp_envs.wrappers.TimeCost)",
        "bc_checkpoint": None if bc_ckpt is None else str(bc_ckpt),
    }
    H = protocol.eval.horizon.get(cfg.suite, 0)
    if H:  # a shortened evaluation (the quick suite) is another configuration
        cell_cfg["eval_horizon"] = H
    if (d / "row.json").exists():
        old = json.loads((d / "config.json").read_text()) if (d / "config.json").exists() else None
        if old is not None and old != json.loads(json.dumps(cell_cfg)):
            raise RuntimeError(
                f"{d} was finished with another configuration ({old}); use another --out or delete it"
            )
        log(f"[finetune] {d.name}: finished, skipped")
        return json.loads((d / "row.json").read_text())
    d.mkdir(parents=True, exist_ok=True)
    atomic_write_json(d / "config.json", cell_cfg)
    test = load_dataset(env_id, "test", cfg.data_dir)  # checksum verified
    all_episodes = test.episodes()
    idx = eval_indices(len(all_episodes["q0"]), ft.n_eval_episodes)
    episodes = {k: v[idx] for k, v in all_episodes.items()}
    expert = build_policy("expert", env_id).double()
    train_env = make_sb3_vec_env(
        env_id, ft.n_envs, seed=seed, cost_per_second=ft.time_cost, **dict(ft.env_kwargs)
    )
    model = make_model(cfg, ft, env_id, method, seed, bc_ckpt, train_env, H)
    # the BC (or initial) policy on the whole test protocol, for the before/after comparison
    before_row, _, expert_roll = test_evaluation(actor(model), expert, test, protocol, None, H)
    expert_times = episode_times(expert_roll.take(idx))  # the expert on the evaluation episodes
    select = None
    if ft.select == "train":
        select = train_selection(cfg, ft, env_id, expert, H)
    cb = make_callback(
        lambda m: evaluate_sb3(m, env_id, episodes, expert_times, ft.time_cost, H),
        ft.eval_every * ft.n_steps * ft.n_envs,
        select,
    )
    t0 = time.perf_counter()
    model.learn(total_timesteps=ft.timesteps, callback=cb, progress_bar=False)
    wall = time.perf_counter() - t0
    train_seconds = wall - cb.eval_seconds
    if cb.curve[-1]["timesteps"] != model.num_timesteps:
        cb.evaluate()
    kept = int(model.num_timesteps) if select is None else select.restore(model)
    model.save(d / "model.zip")
    if method != SCRATCH:  # the fine-tuned module as a safe checkpoint (load_checkpoint, video)
        save_checkpoint(d / "policy.pt", model.policy.base, method, seed)
    _save_curve(d / "curve.csv", cb.curve)
    train_env.close()
    model.policy.set_training_mode(False)
    after_row, arrays, _ = test_evaluation(actor(model), expert, test, protocol, expert_roll, H)
    atomic_savez(d / "rollouts.npz", **arrays)
    first = cb.curve[0]
    last = next(r for r in reversed(cb.curve) if r["timesteps"] == kept)  # the kept policy's
    n_actor, n_total = _n_params(model)
    monos = [r["lyapunov_monotone"] for r in cb.curve]
    has_V = not any(np.isnan(m) for m in monos)
    row: dict[str, Any] = {
        "env": short,
        "env_kwargs": "",
        "method": lb_method,
        "seed": seed,
        "snapshot": kept,
        **after_row,
        "timesteps": int(model.num_timesteps),
        "n_params": n_actor,
        "n_params_total": n_total,
        "lyapunov_monotone_training_min": float(min(monos)) if has_V else None,
        "lyapunov_max_increase_training": float(max(r["lyapunov_max_increase"] for r in cb.curve))
        if has_V
        else None,
        "return_before": first["return_mean"],
        "return_after": last["return_mean"],
        "objective_before": first["objective_mean"],
        "objective_after": last["objective_mean"],
        **{f"{k}_before": before_row.get(k) for k in BEFORE_KEYS},
        "time_cost": ft.time_cost,
        **projection_summary(cb.curve),
        "n_evaluations": len(cb.curve),
        "train_seconds": train_seconds,
        "eval_seconds_training": cb.eval_seconds,
        "steps_per_second": model.num_timesteps / max(train_seconds, 1e-9),
        "eval_seeds": f"test split (seed {protocol.data.seeds['test']}); during training "
        f"{first['episodes']} test episodes evenly spread",
        "checkpoint_rule": f"last PPO update ({int(model.num_timesteps)} timesteps)"
        if select is None
        else f"best on {len(select.expert_times)} training episodes (collisions, failures, "
        f"non-monotone V, time ratio) over {len(cb.curve)} evaluations: {kept} timesteps",
        "selected_timesteps": kept,
        "train_iterations": int(model.num_timesteps // (ft.n_steps * ft.n_envs)),
        "bc_checkpoint": "" if bc_ckpt is None else str(bc_ckpt),
        "dataset": f"{cfg.data_dir}/{short}",
        "dataset_sha256": f"test:{test.sha256}",
        "config_hash": config_hash(cell_cfg),
    }
    row.update({k: v for k, v in provenance().items() if k != "dataset_sha256"})
    validate_row(row, source=d)
    atomic_write_json(d / "row.json", row)  # last: marks the cell finished
    log(
        f"[finetune] {d.name}: success {row['success_rate_before']:.2f} -> {row['success_rate']:.2f}, "
        f"collision {row['collision_rate_before']:.2f} -> {row['collision_rate']:.2f}, "
        f"objective {row['objective_before']:.3f} -> {row['objective_after']:.3f}, V monotone "
        f"{row.get('lyapunov_monotone')} (training min {row['lyapunov_monotone_training_min']}), "
        f"{row['steps_per_second']:.0f} steps/s"
    )
    return row


@dataclass(frozen=True)
class FinetuneCell:
    """One fine-tuning cell, run by the pipeline's backends (:mod:`benchmarks.pipeline.backends`)."""

    cfg: FinetuneConfig
    env: str
    method: str
    seed: int

    @property
    def short(self) -> str:
        from benchmarks.protocol.tasks import get_protocol

        return get_protocol(self.env).short

    @property
    def label(self) -> str:
        """The leaderboard method of the cell (``rmpfusion+ppo``, ``ppo``)."""
        return leaderboard_method(self.method)

    # what the Ray backend asks of a cell (see benchmarks.pipeline.cell.CellConfig)
    def directory(self, out: str | Path) -> Path:
        """``OUT/finetune/<env>__<method>__s<seed>``."""
        return Path(out) / "finetune" / f"{self.short}__{self.label}__s{self.seed}"

    def task_inputs(self, out: str | Path) -> dict[str, bytes]:
        """The BC checkpoint, as ``bc/<its path under bc_dir>`` (none for ``ppo``; a missing one
        is the task's error, which names the command that makes it)."""
        if self.method == SCRATCH:
            return {}
        try:
            path = find_bc_checkpoint(self.cfg.bc_dir, self.short, self.method, self.seed)
        except FileNotFoundError:
            return {}
        return {f"bc/{path.relative_to(self.cfg.bc_dir).as_posix()}": path.read_bytes()}

    def for_task(self, root: str | Path) -> FinetuneCell:
        """The cell with its directories under a task's ``root`` (``out``, ``data``, ``bc``)."""
        r = Path(root)
        cfg = dataclasses.replace(
            self.cfg, out=str(r / "out"), data_dir=str(r / "data"), bc_dir=str(r / "bc"), workers=1
        )
        return FinetuneCell(cfg, self.env, self.method, self.seed)

    def driver_files(
        self, files: dict[str, bytes], root: str | Path, driver_data_dir: str | Path
    ) -> dict[str, bytes]:
        """A task's files with the driver's paths (``dataset``, ``bc_checkpoint`` of the row and
        the config) and the row's ``config_hash`` of the config as the driver's run writes it."""
        from benchmarks.pipeline.cell import map_path_prefix, rewrite_row_paths

        r = Path(root)
        paths = {str(r / "data"): str(Path(driver_data_dir)), str(r / "bc"): str(self.cfg.bc_dir)}
        out = dict(files)
        config = None
        if "config.json" in files:
            config = json.loads(files["config.json"])
            config["bc_checkpoint"] = map_path_prefix(config.get("bc_checkpoint"), paths)
            out["config.json"] = (canonical_json(config, indent=2) + "\n").encode("utf-8")
        out = rewrite_row_paths(out, paths, keys=("dataset", "bc_checkpoint"))
        if config is not None and "row.json" in out:
            row = json.loads(out["row.json"])
            row["config_hash"] = config_hash(config)
            out["row.json"] = (canonical_json(row, indent=2) + "\n").encode("utf-8")
        return out


def run_finetune_cell(cell: FinetuneCell, out: str, data_dir: str, stage: str) -> str:
    """The fine-tuning stage of one cell (``fn`` of :func:`benchmarks.pipeline.backends.run_cells_local`)."""
    run_cell(cell.cfg, cell.env, cell.method, cell.seed, log=_LOG[0])
    return out


_LOG = [print]  # the in-process log of run_finetune (spawned workers print)


def run_finetune(cfg: FinetuneConfig, log=print) -> list[dict]:
    """Run every cell of ``cfg`` (finished ones are read back); returns the rows.

    Cells run through the pipeline's backends: ``local``, in this process (``workers <= 1``) or in
    ``workers`` spawned processes; ``ray``, one Ray task per cell with its BC checkpoint and
    dataset shipped (no shared file system; the files written are the local backend's, apart from
    timing and provenance fields). A failing cell (e.g. a missing BC checkpoint) is reported and
    the others go on; the failures are raised together at the end as a :class:`FinetuneFailed`
    after ``OUT/finetune/leaderboard.csv`` is written.
    """
    from benchmarks.pipeline.backends import BACKENDS, run_cells_local, run_cells_ray

    if cfg.backend not in BACKENDS:
        raise ValueError(f"unknown backend {cfg.backend!r}; valid backends: {list(BACKENDS)}")
    if cfg.address is not None and cfg.backend != "ray":
        raise ValueError(
            f"address={cfg.address!r} needs backend='ray' (--backend ray --address ...)"
        )

    cells = [
        FinetuneCell(cfg, env, method, seed)
        for env in cfg.resolved_envs()
        for method in cfg.methods
        for seed in cfg.seeds
    ]
    _LOG[0] = log
    try:
        if cfg.backend == "ray":
            errors = run_cells_ray(
                cells,
                cfg.out,
                cfg.data_dir,
                "finetune",
                address=cfg.address,
                num_cpus=cfg.workers if cfg.address is None and cfg.workers > 1 else None,
                log=log,
                fn=run_finetune_cell,
            )
        else:
            errors = run_cells_local(
                cells,
                cfg.out,
                cfg.data_dir,
                "finetune",
                workers=cfg.workers,
                log=lambda *a: None,
                fn=run_finetune_cell,
            )
    finally:
        _LOG[0] = print
    failures = []
    for c, tb in errors:
        last = tb.strip().splitlines()[-1] if tb.strip() else "error"
        failures.append(f"{c.env}/{c.method}/s{c.seed}: {last}")
        log(f"[finetune] FAILED {failures[-1]}")
    failed = {(c.env, c.method, c.seed) for c, _ in errors}
    rows = [
        run_cell(cfg, c.env, c.method, c.seed, log=lambda *a: None)  # finished: read back
        for c in cells
        if (c.env, c.method, c.seed) not in failed
    ]
    write_finetune_leaderboard(cfg.out)
    if failures:
        raise FinetuneFailed(failures)
    return rows


def collect_finetune_rows(out: str | Path) -> list[dict]:
    """Rows of the finished cells ``OUT/finetune/*/row.json`` (leaderboard order)."""
    from benchmarks.report.leaderboard import sort_key

    rows = []
    for p in sorted(Path(out).glob("finetune/*/row.json")):
        row = json.loads(p.read_text())
        validate_row(row, source=p.parent)
        rows.append({k: (float("nan") if v is None else v) for k, v in row.items()})
    rows.sort(key=sort_key)
    return rows


def write_finetune_leaderboard(out: str | Path) -> Path | None:
    """``OUT/finetune/leaderboard.csv`` from :func:`collect_finetune_rows` (``None`` when no rows)."""
    rows = collect_finetune_rows(out)
    return write_leaderboard(rows, Path(out) / "finetune" / "leaderboard.csv") if rows else None
