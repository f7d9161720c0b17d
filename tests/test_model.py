"""The G1 MJCF (robots/g1/g1.xml + scene.xml): structure, actuation, collision model, and that
the scene's solver settings hold a standing and a lying robot, in MuJoCo and MJX (CPU)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from stablemimic_jax.robots import g1

PRIMITIVES = {int(mujoco.mjtGeom.mjGEOM_CAPSULE), int(mujoco.mjtGeom.mjGEOM_SPHERE), int(mujoco.mjtGeom.mjGEOM_BOX)}

# BeyondMimic's gains are deliberately soft (10 Hz): the ankles' 2 x 28.5 Nm/rad is far below the
# ~225 Nm/rad of gravitational stiffness of the whole body over them, and the waist pitch is
# marginal for the torso, so a constant PD target cannot balance the default pose (it tips over
# the toes in ~1.5 s; a policy's feedback does the balancing in training). The standing tests
# therefore stiffen the same actuators through their target, ctrl = q0 + STAND_BOOST (q0 - q)
# (joint stiffness x9), which tests the model, contacts and solver, not a controller.
STAND_BOOST = 8.0


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(g1.scene_xml()))


@pytest.fixture(scope="module")
def mjx_model(model):
    from mujoco import mjx

    return mjx.put_model(model)


def _name(m, obj, i):
    return mujoco.mj_id2name(m, obj, i)


def _robot_geoms(m):
    return [g for g in range(m.ngeom) if m.geom_bodyid[g] != 0]


def _floor(m):
    return m.geom("floor").id


def lowest_geom_z(m, d) -> float:
    """Lowest world-z point over all robot collision geoms (after mj_kinematics)."""
    zs = []
    for g in _robot_geoms(m):
        p, R, s = d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3), m.geom_size[g]
        t = m.geom_type[g]
        if t == mujoco.mjtGeom.mjGEOM_SPHERE:
            zs.append(p[2] - s[0])
        elif t == mujoco.mjtGeom.mjGEOM_CAPSULE:
            zs.append(p[2] - abs(R[2, 2]) * s[1] - s[0])
        elif t == mujoco.mjtGeom.mjGEOM_BOX:
            zs.append(p[2] - np.abs(R[2, :]) @ s[:3])
        else:
            raise AssertionError(f"non-primitive geom {g}")
    return float(min(zs))


def _floor_contacts(m, d):
    fl = _floor(m)
    out = []
    for i in range(d.ncon):
        c = d.contact[i]
        if fl in (c.geom1, c.geom2):
            other = c.geom2 if c.geom1 == fl else c.geom1
            out.append((other, float(c.dist)))
    return out


# ---------------------------------------------------------------- structure and actuation


def test_sizes_and_mjx_load(model, mjx_model):
    assert (model.nq, model.nv, model.nu) == (36, 35, 29)
    assert mjx_model.nq == 36 and mjx_model.nv == 35 and mjx_model.nu == 29
    assert model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    assert model.key("stand").id >= 0


def test_joint_and_actuator_order(model):
    joints = tuple(_name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(1, model.njnt))
    assert joints == g1.JOINT_NAMES
    act_joints = tuple(_name(model, mujoco.mjtObj.mjOBJ_JOINT, model.actuator_trnid[a, 0])
                       for a in range(model.nu))
    assert act_joints == g1.JOINT_NAMES
    # qpos addresses follow the same order right after the 7 free-joint coordinates
    np.testing.assert_array_equal(model.jnt_qposadr[1:], np.arange(7, 36))


def test_actuation_matches_constants(model):
    kp = model.actuator_gainprm[:, 0]
    kv = -model.actuator_biasprm[:, 2]
    np.testing.assert_allclose(kp, g1.KP, rtol=1e-5)
    np.testing.assert_allclose(-model.actuator_biasprm[:, 1], g1.KP, rtol=1e-5)
    np.testing.assert_allclose(kv, g1.KD, rtol=1e-5)
    assert model.actuator_forcelimited.all()
    np.testing.assert_allclose(model.actuator_forcerange[:, 1], g1.EFFORT_LIMIT, rtol=1e-6)
    np.testing.assert_allclose(model.actuator_forcerange[:, 0], -g1.EFFORT_LIMIT, rtol=1e-6)
    np.testing.assert_allclose(model.dof_armature[6:], g1.JOINT_ARMATURE, rtol=1e-5)
    np.testing.assert_array_equal(model.dof_armature[:6], 0)
    # default pose inside the joint ranges; stand keyframe holds the default pose
    lo, hi = model.jnt_range[1:, 0], model.jnt_range[1:, 1]
    assert np.all(g1.DEFAULT_JOINT_POS > lo) and np.all(g1.DEFAULT_JOINT_POS < hi)
    key = model.key("stand")
    np.testing.assert_allclose(key.qpos[7:], g1.DEFAULT_JOINT_POS, atol=1e-6)
    np.testing.assert_allclose(key.ctrl, g1.DEFAULT_JOINT_POS, atol=1e-6)
    assert key.qpos[2] == pytest.approx(g1.STAND_HEIGHT, abs=1e-6)


# ---------------------------------------------------------------- collision model


def test_collision_geoms_are_primitives_and_hit_the_floor(model):
    m = model
    fl = _floor(m)
    colliding = [g for g in _robot_geoms(m) if m.geom_contype[g] or m.geom_conaffinity[g]]
    assert colliding, "no robot collision geoms"
    for g in colliding:
        assert m.geom_type[g] in PRIMITIVES, _name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
        mask = (m.geom_contype[g] & m.geom_conaffinity[fl]) | (m.geom_contype[fl] & m.geom_conaffinity[g])
        assert mask, f"{_name(m, mujoco.mjtObj.mjOBJ_GEOM, g)} cannot touch the floor"
    bodies = {_name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g]) for g in colliding}
    needed = {"pelvis", "torso_link"}
    for s in ("left", "right"):
        needed |= {f"{s}_shoulder_yaw_link", f"{s}_elbow_link", f"{s}_wrist_yaw_link",
                   f"{s}_hip_yaw_link", f"{s}_knee_link", f"{s}_ankle_roll_link"}
    assert needed <= bodies, needed - bodies
    names = {_name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in colliding}
    assert "head_collision" in names


def test_self_collision_only_through_explicit_pairs(model):
    from mujoco.mjx._src import collision_driver

    m = model
    fl = _floor(m)
    robot = _robot_geoms(m)
    for a in robot:  # no robot-robot pair from contype/conaffinity
        for b in robot:
            if a < b:
                mask = (m.geom_contype[a] & m.geom_conaffinity[b]) | (m.geom_contype[b] & m.geom_conaffinity[a])
                assert not mask
    pairs = list(collision_driver.geom_pairs(m))
    explicit = [p for p in pairs if p[2] >= 0]
    implicit = [p for p in pairs if p[2] < 0]
    assert len(explicit) == m.npair > 0
    assert all(fl in p[:2] for p in implicit)
    n_coll = sum(1 for g in robot if m.geom_contype[g] or m.geom_conaffinity[g])
    assert len(implicit) == n_coll


# ---------------------------------------------------------------- standing


def _stand_ctrl(qj):
    q0 = g1.DEFAULT_JOINT_POS.astype(np.float64)
    return q0 + STAND_BOOST * (q0 - qj)


def _upright(quat) -> float:
    w, x, y, z = quat
    return 1.0 - 2.0 * (x * x + y * y)  # z-axis of the pelvis dotted with world z


def test_stands_mujoco(model):
    m = model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("stand").id)
    mujoco.mj_forward(m, d)
    # keyframe height rests the soles on the floor
    assert lowest_geom_z(m, d) == pytest.approx(0.0, abs=2e-3)
    z0 = d.qpos[2]
    zs, ups = [], []
    for _ in range(int(2.0 / m.opt.timestep)):
        d.ctrl[:] = _stand_ctrl(d.qpos[7:])
        mujoco.mj_step(m, d)
        zs.append(d.qpos[2])
        ups.append(_upright(d.qpos[3:7]))
    assert np.max(np.abs(np.array(zs) - z0)) < 0.03
    assert min(ups) > 0.98
    assert np.linalg.norm(d.qpos[:2]) < 0.05
    feet = {_name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g]) for g, _ in _floor_contacts(m, d)}
    assert feet == set(g1.FEET)


def test_stands_mjx(model, mjx_model):
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    m = model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("stand").id)
    dx = mjx.put_data(m, d)
    q0 = jnp.asarray(g1.DEFAULT_JOINT_POS)

    def step(dx, _):
        qj = dx.qpos[7:]
        dx = dx.replace(ctrl=q0 + STAND_BOOST * (q0 - qj))
        dx = mjx.step(mjx_model, dx)
        return dx, (dx.qpos[2], dx.qpos[3:7])

    n = int(0.5 / m.opt.timestep)
    dx, (zs, quats) = jax.jit(lambda dx: jax.lax.scan(step, dx, None, length=n))(dx)
    zs, quats = np.asarray(zs), np.asarray(quats)
    assert np.all(np.isfinite(zs))
    assert np.max(np.abs(zs - d.qpos[2])) < 0.03
    assert min(_upright(q) for q in quats) > 0.98


# ---------------------------------------------------------------- lying


def lying_pose(prone: bool) -> np.ndarray:
    """Relaxed lying pose: legs straight, arms along the body resting on the floor."""
    q = np.zeros(29)
    J = g1.JOINT_NAMES.index
    for s, sg in (("left", 1), ("right", -1)):
        q[J(f"{s}_knee_joint")] = 0.1
        q[J(f"{s}_elbow_joint")] = 1.45  # pi/2 is a straight arm
        q[J(f"{s}_shoulder_roll_joint")] = 0.15 * sg
        # arms toward the floor: forward when face down, backward when face up
        q[J(f"{s}_shoulder_pitch_joint")] = -0.05 if prone else 0.15
        q[J(f"{s}_ankle_pitch_joint")] = 0.3 if prone else 0.0  # toes down when face down
    return q


@pytest.mark.parametrize("prone", [True, False], ids=["prone", "supine"])
def test_lying_settles(model, prone):
    m = model
    d = mujoco.MjData(m)
    qj = lying_pose(prone)
    ang = np.pi / 2 if prone else -np.pi / 2  # pelvis z-axis to +x (head forward), face down/up
    d.qpos[3:7] = [np.cos(ang / 2), 0, np.sin(ang / 2), 0]
    d.qpos[7:] = qj
    mujoco.mj_kinematics(m, d)
    d.qpos[2] += 0.01 - lowest_geom_z(m, d)  # drop from 1 cm
    assert 0.07 < d.qpos[2] < 0.2
    mujoco.mj_forward(m, d)
    min_dist = np.inf
    for _ in range(int(2.0 / m.opt.timestep)):
        d.ctrl[:] = qj
        mujoco.mj_step(m, d)
        fc = _floor_contacts(m, d)
        if fc:
            min_dist = min(min_dist, min(dist for _, dist in fc))
    assert min_dist > -0.01, min_dist
    touching = {_name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g, _ in _floor_contacts(m, d)}
    assert touching & {"pelvis_collision", "torso_collision"}, touching
    assert d.qpos[2] < 0.2
    assert np.abs(d.qvel[:3]).max() < 0.02 and np.abs(d.qvel).max() < 0.1
