"""Dataset generators of the built-in tasks (named by their :class:`~benchmarks.protocol.tasks.DataProtocol`).

A generator takes a :class:`~benchmarks.protocol.datasets.DatasetSpec` and returns the dataset's arrays:
samples ``q, qd, goal, obstacles, action, episode, env, step, time`` (plus the env's extra
observation keys) and per-episode ``episode_*`` arrays (``q0, qd0, goal, obstacles, env, length``)
from which the test episodes are replayed. Every rollout goes through :func:`rmp_envs.rollout.rollout`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from benchmarks.protocol.datasets import DatasetSpec

__all__ = ["franka_tasks", "generate_franka", "generate_point2d", "rollout_samples"]


def rollout_samples(r, episodes: dict[str, np.ndarray], steps_of, extra: dict[str, str]) -> dict:
    """Stack the samples ``steps_of(i, length)`` of every episode of a rollout."""
    keys = ("q", "qd", *extra, "goal", "obstacles", "action", "episode", "env", "step", "time")
    rows: dict[str, list] = {k: [] for k in keys}
    for i in range(len(r.length)):
        steps = steps_of(i, int(r.length[i]))
        n = len(steps)
        rows["q"].append(r.q[i, steps])
        rows["qd"].append(r.qd[i, steps])
        rows["action"].append(r.action[i, steps])
        for k, src in extra.items():
            v = r.extras[src][i, steps]
            rows[k].append(v if v.ndim > 1 else v[:, None])
        rows["goal"].append(np.repeat(np.asarray(episodes["goal"][i], np.float64)[None], n, 0))
        rows["obstacles"].append(
            np.repeat(np.asarray(episodes["obstacles"][i], np.float64)[None], n, 0)
        )
        rows["episode"].append(np.full(n, i, np.int64))
        rows["env"].append(np.full(n, episodes["env"][i], np.int64))
        rows["step"].append(steps)
        rows["time"].append(steps * r.dt)
    out = {k: np.concatenate(v) for k, v in rows.items()}
    out.update({f"episode_{k}": v for k, v in episodes.items()})
    out["episode_length"] = np.asarray(r.length, np.int64)
    return out


MAX_REDRAWS = 20
"""Rounds of redrawing the starts whose expert demonstration fails or leaves the action box."""


def generate_point2d(spec: DatasetSpec) -> dict[str, np.ndarray]:
    """2-D: ``n_envs`` random scenes x ``n_traj`` unique starts, ``n_samples`` equidistant samples.

    A start whose expert rollout would leave the action box or miss the goal is redrawn in its
    scene (after the first draws, from the same generator): the data holds only demonstrations
    the env accepts unclipped. The paper's splits (20 and 5 scenes) need no redraw; spreading the
    trajectories over other scene counts meets the rare start from which the expert's barrier
    accelerations exceed the bounds (their number is the ``rejected_starts`` array).
    """
    from benchmarks.protocol.methods import build_policy
    from policies.registry import task_info
    from rmp_envs import point2d as P
    from rmp_envs.rollout import rollout

    k = task_info(spec.env_id).obs_dims["obstacles"][0]
    rng = np.random.default_rng(spec.seed)
    ep: dict[str, list] = {"goal": [], "obstacles": [], "q0": [], "qd0": [], "env": []}
    scenes = []
    for e in range(spec.n_envs):
        scene = P.sample_scene(rng, k)
        scenes.append(scene)
        starts: list[np.ndarray] = []
        while len(starts) < spec.n_traj:  # unique initial states (positions differ)
            q, qd = P.sample_initial_state(rng, scene)
            if all(np.any(q != s) for s in starts):
                starts.append(q)
                for key, v in (("goal", scene["goal"]), ("obstacles", scene["obstacles"])):
                    ep[key].append(v)
                ep["q0"].append(q)
                ep["qd0"].append(qd)
                ep["env"].append(e)
    episodes = {k_: np.array(v) for k_, v in ep.items()}
    episodes["env"] = episodes["env"].astype(np.int64)
    expert = build_policy("expert", spec.env_id)
    redrawn = 0
    for _ in range(MAX_REDRAWS + 1):
        r = rollout(expert, spec.env_id, episodes, max_steps=spec.max_steps, action_bounds="clip")
        bad = np.flatnonzero((r.clipped > 0) | ~r.success)
        if len(bad) == 0:
            break
        for i in bad:  # a new unique start in the same scene
            e = int(episodes["env"][i])
            others = episodes["q0"][episodes["env"] == e]
            while True:
                q, qd = P.sample_initial_state(rng, scenes[e])
                if all(np.any(q != s) for s in others):
                    break
            episodes["q0"][i], episodes["qd0"][i] = q, qd
        redrawn += len(bad)
    else:
        raise RuntimeError(
            f"expert failed or left the action box on {len(bad)} trajectories of {spec} after "
            f"{MAX_REDRAWS} rounds of redrawing their starts: {bad[:10]}"
        )

    def steps_of(i: int, L: int) -> np.ndarray:
        return np.unique(np.round(np.linspace(0, L - 1, spec.n_samples)).astype(np.int64))

    out = rollout_samples(r, episodes, steps_of, {})
    if redrawn:
        out["rejected_starts"] = np.asarray(redrawn, np.int64)
    return out


def franka_tasks(seed: int, n: int, env_kwargs: dict[str, Any] | None = None, layout="test"):
    """``n`` FrankaObstacle episodes (``q0, qd0, goal, obstacles, env``) deterministic in ``seed``."""
    from rmp_envs.franka.tasks import tasks_for_protocol

    n_obstacles = int((env_kwargs or {}).get("n_obstacles", 1))
    tasks = tasks_for_protocol(seed, n, layout, n_obstacles=n_obstacles)
    return {
        "q0": np.array([t["q"] for t in tasks], np.float64),
        "qd0": np.array([t["qd"] for t in tasks], np.float64),
        "goal": np.array([t["goal"] for t in tasks], np.float64),
        "obstacles": np.array([t["obstacles"] for t in tasks], np.float64),
        "env": np.zeros(len(tasks), np.int64),
    }


def franka_random_tasks(seed: int, n: int, env_kwargs: dict[str, Any] | None = None):
    """:func:`franka_tasks` of the ``"random"`` layout (the PPO training envs' distribution)."""
    return franka_tasks(seed, n, env_kwargs, layout="random")


def generate_franka(spec: DatasetSpec) -> dict[str, np.ndarray]:
    """FrankaObstacle: ``n_traj`` tasks of the split's layout, a sample every ``sample_period`` s.

    Every drawn task is recorded: the expert stays inside the env's acceleration bounds by the
    design of its tree (``policies.tasks.franka.EXPERT_LEAVES``), so the rollout runs in ``"raise"``
    mode and a violation stops the generator instead of being clipped or skipped.
    """
    from benchmarks.protocol.methods import build_policy
    from benchmarks.protocol.tasks import get_protocol
    from rmp_envs.rollout import rollout

    expert = build_policy("expert", spec.env_id)
    episodes = franka_tasks(spec.seed, spec.n_traj, layout=spec.layout)
    r = rollout(expert, spec.env_id, episodes, max_steps=spec.max_steps, action_bounds="raise")
    every = round(spec.sample_period / r.dt)
    out = rollout_samples(
        r,
        episodes,
        lambda i, L: np.arange(0, L, every),
        dict(get_protocol(spec.env_id).data.rollout_obs),
    )
    out.update(episode_success=np.asarray(r.success, bool))
    return out
