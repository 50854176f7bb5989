"""The vector-env protocol shared by the package's native batched envs.

:class:`BatchedVectorEnv` implements what gymnasium 1.x asks of a :class:`gymnasium.vector.VectorEnv`
once: per-env seeding (``reset(seed=s)`` seeds env ``i`` with ``s + i``, as ``SyncVectorEnv`` does, so
env ``i`` replays ``gym.make(id).reset(seed=s + i)``), per-env reset options (each option an array
with a leading ``num_envs`` axis), ``options["reset_mask"]``, truncation at ``max_episode_steps``
and the three :class:`~gymnasium.vector.AutoresetMode` semantics, the per-key ``_key`` info masks and
``render`` as a grid of env frames. A subclass supplies the env itself through four hooks:
``_reset_env`` (one env's task and initial state), ``_step_envs`` (the batched transition of the
active envs), ``_observe`` (the batched observation) and ``_frame`` (one env's picture).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

__all__ = ["BatchedVectorEnv", "parse_autoreset_mode"]


def parse_autoreset_mode(mode: AutoresetMode | str) -> AutoresetMode:
    """``AutoresetMode`` from itself, its value (``"NextStep"``) or its name (``"next_step"``)."""
    if isinstance(mode, AutoresetMode):
        return mode
    for m in AutoresetMode:
        if mode in (m.value, m.name, m.name.lower()):
            return m
    raise ValueError(
        f"autoreset_mode must be a gymnasium.vector.AutoresetMode or one of "
        f"{[m.value for m in AutoresetMode]}, got {mode!r}"
    )


class BatchedVectorEnv(VectorEnv):
    """Base of the native vector envs: the gymnasium protocol around a subclass's batched step.

    Autoreset (``metadata["autoreset_mode"]``, chosen by the ``autoreset_mode`` argument):

    * ``NEXT_STEP`` (default, gymnasium's default): the step that ends an episode returns its last
      observation; the next ``step`` resets that env (from its own generator, no options), ignores
      its action and returns the reset observation with reward 0 and
      ``terminated = truncated = False``.
    * ``SAME_STEP``: an env that ends is reset in the same ``step``; the returned observation and
      info rows are the reset ones, the last observation and info of the ended episode are in
      ``info["final_obs"]`` (an object array of per-env observation dicts, ``None`` elsewhere) and
      ``info["final_info"]`` (a dict of arrays), with masks ``info["_final_obs"]``,
      ``info["_final_info"]``.
    * ``DISABLED``: nothing resets itself; an ended env is no longer stepped (it holds its last
      state, reward 0, and repeats its ``terminated`` / ``truncated``) until
      ``reset(options={"reset_mask": mask})`` resets the envs of the boolean ``(num_envs,)`` mask.

    ``info`` holds every key of the single env's info as an ``(num_envs,)`` array with its mask
    ``_key`` (all true: every env reports every key, at reset and at every step).
    """

    metadata: ClassVar[dict[str, Any]] = {"autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int,
        single_env: Any,
        *,
        max_episode_steps: int,
        autoreset_mode: AutoresetMode | str,
        render_mode: str | None,
        render_envs: int,
    ) -> None:
        if (
            isinstance(num_envs, bool)
            or not isinstance(num_envs, (int, np.integer))
            or num_envs < 1
        ):
            raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
        if (
            isinstance(max_episode_steps, bool)
            or not isinstance(max_episode_steps, (int, np.integer))
            or max_episode_steps < 1
        ):
            raise ValueError(f"max_episode_steps must be an int >= 1, got {max_episode_steps!r}")
        if (
            isinstance(render_envs, bool)
            or not isinstance(render_envs, (int, np.integer))
            or render_envs < 1
        ):
            raise ValueError(f"render_envs must be an int >= 1, got {render_envs!r}")
        self.num_envs = int(num_envs)
        self.max_episode_steps = int(max_episode_steps)
        self.autoreset_mode = parse_autoreset_mode(autoreset_mode)
        self.metadata = {
            **single_env.metadata,
            **type(self).metadata,
            "autoreset_mode": self.autoreset_mode,
        }
        self.render_mode = render_mode
        self.render_envs = int(render_envs)
        self.single_observation_space = single_env.observation_space
        self.single_action_space = single_env.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        n = self.num_envs
        self._rngs: list[np.random.Generator | None] = [None] * n
        self._steps = np.zeros(n, dtype=np.int64)
        self._needs_reset = np.zeros(n, dtype=bool)  # NEXT_STEP: reset at the next step
        self._ended = np.zeros(n, dtype=bool)  # DISABLED: frozen until a masked reset
        self._last_term = np.zeros(n, dtype=bool)
        self._last_trunc = np.zeros(n, dtype=bool)
        self._was_reset = False

    # -- hooks of the subclass -------------------------------------------------------------------
    def _reset_env(
        self, i: int, rng: np.random.Generator, options: dict[str, Any]
    ) -> dict[str, Any]:
        """Reset env ``i`` (its task from ``options``, the rest drawn from ``rng``); its info."""
        raise NotImplementedError

    def _step_envs(
        self, actions: np.ndarray, active: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """Step the ``active`` envs ``(N,)`` with their rows of the checked ``actions``.

        Returns ``(reward (N,), terminated (N,), info)``; rows of inactive envs are not stepped:
        reward 0, not terminated, info of their current state.
        """
        raise NotImplementedError

    def _observe(self) -> dict[str, np.ndarray]:
        """The batched observation (fresh arrays, leading ``num_envs``)."""
        raise NotImplementedError

    def _check_actions(self, actions: Any) -> np.ndarray:
        """The checked ``(N, action_dim)`` float64 actions (ValueError otherwise)."""
        raise NotImplementedError

    def _frame(self, i: int) -> np.ndarray:
        """The ``(H, W, 3)`` uint8 frame of env ``i``."""
        raise NotImplementedError

    # -- the protocol ----------------------------------------------------------------------------
    def _seeds(self, seed: int | list[int | None] | None) -> list[int | None]:
        n = self.num_envs
        if seed is None:
            return [None] * n
        if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            return [int(seed) + i for i in range(n)]
        seeds = list(seed)
        if len(seeds) != n:
            raise ValueError(
                f"seed must be None, an int (env i gets seed + i) or a list of num_envs={n} seeds, "
                f"got a list of length {len(seeds)}"
            )
        return seeds

    def _split_options(
        self, options: dict[str, Any] | None
    ) -> tuple[np.ndarray, list[dict[str, Any]]]:
        """``(reset_mask (N,), per-env option dicts)`` of vector ``options``."""
        n = self.num_envs
        if options is None:
            options = {}
        if not isinstance(options, dict):
            raise ValueError(
                "options must be a dict of per-env arrays (leading dimension num_envs) or None, "
                f"got {type(options).__name__}"
            )
        options = dict(options)
        mask = options.pop("reset_mask", None)
        if mask is None:
            mask = np.ones(n, dtype=bool)
        else:
            mask = np.asarray(mask)
            if mask.shape != (n,) or mask.dtype != np.bool_:
                raise ValueError(
                    f"options['reset_mask'] must be a bool array of shape ({n},), got dtype "
                    f"{mask.dtype} and shape {mask.shape}"
                )
            if not mask.any():
                raise ValueError("options['reset_mask'] must select at least one env")
        rows: dict[str, Any] = {}
        for key, value in options.items():
            if value is None:
                continue
            arr = np.asarray(value)
            if arr.ndim == 0 or arr.shape[0] != n:
                raise ValueError(
                    f"options[{key!r}] must have a leading dimension num_envs={n} (one value per "
                    f"env, row i for env i), got shape {arr.shape}"
                )
            rows[key] = arr
        per_env = [{k: v[i] for k, v in rows.items()} for i in range(n)]
        return mask, per_env

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Reset the envs (all, or those of ``options["reset_mask"]``); see the class docstring.

        Args:
            seed: ``None``, an int (env ``i`` is seeded with ``seed + i``) or one seed per env.
            options: The single env's reset options, each an array whose row ``i`` is env
                ``i``'s (``None``: sampled), and optionally ``reset_mask`` ``(num_envs,)`` bool.
        """
        seeds = self._seeds(seed)
        mask, per_env = self._split_options(options)
        if not self._was_reset and not mask.all():
            raise ValueError("the first reset must reset every env: omit options['reset_mask']")
        infos = {
            int(i): self._reset_one(int(i), seeds[i], per_env[i]) for i in np.flatnonzero(mask)
        }
        self._was_reset = True
        info = self._current_info()
        self._write_rows(info, infos)
        return self._observe(), self._with_masks(info)

    def _reset_one(self, i: int, seed: int | None, options: dict[str, Any]) -> dict[str, Any]:
        if seed is not None or self._rngs[i] is None:
            self._rngs[i], _ = seeding.np_random(seed)
        info = self._reset_env(i, self._rngs[i], options)
        self._steps[i] = 0
        self._needs_reset[i] = self._ended[i] = False
        self._last_term[i] = self._last_trunc[i] = False
        return info

    def step(
        self, actions: Any
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every env with its row of ``actions`` ``(num_envs, action_dim)``; autoreset as the
        class docstring says."""
        if not self._was_reset:
            raise RuntimeError("call reset() before step()")
        a = self._check_actions(actions)
        mode = self.autoreset_mode
        if mode == AutoresetMode.NEXT_STEP:
            active = ~self._needs_reset
        elif mode == AutoresetMode.DISABLED:
            active = ~self._ended
        else:
            active = np.ones(self.num_envs, dtype=bool)
        reward, terminated, info = self._step_envs(a, active)
        reward = np.where(active, reward, 0.0)
        self._steps[active] += 1
        terminated = terminated & active
        truncated = (self._steps >= self.max_episode_steps) & active
        done = terminated | truncated
        infos: dict[int, dict[str, Any]] = {}
        extra: dict[str, Any] = {}
        if mode == AutoresetMode.NEXT_STEP:
            for i in np.flatnonzero(self._needs_reset):
                infos[int(i)] = self._reset_one(int(i), None, {})
            self._needs_reset = done
        elif mode == AutoresetMode.SAME_STEP:
            if done.any():
                obs = self._observe()
                final_obs = np.full(self.num_envs, None, dtype=object)
                for i in np.flatnonzero(done):
                    final_obs[i] = {k: v[i] for k, v in obs.items()}
                final_info = {k: v.copy() for k, v in info.items()}
                for k in info:
                    final_info[f"_{k}"] = done.copy()
                extra = {
                    "final_obs": final_obs,
                    "_final_obs": done.copy(),
                    "final_info": final_info,
                    "_final_info": done.copy(),
                }
                for i in np.flatnonzero(done):
                    infos[int(i)] = self._reset_one(int(i), None, {})
        else:
            frozen = self._ended
            terminated = np.where(frozen, self._last_term, terminated)
            truncated = np.where(frozen, self._last_trunc, truncated)
            self._last_term, self._last_trunc = terminated.copy(), truncated.copy()
            self._ended = frozen | done
        self._write_rows(info, infos)
        info = self._with_masks(info)
        info.update(extra)
        return self._observe(), reward, terminated, truncated, info

    def _current_info(self) -> dict[str, np.ndarray]:
        """Info arrays of the current states: the inactive rows of a zero-action step."""
        _, _, info = self._step_envs(
            np.zeros(self.action_space.shape), np.zeros(self.num_envs, dtype=bool)
        )
        return info

    @staticmethod
    def _write_rows(info: dict[str, np.ndarray], rows: dict[int, dict[str, Any]]) -> None:
        for i, row in rows.items():
            for k, v in row.items():
                info[k][i] = v

    def _with_masks(self, info: dict[str, np.ndarray]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        every = np.ones(self.num_envs, dtype=bool)
        for k, v in info.items():
            out[k] = v
            out[f"_{k}"] = every.copy()
        return out

    def render(self) -> np.ndarray | None:
        """``rgb_array``: the frames of the first ``render_envs`` envs tiled row-major in a grid of
        ``ceil(sqrt(n))`` columns (unused cells black), uint8; ``None`` without a render mode."""
        if self.render_mode != "rgb_array":
            return None
        if not self._was_reset:
            raise RuntimeError("call reset() before render()")
        n = min(self.num_envs, self.render_envs)
        frames = [self._frame(i) for i in range(n)]
        cols = math.ceil(math.sqrt(n))
        rows = math.ceil(n / cols)
        h, w, c = frames[0].shape
        grid = np.zeros((rows * h, cols * w, c), dtype=np.uint8)
        for i, f in enumerate(frames):
            r, col = divmod(i, cols)
            grid[r * h : (r + 1) * h, col * w : (col + 1) * w] = f
        return grid
