"""The FrankaObstacle transition on a batch of ``MjData`` of one ``MjModel``.

:class:`FrankaSim` is the one implementation of the env's dynamics, observation, reward and info:
:class:`~rmp_envs.franka.env.FrankaObstacleEnv` steps its ``MjData`` through it as a batch of one,
:class:`~rmp_envs.franka.vector.FrankaObstacleVectorEnv` its ``N``.

Per 2 ms substep and env, only MuJoCo's calls run per env (MuJoCo's control pattern around
``mj_step1`` / ``mj_step2``): the position and velocity stages (``mj_step1``), inverse dynamics of
the commanded ``qacc`` from them (``mj_inverseSkip`` past the velocity stage: ``mj_inverse``
without recomputing what ``mj_step1`` computed), the torque into ``ctrl`` (MuJoCo clamps it to the
actuator's ``ctrlrange``: the torque limit) and the acceleration stage and Euler integration
(``mj_step2``). Together these are ``mj_inverse`` + ``mj_step`` of the same state, operation for
operation (a test holds the two bitwise equal). Each step ends with ``mj_step1`` of the new state:
the kinematics and contacts of the observation (a step computes everything from ``qpos`` and
``qvel``, whatever was done to ``MjData`` between steps). Everything else (control points,
clearances, distances, torque ratios, rewards, infos) is numpy on the ``(N, ...)`` batch.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rmp_envs.franka import model as franka_model
from rmp_envs.franka.tasks import (
    _CP_LINKS,
    _CP_OFFSETS,
    _CP_RADII,
    SUCCESS_DISTANCE,
    cylinder_clearance,
)

try:
    import mujoco
except ImportError as exc:  # pragma: no cover - depends on the environment
    raise ImportError(
        'The Franka environment needs MuJoCo: pip install "rmp-envs[mujoco]"'
    ) from exc

__all__ = ["INFO_KEYS", "FrankaSim"]

#: The info keys of a step, with their dtypes.
INFO_KEYS = (
    ("is_success", np.bool_),
    ("collision", np.bool_),
    ("goal_distance", np.float64),
    ("min_clearance", np.float64),
    ("torque_clipped", np.bool_),
    ("max_torque_ratio", np.float64),
)


def _as_index(addresses: np.ndarray) -> slice | np.ndarray:
    """``addresses`` as a basic slice when they are consecutive and increasing, else as they are."""
    a = np.asarray(addresses)
    if a.size and np.array_equal(a, np.arange(a[0], a[0] + a.size)):
        return slice(int(a[0]), int(a[0]) + a.size)
    return a


class FrankaSim:
    """The task's ``MjModel`` (obstacles loaded per env), its addresses and the batched transition.

    Args:
        model: A model of :func:`rmp_envs.franka.model.get_model` (torque motors of gear 1 whose
            ``ctrlrange`` is the torque limit).
        n_substeps: 2 ms physics substeps per control step.
    """

    def __init__(self, model: Any, n_substeps: int) -> None:
        m = self.model = model
        self.n_substeps = int(n_substeps)
        names = franka_model.ARM_JOINT_NAMES
        self._qpos_adr = np.array([m.jnt_qposadr[m.joint(n).id] for n in names], dtype=np.int64)
        self._dof_adr = np.array([m.jnt_dofadr[m.joint(n).id] for n in names], dtype=np.int64)
        act_joint = m.actuator_trnid[:, 0]
        order = [int(np.flatnonzero(act_joint == m.joint(n).id)[0]) for n in names]
        self._act_ids = np.array(order, dtype=np.int64)
        gear = m.actuator_gear[self._act_ids, 0]
        if not (np.all(gear == 1.0) and m.actuator_ctrllimited[self._act_ids].all()):
            raise ValueError(
                "FrankaSim needs torque motors of gear 1 with a ctrlrange (the model of "
                "rmp_envs.franka.model.get_model): ctrl is the joint torque, clamped by MuJoCo"
            )
        lo, hi = m.actuator_ctrlrange[self._act_ids].T
        self.tau_max = np.minimum(np.abs(lo), np.abs(hi))
        # basic slices where the addresses are consecutive (the shipped model): MjData indexed
        # without fancy-index copies (the same elements)
        self._dof_ix, self._qpos_ix, self._act_ix = (
            _as_index(a) for a in (self._dof_adr, self._qpos_adr, self._act_ids)
        )
        self._is_robot_geom = np.zeros(m.ngeom, dtype=bool)
        self._is_robot_geom[franka_model.robot_geom_ids(m)] = True
        self._ee_site = m.site("ee").id
        link_body = np.array([m.body(f"panda0_link{i}").id for i in range(8)])
        self._cp_body = link_body[_CP_LINKS]
        self._obstacle_ids = franka_model.obstacle_ids(m)
        self._loaded: np.ndarray | None = None  # the obstacles now in the model

    # -- state ------------------------------------------------------------------------------------
    def load_obstacles(self, obstacles: np.ndarray) -> None:
        """Put ``(n_obstacles, 4)`` obstacles into the model unless they are the ones in it."""
        loaded = self._loaded
        if loaded is None or loaded.shape != obstacles.shape or not (loaded == obstacles).all():
            franka_model.set_obstacles(self.model, obstacles, self._obstacle_ids)
            self._loaded = np.array(obstacles, dtype=np.float64)

    def reset_data(self, data: Any, q: np.ndarray, qd: np.ndarray) -> None:
        """The whole integration state of ``data`` reset (``mj_resetData``) to ``q``, ``qd`` and
        its stages computed (``mj_forward``) with the loaded obstacles."""
        mujoco.mj_resetData(self.model, data)
        data.qpos[self._qpos_adr] = q
        data.qvel[self._dof_adr] = qd
        mujoco.mj_forward(self.model, data)

    def in_collision(self, data: Any) -> bool:
        """Whether a contact of ``data`` joins a robot geom and a world geom (obstacle, floor)."""
        ncon = data.ncon
        if ncon == 0:
            return False
        robot = self._is_robot_geom[data.contact.geom[:ncon]]
        return bool(np.any(robot[:, 0] ^ robot[:, 1]))

    def collision_pairs(self, data: Any, obstacles: np.ndarray) -> list[str]:
        """``"<robot body> touches <obstacle i | the floor>"`` for every robot/world contact."""
        m = self.model
        deepest: dict[tuple[str, str], float] = {}
        for c in data.contact[: data.ncon]:
            g0, g1 = int(c.geom[0]), int(c.geom[1])
            if self._is_robot_geom[g0] == self._is_robot_geom[g1]:
                continue
            robot, other = (g0, g1) if self._is_robot_geom[g0] else (g1, g0)
            name = m.geom(other).name
            if name.startswith("obstacle"):
                i = int(name.removeprefix("obstacle"))
                what = f"obstacle {i} {np.round(obstacles[i], 4).tolist()}"
            else:
                what = "the floor" if name == "ground" else f"geom {name or other}"
            key = (m.body(int(m.geom_bodyid[robot])).name, what)
            deepest[key] = max(deepest.get(key, 0.0), -float(c.dist))
        return [f"{b} touches {w} (penetration {p:.4g} m)" for (b, w), p in deepest.items()]

    # -- the transition -----------------------------------------------------------------------------
    def advance(
        self, datas: list[Any], accel: np.ndarray, obstacles: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Run one control step of substeps on each ``MjData`` with its row of ``accel``.

        Args:
            datas: ``N`` ``MjData`` of the model.
            accel: ``(N, 7)`` float64 commanded joint accelerations, rad/s^2.
            obstacles: ``(N, n_obstacles, 4)`` each env's obstacles (loaded for its substeps).

        Returns:
            ``collision (N,)`` (a robot/world contact at a substep's start or at the end) and the
            inverse-dynamics torques before clamping ``(N, n_substeps, 7)``, Nm.
        """
        m, n_sub = self.model, self.n_substeps
        dof, act = self._dof_ix, self._act_ix
        step1, step2, inverse = mujoco.mj_step1, mujoco.mj_step2, mujoco.mj_inverseSkip
        vel_stage = mujoco.mjtStage.mjSTAGE_VEL
        n = len(datas)
        cmd = np.zeros((n, m.nv))
        cmd[:, dof] = accel
        taus = np.empty((n, n_sub, len(self._act_ids)))
        collision = np.zeros(n, dtype=bool)
        for i, d in enumerate(datas):
            self.load_obstacles(obstacles[i])
            qacc, qfrc, ctrl, c, tau = d.qacc, d.qfrc_inverse, d.ctrl, cmd[i], taus[i]
            hit = False
            for s in range(n_sub):
                step1(m, d)
                if not hit and d.ncon:
                    hit = self.in_collision(d)
                qacc[:] = c
                inverse(m, d, vel_stage, 1)
                t = qfrc[dof]
                tau[s] = t
                ctrl[act] = t
                step2(m, d)
            step1(m, d)
            collision[i] = hit or self.in_collision(d)
        return collision, taus

    def observe(
        self, datas: list[Any], goal: np.ndarray, obstacles: np.ndarray
    ) -> dict[str, np.ndarray]:
        """The batched observation ``(N, ...)`` of the current states (fresh arrays)."""
        q = np.array([d.qpos for d in datas])[:, self._qpos_ix]
        qd = np.array([d.qvel for d in datas])[:, self._dof_ix]
        ee = np.array([d.site_xpos[self._ee_site] for d in datas])
        cp = self._cp_body
        pos = np.array([d.xpos for d in datas])[:, cp]
        rot = np.array([d.xmat for d in datas])[:, cp].reshape(len(datas), -1, 3, 3)
        points = pos + np.einsum("nkij,kj->nki", rot, _CP_OFFSETS)
        clearance = cylinder_clearance(points, _CP_RADII, obstacles).min(axis=(1, 2))
        v = ee - goal
        return {
            "q": q,
            "qd": qd,
            "goal": np.array(goal, dtype=np.float64),
            "obstacles": np.array(obstacles, dtype=np.float64),
            "ee": ee,
            "goal_distance": np.sqrt(np.add.reduce(v * v, axis=1))[:, None],
            "obstacle_distance": clearance[:, None],
        }

    def step(
        self,
        datas: list[Any],
        accel: np.ndarray,
        goal: np.ndarray,
        obstacles: np.ndarray,
        prev_distance: np.ndarray,
        terminate_on_success: bool,
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """One env step of each ``MjData``: :meth:`advance`, then observation, reward and info.

        Args:
            datas, accel, obstacles: as :meth:`advance`.
            goal: ``(N, 3)`` each env's goal, m.
            prev_distance: ``(N,)`` each end effector's goal distance before the step, m.
            terminate_on_success: whether success ends an episode.

        Returns:
            ``(obs, reward (N,), terminated (N,), info)``: the observation of :meth:`observe`,
            ``(d_prev - d) - 10 * collision + 1 * is_success``, and the :data:`INFO_KEYS` arrays.
        """
        collision, taus = self.advance(datas, accel, obstacles)
        ratios = (np.abs(taus) / self.tau_max).max(axis=2)
        obs = self.observe(datas, goal, obstacles)
        info = self.info(obs, collision, ratios)
        success = info["is_success"]
        reward = (prev_distance - info["goal_distance"]) - 10.0 * collision + 1.0 * success
        terminated = collision | (success & terminate_on_success)
        return obs, reward, terminated, info

    @staticmethod
    def info(
        obs: dict[str, np.ndarray], collision: np.ndarray, ratios: np.ndarray
    ) -> dict[str, np.ndarray]:
        """The :data:`INFO_KEYS` arrays ``(N,)`` of observations, collisions and the torque ratios
        ``|tau| / tau_max`` ``(N, n_substeps)`` (max over joints; ``n_substeps`` 0 at reset)."""
        gd = obs["goal_distance"][:, 0]
        return {
            "is_success": gd < SUCCESS_DISTANCE,
            "collision": collision,
            "goal_distance": gd,
            "min_clearance": obs["obstacle_distance"][:, 0],
            "torque_clipped": (ratios > 1.0).any(axis=1),
            # fmax with 0 first: a NaN ratio never wins
            "max_torque_ratio": np.fmax.reduce(ratios, axis=1, initial=0.0),
        }
