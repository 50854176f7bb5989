"""Gymnasium wrappers of the package.

:class:`TimeCost` is the reward that PPO fine-tuning (``rmp-bench finetune``) optimises.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym

__all__ = ["TimeCost"]


class TimeCost(gym.Wrapper):
    """Subtract a cost per second of episode time from the reward.

    ``reward' = reward - cost_per_second * dt`` on every step, with ``dt`` the control period of the
    wrapped env (``env.unwrapped.dt``, s). Observations, termination, truncation and ``info`` are
    passed through unchanged.

    Why: the envs' own reward ``(d_prev - d) - 10 * collision + 1 * is_success`` telescopes to
    ``d_0 - d_T (+ 1)``, the same total for every policy that reaches the goal without contact,
    however long it takes; a time cost makes the fastest collision-free path the best one.

    Args:
        env: The env to wrap; its unwrapped env must have a positive ``dt`` attribute.
        cost_per_second: The cost per second of episode time (>= 0, finite).

    Raises:
        ValueError: ``cost_per_second`` is negative or not finite, or the env has no positive ``dt``.
    """

    def __init__(self, env: gym.Env, cost_per_second: float):
        super().__init__(env)
        c = float(cost_per_second)
        if not (c >= 0.0 and c != float("inf")):
            raise ValueError(
                f"TimeCost: cost_per_second must be a finite number >= 0, got {cost_per_second!r}"
            )
        dt = getattr(env.unwrapped, "dt", None)
        if not isinstance(dt, (int, float)) or not dt > 0:
            raise ValueError(
                f"TimeCost: the env {env.unwrapped.__class__.__name__} has no positive control "
                f"period `dt` (got {dt!r}); give it a `dt` property in seconds"
            )
        self.cost_per_second = c
        self.step_cost = c * float(dt)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, float(reward) - self.step_cost, terminated, truncated, info
