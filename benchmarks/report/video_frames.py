"""The frames of ``rmp-bench video``: the panels' rollouts, the frame schedule, the composed and
labelled frames and the GIF / MP4 writer (:mod:`benchmarks.report.video` runs the command)."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "Panel",
    "compose_frames",
    "control_period",
    "frame_schedule",
    "outcome",
    "record_panels",
    "write_video",
]

_INSTALL = 'videos need imageio and Pillow: pip install "rmp-envs[video]"'
_INSTALL_MP4 = (
    'MP4 videos need imageio-ffmpeg: pip install "rmp-envs[video]" (or write GIFs: --format gif)'
)


@dataclass(frozen=True)
class Panel:
    """One policy of a video.

    Attributes:
        label: Shown on the panel (the method / row name).
        policy: The policy (a torch module the rollout engine accepts).
        source: Where it came from (a file, or ``"built"``).
    """

    label: str
    policy: Any
    source: str


# --------------------------------------------------------------------------------------------------
# panels


def control_period(env_id: str) -> float:
    """The env's control period (s), from a freshly made env."""
    import gymnasium as gym

    import rmp_envs  # noqa: F401  (registers the envs)

    env = gym.make(env_id)
    try:
        u = env.unwrapped
        return float(getattr(u, "dt", getattr(u, "control_period", 0.0)))
    finally:
        env.close()


def record_panels(
    panels: Sequence[Panel], env_id: str, episodes: Mapping[str, np.ndarray], max_steps: int = 0
) -> list:
    """One :class:`rmp_envs.rollout.Rollout` per panel on ``episodes`` (the rollout engine, actions
    clipped to the action space as the evaluation does; ``max_steps`` 0: the env's horizon)."""
    import torch

    from rmp_envs.rollout import rollout

    with torch.no_grad():
        return [
            rollout(p.policy, env_id, episodes, max_steps=max_steps, action_bounds="clip")
            for p in panels
        ]


def frame_schedule(
    lengths: Sequence[int], dt: float, fps: float, speed: float = 1.0, hold_seconds: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Which recorded state each panel shows in each frame.

    Args:
        lengths: ``(P,)`` steps taken by each panel's episode.
        dt: Control period (s).
        fps: Video frames per second.
        speed: Simulated seconds per video second.
        hold_seconds: Extra video seconds on the final frame.

    Returns:
        ``times (F,)`` simulated seconds of each frame and ``index (F, P)`` state indices (clamped
        to each panel's length: a finished panel stays on its last state), with
        ``F = ceil(T * fps / speed) + 1 + round(hold_seconds * fps)``, ``T = max(lengths) * dt``.
    """
    lengths = np.asarray(lengths, dtype=np.int64)
    total = float(lengths.max()) * dt
    n_play = math.ceil(total * fps / speed - 1e-9) + 1
    n = n_play + round(hold_seconds * fps)
    times = np.minimum(np.arange(n) * speed / fps, total)
    index = np.minimum(np.rint(times / dt).astype(np.int64)[:, None], lengths[None, :])
    return times, index


_GREEN, _RED, _GRAY = (30, 160, 60), (210, 30, 30), (110, 110, 110)


def outcome(r, i: int = 0) -> tuple[str, tuple[int, int, int]]:
    """``SUCCESS`` / ``COLLISION`` / ``TIMEOUT`` of episode ``i`` of a rollout, and its colour."""
    if bool(r.success[i]):
        return "SUCCESS", _GREEN
    if bool(r.collision[i]):
        return "COLLISION", _RED
    return "TIMEOUT", _GRAY


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):  # Pillow without FreeType: the fixed bitmap font
        return ImageFont.load_default()


def _label(img: np.ndarray, title: str, stamp: str, outcome: tuple[str, Any] | None) -> np.ndarray:
    """Draw the panel's title (top left), time stamp (bottom left) and outcome (top right)."""
    try:
        from PIL import Image, ImageDraw
    except ImportError as err:
        raise ImportError(_INSTALL) from err

    h = img.shape[0]
    font = _font(max(10, h // 22))
    pil = Image.fromarray(img)
    draw = ImageDraw.Draw(pil, "RGBA")
    pad = max(2, h // 80)
    for text, xy, anchor in ((title, (pad, pad), "la"), (stamp, (pad, h - pad), "ld")):
        box = draw.textbbox(xy, text, font=font, anchor=anchor)
        draw.rectangle((box[0] - pad, box[1] - pad, box[2] + pad, box[3] + pad), (0, 0, 0, 150))
        draw.text(xy, text, font=font, fill=(255, 255, 255), anchor=anchor)
    draw.line((img.shape[1] - 1, 0, img.shape[1] - 1, h - 1), fill=(190, 190, 190), width=1)
    if outcome is not None:
        text, color = outcome
        w = img.shape[1]
        box = draw.textbbox((w - pad, pad), text, font=font, anchor="ra")
        draw.rectangle((box[0] - pad, box[1] - pad, box[2] + pad, box[3] + pad), (*color, 230))
        draw.text((w - pad, pad), text, font=font, fill=(255, 255, 255), anchor="ra")
        border = max(2, h // 90)
        draw.rectangle((0, 0, w - 1, h - 1), outline=color, width=border)
    return np.asarray(pil)


def _trail(renderer, r, t: int) -> np.ndarray:
    source = getattr(renderer, "trail_source", "q")
    pts = r.q[0] if source == "q" else r.extras[source][0]
    return pts[: t + 1]


def compose_frames(
    renderer,
    labels: Sequence[str],
    rollouts: Sequence,
    times: np.ndarray,
    index: np.ndarray,
    *,
    annotate: bool = True,
) -> np.ndarray:
    """The video's frames: panels side by side, left to right in ``labels`` order.

    Args:
        renderer: The task's frame renderer (:func:`rmp_envs.frames.frame_renderer`).
        labels: ``(P,)`` panel titles.
        rollouts: ``(P,)`` single-episode rollouts.
        times, index: :func:`frame_schedule`.
        annotate: Draw titles, time stamps and outcomes (``False``: the renderer's frames only).

    Returns:
        ``(F, H, P * W, 3)`` uint8.
    """
    frames = []
    cache: dict[tuple[int, int], np.ndarray] = {}
    for f in range(len(times)):
        row = []
        for p, r in enumerate(rollouts):
            t = int(index[f, p])
            length = int(r.length[0])
            done = t >= length
            key = (p, t)
            if key not in cache:  # a frozen panel is drawn once
                cache = {k: v for k, v in cache.items() if k[0] != p}
                cache[key] = renderer.frame(r.q[0, t], trail=_trail(renderer, r, t))
            img = cache[key]
            if annotate:
                stamp = f"t = {t * r.dt:5.2f} s"
                img = _label(img, labels[p], stamp, outcome(r) if done else None)
            row.append(img)
        frames.append(np.concatenate(row, axis=1))
    return np.stack(frames)


# --------------------------------------------------------------------------------------------------
# writing


def _gif_images(frames: np.ndarray) -> list:
    """The frames as palette images with ONE 256-colour palette (median cut over up to 9 frames,
    the last included) and no dithering: per-frame palettes and dither noise change every pixel
    of every frame, which GIF's frame differencing cannot compress (15-20 % larger files)."""
    from PIL import Image

    picks = sorted({*range(0, len(frames), max(1, len(frames) // 8)), len(frames) - 1})
    sample = Image.fromarray(np.concatenate([frames[i] for i in picks], axis=0))
    palette = sample.quantize(256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    return [Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]


def write_video(path: str | os.PathLike, frames: np.ndarray, fps: float) -> Path:
    """Write ``frames (F, H, W, 3)`` uint8 atomically as GIF (Pillow, one palette; identical
    consecutive frames are merged into one longer frame) or MP4 (imageio-ffmpeg, H.264), chosen by
    the suffix of ``path``.

    Raises:
        ValueError: another suffix, or frames that are not ``(F, H, W, 3)`` uint8.
        ImportError: the ``video`` extra is missing (the message names it).
    """
    from benchmarks.io import atomic_write

    path = Path(path)
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or not len(frames):
        raise ValueError(f"frames must be (F, H, W, 3) uint8 with F >= 1, got {frames.shape}")
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ValueError(f"{path}: video format {suffix!r} is not supported; use .gif or .mp4")
    try:
        import imageio.v3 as iio
        import PIL  # noqa: F401  (GIF frames, labels)
    except ImportError as err:
        raise ImportError(_INSTALL) from err
    if suffix == ".gif":

        def write(tmp: str) -> None:
            images = _gif_images(frames)
            images[0].save(
                tmp,
                format="GIF",
                save_all=True,
                append_images=images[1:],
                duration=1000.0 / fps,
                loop=0,
            )

    else:
        try:
            import imageio_ffmpeg  # noqa: F401  (the FFMPEG plugin's binary)
        except ImportError as err:
            raise ImportError(_INSTALL_MP4) from err
        if frames.shape[1] % 2 or frames.shape[2] % 2:
            raise ValueError(f"MP4 frames need even height and width, got {frames.shape[1:3]}")

        def write(tmp: str) -> None:
            iio.imwrite(
                tmp,
                frames,
                extension=".mp4",
                plugin="FFMPEG",
                fps=fps,
                codec="libx264",
                quality=7,
                macro_block_size=2,
                ffmpeg_log_level="error",
                output_params=["-f", "mp4"],  # the temporary file's name has no .mp4 suffix
            )

    return atomic_write(path, write)
