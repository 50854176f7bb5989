"""Export the benchmark's expert datasets as `Minari <https://minari.farama.org>`_ datasets.

``rmp-bench data export-minari [--env ...] [--data-dir data] [--split train test] [--minari-root DIR]``
(needs the ``minari`` extra: ``pip install "rmp-envs[minari]"``, Python >= 3.11) writes each
dataset under ``$MINARI_DATASETS_PATH`` (default ``~/.minari/datasets``) with the id

- ``rmp_envs/<env>/expert-v0`` for the train split, ``rmp_envs/<env>/expert-test-v0`` for the test
  split (``<env>``: ``2d1level``, ``2d2level``, ``FrankaObstacle``),

whose env spec is the registered ``rmp_envs/<env>-v0`` (entry point string, ``max_episode_steps``),
so ``minari.load_dataset(id).recover_environment()`` is ``gym.make("rmp_envs/<env>-v0")``.

Layout of a Minari episode (one per trajectory of our dataset, grouped by ``episode``, in order):

- **Subsampled.** Our datasets keep the paper's temporally equidistant samples (2-D: 60 per
  trajectory; Franka: every 0.1 s = 5 env steps), not every env step, so one Minari step spans
  several env steps: ``infos["step"]`` / ``infos["time"]`` (length ``n + 1``) give the env step
  index and time (s) of every observation. ``actions[k]`` is the expert acceleration recorded at
  ``observations[k]`` (the action applied in the env step that starts there).
- ``observations``: the env's ``Dict`` observation at each of the ``n`` recorded samples, plus one
  last entry (Minari needs ``n + 1``). 2-D: the last sample is the state before the final env step,
  so the last entry is the exact terminal state (the env's ``step_dynamics`` under the last action).
  Franka: the dataset holds no later state; the last entry repeats the last sample. Franka keys the
  dataset does not store (``ee``, ``goal_distance``, ``obstacle_distance``) are computed by
  resetting the env to each recorded state (``reset(options=...)``).
- ``rewards[k]``: the env's reward summed over the env steps the Minari step spans, i.e.
  ``d_k - d_{k+1} - 10 collision + 1 success`` with ``d`` the goal distance (the sum telescopes;
  the expert never collides); exact for the 2-D envs, for Franka exact except the last step
  (whose end state is not recorded).
- ``terminations[-1]`` is the episode's success (the expert reaches every 2-D goal),
  ``truncations[-1]`` its complement; all other entries are ``False``.
- the episode's ``options`` are the env's reset options (``goal, obstacles, q, qd``) that replay it
  exactly: ``env.reset(options=episode_options)``.
- the action space stored is the env's bounds in float64 (our actions are float64; the env's
  float32 ``Box`` would round them); the observation space is the env's.
"""

from __future__ import annotations

import contextlib
import os
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np

__all__ = ["dataset_id_for", "export_all", "export_minari", "import_minari"]


def import_minari():
    """Import minari or raise an ImportError that says how to install it."""
    try:
        import minari
    except ImportError as e:
        raise ImportError(
            'exporting to Minari needs minari (Python >= 3.11): pip install "rmp-envs[minari]" '
            '(or pip install "minari[hdf5]")'
        ) from e
    return minari


def dataset_id_for(env_id: str, split: str = "train") -> str:
    """``rmp_envs/<short>/expert-v0`` (train) or ``rmp_envs/<short>/expert-test-v0`` (test)."""
    from policies.registry import canonical_env_id, short_name

    if split not in ("train", "test"):
        raise ValueError(f"split must be 'train' or 'test', got {split!r}")
    short = short_name(canonical_env_id(env_id))
    return f"rmp_envs/{short}/expert{'' if split == 'train' else '-test'}-v0"


@contextlib.contextmanager
def _minari_root(root: str | Path | None) -> Iterator[None]:
    """Point ``MINARI_DATASETS_PATH`` at ``root`` for the block (Minari reads it at every call)."""
    if root is None:
        yield
        return
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(Path(root).resolve())
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def _episode_observations(
    env, a: dict[str, np.ndarray], idx: np.ndarray, goal: np.ndarray, obstacles: np.ndarray
) -> dict[str, np.ndarray]:
    """The env's observations at the samples ``idx`` of one episode, (n, ...) per key."""
    keys = list(env.observation_space.spaces)
    stored = {k: a[k][idx] for k in ("q", "qd", "goal", "obstacles")}
    if set(keys) <= set(stored):
        return {k: np.asarray(stored[k], np.float64) for k in keys}
    obs = []  # keys the dataset lacks: let the env compute them at each recorded state
    for j in idx:
        o, _ = env.unwrapped.reset(
            options={"q": a["q"][j], "qd": a["qd"][j], "goal": goal, "obstacles": obstacles}
        )
        obs.append(o)
    return {k: np.stack([np.asarray(o[k], np.float64) for o in obs]) for k in keys}


def export_minari(
    env_id: str,
    data_dir: str | Path = "data",
    split: str = "train",
    dataset_id: str | None = None,
    minari_root: str | Path | None = None,
    overwrite: bool = True,
) -> str:
    """Write one of our datasets (verified against its manifest) as a Minari dataset.

    Args:
        env_id: Env id or short name (``"2d2level"``).
        data_dir: Our dataset directory (``DATA/<env>/{split}.npz`` and ``manifest.json``).
        split: ``"train"`` or ``"test"``.
        dataset_id: Minari id; default :func:`dataset_id_for` (``rmp_envs/<env>/expert-v0``).
        minari_root: Minari's dataset directory; default ``$MINARI_DATASETS_PATH`` or
            ``~/.minari/datasets``.
        overwrite: Replace an existing local Minari dataset of that id (else Minari raises).

    Returns:
        The Minari dataset id (``minari.load_dataset(id)`` with the same root loads it).

    Raises:
        ImportError: minari is not installed.
        FileNotFoundError, benchmarks.protocol.datasets.DatasetChecksumError: as :func:`load_dataset`.
    """
    import gymnasium as gym

    import rmp_envs  # noqa: F401  (registers the ids)
    from benchmarks.protocol.datasets import load_dataset
    from benchmarks.provenance import package_version
    from policies.registry import canonical_env_id

    minari = import_minari()
    from minari.data_collector import EpisodeBuffer

    env_id = canonical_env_id(env_id)
    dataset_id = dataset_id or dataset_id_for(env_id, split)
    ds = load_dataset(env_id, split, data_dir)
    a, ep = ds.arrays, ds.episodes()
    env = gym.make(env_id)
    buffers = []
    for i in range(len(ep["q0"])):
        idx = np.flatnonzero(a["episode"] == i)
        idx = idx[np.argsort(a["step"][idx], kind="stable")]
        goal, obstacles = ep["goal"][i], ep["obstacles"][i]
        obs = _episode_observations(env, a, idx, goal, obstacles)
        actions = np.asarray(a["action"][idx], np.float64)
        steps, times = a["step"][idx].astype(np.int64), a["time"][idx].astype(np.float64)
        success = bool(ep["success"][i]) if "success" in ep else True
        if steps[-1] == ep["length"][i] - 1:  # the exact terminal state: one env step from it
            env.reset(
                options={
                    "q": obs["q"][-1],
                    "qd": obs["qd"][-1],
                    "goal": goal,
                    "obstacles": obstacles,
                }
            )
            o, _, _, _, info = env.step(actions[-1])
            last = {k: o[k] for k in obs}
            success = bool(info["is_success"]) if "success" not in ep else success
            dt = float(times[-1] / steps[-1]) if steps[-1] else float(env.unwrapped.dt)
            last_step, last_time = steps[-1] + 1, (steps[-1] + 1) * dt
        else:
            last = {k: v[-1] for k, v in obs.items()}
            last_step, last_time = steps[-1], times[-1]
        obs = {
            k: np.concatenate([v, np.asarray(last[k], np.float64)[None]]) for k, v in obs.items()
        }
        if "goal_distance" in obs:
            d = obs["goal_distance"][:, 0]
        else:
            d = np.linalg.norm(obs["q"] - obs["goal"], axis=-1)
        n = len(actions)
        rewards = d[:-1] - d[1:]
        rewards[-1] += 1.0 * success
        terminations = np.zeros(n, bool)
        truncations = np.zeros(n, bool)
        terminations[-1], truncations[-1] = success, not success
        buffers.append(
            EpisodeBuffer(
                id=i,
                options={
                    "goal": np.asarray(goal, np.float64),
                    "obstacles": np.asarray(obstacles, np.float64),
                    "q": np.asarray(ep["q0"][i], np.float64),
                    "qd": np.asarray(ep["qd0"][i], np.float64),
                },
                observations=obs,
                actions=actions,
                rewards=rewards.astype(np.float64),
                terminations=terminations,
                truncations=truncations,
                infos={"step": np.append(steps, last_step), "time": np.append(times, last_time)},
            )
        )
    space = env.action_space
    action_space = gym.spaces.Box(
        space.low.astype(np.float64), space.high.astype(np.float64), dtype=np.float64
    )
    requirements = [f"rmp-envs>={package_version()}"] if package_version() != "unknown" else []
    if _needs_mujoco(env):
        requirements.append("mujoco>=3.2")
    spec = ds.manifest["files"][f"{split}.npz"]["spec"]
    with _minari_root(minari_root), warnings.catch_warnings():
        if overwrite and dataset_id in minari.list_local_datasets():
            minari.delete_dataset(dataset_id)
        warnings.filterwarnings("ignore", message="`author_email` is set to None")
        minari.create_dataset_from_buffers(
            dataset_id=dataset_id,
            buffer=buffers,
            env=env.spec,
            eval_env=env.spec,
            algorithm_name="RMP-tree* expert (rmp_envs, env.unwrapped.expert())",
            author="rmp-envs",
            code_permalink="benchmarks/report/minari_export.py",
            action_space=action_space,
            observation_space=env.observation_space,
            description=(
                f"Expert demonstrations of {env_id} ({split} split of the RMPfusion benchmark dataset, "
                f"sha256 {ds.sha256}, generator {spec}). Subsampled: one Minari step spans several env "
                "steps (infos['step'] / infos['time'] give the env step and time of each observation); "
                "rewards are the env's summed over those steps. Episode options replay the episode."
            ),
            requirements=requirements,
        )
    env.close()
    return dataset_id


def _needs_mujoco(env) -> bool:
    """Whether the env's module runs on MuJoCo (it imports ``mujoco``)."""
    import sys

    module = sys.modules.get(type(env.unwrapped).__module__)
    return module is not None and "mujoco" in vars(module)


def export_all(envs, data_dir, splits, minari_root: str | None = None, log=print) -> int:
    """``rmp-bench data export-minari``: export the selected datasets; one line per dataset.

    Returns:
        The exit code (1 when any dataset failed; every dataset is tried).
    """
    code = 0
    for e in envs:
        for split in splits:
            try:
                did = export_minari(e, data_dir, split, minari_root=minari_root)
                log(f"{e} {split}: -> {did}")
            except ImportError:
                raise
            except Exception as err:  # report every dataset, then fail
                log(f"{e} {split}: FAILED {type(err).__name__}: {err}")
                code = 1
    return code
