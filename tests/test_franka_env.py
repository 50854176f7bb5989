"""rmp_envs.franka.env.FrankaObstacleEnv: checkers, determinism, inverse dynamics, errors, contacts."""

from __future__ import annotations

import functools
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("gymnasium_robotics")  # the Franka assets (found without importing it)

import gymnasium  # noqa: E402

from policies.robots import panda  # noqa: E402
from rmp_envs.franka import model as franka_model  # noqa: E402
from rmp_envs.franka import sim as franka_sim  # noqa: E402
from rmp_envs.franka import tasks as franka_tasks  # noqa: E402
from rmp_envs.franka.env import FrankaObstacleEnv  # noqa: E402

pytestmark = pytest.mark.mujoco
torch.set_num_threads(1)

TEST_ID = "rmp_envs_test/FrankaObstacle-v0"
INFO_KEYS = {
    "is_success",
    "collision",
    "goal_distance",
    "min_clearance",
    "torque_clipped",
    "max_torque_ratio",
}
# Warnings the checkers raise by design (documented in the env docstring): the action is a joint
# acceleration in rad/s^2, not a normalised [-1, 1] box; "obstacles" is an (n, 4) table.
EXPECTED_WARNINGS = ("symmetric and normalized", "unconventional shape")


@pytest.fixture(scope="module")
def env():
    e = FrankaObstacleEnv()
    yield e
    e.close()


@pytest.fixture(scope="module")
def registered():
    if TEST_ID not in gymnasium.registry:
        gymnasium.register(
            TEST_ID, entry_point="rmp_envs.franka.env:FrankaObstacleEnv", max_episode_steps=500
        )
    return TEST_ID


def _unexpected(records):
    return [
        str(r.message) for r in records if not any(e in str(r.message) for e in EXPECTED_WARNINGS)
    ]


@functools.cache
def _has_gl() -> bool:
    """Whether MuJoCo can open an offscreen context; probed in a subprocess, because a missing
    GL backend can crash the process instead of raising."""
    probe = (
        "import mujoco; m = mujoco.MjModel.from_xml_string('<mujoco/>'); "
        "r = mujoco.Renderer(m, 8, 8); r.close()"
    )
    try:
        res = subprocess.run([sys.executable, "-c", probe], capture_output=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return res.returncode == 0


def test_gymnasium_check_env(registered):
    from gymnasium.utils.env_checker import check_env

    kwargs = {} if _has_gl() else {"skip_render_check": True}
    e = gymnasium.make(registered)
    with warnings.catch_warnings(record=True) as records:
        warnings.simplefilter("always")
        check_env(e.unwrapped, **kwargs)
    e.close()
    assert _unexpected(records) == []


def test_sb3_check_env(env):
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    with warnings.catch_warnings(record=True) as records:
        warnings.simplefilter("always")
        sb3_checker.check_env(env, warn=True)
    assert _unexpected(records) == []


def test_reset_restores_integration_state(env):
    from gymnasium.envs.mujoco.utils import check_mujoco_reset_state

    check_mujoco_reset_state(env, seed=7)
    # and explicitly: qpos, qvel, act, time, warmstart after stepping
    env.reset(seed=3)
    first = (env.data.qpos.copy(), env.data.qvel.copy(), env.data.act.copy(), env.data.time)
    warm = env.data.qacc_warmstart.copy()
    for _ in range(5):
        env.step(env.action_space.sample() * 0.1)
    env.reset(seed=3)
    np.testing.assert_array_equal(env.data.qpos, first[0])
    np.testing.assert_array_equal(env.data.qvel, first[1])
    np.testing.assert_array_equal(env.data.act, first[2])
    assert env.data.time == first[3]
    np.testing.assert_array_equal(env.data.qacc_warmstart, warm)


def test_seeded_determinism():
    envs = [FrankaObstacleEnv(layout="random", n_obstacles=2) for _ in range(2)]
    obs = [e.reset(seed=11)[0] for e in envs]
    rng = np.random.default_rng(0)
    for _ in range(10):
        a = (rng.uniform(-0.3, 0.3, 7) * np.array(panda.ACCELERATION_LIMITS)).astype(np.float32)
        obs = [e.step(a)[0] for e in envs]
        for key in obs[0]:
            np.testing.assert_array_equal(obs[0][key], obs[1][key])
    other = FrankaObstacleEnv(layout="random", n_obstacles=2).reset(seed=12)[0]
    assert not np.array_equal(other["goal"], envs[0].reset(seed=11)[0]["goal"])


def test_inverse_dynamics_realises_commanded_acceleration(env):
    """Without clipping, qd changes by exactly control_period * action (Euler, INVDISCRETE)."""
    obs, _ = env.reset(seed=5)
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(10):
        a = rng.uniform(-0.3, 0.3, 7) * np.array(panda.ACCELERATION_LIMITS)
        qd0 = obs["qd"]
        obs, _, terminated, _, info = env.step(a)
        assert not terminated
        if info["torque_clipped"]:
            continue
        assert 0.0 < info["max_torque_ratio"] <= 1.0
        np.testing.assert_allclose((obs["qd"] - qd0) / env.control_period, a, atol=1e-8, rtol=0)
        checked += 1
    assert checked >= 8


def _reference_step(env, action):
    """One step by the route the env's manual states: per substep ``qacc = action``,
    ``mj_inverse``, ``ctrl = clip(torque)``, ``mj_step``; then ``mj_forward``. Returns the
    torques ``(n_substeps, 7)`` and whether a substep had a constraint (contact, joint limit)."""
    m, d = env.model, env.data
    lo, hi = m.actuator_ctrlrange.T
    taus, constrained = [], False
    for _ in range(env.n_substeps):
        d.qacc[:] = action
        mujoco.mj_inverse(m, d)
        constrained |= d.nefc > 0
        taus.append(d.qfrc_inverse.copy())
        d.ctrl[:] = np.clip(taus[-1], lo, hi)
        mujoco.mj_step(m, d)
    mujoco.mj_forward(m, d)
    return np.array(taus), constrained


@pytest.mark.parametrize(
    "case",
    [
        # into a joint-4 limit (a constraint without contact), asset damping: torques clip
        dict(q=(0.0, -0.3, 0.0, -0.6, 0.0, 1.5, 0.8), qd=(0, 0, 0, 3.0, 0, 0, 0), damping=None),
        # turning about joint 1 into an obstacle: contact substeps, then the collision step
        dict(q=panda.HOME_Q, qd=(0,) * 7, damping=1.0, hit=True),
    ],
    ids=["joint-limit", "contact"],
)
def test_step_is_inverse_dynamics_then_mj_step_bitwise(case):
    """The env's mj_step1 / mj_inverseSkip / mj_step2 calls are mj_inverse + mj_step of the same
    state, operation for operation: the MjData of both routes stay equal bit for bit."""
    obstacle = (0.3 * np.cos(np.pi / 4), 0.3 * np.sin(np.pi / 4), 0.05, 0.6)
    task = dict(q=case["q"], qd=case["qd"], goal=(0.5, -0.2, 0.4), obstacles=[obstacle])
    env, ref = (FrankaObstacleEnv(joint_damping=case["damping"]) for _ in range(2))
    env.reset(options=task)
    ref.reset(options=task)
    rng = np.random.default_rng(0)
    constrained = clipped = False
    for _ in range(60):
        a = rng.uniform(-0.5, 0.5, 7) * np.array(panda.ACCELERATION_LIMITS)
        if case.get("hit"):
            a[0] = 5.0
        a = a.astype(np.float32)
        _, _, terminated, _, info = env.step(a)
        taus, con = _reference_step(ref, a.astype(np.float64))
        constrained |= con
        clipped |= info["torque_clipped"]
        for field in ("qpos", "qvel", "qacc_warmstart", "xpos", "site_xpos", "actuator_force"):
            assert np.array_equal(getattr(env.data, field), getattr(ref.data, field)), field
        assert env.data.ncon == ref.data.ncon
        assert info["max_torque_ratio"] == (np.abs(taus) / env.sim.tau_max).max()
        if terminated:
            break
    assert constrained and clipped
    assert terminated == bool(case.get("hit")) and info["collision"] == terminated


def test_step_recomputes_the_state_written_between_steps():
    """A step starts from qpos / qvel as they are: a state written into MjData without
    mj_forward steps as the same state with mj_forward."""
    envs = [FrankaObstacleEnv() for _ in range(2)]
    a = np.full(7, 0.5, np.float32)
    for e in envs:
        e.reset(seed=1)
        e.step(a)
        e.data.qpos[1] += 0.05
        e.data.qvel[0] += 0.3
    mujoco.mj_forward(envs[0].model, envs[0].data)
    out = [e.step(a) for e in envs]
    for k, v in out[0][0].items():
        assert np.array_equal(v, out[1][0][k]), k
    assert out[0][1:] == out[1][1:]


def test_torque_clipping_reported():
    """With the asset's heavy damping (100 Ns/rad) holding 2 rad/s needs 200 Nm > 87 Nm."""
    e = FrankaObstacleEnv(joint_damping=None)
    qd = np.array([2.0, 0, 0, 0, 0, 0, 0])
    obs, _ = e.reset(seed=5, options={"q": panda.HOME_Q, "qd": qd})
    obs, _, _, _, info = e.step(np.zeros(7, np.float32))
    assert info["torque_clipped"] and info["max_torque_ratio"] > 2.0
    assert obs["qd"][0] < 2.0 - 0.1  # the clipped torque cannot hold the velocity
    np.testing.assert_allclose(e.data.actuator_force[0], 87.0)  # pushes against the damping


def test_info_keys_and_fresh_objects(env):
    obs, info = env.reset(seed=0)
    assert set(info) == INFO_KEYS and info["max_torque_ratio"] == 0.0
    obs2, _, _, _, info2 = env.step(np.zeros(7, np.float32))
    assert set(info2) == INFO_KEYS and info2 is not info
    assert info["min_clearance"] == obs["obstacle_distance"][0]
    np.testing.assert_allclose(obs2["ee"], env.data.site_xpos[env.model.site("ee").id])
    obs2["q"][:] = 99.0
    assert not np.any(env.data.qpos == 99.0)
    # the ee observation agrees with the torch kinematics
    fk = panda.panda_fk(torch.tensor(env.data.qpos[:7].copy()))
    np.testing.assert_allclose(
        fk.ee.numpy(), env.data.site_xpos[env.model.site("ee").id], atol=1e-9
    )


def test_replay_task_with_options():
    e = FrankaObstacleEnv(layout="random")
    obs, _ = e.reset(seed=21)
    options = {
        "q": obs["q"],
        "qd": np.full(7, 0.1),
        "goal": obs["goal"],
        "obstacles": obs["obstacles"],
    }
    again, _ = FrankaObstacleEnv().reset(seed=99, options=options)
    for key in ("q", "goal", "obstacles"):
        np.testing.assert_array_equal(again[key], obs[key])
    np.testing.assert_array_equal(again["qd"], options["qd"])
    task = franka_tasks.sample_task(np.random.default_rng(0), 3, "test")
    assert set(task) == {"q", "qd", "goal", "obstacles"} and task["obstacles"].shape == (3, 4)
    np.testing.assert_array_equal(task["obstacles"], np.array(franka_tasks.LAYOUTS["test"]))


def test_sampled_tasks_are_valid():
    rng = np.random.default_rng(0)
    for layout in ("train", "test", "random"):
        for n in (1, 2, 3):
            task = franka_tasks.sample_task(rng, n, layout)
            franka_tasks.validate_goal(task["goal"])
            franka_tasks.validate_obstacles(task["obstacles"], n)
            pts = panda.panda_fk(torch.tensor(task["q"])).points.numpy()[1:]
            clear = franka_tasks.cylinder_clearance(
                pts, np.array(panda.CONTROL_POINT_RADII), task["obstacles"]
            )
            assert clear.min() >= franka_tasks.START_CLEARANCE
    assert not np.array_equal(franka_tasks.LAYOUTS["train"], franka_tasks.LAYOUTS["test"])


@pytest.mark.parametrize(
    ("action", "match"),
    [
        (np.zeros(6, np.float32), r"shape \(7,\)"),
        (np.zeros((1, 7), np.float32), r"shape \(7,\)"),
        (np.zeros(7, np.int64), "float array"),
        (np.array([np.nan, 0, 0, 0, 0, 0, 0]), "NaN or inf"),
        (np.array([0, np.inf, 0, 0, 0, 0, 0]), "NaN or inf"),
        (np.array([0, 8.0, 0, 0, 0, 0, 0]), r"out of bounds at joints \[1\].*np.clip"),
    ],
)
def test_bad_actions_raise(env, action, match):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)


def test_bad_task_arguments_raise(env):
    with pytest.raises(ValueError, match="n_obstacles must be 1, 2 or 3"):
        FrankaObstacleEnv(n_obstacles=4)
    with pytest.raises(ValueError, match="layout must be"):
        FrankaObstacleEnv(layout="hard")
    with pytest.raises(ValueError, match=r"multiple of the 0\.002 s"):
        FrankaObstacleEnv(control_period=0.003)
    with pytest.raises(ValueError, match="goes through the robot base"):
        FrankaObstacleEnv(obstacles=[(0.1, 0.0, 0.05, 0.4)])
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"goal_xyz": (0.5, 0, 0.3)})
    with pytest.raises(ValueError, match="out of reach"):
        env.reset(options={"goal": (1.2, 0.0, 0.3)})
    with pytest.raises(ValueError, match="below the floor"):
        env.reset(options={"goal": (0.5, 0.0, -0.1)})
    with pytest.raises(ValueError, match="goes through the robot base"):
        env.reset(options={"obstacles": [(0.0, 0.1, 0.05, 0.4)]})
    with pytest.raises(ValueError, match=r"shape \(n_obstacles, 4\)"):
        env.reset(options={"obstacles": [(0.5, 0.1, 0.05)]})
    with pytest.raises(ValueError, match="expected 1 obstacles"):
        env.reset(options={"obstacles": [(0.5, 0.1, 0.05, 0.4)] * 2})
    with pytest.raises(ValueError, match="outside the joint limits at joints \\[3\\]"):
        env.reset(options={"q": (0, 0, 0, 0.0, 0, 0, 0)})


def test_collision_terminates(env):
    """An obstacle on the path of the arm turning about joint 1: the episode ends with a collision."""
    obstacle = (0.3 * np.cos(np.pi / 4), 0.3 * np.sin(np.pi / 4), 0.05, 0.6)
    _, info = env.reset(
        seed=0, options={"q": panda.HOME_Q, "goal": (0.5, -0.2, 0.4), "obstacles": [obstacle]}
    )
    assert not info["collision"] and info["min_clearance"] > 0
    a = np.zeros(7, np.float32)
    a[0] = 5.0
    for _ in range(100):
        _, reward, terminated, truncated, info = env.step(a)
        if terminated:
            break
    assert terminated and info["collision"] and not truncated
    assert reward < -9.0
    assert info["min_clearance"] < 0.02  # the spheres cover the geometry


def test_success_terminates(env):
    obs, _ = env.reset(seed=0, options={"q": panda.HOME_Q})
    ee = obs["ee"]
    obs, info = env.reset(seed=0, options={"q": panda.HOME_Q, "goal": ee + 0.01})
    assert info["is_success"]
    _, reward, terminated, _, info = env.step(np.zeros(7, np.float32))
    assert terminated and info["is_success"] and reward > 0.9


def test_moved_obstacles_collide_like_a_recompiled_model():
    """set_obstacles (no recompile) gives the same contacts as a model compiled with the obstacle."""
    obstacle = (0.35, 0.1, 0.07, 0.55)
    q = np.array(panda.HOME_Q)
    moved = franka_model.get_model(1)
    franka_model.set_obstacles(moved, [obstacle])
    spec = franka_model.build_spec(1)
    spec.body("obstacle0").pos = [obstacle[0], obstacle[1], 0.0]
    geom = spec.geom("obstacle0")
    geom.size = [obstacle[2], obstacle[3] / 2, 0.0]
    geom.pos = [0.0, 0.0, obstacle[3] / 2]
    fresh = spec.compile()
    contacts = []
    for m in (moved, fresh):
        d = mujoco.MjData(m)
        d.qpos[:7] = q
        mujoco.mj_forward(m, d)
        contacts.append(
            sorted((int(c.geom[0]), int(c.geom[1]), round(float(c.dist), 9)) for c in d.contact)
        )
    assert contacts[0] == contacts[1] and len(contacts[0]) > 0


def test_render_rgb_array():
    if not _has_gl():
        pytest.skip("no OpenGL context (set MUJOCO_GL=egl or osmesa)")
    e = FrankaObstacleEnv(render_mode="rgb_array", width=64, height=48)
    e.reset(seed=0)
    frame = e.render()
    e.close()
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8 and frame.std() > 0


# ---------------------------------------------------------------------------------------------
# reset(options=...): a goal inside an obstacle, a start in collision
# ---------------------------------------------------------------------------------------------


def test_goal_inside_an_obstacle_is_refused(env):
    with pytest.raises(ValueError) as info:
        env.reset(seed=0, options={"goal": (0.5, 0.0, 0.2)})  # inside the train-layout cylinder
    assert str(info.value) == (
        "goal [0.5, 0.0, 0.2] lies inside obstacle 0 [0.5, 0.0, 0.06, 0.45] (rows x, y, radius, "
        "height; clearance -0.06 m <= 0): the end effector cannot reach it without a collision; "
        "move options['goal'] out of the cylinder (sampled goals keep 0.08 m) or move the obstacle"
    )
    two = FrankaObstacleEnv(n_obstacles=2, layout="test")
    rows = np.array(franka_tasks.LAYOUTS["test"][:2])
    goal = (rows[1, 0], rows[1, 1] + 0.02, 0.1)  # in the second cylinder
    with pytest.raises(ValueError, match=r"lies inside obstacle 1 \[0.55, -0.25, 0.05, 0.3\]"):
        two.reset(seed=0, options={"goal": goal})
    # just above the cylinder top is outside: accepted
    _, info = two.reset(seed=0, options={"goal": (rows[1, 0], rows[1, 1], rows[1, 3] + 0.05)})
    assert not info["collision"]


def test_start_in_collision_is_refused(env):
    with pytest.raises(ValueError) as info:
        env.reset(seed=0, options={"q": panda.HOME_Q, "obstacles": [(0.3, 0.0, 0.1, 0.8)]})
    msg = str(info.value)
    assert msg.startswith(
        "the initial configuration (options['q']) [0.0, -0.7854, 0.0, -2.3562, 0.0, 0.0, 0.7854] "
        "is in collision: panda0_link5 touches obstacle 0 [0.3, 0.0, 0.1, 0.8] (penetration "
    ), msg
    assert msg.endswith(
        "choose a q whose arm clears every obstacle and the floor (sampled starts keep 0.03 m "
        "between the control-point spheres and the obstacles), or move the obstacles. Reset "
        "again before stepping."
    ), msg
    assert msg.count("panda0_link6 touches obstacle 0") == 1  # one line per link and obstacle
    with pytest.raises(ValueError, match=r"panda0_link6 touches the floor \(penetration 0.0167"):
        env.reset(seed=0, options={"q": (0.0, 1.7, 0.0, -0.5, 0.0, 0.5, 0.0)})
    # the env is usable again after a valid reset
    _, info = env.reset(seed=0)
    assert not info["collision"]


def test_none_options_mean_sample(env):
    a, _ = env.reset(seed=3)
    b, _ = env.reset(seed=3, options={"q": None, "qd": None, "goal": None, "obstacles": None})
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    with pytest.raises(ValueError, match=r"options must be a dict with keys among \['goal', "):
        env.reset(options=[("q", panda.HOME_Q)])


def test_address_slices_index_as_the_address_arrays():
    """The substep loop indexes MjData by basic slices where the addresses are consecutive (the
    shipped model); an env forced onto the address arrays steps bitwise the same."""
    assert franka_sim._as_index(np.array([3, 4, 5])) == slice(3, 6)
    idx = np.array([0, 2, 3])
    assert franka_sim._as_index(idx) is idx
    fast, ref = FrankaObstacleEnv(n_obstacles=2), FrankaObstacleEnv(n_obstacles=2)
    assert fast.sim._dof_ix == slice(0, 7) and fast.sim._act_ix == slice(0, 7)
    s = ref.sim
    s._dof_ix, s._qpos_ix, s._act_ix = s._dof_adr, s._qpos_adr, s._act_ids
    rng = np.random.default_rng(0)
    for env in (fast, ref):
        env.reset(seed=5)
    for _ in range(40):
        a = rng.uniform(fast.action_space.low, fast.action_space.high).astype(np.float32)
        out = [env.step(a) for env in (fast, ref)]
        for k, v in out[0][0].items():
            assert np.array_equal(v, out[1][0][k]), k
        assert out[0][1:] == out[1][1:]
