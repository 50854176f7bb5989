"""Multi-obstacle generalisation (paper Appendix D.2): Franka policies trained with one cylinder,
evaluated with 2 and 3 cylinders without retraining.

The expert and ``rmpfusion`` share one obstacle weight per control point across obstacles, so
their trees grow with the obstacles while the learnable parameters stay the same: the
one-obstacle checkpoint is loaded into the n-obstacle tree (every parameter is shared, checked).
The ``mlp`` baselines have a fixed input size; they are evaluated on the same tasks seeing only
the first cylinder (rows ``mlp[first-obstacle]``), which is what such a network can do without
retraining.

Tasks: :func:`rmp_envs.franka.rollout.tasks_for_protocol` with the ``test`` layout (its first
``n`` cylinders), seed 3000 + n, 20 tasks; env: ``gym.make("rmp_envs/FrankaObstacle-v0",
n_obstacles=n)``. Actions outside the bounds are clipped (for every policy, the expert included,
which was tuned with one cylinder) and counted in ``action_clip_rate``. Rows are written as ``row_gen<n>.json`` into the trained cell's directory, so
they land in the same leaderboard (``env`` = ``FrankaObstacle[n_obstacles=n]``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.evaluate import _path_metrics, _rates, lyapunov_stats
from benchmarks.io import atomic_write_json
from benchmarks.leaderboard import PROVENANCE_COLUMNS

__all__ = ["GENERALIZE_OBSTACLES", "load_for_obstacles", "run_generalization"]

GENERALIZE_OBSTACLES = (2, 3)
N_TASKS = 20


def load_for_obstacles(checkpoint: Path, n_obstacles: int):
    """Load a one-obstacle Franka checkpoint into the tree for ``n_obstacles`` cylinders.

    The file is read and validated by :func:`policies.base.read_policy_file`
    (``torch.load(weights_only=True)``, nothing in it runs) and must fit the one-obstacle policy it
    names before its weights go into the bigger tree.
    """
    from policies import make_policy
    from policies.base import read_policy_file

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
    """Feeds a one-obstacle MLP policy the first cylinder only (its input size is fixed)."""

    def __init__(self, base):
        super().__init__()
        self.base = base
        self.name = f"{base.name}[first-obstacle]"

    def forward(self, obs):
        obs = dict(obs)
        obs["obstacles"] = obs["obstacles"][:, :1]
        return self.base(obs)


def _evaluate(policy, expert_roll, tasks, n: int, r: dict | None, max_steps: int) -> dict:
    from rmp_envs.franka.rollout import rollout

    t0 = time.perf_counter()
    if r is None:
        r = rollout(policy, tasks, n_obstacles=n, action_bounds="clip", max_steps=max_steps)
    goal = np.array([t["goal"] for t in tasks])
    row = _rates(r["success"], r["collision"])
    m = _path_metrics(r["q"], r["ee"], goal, r["length"], r["time_to_goal"])
    me = _path_metrics(
        expert_roll["q"],
        expert_roll["ee"],
        goal,
        expert_roll["length"],
        expert_roll["time_to_goal"],
    )
    for k in ("time", "conf_length", "ee_length", "goal_distance"):
        ratio = m[k] / np.maximum(me[k], 1e-9)
        row[f"{k}_ratio_mean"] = float(ratio.mean())
        row[f"{k}_ratio_std"] = float(ratio.std(ddof=1))
    row["final_goal_distance"] = float(m["goal_distance"].mean())
    row["action_clip_rate"] = float(r["clipped"].sum() / max(r["length"].sum(), 1))
    if "V" in r:
        mono, rises = lyapunov_stats(r["V"], r["length"])
        row["lyapunov_monotone"] = float(mono.mean())
        row["lyapunov_max_increase"] = float(rises.max())
    row["eval_seconds"] = time.perf_counter() - t0
    return row


def run_generalization(
    out: str | Path,
    obstacles=GENERALIZE_OBSTACLES,
    *,
    n_tasks: int = N_TASKS,
    max_steps: int = 500,
    log=print,
) -> list[dict]:
    """Evaluate every finished FrankaObstacle cell of ``out`` with more cylinders.

    Args:
        out: Results directory (its ``cells/FrankaObstacle__*``).
        obstacles: Numbers of cylinders to evaluate with.
        n_tasks: Tasks per number of cylinders (20; the quick suite uses 3).
        max_steps: Horizon (500 = 10 s; the quick suite uses 150).
    """
    from policies import make_policy
    from rmp_envs.franka.rollout import rollout, tasks_for_protocol

    out = Path(out)
    cells = sorted(p for p in out.glob("cells/FrankaObstacle__*") if (p / "row.json").exists())
    rows = []
    for n in obstacles:
        tasks = tasks_for_protocol(3000 + n, n_tasks, "test", n_obstacles=n)
        expert = make_policy("expert", "FrankaObstacle", n_obstacles=n)
        expert_roll = None
        for cell in cells:
            target = cell / f"row_gen{n}.json"
            if target.exists():
                rows.append(json.loads(target.read_text()))
                continue
            base = json.loads((cell / "row.json").read_text())
            if base["method"] == "expert":
                policy = expert
            elif base["method"] == "rmpfusion":
                policy = load_for_obstacles(cell / "policy.pt", n)
            else:
                from policies.base import BasePolicy

                policy = _FirstObstacle(BasePolicy.load(cell / "policy.pt"))
            if expert_roll is None:
                # clip mode: the expert was tuned with one cylinder; its clip rate is reported
                expert_roll = rollout(
                    expert, tasks, n_obstacles=n, action_bounds="clip", max_steps=max_steps
                )
            method = (
                base["method"]
                if base["method"] in ("expert", "rmpfusion")
                else f"{base['method']}[first-obstacle]"
            )
            keep = ("seed", "n_params", "snapshot", "train_seconds", "train_iterations")
            row = {k: v for k, v in base.items() if k in keep + PROVENANCE_COLUMNS}
            row.update(
                env=f"FrankaObstacle[n_obstacles={n}]",
                method=method,
                checkpoint_rule=f"{base['checkpoint_rule']}; trained with 1 cylinder, no retraining",
                eval_seeds=f"tasks_for_protocol(seed={3000 + n}, n={n_tasks}, layout='test')",
            )
            r = expert_roll if policy is expert else None
            row.update(_evaluate(policy, expert_roll, tasks, n, r, max_steps))
            atomic_write_json(target, row)
            rows.append(row)
            log(
                f"[generalize] {row['env']} {method} s{row['seed']}: success {row['success_rate']:.2f} "
                f"collisions {row['collision_rate']:.2f}"
            )
    return rows
