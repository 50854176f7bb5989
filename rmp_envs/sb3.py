"""stable-baselines3 ``VecEnv`` over the package's native vector envs (needs the ``sb3`` extra).

SB3 (2.x) steps its own ``VecEnv`` API, not gymnasium's ``VectorEnv``: ``dones`` instead of
``terminated`` / ``truncated``, a list of per-env info dicts, the reset-in-the-same-step convention
with ``info["terminal_observation"]`` and ``info["TimeLimit.truncated"]``. :class:`SB3VecEnv`
translates a vector env in ``SAME_STEP`` autoreset mode into it, so ``PPO("MultiInputPolicy",
make_sb3_vec_env("rmp_envs/2d2level-v0", 64))`` collects 64 envs with one batched step; the
transitions equal SB3's ``DummyVecEnv`` over 64 ``gym.make`` envs (a test).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

__all__ = ["SB3VecEnv", "make_sb3_vec_env"]


def make_sb3_vec_env(
    env_id: str,
    n_envs: int,
    seed: int | None = None,
    cost_per_second: float = 0.0,
    **env_kwargs: Any,
) -> SB3VecEnv:
    """``SB3VecEnv`` of ``gym.make_vec(env_id, n_envs, vectorization_mode="vector_entry_point",
    autoreset_mode=SAME_STEP, **env_kwargs)``; ``seed`` seeds env ``i`` with ``seed + i`` (as SB3's
    ``make_vec_env``); ``cost_per_second`` as :class:`SB3VecEnv`'s."""
    import gymnasium as gym

    venv = gym.make_vec(
        env_id,
        num_envs=n_envs,
        vectorization_mode="vector_entry_point",
        autoreset_mode=AutoresetMode.SAME_STEP,
        **env_kwargs,
    )
    out = SB3VecEnv(venv, cost_per_second=cost_per_second)
    if seed is not None:
        out.seed(seed)
    return out


class SB3VecEnv(VecEnv):
    """An SB3 ``VecEnv`` of a gymnasium vector env with ``autoreset_mode=SAME_STEP``.

    Args:
        venv: A :class:`rmp_envs.vector.BatchedVectorEnv` (any gymnasium ``VectorEnv`` with
            SAME_STEP autoreset and per-key info arrays works).
        cost_per_second: :class:`rmp_envs.wrappers.TimeCost`'s reward: ``reward - cost_per_second
            * dt`` every step (``dt`` the vector env's control period), in float64 before SB3's
            float32 rewards, as ``TimeCost`` inside a ``DummyVecEnv`` computes it.

    Raises:
        ValueError: the vector env autoresets in another mode, or a bad ``cost_per_second``.
    """

    def __init__(self, venv: Any, cost_per_second: float = 0.0) -> None:
        mode = venv.metadata.get("autoreset_mode")
        if mode != AutoresetMode.SAME_STEP:
            raise ValueError(
                f"SB3VecEnv needs a vector env with autoreset_mode=SAME_STEP (SB3's convention), got "
                f"{mode}; make it with gym.make_vec(..., autoreset_mode=AutoresetMode.SAME_STEP)"
            )
        c = float(cost_per_second)
        if not (c >= 0.0 and c != float("inf")):
            raise ValueError(
                f"cost_per_second must be a finite number >= 0, got {cost_per_second!r}"
            )
        self.cost_per_second = c
        self.step_cost = c * float(venv.dt)
        self.venv = venv
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
        self._actions: np.ndarray | None = None

    # -- the VecEnv API --------------------------------------------------------------------------
    def reset(self) -> dict[str, np.ndarray]:
        """Reset every env with the seeds of :meth:`seed` and options of :meth:`set_options`."""
        seeds = list(self._seeds) if any(s is not None for s in self._seeds) else None
        obs, info = self.venv.reset(seed=seeds, options=self._stacked_options())
        self.reset_infos = self._rows(info)
        self._reset_seeds()
        self._reset_options()
        return obs

    def _stacked_options(self) -> dict[str, np.ndarray] | None:
        keys = {k for o in self._options for k in o}
        if not keys:
            return None
        missing = [i for i, o in enumerate(self._options) if set(o) != keys]
        if missing:
            raise ValueError(
                f"set_options must give every env the same keys {sorted(keys)}; envs {missing} "
                "differ (a vector env resets all envs with one array per key)"
            )
        return {k: np.stack([np.asarray(o[k]) for o in self._options]) for k in keys}

    @staticmethod
    def _keys(info: dict[str, Any]) -> list[str]:
        return [k for k in info if k[0] != "_" and k not in ("final_obs", "final_info")]

    def _rows(self, info: dict[str, Any]) -> list[dict[str, Any]]:
        """Per-env info dicts of Python scalars (as a single env's info holds them)."""
        keys = self._keys(info)
        columns = [info[k].tolist() for k in keys]
        return [dict(zip(keys, row, strict=False)) for row in zip(*columns, strict=False)]

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        obs, rew, term, trunc, info = self.venv.step(self._actions)
        dones = term | trunc
        keys = self._keys(info)
        # one pass of zip/dict over the columns (equal lengths), "TimeLimit.truncated" among them
        columns = [info[k].tolist() for k in keys]
        columns.append((trunc & ~term).tolist())
        row_keys = [*keys, "TimeLimit.truncated"]
        infos = [dict(zip(row_keys, row, strict=False)) for row in zip(*columns, strict=False)]
        if dones.any():
            final = info["final_info"]
            for i in np.flatnonzero(dones).tolist():
                # the rows of reset envs are their reset infos, the step's row their final info
                self.reset_infos[i] = {k: info[k][i].item() for k in keys}
                infos[i] = {
                    **{k: final[k][i].item() for k in keys},
                    "TimeLimit.truncated": infos[i]["TimeLimit.truncated"],
                    "terminal_observation": info["final_obs"][i],
                }
        if self.step_cost:
            rew = rew - self.step_cost
        return obs, rew.astype(np.float32), dones, infos

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The vector env's attribute, once per index (all envs share it)."""
        value = getattr(self.venv, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set an attribute of the vector env (shared by all envs)."""
        setattr(self.venv, attr_name, value)

    def env_method(
        self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs
    ) -> list[Any]:
        """Call a method of the vector env once; its result for each index."""
        value = getattr(self.venv, method_name)(*method_args, **method_kwargs)
        return [value for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        """No env is wrapped by a gymnasium wrapper."""
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        """One frame per env (``render_mode="rgb_array"``)."""
        if self.venv.render_mode != "rgb_array":
            return [None] * self.num_envs
        return [self.venv._frame(i) for i in range(self.num_envs)]
