"""Record the shipped experts' float64 actions on fixed, seeded states (re-runnable script).

For each env, ``EPISODES`` seeded resets each give ``PER_EPISODE`` states taken every ``STRIDE``
steps of a rollout driven by the expert itself (float32 ``predict``, as a user would). The float64
actions of ``make_policy("expert", env_id).double()`` on those states are stored with the states in
``tests/data/expert_actions.npz`` (plain arrays, no pickle), keys ``"{env}:{obs key}"`` and
``"{env}:action"``. ``tests/test_expert_regression.py`` checks that the code reproduces them.

Usage (from the repository root)::

    MUJOCO_GL=egl python -m tests.data.record_expert_actions              # all envs
    MUJOCO_GL=egl python -m tests.data.record_expert_actions --env FrankaObstacle   # re-record one

Re-recording one env keeps the other envs' arrays as they are. Re-record after an intended change of
an expert (e.g. a new Franka expert) and say so in the commit.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

PATH = Path(__file__).with_name("expert_actions.npz")
ENVS = {
    # short name: (env id, episodes, states per episode, stride in steps)
    "2d1level": ("rmp_envs/2d1level-v0", 10, 30, 7),
    "2d2level": ("rmp_envs/2d2level-v0", 10, 30, 7),
    "FrankaObstacle": ("rmp_envs/FrankaObstacle-v0", 10, 30, 3),
}


def record(short: str) -> dict[str, np.ndarray]:
    """The states and float64 expert actions of one env (see the module docstring)."""
    import gymnasium as gym
    import torch

    import rmp_envs  # noqa: F401  (registers the envs)
    from policies import make_policy

    env_id, episodes, per_episode, stride = ENVS[short]
    env = gym.make(env_id)
    expert = env.unwrapped.expert()
    states: dict[str, list[np.ndarray]] = {}
    for ep in range(episodes):
        obs, _ = env.reset(seed=1000 + ep)
        got = 0
        step = 0
        while got < per_episode:
            if step % stride == 0:
                for k in expert.obs_keys:
                    states.setdefault(k, []).append(np.asarray(obs[k], dtype=np.float64).copy())
                got += 1
            action, _ = expert.predict(obs)
            # the rollout only has to visit states; the recorded actions are not clipped
            action = np.clip(action, env.action_space.low, env.action_space.high)
            obs, _, terminated, truncated, _ = env.step(action)
            step += 1
            if terminated or truncated:
                obs, _ = env.reset(seed=10_000 + 100 * ep + step)
    env.close()
    batch = {k: np.stack(v) for k, v in states.items()}
    ref = make_policy("expert", env_id).double()
    with torch.no_grad():
        action = ref.act({k: torch.as_tensor(v) for k, v in batch.items()}).numpy()
    out = {f"{short}:{k}": v for k, v in batch.items()}
    out[f"{short}:action"] = action.astype(np.float64)
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", nargs="*", choices=list(ENVS), default=list(ENVS))
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    arrays: dict[str, np.ndarray] = {}
    if PATH.exists():
        with np.load(PATH, allow_pickle=False) as old:
            arrays = {k: old[k] for k in old.files if k.split(":")[0] not in args.env}
    for short in args.env:
        arrays.update(record(short))
        print(f"{short}: {len(arrays[f'{short}:action'])} states")
    tmp = PATH.with_name(PATH.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, PATH)
    print(f"wrote {PATH}")


if __name__ == "__main__":
    main()
