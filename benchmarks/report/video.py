"""``rmp-bench video``: one test task per env, several policies side by side in one GIF or MP4.

For each selected env the test split's episode ``--task`` is rolled out by every panel's policy
through the one rollout engine (:func:`rmp_envs.rollout.rollout`, actions clipped to the action
space as in the evaluation); the recorded states are then drawn by the env's frame renderer
(:func:`rmp_envs.frames.frame_renderer`: numpy for the 2-D envs, MuJoCo's offscreen renderer for
FrankaObstacle, ``MUJOCO_GL=egl`` headless). Nothing steps an env a second time.

Panels (``--policies``, default ``expert rmpfusion mlp best-finetuned``):

- ``expert``: the task's expert (built, no file).
- a registered method (``rmpfusion``, ``mlp``, ``mlp-large``, ``module.path:function``): its BC
  checkpoint of seed ``--seed``, ``OUT/cells/<env>__<method>__s<seed>__*/policy.pt``.
- a fine-tuned row name ``<method>+ppo`` / ``<method>+dagger``:
  ``OUT/finetune/<env>__<name>__s<seed>/policy.pt`` or ``OUT/cells/<env>__<name>__s<seed>__*/policy.pt``.
- ``best-finetuned``: of the fine-tuned rows (``<method>+<algo>``) of ``OUT/leaderboard.csv`` for
  this env and seed whose policy file exists, the one with the highest success rate, then the
  highest return after fine-tuning, then the lowest online loss. When there is none the panel is
  left out and stdout says so.
- a path to a policy file (``BasePolicy.save`` or a cell checkpoint; read without running code).

Every panel is labelled with its policy and, once its episode has ended, ``SUCCESS``,
``COLLISION`` or ``TIMEOUT`` (and a coloured frame); each shows its own time stamp. All panels
have the same number of frames: a finished panel stays on its last state. Frame ``k`` shows the
simulation time ``min(k * speed / fps, T)`` (``T``: the longest episode), plus ``hold_seconds``
of the final frame.

Videos need the ``video`` extra: ``pip install "rmp-envs[video]"`` (imageio, Pillow, imageio-ffmpeg
for MP4).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.config import VideoConfig
from benchmarks.report.video_frames import (
    Panel,
    compose_frames,
    control_period,
    frame_schedule,
    outcome,
    record_panels,
    write_video,
)

__all__ = [
    "BEST_FINETUNED",
    "DEFAULT_PANELS",
    "Panel",
    "UnknownPolicyError",
    "VideoConfig",
    "best_finetuned",
    "compose_frames",
    "frame_schedule",
    "load_policy_file",
    "record_panels",
    "render_video",
    "resolve_panels",
    "run_video",
    "write_video",
]

BEST_FINETUNED = "best-finetuned"
DEFAULT_PANELS = ("expert", "rmpfusion", "mlp", BEST_FINETUNED)


class UnknownPolicyError(ValueError):
    """A ``--policies`` entry that is no registered method, fine-tuned row name or file."""


def load_policy_file(path: str | os.PathLike):
    """A policy from a file written by ``BasePolicy.save`` or a cell checkpoint (no code runs).

    Raises:
        FileNotFoundError: no file at ``path``.
        policies.base.CheckpointError: the file is not a policy file (the message says why).
    """
    from policies.base import CheckpointError
    from policies.files import read_policy_file

    try:
        return read_policy_file(path).build()
    except CheckpointError as err:  # a cell checkpoint of an outside method (not a policies name)
        from benchmarks.protocol.methods import MethodError, load_checkpoint

        try:
            return load_checkpoint(path)
        except (MethodError, CheckpointError):
            raise err from None


def _label_of(path: Path, policy: Any) -> str:
    """The method of a cell / fine-tune directory name ``<env>__<method>__s<seed>[__hash]``."""
    parts = path.parent.name.split("__")
    if len(parts) >= 3 and parts[2].startswith("s"):
        return parts[1]
    return str(getattr(policy, "name", path.stem))


def _find_cell(out: Path, short: str, name: str, seed: int) -> Path | None:
    hits = sorted(
        (out / "cells").glob(f"{short}__{name}__s{seed}__*/policy.pt"),
        key=lambda p: (p.stat().st_mtime, str(p)),
    )
    return hits[-1] if hits else None


def _finetuned_file(out: Path, short: str, name: str, seed: int) -> Path | None:
    p = out / "finetune" / f"{short}__{name}__s{seed}" / "policy.pt"
    return p if p.is_file() else _find_cell(out, short, name, seed)


def _nan_last(v: Any, sign: float) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return math.inf
    return math.inf if math.isnan(x) else sign * x


def best_finetuned(
    rows: Sequence[Mapping[str, Any]], out: Path, short: str, seed: int
) -> tuple[str, Path] | None:
    """The best fine-tuned row of ``short`` / ``seed`` that has a policy file, or ``None``.

    Candidates are rows whose method is ``<method>+<algorithm>`` (``+ppo``, ``+dagger``) without
    ``env_kwargs``; ranked by success rate (high first), then ``return_after`` (high first), then
    online loss (low first); a missing value ranks last.

    Returns:
        ``(row method name, policy file)``.
    """
    cands = []
    for row in rows:
        method = str(row.get("method", ""))
        if row.get("env") != short or "+" not in method or row.get("env_kwargs"):
            continue
        try:
            if int(row.get("seed")) != seed:
                continue
        except (TypeError, ValueError):
            continue
        path = _finetuned_file(out, short, method, seed)
        if path is None:
            continue
        key = (
            _nan_last(row.get("success_rate"), -1.0),
            _nan_last(row.get("return_after"), -1.0),
            _nan_last(row.get("online_loss"), 1.0),
            method,
        )
        cands.append((key, method, path))
    if not cands:
        return None
    _, method, path = min(cands)
    return method, path


def _check_env(policy: Any, env_id: str, source: str) -> None:
    got = getattr(policy, "env_id", env_id)
    if got != env_id:
        raise ValueError(
            f"{source}: the policy is for {got}, not {env_id}; pick a file of {env_id}"
        )


def resolve_panels(
    env_id: str,
    out: str | os.PathLike,
    seed: int = 0,
    names: Sequence[str] | None = None,
    log=print,
) -> list[Panel]:
    """The panels of one env's video (see the module docstring for the names).

    Raises:
        UnknownPolicyError: a name that is no registered method, fine-tuned row or existing file.
        FileNotFoundError: the checkpoint of a named policy does not exist (the message says where
            it was looked for and how to make it).
    """
    from benchmarks.protocol.methods import MethodError, build_policy, get_method
    from policies.registry import short_name

    out, short = Path(out), short_name(env_id)
    explicit = names is not None
    panels = []
    for name in DEFAULT_PANELS if names is None else names:
        if name == BEST_FINETUNED:
            from benchmarks.report.leaderboard import read_leaderboard

            board = out / "leaderboard.csv"
            rows = read_leaderboard(board) if board.is_file() else []
            best = best_finetuned(rows, out, short, seed)
            if best is None:
                log(
                    f"{short}: no fine-tuned learner of seed {seed} with a policy file "
                    f"(rows <method>+ppo / <method>+dagger of {board} with "
                    f"{out}/finetune/{short}__<row>__s{seed}/policy.pt or "
                    f"{out}/cells/{short}__<row>__s{seed}__*/policy.pt); its panel is left out"
                )
                continue
            method, path = best
            panels.append(Panel(method, load_policy_file(path), str(path)))
            continue
        path = Path(name)
        if name.endswith(".pt") or os.sep in name or path.is_file():
            policy = load_policy_file(path)  # FileNotFoundError names the path
            _check_env(policy, env_id, name)
            panels.append(Panel(_label_of(path, policy), policy, str(path)))
            continue
        if "+" in name:
            found = _finetuned_file(out, short, name, seed)
            if found is None:
                raise FileNotFoundError(
                    f"no policy file of {name} seed {seed} for {short}: looked for "
                    f"{out}/finetune/{short}__{name}__s{seed}/policy.pt and "
                    f"{out}/cells/{short}__{name}__s{seed}__*/policy.pt; fine-tune it first or "
                    "pass the path of its policy file"
                )
            panels.append(Panel(name, load_policy_file(found), str(found)))
            continue
        try:
            spec = get_method(name)
        except MethodError as err:
            raise UnknownPolicyError(
                f"unknown policy {name!r} for --policies: give a registered method name, "
                f"{BEST_FINETUNED!r}, a fine-tuned row name (<method>+ppo, <method>+dagger) or the "
                f"path of a policy file ({err})"
            ) from None
        if not spec.trainable:
            panels.append(Panel(name, build_policy(name, env_id, seed=seed), "built"))
            continue
        found = _find_cell(out, short, name, seed)
        if found is None:
            raise FileNotFoundError(
                f"no BC checkpoint of {name} seed {seed} for {short}: looked for "
                f"{out}/cells/{short}__{name}__s{seed}__*/policy.pt; run `rmp-bench run --env "
                f"{short} --method {name} --seeds {seed} --out {out}` first, pass the --out of an "
                "earlier run or the path of a policy file"
                + ("" if explicit else " (or choose the panels with --policies)")
            )
        panels.append(Panel(name, load_policy_file(found), str(found)))
    if not panels:
        raise ValueError(f"{short}: no panel to render; choose policies with --policies")
    return panels


# --------------------------------------------------------------------------------------------------
# the command


def _data_dir(cfg: VideoConfig, short: str) -> Path:
    if cfg.data_dir is not None:
        return Path(cfg.data_dir)
    own = Path(cfg.out) / "data"
    return own if (own / short / "manifest.json").is_file() else Path("data")


def render_video(
    env_id: str,
    panels: Sequence[Panel],
    episodes: Mapping[str, np.ndarray],
    *,
    fps: float = 12.0,
    speed: float = 1.0,
    size: int = 320,
    max_steps: int = 0,
    hold_seconds: float = 1.0,
    annotate: bool = True,
) -> tuple[np.ndarray, list]:
    """Record one episode (``episodes`` of length 1) with every panel and compose its frames.

    Returns:
        ``(frames (F, size, P * size, 3) uint8, the P rollouts)``.
    """
    from rmp_envs.frames import frame_renderer

    if len(episodes["q0"]) != 1:
        raise ValueError(f"render_video takes one episode, got {len(episodes['q0'])}")
    rollouts = record_panels(panels, env_id, episodes, max_steps)
    dt = rollouts[0].dt
    times, index = frame_schedule(
        [int(r.length[0]) for r in rollouts], dt, fps, speed, hold_seconds
    )
    with frame_renderer(
        env_id, episodes["goal"][0], episodes["obstacles"][0], width=size, height=size
    ) as renderer:
        frames = compose_frames(
            renderer, [p.label for p in panels], rollouts, times, index, annotate=annotate
        )
    return frames, rollouts


def run_video(cfg: VideoConfig, log=print) -> list[Path]:
    """``rmp-bench video``: one video per env and format; returns the written paths."""
    from benchmarks.protocol.datasets import load_dataset
    from benchmarks.protocol.tasks import get_protocol, protocol_ids
    from policies.registry import short_name

    cfg.check()
    written = []
    for env in cfg.envs or protocol_ids():
        protocol = get_protocol(env)
        env_id, short = protocol.env_id, short_name(protocol.env_id)
        test = load_dataset(env_id, "test", _data_dir(cfg, short))
        ep = test.episodes()
        n = len(ep["q0"])
        if cfg.task >= n:
            raise ValueError(
                f"--task {cfg.task}: the {short} test split has {n} episodes (0..{n - 1})"
            )
        one = {k: v[cfg.task : cfg.task + 1] for k, v in ep.items()}
        panels = resolve_panels(env_id, cfg.out, cfg.seed, cfg.policies, log=log)
        suite = test.manifest.get("files", {}).get("test.npz", {}).get("size", "paper")
        max_steps = int(protocol.eval.horizon.get(suite, 0))
        if cfg.max_seconds:
            cap = max(1, round(cfg.max_seconds / control_period(env_id)))
            max_steps = min(max_steps, cap) if max_steps else cap
        frames, rollouts = render_video(
            env_id,
            panels,
            one,
            fps=cfg.fps,
            speed=cfg.speed,
            size=cfg.size,
            max_steps=max_steps,
            hold_seconds=cfg.hold_seconds,
        )
        video_dir = Path(cfg.video_dir) if cfg.video_dir is not None else Path(cfg.out) / "videos"
        for fmt in cfg.formats:
            path = write_video(
                video_dir / f"{short}__task{cfg.task}__s{cfg.seed}.{fmt}", frames, cfg.fps
            )
            written.append(path)
            ends = ", ".join(
                f"{p.label}: {outcome(r)[0].lower()} at {int(r.length[0]) * r.dt:.2f} s"
                for p, r in zip(panels, rollouts, strict=True)
            )
            log(
                f"{path}: {len(frames)} frames {frames.shape[2]}x{frames.shape[1]} px, "
                f"{path.stat().st_size / 1e6:.2f} MB; {ends}"
            )
    return written
