"""Numpy-only 2-D rasteriser for the point-robot environments.

No OpenGL, no pygame: every primitive is drawn into an ``(H, W, 3)`` ``uint8`` array with
vectorised numpy. Primitives take *world* coordinates (metres) through a :class:`Viewport`, which
maps the square ``[-half_extent, half_extent]^2`` onto the image with ``+y`` pointing up.

Everything clips silently at the image border (drawing partly or wholly outside is not an error).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

Color = tuple[int, int, int]

WHITE: Color = (255, 255, 255)
BLACK: Color = (0, 0, 0)
GRAY: Color = (150, 150, 150)
ORANGE: Color = (255, 140, 0)
TRAIL: Color = (40, 120, 220)
OBSTACLE_COLORS: tuple[Color, ...] = ((220, 40, 40), (40, 70, 220), (40, 160, 60), (160, 60, 200))


@dataclass(frozen=True)
class Viewport:
    """Maps world coordinates (m) to pixel coordinates.

    Args:
        width: Image width in pixels.
        height: Image height in pixels.
        half_extent: Half-width (m) of the square world window centred at the origin.
    """

    width: int = 400
    height: int = 400
    half_extent: float = 5.5

    def __post_init__(self) -> None:
        if int(self.width) < 1 or int(self.height) < 1:
            raise ValueError(
                f"viewport size must be positive, got width={self.width}, height={self.height}"
            )
        if not (np.isfinite(self.half_extent) and self.half_extent > 0):
            raise ValueError(f"half_extent must be a positive finite float, got {self.half_extent}")

    @property
    def scale(self) -> tuple[float, float]:
        """Pixels per metre along (x, y)."""
        return (
            self.width / (2.0 * self.half_extent),
            self.height / (2.0 * self.half_extent),
        )

    def to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """World points ``(..., 2)`` (m) to continuous pixel coordinates ``(..., 2)`` as (col, row)."""
        xy = np.asarray(xy, dtype=np.float64)
        sx, sy = self.scale
        col = (xy[..., 0] + self.half_extent) * sx
        row = (self.half_extent - xy[..., 1]) * sy
        return np.stack([col, row], axis=-1)

    def blank(self, color: Color = WHITE) -> np.ndarray:
        """A fresh ``(height, width, 3)`` uint8 canvas filled with ``color``."""
        img = np.empty((self.height, self.width, 3), dtype=np.uint8)
        img[...] = np.asarray(color, dtype=np.uint8)
        return img


def _pixel_centres(lo: float, hi: float, n: int) -> tuple[int, int]:
    """Integer index range [i0, i1) of pixels whose centres may lie in [lo, hi], clipped to [0, n)."""
    i0 = max(int(np.floor(lo)), 0)
    i1 = min(int(np.ceil(hi)) + 1, n)
    return i0, i1


def fill_circle(
    img: np.ndarray, view: Viewport, center: np.ndarray, radius: float, color: Color
) -> np.ndarray:
    """Fill the disc of ``radius`` (m) around ``center`` (2,) (m). Modifies and returns ``img``.

    A pixel is painted when its centre lies inside the disc; a disc smaller than one pixel still
    paints the pixel containing its centre, so tiny markers stay visible.
    """
    h, w = img.shape[:2]
    c = view.to_pixel(center)
    sx, sy = view.scale
    rx, ry = radius * sx, radius * sy
    c0, c1 = _pixel_centres(c[0] - rx - 0.5, c[0] + rx - 0.5, w)
    r0, r1 = _pixel_centres(c[1] - ry - 0.5, c[1] + ry - 0.5, h)
    if c0 < c1 and r0 < r1:
        cols = np.arange(c0, c1) + 0.5
        rows = np.arange(r0, r1) + 0.5
        dx = (cols[None, :] - c[0]) / max(rx, 1e-12)
        dy = (rows[:, None] - c[1]) / max(ry, 1e-12)
        mask = dx**2 + dy**2 <= 1.0
        img[r0:r1, c0:c1][mask] = color
    ci, ri = int(np.floor(c[0])), int(np.floor(c[1]))
    if 0 <= ci < w and 0 <= ri < h:
        img[ri, ci] = color
    return img


def fill_square(
    img: np.ndarray, view: Viewport, center: np.ndarray, half_side: float, color: Color
) -> np.ndarray:
    """Fill the axis-aligned square of half side ``half_side`` (m) around ``center`` (2,) (m)."""
    h, w = img.shape[:2]
    c = view.to_pixel(center)
    sx, sy = view.scale
    c0, c1 = _pixel_centres(c[0] - half_side * sx - 0.5, c[0] + half_side * sx - 0.5, w)
    r0, r1 = _pixel_centres(c[1] - half_side * sy - 0.5, c[1] + half_side * sy - 0.5, h)
    if c0 < c1 and r0 < r1:
        img[r0:r1, c0:c1] = color
    return img


def polyline(
    img: np.ndarray, view: Viewport, points: np.ndarray, color: Color, thickness: int = 2
) -> np.ndarray:
    """Draw the open polyline through ``points`` (N, 2) (m) with a square pen of ``thickness`` px.

    Each segment is sampled at sub-pixel spacing and every sample stamps a ``thickness`` x
    ``thickness`` block, so the line is gap-free. ``N < 1`` draws nothing; ``N == 1`` a dot.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if pts.shape[0] == 0:
        return img
    h, w = img.shape[:2]
    px = view.to_pixel(pts)
    if px.shape[0] == 1:
        samples = px
    else:
        seg = px[1:] - px[:-1]
        n = np.maximum(np.ceil(np.abs(seg).max(axis=1) * 2.0).astype(np.int64), 1)
        idx = np.repeat(np.arange(seg.shape[0]), n)
        starts = np.cumsum(n) - n
        t = (np.arange(n.sum()) - np.repeat(starts, n)) / np.repeat(n, n)
        samples = np.concatenate([px[idx] + t[:, None] * seg[idx], px[-1:]], axis=0)
    k = max(int(thickness), 1)
    offs = np.arange(k) - (k - 1) // 2
    base = np.floor(samples).astype(np.int64)
    cols = (base[:, 0:1] + offs[None, :])[:, :, None].repeat(k, axis=2)
    rows = (base[:, 1:2] + offs[None, :])[:, None, :].repeat(k, axis=1)
    cols, rows = cols.ravel(), rows.ravel()
    keep = (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
    img[rows[keep], cols[keep]] = color
    return img


def draw_scene(
    view: Viewport,
    goal: np.ndarray,
    obstacles: np.ndarray,
    q: np.ndarray,
    trail: np.ndarray | None = None,
) -> np.ndarray:
    """A fresh frame of a 2-D task: what :meth:`rmp_envs.point2d.Point2DEnv.render` shows.

    Args:
        view: The viewport.
        goal: ``(2,)`` goal position (m), an orange square.
        obstacles: ``(K, 3)`` discs ``(cx, cy, r)`` (m), filled with :data:`OBSTACLE_COLORS`.
        q: ``(2,)`` robot position (m), a black dot.
        trail: ``(k, 2)`` past positions (m), a blue polyline; ``None``: none.

    Returns:
        ``(view.height, view.width, 3)`` uint8.
    """
    img = view.blank()
    for i, (cx, cy, r) in enumerate(np.asarray(obstacles, dtype=np.float64).reshape(-1, 3)):
        color = OBSTACLE_COLORS[i % len(OBSTACLE_COLORS)]
        fill_circle(img, view, np.array([cx, cy]), float(r), color)
    fill_square(img, view, np.asarray(goal, dtype=np.float64), 0.15, ORANGE)
    if trail is not None:
        polyline(img, view, np.asarray(trail, dtype=np.float64).reshape(-1, 2), TRAIL, thickness=2)
    fill_circle(img, view, np.asarray(q, dtype=np.float64), 0.08, BLACK)
    return img


class PlaneFrameRenderer:
    """Frames of one 2-D point-robot task at any position (numpy only, no OpenGL).

    Args:
        goal: ``(2,)`` goal (m).
        obstacles: ``(K, 3)`` discs ``(cx, cy, r)`` (m).
        width, height: Frame size in pixels; the square ``[-half_extent, half_extent]^2`` is shown.
        half_extent: Half-width (m) of the world window (5.5: the envs' arena of 5 m plus 10 %).

    Raises:
        ValueError: bad goal or obstacle shapes, non-finite values, a bad viewport.
    """

    trail_source = "q"
    """The trail is the robot's own past positions (:class:`rmp_envs.rollout.Rollout` ``q``)."""

    def __init__(
        self,
        goal: np.ndarray,
        obstacles: np.ndarray,
        *,
        width: int = 320,
        height: int = 320,
        half_extent: float = 5.5,
    ):
        goal = np.asarray(goal, dtype=np.float64)
        obstacles = np.asarray(obstacles, dtype=np.float64)
        if goal.shape != (2,) or obstacles.ndim != 2 or obstacles.shape[1] != 3:
            raise ValueError(
                f"goal must have shape (2,) and obstacles (K, 3), got {goal.shape} and "
                f"{obstacles.shape}"
            )
        if not (np.isfinite(goal).all() and np.isfinite(obstacles).all()):
            raise ValueError("goal and obstacles must be finite")
        self.goal, self.obstacles = goal, obstacles
        self.view = Viewport(int(width), int(height), float(half_extent))

    def frame(self, q: np.ndarray, trail: np.ndarray | None = None) -> np.ndarray:
        """The ``(height, width, 3)`` uint8 frame with the robot at ``q`` ``(2,)`` and its ``trail``."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (2,) or not np.isfinite(q).all():
            raise ValueError(f"q must be a finite (2,) position (m), got {q.tolist()}")
        return draw_scene(self.view, self.goal, self.obstacles, q, trail)

    def close(self) -> None:
        """Nothing to free (the same interface as the MuJoCo renderer)."""

    def __enter__(self) -> PlaneFrameRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
