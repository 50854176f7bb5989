"""Frames of recorded states: one renderer per registered env (``rmp_envs.FRAME_RENDERERS``).

A frame renderer draws one task (goal, obstacles) at any configuration, independent of what it drew
before, so trajectories recorded by the rollout engine (:func:`rmp_envs.rollout.rollout`) become
pictures without stepping an env again::

    with frame_renderer(env_id, goal, obstacles, width=320, height=320) as r:
        img = r.frame(q, trail=points)          # (320, 320, 3) uint8

Every renderer has ``frame(q, trail=None)``, ``close()``, context-manager support and
``trail_source``: ``"q"`` (the trail is the recorded positions) or the ``Rollout.extras`` key of
the trail points (FrankaObstacle: ``"ee"``, the end effector). Outside code registers its env's
renderer with :func:`register_frame_renderer`.
"""

from __future__ import annotations

import importlib
from typing import Any

import numpy as np

__all__ = ["RenderError", "frame_renderer", "register_frame_renderer"]

_RENDERERS: dict[str, Any] = {}


class RenderError(RuntimeError):
    """A frame cannot be drawn on this machine (no OpenGL context); the message says what to set."""


def register_frame_renderer(env_id: str, renderer: Any) -> None:
    """Register the frame renderer of ``env_id``: a class (or ``"module:Class"``) called as
    ``renderer(goal, obstacles, width=, height=)``."""
    _RENDERERS[env_id] = renderer


def frame_renderer(
    env_id: str, goal: np.ndarray, obstacles: np.ndarray, *, width: int = 320, height: int = 320
):
    """The frame renderer of ``env_id`` for one task.

    Raises:
        ValueError: no renderer is registered for ``env_id`` (the message lists those that are).
    """
    from rmp_envs import FRAME_RENDERERS

    cls = _RENDERERS.get(env_id) or FRAME_RENDERERS.get(env_id)
    if cls is None:
        known = sorted({*FRAME_RENDERERS, *_RENDERERS})
        raise ValueError(
            f"no frame renderer is registered for {env_id!r} (registered: {known}); register "
            "one with rmp_envs.frames.register_frame_renderer(env_id, cls)"
        )
    if isinstance(cls, str):
        mod, _, name = cls.partition(":")
        cls = getattr(importlib.import_module(mod), name)
        _RENDERERS[env_id] = cls
    return cls(goal, obstacles, width=width, height=height)
