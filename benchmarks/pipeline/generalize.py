"""Generalisation stage (paper Appendix D.2): trained policies evaluated on registered variants of
their env without retraining (FrankaObstacle: trained with one cylinder, evaluated with 2 and 3).

The variants are the task protocol's :class:`~benchmarks.protocol.tasks.GeneralizeProtocol` (``env_kwargs``
of each variant, a task sampler, sizes per suite). The expert and ``rmpfusion`` share one obstacle
weight per control point across obstacles, so their trees grow with the obstacles while the
learnable parameters stay the same: the one-obstacle checkpoint is loaded into the n-obstacle tree
(every parameter is shared, checked). A fixed method (``rmpflow``, the unit-weight tree) has no
checkpoint: it is built for the variant. Other methods have a fixed input size; they are evaluated on
the same tasks seeing only the first obstacle (method ``<name>[first-obstacle]``), which is what
such a network can do without retraining.

Actions outside the bounds are clipped (for every policy, the expert included, which was tuned with
one cylinder) and counted in ``action_clip_rate``. Rows are written as ``row_gen<n>.json`` into the
trained cell's directory, so they land in the same leaderboard, with ``env`` the task's short name
and ``env_kwargs`` the variant (``n_obstacles=2``).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch

from benchmarks.io import atomic_write_json
from benchmarks.protocol.evaluate import rollout_metrics
from benchmarks.protocol.tasks import get_protocol, resolve
from benchmarks.report.leaderboard import PROVENANCE_COLUMNS

__all__ = ["format_env_kwargs", "load_for_obstacles", "run_generalization"]

_MACHINE = ("platform", "cpu")
"""Provenance keys of the base row kept outside the leaderboard's provenance columns."""

_KEEP = (
    "seed",
    "n_params",
    "snapshot",
    "train_seconds",
    "train_iterations",
    "expert_labels",
    "dagger_rounds",
)


def format_env_kwargs(kwargs: Mapping[str, Any]) -> str:
    """``{"n_obstacles": 2}`` -> ``"n_obstacles=2"`` (the ``env_kwargs`` column; ``""`` for none)."""
    return ",".join(f"{k}={kwargs[k]}" for k in sorted(kwargs))


def load_for_obstacles(checkpoint: Path, n_obstacles: int):
    """Load a one-obstacle Franka checkpoint into the tree for ``n_obstacles`` cylinders.

    The file is read and validated by :func:`policies.files.read_policy_file`
    (``torch.load(weights_only=True)``, nothing in it runs) and must fit the one-obstacle policy it
    names before its weights go into the bigger tree.
    """
    from policies import make_policy
    from policies.files import read_policy_file

    f = read_policy_file(checkpoint)
    cfg = {k: v for k, v in f.config.items() if k != "n_obstacles"}
    policy = make_policy(f.name, f.env_id, n_obstacles=n_obstacles, **cfg)
    f.build()  # the file fits the policy it names (names, shapes, dtypes, action box)
    f.check_against(policy, strict=False)
    policy.to(f.dtype)
    res = policy.load_state_dict(f.state_dict, strict=False)
    if res.unexpected_keys:
        raise ValueError(f"{checkpoint}: unexpected parameters {res.unexpected_keys[:3]}")
    loaded = f.state_dict
    own = policy.state_dict()
    for k in res.missing_keys:  # duplicates of shared weights on the new obstacles' edges
        if not any(own[k].data_ptr() == own[j].data_ptr() for j in loaded):
            raise ValueError(
                f"{checkpoint}: parameter {k} of the {n_obstacles}-obstacle tree is not shared"
            )
    return policy


class _FirstObstacle(torch.nn.Module):
    """Feeds a one-obstacle policy the first obstacle only (its input size is fixed)."""

    def __init__(self, base):
        super().__init__()
        self.base = base
        self.name = f"{base.name}[first-obstacle]"

    def forward(self, obs):
        obs = dict(obs)
        obs["obstacles"] = obs["obstacles"][:, :1]
        return self.base(obs)


def _variant_policy(cell: Path, label: str, expert, n: int, env_id: str):
    """The cell's policy on an ``n``-obstacle variant and its row's method name.

    ``label`` is the row's method (``mlp+dagger`` for a DAgger cell); the factory is the cell
    configuration's ``method`` (``mlp``).
    """
    from benchmarks.protocol.methods import build_policy, get_method, load_checkpoint
    from policies import POLICY_NAMES, make_policy

    method = label
    if (cell / "config.json").exists():
        cfg = json.loads((cell / "config.json").read_text())
        if isinstance(cfg, dict) and isinstance(cfg.get("method"), str):
            method = cfg["method"]
    spec = get_method(method)
    if method == "expert":  # the protocol's reference policy, rebuilt for the variant
        return expert, label
    if not spec.trainable:  # a fixed policy (rmpflow): nothing to load, built for the variant
        policy = build_policy(method, env_id)
        if spec.scales_to_variants and policy.name in POLICY_NAMES:
            cfg = {k: v for k, v in policy.config.items() if k != "n_obstacles"}
            return make_policy(policy.name, env_id, n_obstacles=n, **cfg), label
        return _FirstObstacle(policy), f"{label}[first-obstacle]"
    if spec.scales_to_variants:
        return load_for_obstacles(cell / "policy.pt", n), label
    return _FirstObstacle(load_checkpoint(cell / "policy.pt")), f"{label}[first-obstacle]"


def _cell_methods(out: Path) -> set[str]:
    """The methods of the cells under ``out`` (their ``config.json``), for the workers to register."""
    methods = set()
    for p in out.glob("cells/*/config.json"):
        cfg = json.loads(p.read_text())
        if isinstance(cfg, dict) and isinstance(cfg.get("method"), str):
            methods.add(cfg["method"])
    return methods


def _variant_rows(
    out: str, protocol, kw: Mapping[str, Any], suite: str, registrations: Mapping | None = None
) -> list[tuple[dict, bool]]:
    """Rows of every finished cell of ``protocol``'s task on one variant ``kw``.

    Module-level, so that it runs in a spawned worker as well as in the driver: cells whose
    ``row_gen<n>.json`` exists are read back, the others are evaluated and written (atomically).

    Returns:
        ``[(row, computed)]`` in the cells' sorted order; ``computed`` is false for a row read back.
    """
    from benchmarks.protocol.methods import import_registrations
    from policies import make_policy
    from rmp_envs.rollout import rollout

    import_registrations(dict(registrations or {}))
    torch.set_num_threads(1)  # as the cells and the driver (benchmarks.cli) run
    g = protocol.generalize
    cells = sorted(
        p for p in Path(out).glob(f"cells/{protocol.short}__*") if (p / "row.json").exists()
    )
    kw = dict(kw)
    n = int(kw.get("n_obstacles", 1))
    seed, n_tasks, steps = g.seed + n, g.n_tasks[suite], g.horizon[suite]
    episodes = resolve(g.tasks)(seed, n_tasks, kw)
    expert = make_policy("expert", protocol.env_id, **kw)
    expert_roll = None
    rows: list[tuple[dict, bool]] = []
    for cell in cells:
        target = cell / f"row_gen{n}.json"
        if target.exists():
            rows.append((json.loads(target.read_text()), False))
            continue
        base = json.loads((cell / "row.json").read_text())
        t0 = time.perf_counter()
        policy, method = _variant_policy(cell, base["method"], expert, n, protocol.env_id)
        roll = dict(max_steps=steps, action_bounds="clip", env_kwargs=kw)
        if expert_roll is None:  # clip: the expert was tuned with one obstacle
            expert_roll = rollout(expert, protocol.env_id, episodes, **roll)
        r = expert_roll if policy is expert else rollout(policy, protocol.env_id, episodes, **roll)
        metrics, _ = rollout_metrics(r, expert, episodes, protocol.eval, expert_roll)
        row = {k: v for k, v in base.items() if k in _KEEP + PROVENANCE_COLUMNS + _MACHINE}
        row.update(
            env=protocol.short,
            env_kwargs=format_env_kwargs(kw),
            method=method,
            checkpoint_rule=f"{base['checkpoint_rule']}; trained with 1 cylinder, no retraining",
            eval_seeds=f"tasks_for_protocol(seed={seed}, n={n_tasks}, layout='test')",
        )
        row.update(
            {k: v for k, v in metrics.items() if not k.startswith("online_loss")},
            eval_seconds=time.perf_counter() - t0,
        )
        atomic_write_json(target, row)
        rows.append((row, True))
    return rows


def run_generalization(
    out: str | Path,
    *,
    suite: str = "paper",
    envs: Iterable[str] | None = None,
    variants: Iterable[Mapping[str, Any]] | None = None,
    workers: int = 1,
    log=print,
) -> list[dict]:
    """Evaluate every finished cell of ``out`` whose task has variants on those variants.

    Each (task, variant) is one job: its cells share the variant's expert rollout. With
    ``workers > 1`` the jobs run in that many spawned local processes (the variants of the Franka
    task side by side), each writing its own ``row_gen<n>.json`` files; the rows are the same as
    from one process, apart from ``eval_seconds``.

    Args:
        out: Results directory.
        suite: Sizes of the protocol (``"paper"`` or ``"quick"``).
        envs: Env ids or short names (default: every task with a generalisation protocol).
        variants: Override the protocol's variants (``env_kwargs`` dicts).
        workers: Local worker processes (``<= 1``: this process).
        log: Called with one line per evaluated row.

    Returns:
        The rows, task by task, variant by variant, in the cells' sorted order.
    """
    from benchmarks.protocol.methods import export_registrations
    from benchmarks.protocol.tasks import protocol_ids

    out = Path(out)
    jobs = []
    for env in envs if envs is not None else protocol_ids():
        protocol = get_protocol(env)
        if protocol.generalize is None or not any(out.glob(f"cells/{protocol.short}__*/row.json")):
            continue
        for kw in variants if variants is not None else protocol.generalize.variants:
            jobs.append((protocol, dict(kw)))
    results: list[list[tuple[dict, bool]]] = []
    if workers <= 1 or len(jobs) <= 1:
        results = [_variant_rows(str(out), p, kw, suite) for p, kw in jobs]
    else:
        from benchmarks.pipeline.backends import _worker_pool

        regs = export_registrations(_cell_methods(out))
        with _worker_pool(min(workers, len(jobs))) as submit:
            futs = [submit(_variant_rows, str(out), p, kw, suite, regs) for p, kw in jobs]
            results = [f.result() for f in futs]
    rows = []
    for job in results:
        for row, computed in job:
            rows.append(row)
            if computed:
                log(
                    f"[generalize] {row['env']}[{row['env_kwargs']}] {row['method']} "
                    f"s{row['seed']}: success {row['success_rate']:.2f} "
                    f"collisions {row['collision_rate']:.2f}"
                )
    return rows
