"""The paper's numbers beside ours: the ``fidelity`` block of ``docs/fidelity.md``.

:data:`PAPER` lists every figure the paper (Mukadam et al., CoRL 2019) reports for the benchmark's
tasks, with where it is reported; :func:`fidelity_table` puts the mean (95 % CI, seeds) of the
matching leaderboard aggregates beside each. The Franka ratios of Fig. 5b are drawn, not printed:
their entries carry the paper's words instead of a number. ``rmp-bench leaderboard --update
docs/fidelity.md`` fills the ``<!-- results:start fidelity -->`` block
(:func:`benchmarks.report.summary.results_block`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

__all__ = ["PAPER", "PaperFigure", "fidelity_table"]


@dataclass(frozen=True)
class PaperFigure:
    """One figure of the paper.

    Attributes:
        env, method: The leaderboard's names (``mlp`` is the paper's learner-un, ``mlp-large``
            learner-un-large, ``rmpfusion`` learner-rmp).
        metric: The leaderboard column.
        value: The paper's number (``None``: drawn in a figure only).
        where: Where the paper reports it.
        snapshot: The Franka snapshot (learner-0/300/1200); ``None``: the final policy.
        words: What the paper says where it gives no number.
    """

    env: str
    method: str
    metric: str
    value: float | None
    where: str
    snapshot: int | None = None
    words: str = ""


_SEC41 = "Sec. 4.1 Results"
_APPD = "Appendix D.1"
_FIG5 = "Fig. 5b, Sec. 4.2"
_RATIOS = (
    "time_ratio_mean",
    "conf_length_ratio_mean",
    "ee_length_ratio_mean",
    "goal_distance_ratio_mean",
)
_FRANKA_WORDS = {
    0: "the robot barely moves, high goal distance, times out",
    300: "goal error reduced, still often times out",
    1200: "converged towards the expert (ratios near 1)",
}
"""What Sec. 4.2 says of Fig. 5b's learner-0/300/1200 (mean and std of the ratios to the expert
across the 20 test trajectories, drawn as bars)."""
PAPER: tuple[PaperFigure, ...] = (
    PaperFigure("2d1level", "rmpfusion", "batch_loss", 5.42e-5, _SEC41),
    PaperFigure("2d1level", "rmpfusion", "online_loss", 5.82e-5, _SEC41),
    PaperFigure("2d2level", "rmpfusion", "batch_loss", 2.45e-4, f"{_SEC41} (ERRATA: 2d2level)"),
    PaperFigure("2d2level", "rmpfusion", "online_loss", 2.78e-4, f"{_SEC41} (ERRATA: 2d2level)"),
    PaperFigure("2d2level", "rmpfusion", "success_rate", 1.0, _SEC41),
    PaperFigure("2d2level", "rmpfusion", "collision_rate", 0.0, _SEC41),
    PaperFigure("2d2level", "mlp", "batch_loss", 0.111, _SEC41),
    PaperFigure("2d2level", "mlp", "online_loss", 12.203, _SEC41),
    PaperFigure("2d2level", "mlp", "collision_rate", 0.28, _SEC41),
    PaperFigure("2d2level", "mlp", "success_rate", 0.0, _SEC41),
    PaperFigure("2d2level", "mlp-large", "batch_loss", 0.065, _APPD),
    PaperFigure("2d2level", "mlp-large", "online_loss", 0.393, _APPD),
    PaperFigure("2d2level", "mlp-large", "collision_rate", 0.16, _APPD),
    PaperFigure("2d2level", "mlp-large", "success_rate", 0.0, _APPD),
    *(
        PaperFigure("FrankaObstacle", "rmpfusion", "collision_rate", 0.0, _FIG5, s)
        for s in (0, 300, 1200)
    ),
    *(
        PaperFigure("FrankaObstacle", "rmpfusion", m, None, _FIG5, snap, words)
        for snap, words in _FRANKA_WORDS.items()
        for m in _RATIOS
    ),
)


def _num(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _fmt(v: float) -> str:
    if not math.isfinite(v):
        return "—"
    if v == 0 or 1e-2 <= abs(v) < 1e3:
        return f"{v:.3g}"
    return f"{v:.2e}"


def _default_protocol(g: Mapping[str, Any]) -> bool:
    """A group of the paper protocol: no env variant and the protocol's number of scenes (rows
    without a ``scenes`` column are of the default protocol)."""
    from benchmarks.protocol.datasets import dataset_spec

    scenes = _num(g.get("scenes_mean"))
    default = dataset_spec(g["env"], "train").n_envs
    return not g.get("env_kwargs") and (not math.isfinite(scenes) or scenes == default)


def _ours(groups: Sequence[Mapping[str, Any]], fig: PaperFigure) -> str:
    for g in groups:
        snap = _num(g.get("snapshot"))
        same_snap = fig.snapshot is None or (math.isfinite(snap) and int(snap) == fig.snapshot)
        mine = g["env"] == fig.env and g["method"] == fig.method and same_snap
        if mine and _default_protocol(g):
            mean, ci = _num(g.get(f"{fig.metric}_mean")), _num(g.get(f"{fig.metric}_ci"))
            if not math.isfinite(mean):
                return "—"
            tail = f" ± {_fmt(ci)}" if math.isfinite(ci) else ""
            return f"{_fmt(mean)}{tail} (n={int(g['n_seeds'])})"
    return "not run"


def fidelity_table(groups: Sequence[Mapping[str, Any]]) -> str:
    """The markdown table of :data:`PAPER` beside the aggregates of the leaderboard
    (:func:`benchmarks.report.summary.aggregate`: mean ± 95 % CI over the seeds of the default
    protocol's rows)."""
    lines = [
        "| env | method | snapshot | metric | paper | ours | where in the paper |",
        "|---|---|---:|---|---:|---:|---|",
    ]
    for f in PAPER:
        paper = _fmt(f.value) if f.value is not None else f"drawn: {f.words}"
        snap = "" if f.snapshot is None else str(f.snapshot)
        lines.append(
            f"| {f.env} | {f.method} | {snap} | {f.metric} | {paper} | {_ours(groups, f)} | "
            f"{f.where} |"
        )
    return "\n".join(lines) + "\n"
