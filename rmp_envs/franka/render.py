"""Frames of the Franka obstacle task from joint configurations (MuJoCo's offscreen renderer).

:class:`FrankaFrameRenderer` draws ONE task (goal, cylinders) at any configuration ``q``: it sets
``qpos`` on its own ``MjData``, calls ``mj_forward`` and renders the scene from the fixed camera
:func:`default_camera` (which shows the arm, the cylinders and the goal marker). A frame depends on
``q`` (and the optional trail) only, never on what was rendered before, so a recorded trajectory
renders exactly as the env would show it. :meth:`FrankaObstacleEnv.render
<rmp_envs.franka.env.FrankaObstacleEnv.render>` uses the same camera and scene options.

Headless machines need an offscreen OpenGL context: ``MUJOCO_GL=egl`` (GPU or Mesa) or
``MUJOCO_GL=osmesa``. Shadows and reflections are off (:func:`configure_scene`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import mujoco
import numpy as np

from rmp_envs.franka import model as franka_model

__all__ = ["CAMERA", "FrankaFrameRenderer", "configure_scene", "default_camera"]

CAMERA = {"lookat": (0.35, 0.1, 0.3), "distance": 1.8, "azimuth": 120.0, "elevation": -30.0}
"""The fixed free camera of the task: the arm from its side, the cylinders of the ``train`` and
``test`` layouts and the goal region behind them in view."""

TRAIL_RGBA = (0.15, 0.45, 0.95, 0.9)
"""Colour of the end-effector trail spheres."""

TRAIL_RADIUS = 0.006
"""Radius (m) of one end-effector trail sphere."""


def default_camera() -> mujoco.MjvCamera:
    """A fresh free camera set to :data:`CAMERA`."""
    cam = mujoco.MjvCamera()
    cam.lookat[:] = CAMERA["lookat"]
    cam.distance = CAMERA["distance"]
    cam.azimuth = CAMERA["azimuth"]
    cam.elevation = CAMERA["elevation"]
    return cam


def configure_scene(scene: mujoco.MjvScene) -> None:
    """The scene options of every Franka frame: no shadows, no floor reflection (with Mesa's
    software rasteriser they cost 10x and 2x the frame; the picture is also easier to read)."""
    scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
    scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0


class FrankaFrameRenderer:
    """Renders configurations of one Franka task.

    Args:
        goal: ``(3,)`` goal position (m), drawn as the model's green ``goal`` site.
        obstacles: ``(K, 4)`` cylinders ``(x, y, radius, height)`` (m), ``K`` in 1..3.
        width, height: Frame size in pixels (at most the model's offscreen buffer, 640 x 480).
        goal_radius: Radius (m) of the goal marker (the model's ``goal`` site, 0.025 m in the env's
            frames); ``None`` keeps the model's.

    Raises:
        ValueError: bad obstacle or goal arrays, or a frame larger than the offscreen buffer.
    """

    trail_source = "ee"
    """The :class:`rmp_envs.rollout.Rollout` ``extras`` key whose points form the trail."""

    def __init__(
        self,
        goal: np.ndarray,
        obstacles: np.ndarray,
        *,
        width: int = 320,
        height: int = 320,
        goal_radius: float | None = 0.035,
    ):
        obstacles = np.asarray(obstacles, dtype=np.float64)
        goal = np.asarray(goal, dtype=np.float64)
        if obstacles.ndim != 2 or obstacles.shape[1] != 4 or not 1 <= len(obstacles) <= 3:
            raise ValueError(
                f"obstacles must have shape (K, 4) with K in 1..3 (x, y, radius, height), got "
                f"shape {obstacles.shape}"
            )
        if goal.shape != (3,):
            raise ValueError(f"goal must have shape (3,), got {goal.shape}")
        if not (np.isfinite(obstacles).all() and np.isfinite(goal).all()):
            raise ValueError("goal and obstacles must be finite")
        self.model = franka_model.get_model(len(obstacles))
        m = self.model
        if not (
            0 < int(width) <= m.vis.global_.offwidth and 0 < int(height) <= m.vis.global_.offheight
        ):
            raise ValueError(
                f"frame size {width}x{height} px must be positive and at most the offscreen buffer "
                f"{m.vis.global_.offwidth}x{m.vis.global_.offheight} px; choose a smaller size"
            )
        franka_model.set_obstacles(m, obstacles)
        franka_model.set_goal(m, goal)
        if goal_radius is not None:
            if not (math.isfinite(goal_radius) and goal_radius > 0):
                raise ValueError(f"goal_radius must be > 0 m or None, got {goal_radius!r}")
            m.site_size[m.site("goal").id, 0] = float(goal_radius)
        self.data = mujoco.MjData(m)
        self._qpos_adr = np.array(
            [m.jnt_qposadr[m.joint(n).id] for n in franka_model.ARM_JOINT_NAMES], dtype=np.int64
        )
        self.width, self.height = int(width), int(height)
        self._renderer: mujoco.Renderer | None = None
        self._camera = default_camera()

    def frame(self, q: np.ndarray, trail: Sequence[Sequence[float]] | np.ndarray | None = None):
        """The ``(height, width, 3)`` uint8 frame of configuration ``q`` ``(7,)`` (rad).

        Args:
            q: Joint angles.
            trail: ``(k, 3)`` world points (m) drawn as small blue spheres (the end-effector path
                so far); ``None`` or empty: no trail.
        """
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (7,) or not np.isfinite(q).all():
            raise ValueError(f"q must be 7 finite joint angles (rad), got {q.tolist()}")
        if self._renderer is None:
            try:
                self._renderer = mujoco.Renderer(self.model, self.height, self.width)
            except Exception as err:  # mujoco.FatalError / RuntimeError of its GL loader
                from rmp_envs.frames import RenderError

                raise RenderError(
                    f"MuJoCo could not create an OpenGL context ({' '.join(str(err).split())}); "
                    "on a machine without a display set MUJOCO_GL=egl (GPU or Mesa EGL) or "
                    "MUJOCO_GL=osmesa"
                ) from err
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self._qpos_adr] = q
        mujoco.mj_forward(self.model, self.data)
        r = self._renderer
        r.update_scene(self.data, camera=self._camera)
        configure_scene(r.scene)
        if trail is not None:
            _add_spheres(r.scene, np.asarray(trail, dtype=np.float64).reshape(-1, 3))
        return r.render().copy()

    def close(self) -> None:
        """Free the OpenGL context (a later :meth:`frame` makes a new one)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> FrankaFrameRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _add_spheres(scene: mujoco.MjvScene, points: np.ndarray) -> None:
    """Append one sphere per point to the scene (as many as its geom buffer still holds)."""
    eye = np.eye(3).ravel()
    size = np.array([TRAIL_RADIUS, 0.0, 0.0])
    rgba = np.array(TRAIL_RGBA, dtype=np.float32)
    free = scene.maxgeom - scene.ngeom
    if len(points) > free:  # keep the newest points: the path near the arm matters most
        points = points[len(points) - free :]
    for p in points:
        mujoco.mjv_initGeom(
            scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE, size, p, eye, rgba
        )
        scene.ngeom += 1
