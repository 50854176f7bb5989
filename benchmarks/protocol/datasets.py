"""The paper's datasets (Sec. 4.1-4.2): generation, manifest, checksum verification, loading.

A dataset is one deterministic ``.npz`` per (env, split) under ``data/<env>/`` and a
``manifest.json`` beside it holding the schema version, the generator settings and seeds, the
package and library versions, and the sha256 of every file. :func:`load_dataset` refuses a file
whose checksum does not match its manifest.

Samples (one row per recorded state): ``q``, ``qd``, the auxiliary task state (``goal``,
``obstacles``), the expert acceleration ``action``, and the indices ``episode``, ``env``
(environment / scene index), ``step`` and ``time`` (s). Per-episode arrays (``episode_*``) hold the
initial state and the task of every trajectory, so test episodes can be replayed (online loss).

The data axis: a training set of another number of scenes at the same number of samples
(``scenes=``; 2-D: the paper's 20 scenes x 50 trajectories, or e.g. 200 x 5) is its own file
``train_scenes<N>.npz`` with its own manifest entry, generated on demand (:func:`scenes_spec`).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from benchmarks.io import atomic_savez, atomic_write_json, sha256_file

__all__ = [
    "SCHEMA_VERSION",
    "Dataset",
    "DatasetChecksumError",
    "DatasetSpec",
    "dataset_spec",
    "file_name",
    "generate_dataset",
    "load_dataset",
    "own_scenes",
    "scenes_spec",
    "verify_dataset",
]

SCHEMA_VERSION = 1
_INDEX_KEYS = frozenset({"action", "episode", "env", "step", "time"})


class DatasetChecksumError(RuntimeError):
    """A dataset file does not match the sha256 in its manifest."""


@dataclass(frozen=True)
class DatasetSpec:
    """Generator settings of one dataset (written into the manifest).

    Attributes:
        env_id: Gymnasium id.
        split: ``"train"`` or ``"test"``.
        n_envs: Environments (scenes); Franka: 1 (the obstacle placement of the layout).
        n_traj: Trajectories per environment.
        n_samples: 2-D: temporally equidistant samples per trajectory; Franka: 0 (every
            ``sample_period`` s instead).
        sample_period: Franka: seconds between samples (0.1); 2-D: 0.
        seed: Generator seed.
        layout: Franka obstacle layout (``"train"`` / ``"test"``); ``""`` for 2-D.
        max_steps: Rollout horizon in control steps; 0 means the env's registered horizon (the
            quick suite truncates Franka demonstrations to 150 steps = 3 s).
    """

    env_id: str
    split: str
    n_envs: int
    n_traj: int
    n_samples: int
    sample_period: float
    seed: int
    layout: str = ""
    max_steps: int = 0


def dataset_spec(env_id: str, split: str, size: str = "paper") -> DatasetSpec:
    """The dataset of ``split`` for the ``size`` suite, from the task's registered protocol."""
    from benchmarks.protocol.tasks import SIZES, SPLITS, get_protocol

    if split not in SPLITS:
        raise ValueError(f"split must be one of {list(SPLITS)}, got {split!r}")
    if size not in SIZES:
        raise ValueError(f"size must be one of {list(SIZES)}, got {size!r}")
    p = get_protocol(env_id)
    d = p.data
    n_envs, n_traj = d.sizes[size][split]
    return DatasetSpec(
        p.env_id,
        split,
        n_envs,
        n_traj,
        d.n_samples,
        d.sample_period,
        d.seeds[split],
        d.layouts.get(split, ""),
        d.max_steps.get(size, 0),
    )


def scenes_spec(spec: DatasetSpec, scenes: int | None) -> DatasetSpec:
    """``spec`` with its trajectories spread over ``scenes`` scenes (the same number of
    trajectories and samples); ``None`` or the protocol's own number: ``spec`` itself.

    Raises:
        ValueError: not the train split, a one-scene protocol (FrankaObstacle), or a number of
            scenes that does not divide the trajectories (the message lists the valid ones).
    """
    if scenes is None or scenes == spec.n_envs:
        return spec
    total = spec.n_envs * spec.n_traj
    if spec.split != "train":
        raise ValueError(f"scenes applies to the train split only, got split {spec.split!r}")
    if spec.n_envs < 2:
        raise ValueError(
            f"{spec.env_id}: its training data has one scene (obstacle placement); the number "
            "of scenes is a protocol option of the multi-scene (2-D) tasks"
        )
    valid = [d for d in range(2, total + 1) if total % d == 0]
    if not isinstance(scenes, int) or scenes not in valid:
        raise ValueError(
            f"scenes must divide the {total} training trajectories of {spec.env_id} (the same "
            f"samples spread over the scenes); got {scenes!r}, valid: {valid}"
        )
    return dataclasses.replace(spec, n_envs=scenes, n_traj=total // scenes)


def file_name(split: str, scenes: int | None = None) -> str:
    """The dataset file of ``split`` (``train_scenes<N>.npz`` for a non-default scene count)."""
    return f"{split}.npz" if scenes is None else f"{split}_scenes{scenes}.npz"


@dataclass
class Dataset:
    """A loaded dataset: ``arrays`` (name -> ndarray), its ``manifest`` and file ``sha256``."""

    arrays: dict[str, np.ndarray]
    manifest: dict
    sha256: str
    path: Path

    def __len__(self) -> int:
        return int(self.arrays["action"].shape[0])

    def observations(self, index: np.ndarray | slice | None = None) -> dict[str, np.ndarray]:
        """The samples as a batched observation dict (the env's keys)."""
        keys = [
            k
            for k in self.arrays
            if k not in _INDEX_KEYS and not k.startswith(("episode_", "rejected_"))
        ]
        sel = slice(None) if index is None else index
        return {k: self.arrays[k][sel] for k in keys}

    @property
    def actions(self) -> np.ndarray:
        return self.arrays["action"]

    def episodes(self) -> dict[str, np.ndarray]:
        """Per-episode arrays (``goal, obstacles, q0, qd0, env, length``)."""
        return {k[len("episode_") :]: v for k, v in self.arrays.items() if k.startswith("episode_")}


def _short(env_id: str) -> str:
    from policies.registry import short_name

    return short_name(env_id)


def own_scenes(env_id: str, split: str, scenes: int | None, size: str = "paper") -> int | None:
    """``scenes`` checked against the protocol of ``size``; ``None`` when it is the protocol's
    own number (the default file).

    Raises:
        ValueError: as :func:`scenes_spec`.
    """
    if scenes is None:
        return None
    spec = dataset_spec(env_id, split, size)
    return None if scenes_spec(spec, scenes) is spec else scenes


def _paths(data_dir: Path, env_id: str, split: str, scenes: int | None = None) -> tuple[Path, Path]:
    d = Path(data_dir) / _short(env_id)
    return d / file_name(split, scenes), d / "manifest.json"


def _versions() -> dict[str, str]:
    from benchmarks.provenance import provenance

    p = provenance()
    return {
        k: p[k]
        for k in (
            "package_version",
            "git_commit",
            "torch_version",
            "numpy_version",
            "gymnasium_version",
            "mujoco_version",
        )
    }


def generate_dataset(
    env_id: str,
    split: str,
    data_dir: str | Path = "data",
    size: str = "paper",
    scenes: int | None = None,
) -> Dataset:
    """Generate one dataset with the expert, write it and update the env's manifest.

    ``scenes``: the train split's trajectories spread over that many scenes (:func:`scenes_spec`).
    """
    from benchmarks.protocol.tasks import get_protocol, resolve

    protocol = get_protocol(env_id)
    env_id = protocol.env_id
    scenes = own_scenes(env_id, split, scenes, size)
    spec = scenes_spec(dataset_spec(env_id, split, size), scenes)
    arrays = resolve(protocol.data.generator)(spec)
    npz, manifest_path = _paths(Path(data_dir), env_id, split, scenes)
    npz.parent.mkdir(parents=True, exist_ok=True)
    atomic_savez(npz, **arrays)
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    manifest.update({"schema_version": SCHEMA_VERSION, "env_id": env_id})
    files = manifest.setdefault("files", {})
    files[npz.name] = {
        "sha256": sha256_file(npz),
        "spec": asdict(spec),
        "size": size,
        "n_samples": int(arrays["action"].shape[0]),
        "n_episodes": int(arrays["episode_q0"].shape[0]),
        "expert_success_rate": float(np.mean(arrays["episode_success"]))
        if "episode_success" in arrays
        else 1.0,
        "versions": _versions(),
    }
    atomic_write_json(manifest_path, manifest)
    return load_dataset(env_id, split, data_dir, scenes)


def verify_dataset(
    env_id: str, split: str, data_dir: str | Path = "data", scenes: int | None = None
) -> str:
    """Check a dataset file against its manifest; return its sha256 or raise."""
    from benchmarks.protocol.tasks import get_protocol

    env_id = get_protocol(env_id).env_id
    npz, manifest_path = _paths(Path(data_dir), env_id, split, scenes)
    if not manifest_path.exists() or not npz.exists():
        how = (
            f"run `rmp-bench data generate --env {_short(env_id)}`"
            if scenes is None
            else f"`rmp-bench run --env {_short(env_id)} --scenes {scenes}` generates it"
        )
        raise FileNotFoundError(
            f"dataset {_short(env_id)}/{split if scenes is None else npz.stem} not found under "
            f"{data_dir}; {how}"
        )
    manifest = json.loads(manifest_path.read_text())
    if manifest.get("schema_version") != SCHEMA_VERSION:
        raise DatasetChecksumError(
            f"{manifest_path}: schema_version {manifest.get('schema_version')!r}, expected {SCHEMA_VERSION}; "
            "regenerate with `rmp-bench data generate`"
        )
    entry = manifest.get("files", {}).get(npz.name)
    if entry is None:
        raise DatasetChecksumError(
            f"{manifest_path} has no entry for {npz.name}; regenerate the dataset"
        )
    digest = sha256_file(npz)
    if digest != entry["sha256"]:
        raise DatasetChecksumError(
            f"{npz}: sha256 {digest} does not match the manifest ({entry['sha256']}); the file was "
            f"modified or is incomplete. Regenerate it with `rmp-bench data generate --env {_short(env_id)}`"
        )
    return digest


def load_dataset(
    env_id: str, split: str, data_dir: str | Path = "data", scenes: int | None = None
) -> Dataset:
    """Load a dataset after verifying its checksum (raises :class:`DatasetChecksumError`);
    ``scenes``: the file of that many training scenes (:func:`file_name`; ``None``: the default
    file, :func:`own_scenes` maps the protocol's own number to it)."""
    from benchmarks.protocol.tasks import get_protocol

    env_id = get_protocol(env_id).env_id
    digest = verify_dataset(env_id, split, data_dir, scenes)
    npz, manifest_path = _paths(Path(data_dir), env_id, split, scenes)
    with np.load(npz, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return Dataset(arrays, json.loads(manifest_path.read_text()), digest, npz)
