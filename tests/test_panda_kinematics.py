"""policies.robots.panda (torch) against the MuJoCo model of rmp_envs.franka."""

from __future__ import annotations

import numpy as np
import pytest
import torch

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("gymnasium_robotics")  # the Franka assets (found without importing it)

from policies.robots import panda  # noqa: E402
from rmp_envs.franka import model as franka_model  # noqa: E402

pytestmark = pytest.mark.mujoco
torch.set_num_threads(1)

N_CONFIGS = 20


@pytest.fixture(scope="module")
def mj():
    model = franka_model.get_model(0)
    return model, mujoco.MjData(model)


@pytest.fixture(scope="module")
def configs():
    rng = np.random.default_rng(0)
    lo, hi = np.array(panda.JOINT_LOWER), np.array(panda.JOINT_UPPER)
    q = rng.uniform(lo, hi, size=(N_CONFIGS, 7))
    qd = rng.uniform(-1, 1, size=(N_CONFIGS, 7)) * np.array(panda.VELOCITY_LIMITS)
    return q, qd


def _forward(model, data, q):
    data.qpos[:] = q
    data.qvel[:] = 0.0
    mujoco.mj_forward(model, data)


def _link_body_ids(model):
    return [model.body(f"panda0_link{i}").id for i in range(8)]


def test_constants_match_model(mj):
    model, _ = mj
    bodies = _link_body_ids(model)
    np.testing.assert_allclose(model.body_pos[bodies], np.array(panda.BODY_POS), atol=1e-12)
    np.testing.assert_allclose(model.body_quat[bodies], np.array(panda.BODY_QUAT), atol=1e-12)
    joints = [model.joint(n).id for n in franka_model.ARM_JOINT_NAMES]
    assert [int(model.jnt_bodyid[j]) for j in joints] == bodies[1:]
    np.testing.assert_array_equal(model.jnt_axis[joints], np.tile([0.0, 0.0, 1.0], (7, 1)))
    np.testing.assert_array_equal(model.jnt_pos[joints], np.zeros((7, 3)))
    np.testing.assert_allclose(model.jnt_range[joints, 0], panda.JOINT_LOWER)
    np.testing.assert_allclose(model.jnt_range[joints, 1], panda.JOINT_UPPER)
    site = model.site("ee").id
    assert model.site_bodyid[site] == bodies[panda.EE_LINK]
    np.testing.assert_allclose(model.site_pos[site], panda.EE_OFFSET)
    acts = [model.actuator(f"panda0_joint{i}").id for i in range(1, 8)]
    np.testing.assert_allclose(model.actuator_ctrlrange[acts, 1], panda.TORQUE_LIMITS)
    assert len(panda.POINT_NAMES) == len(panda.POINT_LINKS) == len(panda.POINT_RADII)
    assert panda.ACCELERATION_LIMITS == (15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0)


def test_fk_matches_mujoco(mj, configs):
    model, data = mj
    q, _ = configs
    fk = panda.panda_fk(torch.tensor(q, dtype=torch.float64))
    bodies = _link_body_ids(model)
    site = model.site("ee").id
    for b in range(N_CONFIGS):
        _forward(model, data, q[b])
        np.testing.assert_allclose(fk.positions[b].numpy(), data.xpos[bodies], atol=1e-6)
        np.testing.assert_allclose(
            fk.rotations[b].numpy(), data.xmat[bodies].reshape(-1, 3, 3), atol=1e-6
        )
        np.testing.assert_allclose(fk.ee[b].numpy(), data.site_xpos[site], atol=1e-6)
        links = np.array(panda.POINT_LINKS)
        expect = data.xpos[bodies][links] + np.einsum(
            "kij,kj->ki",
            data.xmat[bodies].reshape(-1, 3, 3)[links],
            np.array((panda.EE_OFFSET, *panda.CONTROL_POINT_OFFSETS)),
        )
        np.testing.assert_allclose(fk.points[b].numpy(), expect, atol=1e-6)


def test_jacobians_match_mujoco(mj, configs):
    model, data = mj
    q, _ = configs
    x, jac, none = panda.panda_points(torch.tensor(q, dtype=torch.float64))
    assert none is None
    bodies = _link_body_ids(model)
    site = model.site("ee").id
    jacp = np.zeros((3, model.nv))
    for b in range(N_CONFIGS):
        _forward(model, data, q[b])
        mujoco.mj_jacSite(model, data, jacp, None, site)
        np.testing.assert_allclose(jac[b, 0].numpy(), jacp, atol=1e-6)
        for k in range(1, len(panda.POINT_NAMES)):
            mujoco.mj_jac(model, data, jacp, None, x[b, k].numpy(), bodies[panda.POINT_LINKS[k]])
            np.testing.assert_allclose(jac[b, k].numpy(), jacp, atol=1e-6)


def test_jdot_qd_finite_difference_and_autodiff(configs):
    q, qd = configs
    qt, qdt = torch.tensor(q), torch.tensor(qd)
    _, _, jdot_qd = panda.panda_points(qt, qdt)
    h = 1e-6
    _, jp, _ = panda.panda_points(qt + h * qdt)
    _, jm, _ = panda.panda_points(qt - h * qdt)
    fd = ((jp - jm) / (2 * h)) @ qdt[:, None, :, None]
    torch.testing.assert_close(jdot_qd, fd[..., 0], atol=1e-5, rtol=0)

    def jac_qd(qq):
        _, j, _ = panda.panda_points(qq)
        return (j @ qdt[:, None, :, None])[..., 0]

    _, ad = torch.func.jvp(jac_qd, (qt,), (qdt,))
    torch.testing.assert_close(jdot_qd, ad, atol=1e-9, rtol=1e-9)

    # velocities: J qd equals the time derivative of the points (autodiff)
    _, jac, _ = panda.panda_points(qt, qdt)
    _, xdot = torch.func.jvp(lambda qq: panda.panda_points(qq)[0], (qt,), (qdt,))
    torch.testing.assert_close((jac @ qdt[:, None, :, None])[..., 0], xdot, atol=1e-12, rtol=0)


def test_dtypes_and_batch_shapes(configs):
    q, qd = configs
    q32 = torch.tensor(q[:6], dtype=torch.float32).reshape(2, 3, 7)
    qd32 = torch.tensor(qd[:6], dtype=torch.float32).reshape(2, 3, 7)
    x, jac, jdq = panda.panda_points(q32, qd32)
    k = len(panda.POINT_NAMES)
    assert x.shape == (2, 3, k, 3) and jac.shape == (2, 3, k, 3, 7) and jdq.shape == (2, 3, k, 3)
    assert x.dtype == jac.dtype == jdq.dtype == torch.float32
    x64, jac64, jdq64 = panda.panda_points(q32.double(), qd32.double())
    torch.testing.assert_close(jac.double(), jac64, atol=1e-5, rtol=0)
    torch.testing.assert_close(x.double(), x64, atol=1e-5, rtol=0)
    torch.testing.assert_close(jdq.double(), jdq64, atol=1e-4, rtol=1e-4)
    fk = panda.panda_fk(torch.tensor(q[0]))
    assert fk.ee.shape == (3,) and fk.positions.shape == (8, 3)
    with pytest.raises(ValueError, match=r"shape \(\*batch, 7\)"):
        panda.panda_fk(torch.zeros(3, 6))
    with pytest.raises(ValueError, match="floating-point"):
        panda.panda_fk(torch.zeros(3, 7, dtype=torch.long))


def _geom_surface_points(model, data, geom, rng, n=1500):
    """World points on the surface of a collision geom (mesh: vertices plus face samples)."""
    gtype = int(model.geom_type[geom])
    size = model.geom_size[geom]
    if gtype == int(mujoco.mjtGeom.mjGEOM_MESH):
        mesh = model.geom_dataid[geom]
        va, vn = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
        fa, fn = model.mesh_faceadr[mesh], model.mesh_facenum[mesh]
        verts, faces = model.mesh_vert[va : va + vn], model.mesh_face[fa : fa + fn]
        idx = rng.integers(0, fn, n)
        a, b = rng.random((2, n, 1))
        flip = (a + b) > 1
        a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
        tri = verts[faces[idx]]
        local = np.vstack(
            [verts, tri[:, 0] + a * (tri[:, 1] - tri[:, 0]) + b * (tri[:, 2] - tri[:, 0])]
        )
    elif gtype == int(mujoco.mjtGeom.mjGEOM_CAPSULE):
        u = rng.normal(size=(n, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        local = u * size[0]
        local[:, 2] += rng.uniform(-size[1], size[1], n)
    elif gtype == int(mujoco.mjtGeom.mjGEOM_BOX):
        local = rng.uniform(-1, 1, (n, 3))
        axis = rng.integers(0, 3, n)
        local[np.arange(n), axis] = np.sign(local[np.arange(n), axis])
        local *= size[:3]
    else:  # pragma: no cover - the asset has no other collision geom types
        raise AssertionError(f"unexpected geom type {gtype}")
    return data.geom_xpos[geom] + local @ data.geom_xmat[geom].reshape(3, 3).T


def test_control_points_cover_collision_geoms(mj):
    """Fresh surface samples of every moving collision geom lie inside a sphere of its link.

    Link 7's spheres cover link 7, the hand and the welded fingers. Tolerance 1 mm (the fit grew
    every radius by 5 mm over its own samples; offsets are rounded to 0.1 mm).
    """
    model, data = mj
    rng = np.random.default_rng(123)
    q = rng.uniform(panda.JOINT_LOWER, panda.JOINT_UPPER, size=(3, 7))
    bodies = _link_body_ids(model)
    owner = {bodies[i]: i for i in range(1, 8)}
    owner[model.body("panda0_leftfinger").id] = 7
    owner[model.body("panda0_rightfinger").id] = 7
    radii = np.array(panda.POINT_RADII)
    links = np.array(panda.POINT_LINKS)
    checked = set()
    for qq in q:
        _forward(model, data, qq)
        centres = panda.panda_fk(torch.tensor(qq)).points.numpy()
        for geom in franka_model.robot_geom_ids(model):
            body = int(model.geom_bodyid[geom])
            if body not in owner:
                continue  # link 0 is fixed to the world
            link = owner[body]
            pts = _geom_surface_points(model, data, geom, rng)
            sel = (links == link) & (radii > 0)
            dist = np.linalg.norm(pts[:, None] - centres[None, sel], axis=-1) - radii[None, sel]
            worst = dist.min(axis=1).max()
            assert worst <= 1e-3, f"geom {geom} of link {link} sticks out by {worst:.4f} m"
            checked.add(geom)
    assert len(checked) == 7 + 1 + 2 * 13  # link 1-7 meshes, hand mesh, 13 finger geoms each
