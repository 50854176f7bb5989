"""MuJoCo model of the Franka Panda obstacle task, assembled with :class:`mujoco.MjSpec`.

The robot comes from the Franka assets shipped inside gymnasium-robotics
(``envs/assets/kitchen_franka/franka_assets``, Apache-2.0; originally vikashplus/franka). Only the asset
XML and meshes are used; gymnasium-robotics' own environments are never imported (they break on
recent MuJoCo releases).

Changes made to the asset, in :func:`build_spec`:

* The two finger slide joints and their actuators are removed: the fingers are rigidly welded to
  ``panda0_link7`` in the closed position (finger joint = 0). Their collision capsules stay.
* The seven position servos become torque motors: ``gainprm[0] = 1``, ``biasprm = 0``,
  ``ctrlrange = forcerange`` (87 Nm for joints 1-4, 12 Nm for joints 5-7), gear 1, so
  ``ctrl`` is the joint torque in Nm.
* Joint damping. The asset's heavy damping (100 Ns/rad on joints 1-4, 10 on 5-7) exists to stabilise
  its stiff position servos; under torque control it would eat most of the torque budget
  (100 Ns/rad x 1 rad/s = 100 Nm > 87 Nm). It is replaced by ``joint_damping`` (default
  :data:`DEFAULT_JOINT_DAMPING` = 1 Ns/rad on every joint); pass ``joint_damping=None`` to keep
  the asset's values. Inverse dynamics compensates whatever damping is used.
* Robot self-collision is disabled (robot geoms get ``contype=1, conaffinity=0``; floor and obstacles
  ``contype=1, conaffinity=1``), so the only contacts are robot-obstacle and robot-floor. Robot geom
  margins are set to 0 so every contact is a penetration.
* Added: a site ``ee`` at the asset's ``end_effector`` site (``panda0_link7`` frame, 0.21 m along its
  z axis, the point between the finger pads), ``n_obstacles`` static bodies ``obstacle{i}`` each
  with one vertical cylinder geom ``obstacle{i}`` standing on the floor, and a visual-only site
  ``goal``.
* ``mjENBL_INVDISCRETE`` is enabled so ``mj_inverse`` returns the force that the (Euler) integrator
  then applies exactly. Timestep :data:`TIMESTEP` = 2 ms. Gravity is on.

The asset's joint 6 is offset by -pi/2 from Franka's DH convention (its range is -1.6573..2.1127
instead of -0.0175..3.7525); the joint ranges used everywhere are the model's.

Obstacle placement changes per task, so the compiled model is cached per number of obstacles and
the obstacles are moved at reset by :func:`set_obstacles` (body position, geom size, bounding
radius and bounding boxes), not recompiled (a compile costs about 0.4 s, mostly mesh loading).
"""

from __future__ import annotations

import functools
import importlib.util
import os
from collections.abc import Sequence

import numpy as np

try:
    import mujoco
except ImportError as exc:  # pragma: no cover - depends on the environment
    raise ImportError(
        'The Franka environment needs MuJoCo: pip install "rmp-envs[mujoco]"'
    ) from exc

__all__ = [
    "ARM_JOINT_NAMES",
    "DEFAULT_JOINT_DAMPING",
    "ROBOT_BODY_NAMES",
    "TIMESTEP",
    "build_model",
    "build_spec",
    "franka_assets_dir",
    "get_model",
    "obstacle_ids",
    "robot_geom_ids",
    "set_goal",
    "set_obstacles",
]

TIMESTEP = 0.002
DEFAULT_JOINT_DAMPING = 1.0
ARM_JOINT_NAMES = tuple(f"robot:panda0_joint{i}" for i in range(1, 8))
ROBOT_BODY_NAMES = (
    *(f"panda0_link{i}" for i in range(8)),
    "panda0_leftfinger",
    "panda0_rightfinger",
)
_FINGER_JOINTS = ("robot:panda0_finger_joint1", "robot:panda0_finger_joint2")
_FINGER_ACTUATORS = ("r_gripper_finger_joint", "l_gripper_finger_joint")


def franka_assets_dir() -> str:
    """Return the folder with the Franka asset XML files inside gymnasium-robotics.

    Located with ``importlib.util.find_spec`` so gymnasium-robotics is never imported.

    Raises:
        ImportError: if gymnasium-robotics is not installed or lacks the assets.
    """
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or spec.origin is None:
        raise ImportError(
            "The Franka environment needs the Franka assets of gymnasium-robotics: "
            'pip install "rmp-envs[mujoco]"'
        )
    path = os.path.join(
        os.path.dirname(spec.origin), "envs", "assets", "kitchen_franka", "franka_assets"
    )
    if not os.path.isfile(os.path.join(path, "chain.xml")):
        raise ImportError(
            f"gymnasium-robotics is installed but {path} has no chain.xml; reinstall it with "
            'pip install --force-reinstall "rmp-envs[mujoco]"'
        )
    return path


def _wrapper_xml(assets: str) -> str:
    return f"""<mujoco model="franka_obstacle">
  <include file="{assets}/assets.xml"/>
  <compiler angle="radian" meshdir="{assets}/meshes"/>
  <include file="{assets}/basic_scene.xml"/>
  <worldbody>
    <include file="{assets}/chain.xml"/>
  </worldbody>
  <include file="{assets}/actuator.xml"/>
</mujoco>"""


def build_spec(n_obstacles: int = 1, joint_damping: float | None = DEFAULT_JOINT_DAMPING):
    """Assemble the task's :class:`mujoco.MjSpec` (see the module docstring for the edits).

    Args:
        n_obstacles: number of cylinder obstacles (bodies and geoms ``obstacle0``, ...). They are
            placed out of the way (x = 10 + i m) until :func:`set_obstacles` moves them.
        joint_damping: viscous damping of the 7 arm joints in Ns/rad; ``None`` keeps the asset's.

    Returns:
        The edited, uncompiled spec.
    """
    if int(n_obstacles) != n_obstacles or n_obstacles < 0:
        raise ValueError(f"n_obstacles must be a non-negative integer, got {n_obstacles!r}")
    if joint_damping is not None and not (joint_damping >= 0.0):
        raise ValueError(f"joint_damping must be >= 0 or None, got {joint_damping!r}")
    spec = mujoco.MjSpec.from_string(_wrapper_xml(franka_assets_dir()))
    spec.option.timestep = TIMESTEP
    spec.option.gravity = [0.0, 0.0, -9.81]

    for name in _FINGER_ACTUATORS:
        spec.delete(spec.actuator(name))
    for name in _FINGER_JOINTS:
        spec.delete(spec.joint(name))

    for name in ARM_JOINT_NAMES:
        joint = spec.joint(name)
        if joint_damping is not None:
            damping = np.zeros(len(np.atleast_1d(joint.damping)))
            damping[0] = float(joint_damping)
            joint.damping = damping
    for actuator in spec.actuators:
        lo, hi = float(actuator.forcerange[0]), float(actuator.forcerange[1])
        actuator.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        actuator.biastype = mujoco.mjtBias.mjBIAS_NONE
        gain = np.zeros(len(actuator.gainprm))
        gain[0] = 1.0
        actuator.gainprm = gain
        actuator.biasprm = np.zeros(len(actuator.biasprm))
        actuator.gear = np.array([1.0, 0, 0, 0, 0, 0])
        actuator.ctrlrange = [lo, hi]
        actuator.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        actuator.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE

    for body_name in ROBOT_BODY_NAMES:
        for geom in spec.body(body_name).geoms:
            if geom.contype or geom.conaffinity:
                geom.contype = 1
                geom.conaffinity = 0
                geom.margin = 0.0
                geom.gap = 0.0

    spec.body("panda0_link7").add_site(
        name="ee", pos=[0.0, 0.0, 0.21], size=[0.01, 0.0, 0.0], rgba=[1.0, 0.2, 0.2, 1.0]
    )
    world = spec.worldbody
    world.add_site(
        name="goal",
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        pos=[0.5, 0.0, 0.5],
        size=[0.025, 0.0, 0.0],
        rgba=[0.1, 0.9, 0.1, 0.6],
    )
    for i in range(int(n_obstacles)):
        body = world.add_body(name=f"obstacle{i}", pos=[10.0 + i, 0.0, 0.0])
        body.add_geom(
            name=f"obstacle{i}",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[0.05, 0.2, 0.0],
            pos=[0.0, 0.0, 0.2],
            contype=1,
            conaffinity=1,
            rgba=[0.85, 0.35, 0.2, 1.0],
        )
    return spec


def build_model(n_obstacles: int = 1, joint_damping: float | None = DEFAULT_JOINT_DAMPING):
    """Compile :func:`build_spec` and enable ``mjENBL_INVDISCRETE``. Returns a fresh ``MjModel``."""
    model = build_spec(n_obstacles, joint_damping).compile()
    model.opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_INVDISCRETE)
    return model


@functools.lru_cache(maxsize=8)
def _cached_model(n_obstacles: int, joint_damping: float | None):
    return build_model(n_obstacles, joint_damping)


def get_model(n_obstacles: int = 1, joint_damping: float | None = DEFAULT_JOINT_DAMPING):
    """Return a private copy of the cached compiled model for ``n_obstacles`` (cheap, no recompile)."""
    return _copy_model(_cached_model(int(n_obstacles), joint_damping))


def _copy_model(model):
    import copy

    return copy.copy(model)


def robot_geom_ids(model) -> np.ndarray:
    """Ids of the robot's collision geoms (contype != 0) in ``model``."""
    bodies = {model.body(name).id for name in ROBOT_BODY_NAMES}
    return np.array(
        [
            g
            for g in range(model.ngeom)
            if int(model.geom_bodyid[g]) in bodies and int(model.geom_contype[g]) != 0
        ],
        dtype=np.int64,
    )


def obstacle_ids(model) -> tuple[np.ndarray, np.ndarray]:
    """Body and geom ids ``(n_obstacles,)`` of the cylinders ``obstacle0``, ``obstacle1``, ..."""
    bodies, geoms = [], []
    while (b := mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"obstacle{len(bodies)}")) >= 0:
        geoms.append(model.geom(f"obstacle{len(bodies)}").id)
        bodies.append(b)
    return np.array(bodies, dtype=np.int64), np.array(geoms, dtype=np.int64)


def set_obstacles(
    model,
    obstacles: Sequence[Sequence[float]] | np.ndarray,
    ids: tuple[np.ndarray, np.ndarray] | None = None,
) -> None:
    """Move and resize the cylinder obstacles in place.

    Args:
        model: a model from :func:`get_model` / :func:`build_model`.
        obstacles: ``(n_obstacles, 4)`` rows ``(x, y, radius, height)`` in m; each cylinder stands
            on the floor (z from 0 to height).
        ids: :func:`obstacle_ids` of ``model``, if at hand (else looked up by name).

    Updates ``body_pos``, ``geom_pos``, ``geom_size``, ``geom_rbound``, ``geom_aabb`` and the body's
    bounding-volume node so broad- and mid-phase collision stay exact. Call ``mj_forward`` after.
    """
    obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, 4)
    bodies, geoms = obstacle_ids(model) if ids is None else ids
    if len(obstacles) > len(bodies):
        raise ValueError(
            f"the model has {len(bodies)} obstacles, got {len(obstacles)} rows of obstacles"
        )
    for (x, y, radius, height), body, geom in zip(obstacles.tolist(), bodies, geoms, strict=False):
        half = 0.5 * height
        model.body_pos[body] = (x, y, 0.0)
        model.geom_pos[geom] = (0.0, 0.0, half)
        model.geom_size[geom] = (radius, half, 0.0)
        model.geom_rbound[geom] = np.hypot(radius, half)
        model.geom_aabb[geom] = (0.0, 0.0, 0.0, radius, radius, half)
        adr, num = int(model.body_bvhadr[body]), int(model.body_bvhnum[body])
        if num:
            model.bvh_aabb[adr] = (0.0, 0.0, half, radius, radius, half)


def set_goal(model, goal: Sequence[float] | np.ndarray) -> None:
    """Move the visual ``goal`` site (world frame, m)."""
    model.site_pos[model.site("goal").id] = np.asarray(goal, dtype=np.float64)
