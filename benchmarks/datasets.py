"""The paper's datasets (Sec. 4.1-4.2): generation, manifest, checksum verification, loading.

A dataset is one deterministic ``.npz`` per (env, split) under ``data/<env>/`` and a
``manifest.json`` beside it holding the schema version, the generator settings and seeds, the
package and library versions, and the sha256 of every file. :func:`load_dataset` refuses a file
whose checksum does not match its manifest.

Samples (one row per recorded state): ``q``, ``qd``, the auxiliary task state (``goal``,
``obstacles``), the expert acceleration ``action``, and the indices ``episode``, ``env``
(environment / scene index), ``step`` and ``time`` (s). Per-episode arrays (``episode_*``) hold the
initial state and the task of every trajectory, so test episodes can be replayed (online loss).
"""

from __future__ import annotations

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
    "generate_dataset",
    "load_dataset",
    "verify_dataset",
]

SCHEMA_VERSION = 1
SHORT = {
    "rmp_envs/2d1level-v0": "2d1level",
    "rmp_envs/2d2level-v0": "2d2level",
    "rmp_envs/FrankaObstacle-v0": "FrankaObstacle",
}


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
    """The paper protocol (``size="paper"``) or a shrunken one (``"quick"``)."""
    if split not in ("train", "test"):
        raise ValueError(f"split must be 'train' or 'test', got {split!r}")
    if size not in ("paper", "quick"):
        raise ValueError(f"size must be 'paper' or 'quick', got {size!r}")
    quick = size == "quick"
    seed = 1000 if split == "train" else 2000
    if "Franka" in env_id:
        n = (110 if split == "train" else 20) if not quick else (6 if split == "train" else 3)
        return DatasetSpec(env_id, split, 1, n, 0, 0.1, seed, split, 150 if quick else 0)
    if split == "train":
        e, t = (20, 50) if not quick else (4, 10)
    else:
        e, t = (5, 10) if not quick else (2, 4)
    return DatasetSpec(env_id, split, e, t, 60, 0.0, seed)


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
            for k in ("q", "qd", "goal", "obstacles", "ee", "goal_distance", "obstacle_distance")
            if k in self.arrays
        ]
        sel = slice(None) if index is None else index
        return {k: self.arrays[k][sel] for k in keys}

    @property
    def actions(self) -> np.ndarray:
        return self.arrays["action"]

    def episodes(self) -> dict[str, np.ndarray]:
        """Per-episode arrays (``goal, obstacles, q0, qd0, env, length``)."""
        return {k[len("episode_") :]: v for k, v in self.arrays.items() if k.startswith("episode_")}


def _paths(data_dir: Path, env_id: str, split: str) -> tuple[Path, Path]:
    d = Path(data_dir) / SHORT[env_id]
    return d / f"{split}.npz", d / "manifest.json"


def _generate_point2d(spec: DatasetSpec) -> dict[str, np.ndarray]:
    from policies import make_policy
    from rmp_envs import point2d as P
    from rmp_envs.rollout2d import rollout_point2d

    k = 1 if "2d1level" in spec.env_id else 2
    rng = np.random.default_rng(spec.seed)
    goals, obst, q0, qd0, env_idx = [], [], [], [], []
    for e in range(spec.n_envs):
        scene = P.sample_scene(rng, k)
        starts: list[np.ndarray] = []
        while len(starts) < spec.n_traj:  # unique initial states (positions differ)
            q, qd = P.sample_initial_state(rng, scene)
            if all(np.any(q != s) for s in starts):
                starts.append(q)
                goals.append(scene["goal"])
                obst.append(scene["obstacles"])
                q0.append(q)
                qd0.append(qd)
                env_idx.append(e)
    expert = make_policy("expert", spec.env_id)
    r = rollout_point2d(
        expert,
        np.array(goals),
        np.array(obst),
        np.array(q0),
        np.array(qd0),
        out_of_bounds_action="raise",
    )
    if not r.success.all():
        bad = np.flatnonzero(~r.success)
        raise RuntimeError(f"expert failed on {len(bad)} trajectories of {spec}: {bad[:10]}")
    rows: dict[str, list] = {
        k_: []
        for k_ in ("q", "qd", "goal", "obstacles", "action", "episode", "env", "step", "time")
    }
    for i in range(len(q0)):
        L = int(r.length[i])
        steps = np.unique(np.round(np.linspace(0, L - 1, spec.n_samples)).astype(np.int64))
        rows["q"].append(r.q[i, steps])
        rows["qd"].append(r.qd[i, steps])
        rows["action"].append(r.action[i, steps])
        n = len(steps)
        rows["goal"].append(np.repeat(np.array(goals[i])[None], n, 0))
        rows["obstacles"].append(np.repeat(np.array(obst[i])[None], n, 0))
        rows["episode"].append(np.full(n, i, np.int64))
        rows["env"].append(np.full(n, env_idx[i], np.int64))
        rows["step"].append(steps)
        rows["time"].append(steps * P.DT)
    out = {k_: np.concatenate(v) for k_, v in rows.items()}
    out.update(
        episode_goal=np.array(goals),
        episode_obstacles=np.array(obst),
        episode_q0=np.array(q0),
        episode_qd0=np.array(qd0),
        episode_env=np.array(env_idx, np.int64),
        episode_length=r.length,
    )
    return out


def _generate_franka(spec: DatasetSpec) -> dict[str, np.ndarray]:
    from policies import make_policy
    from rmp_envs.franka.rollout import rollout, tasks_for_protocol

    expert = make_policy("expert", spec.env_id)
    steps = spec.max_steps or 500
    # Every drawn task is recorded: the expert stays inside the env's acceleration bounds by the
    # design of its tree (policies.franka.EXPERT_LEAVES), so the rollout runs in "raise" mode and a
    # violation would stop the generator instead of being clipped or skipped.
    tasks = tasks_for_protocol(spec.seed, spec.n_traj, spec.layout)
    r = rollout(expert, tasks, n_obstacles=1, max_steps=steps, action_bounds="raise")
    every = round(spec.sample_period / 0.02)
    rows: dict[str, list] = {
        k_: []
        for k_ in (
            "q",
            "ee",
            "goal_distance",
            "obstacle_distance",
            "qd",
            "goal",
            "obstacles",
            "action",
            "episode",
            "env",
            "step",
            "time",
        )
    }
    for i, task in enumerate(tasks):
        L = int(r["length"][i])
        steps = np.arange(0, L, every)
        n = len(steps)
        rows["q"].append(r["q"][i, steps])
        rows["qd"].append(r["qd"][i, steps])
        rows["action"].append(r["action"][i, steps])
        rows["ee"].append(r["ee"][i, steps])
        rows["goal_distance"].append(r["goal_distance"][i, steps][:, None])
        rows["obstacle_distance"].append(r["min_clearance"][i, steps][:, None])
        rows["goal"].append(np.repeat(np.asarray(task["goal"], np.float64)[None], n, 0))
        rows["obstacles"].append(np.repeat(np.asarray(task["obstacles"], np.float64)[None], n, 0))
        rows["episode"].append(np.full(n, i, np.int64))
        rows["env"].append(np.zeros(n, np.int64))
        rows["step"].append(steps)
        rows["time"].append(steps * 0.02)
    out = {k_: np.concatenate(v) for k_, v in rows.items()}
    out.update(
        episode_goal=np.array([t["goal"] for t in tasks], np.float64),
        episode_obstacles=np.array([t["obstacles"] for t in tasks], np.float64),
        episode_q0=np.array([t["q"] for t in tasks], np.float64),
        episode_qd0=np.array([t["qd"] for t in tasks], np.float64),
        episode_env=np.zeros(len(tasks), np.int64),
        episode_length=np.asarray(r["length"], np.int64),
        episode_success=np.asarray(r["success"], bool),
    )
    return out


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
    env_id: str, split: str, data_dir: str | Path = "data", size: str = "paper"
) -> Dataset:
    """Generate one dataset with the expert, write it and update the env's manifest."""
    from policies.registry import canonical_env_id

    env_id = canonical_env_id(env_id)
    spec = dataset_spec(env_id, split, size)
    arrays = _generate_franka(spec) if "Franka" in env_id else _generate_point2d(spec)
    npz, manifest_path = _paths(Path(data_dir), env_id, split)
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
    return load_dataset(env_id, split, data_dir)


def verify_dataset(env_id: str, split: str, data_dir: str | Path = "data") -> str:
    """Check a dataset file against its manifest; return its sha256 or raise."""
    from policies.registry import canonical_env_id

    env_id = canonical_env_id(env_id)
    npz, manifest_path = _paths(Path(data_dir), env_id, split)
    if not manifest_path.exists() or not npz.exists():
        raise FileNotFoundError(
            f"dataset {SHORT[env_id]}/{split} not found under {data_dir}; "
            f"run `rmp-bench data generate --env {SHORT[env_id]}`"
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
            f"modified or is incomplete. Regenerate it with `rmp-bench data generate --env {SHORT[env_id]}`"
        )
    return digest


def load_dataset(env_id: str, split: str, data_dir: str | Path = "data") -> Dataset:
    """Load a dataset after verifying its checksum (raises :class:`DatasetChecksumError`)."""
    from policies.registry import canonical_env_id

    env_id = canonical_env_id(env_id)
    digest = verify_dataset(env_id, split, data_dir)
    npz, manifest_path = _paths(Path(data_dir), env_id, split)
    with np.load(npz, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return Dataset(arrays, json.loads(manifest_path.read_text()), digest, npz)
