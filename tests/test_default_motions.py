"""The embedded default motions (motions/*.csv, written by motions/make_default_motions.py)."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from stablemimic_jax.robots import g1

MOTIONS = Path(__file__).resolve().parents[1] / "motions"
FPS = 30
# frames as documented in motions/README.md (duration * 30 + 1)
CLIPS = {"dance_default": 514, "getup_prone": 232, "getup_supine": 205, "stand": 751}
TOL = 0.01  # a geom within 1 cm of the floor touches it


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(g1.scene_xml()))


def load(name: str) -> np.ndarray:
    return np.loadtxt(MOTIONS / f"{name}.csv", delimiter=",", ndmin=2)


def _geom_low(m, d, g) -> float:
    p, R, s = d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3), m.geom_size[g]
    if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE:
        return p[2] - s[0]
    if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return p[2] - abs(R[2, 2]) * s[1] - s[0]
    return p[2] - np.abs(R[2, :]) @ s[:3]


def _planted(m, d, side: str) -> bool:
    """Whole sole (heel and toe of both foot capsules) within TOL of the floor."""
    zs = []
    for part in ("in", "out"):
        g = m.geom(f"{side}_foot_{part}_collision").id
        p, R, s = d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3), m.geom_size[g]
        zs += [p[2] + R[2, 2] * s[1] - s[0], p[2] - R[2, 2] * s[1] - s[0]]
    return max(zs) < TOL


def _trunk_down(m, d) -> bool:
    names = ("pelvis", "torso", "head", "left_thigh", "right_thigh")
    return min(_geom_low(m, d, m.geom(f"{n}_collision").id) for n in names) < TOL


def kinematics(m, frames):
    """Per frame: lowest robot-geom z, pelvis z, planted flags and foot-site xy, trunk contact."""
    d = mujoco.MjData(m)
    geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] != 0]
    sites = {s: m.site(f"{s}_foot").id for s in ("left", "right")}
    out = []
    for f in frames:
        d.qpos[:3] = f[:3]
        d.qpos[3:7] = [f[6], f[3], f[4], f[5]]  # xyzw -> wxyz
        d.qpos[7:] = f[7:]
        mujoco.mj_kinematics(m, d)
        out.append(dict(
            low=min(_geom_low(m, d, g) for g in geoms),
            z=f[2],
            planted={s: _planted(m, d, s) for s in sites},
            foot={s: d.site_xpos[i][:2].copy() for s, i in sites.items()},
            trunk=_trunk_down(m, d),
        ))
    return out


@pytest.fixture(scope="module")
def clips(model):
    return {name: (load(name), kinematics(model, load(name))) for name in CLIPS}


@pytest.mark.parametrize("name", list(CLIPS))
def test_format_and_ranges(model, name):
    f = load(name)
    assert f.shape == (CLIPS[name], 36)
    assert np.isfinite(f).all()
    np.testing.assert_allclose(np.linalg.norm(f[:, 3:7], axis=1), 1.0, atol=1e-5)
    lo, hi = model.jnt_range[1:, 0], model.jnt_range[1:, 1]
    assert np.all(f[:, 7:] >= lo - 1e-6) and np.all(f[:, 7:] <= hi + 1e-6)
    # smooth: no joint moves more than 0.25 rad (7.5 rad/s) between frames
    assert np.abs(np.diff(f[:, 7:], axis=0)).max() < 0.25


@pytest.mark.parametrize("name", list(CLIPS))
def test_rests_on_floor(clips, name):
    lows = np.array([k["low"] for k in clips[name][1]])
    assert lows.min() >= -0.005 and lows.max() <= 0.01, (lows.min(), lows.max())


@pytest.mark.parametrize("name", list(CLIPS))
def test_planted_feet_do_not_slide(clips, name):
    kin = clips[name][1]
    worst = 0.0
    for a, b in zip(kin[:-1], kin[1:]):
        if a["trunk"]:  # lying/sitting: the body rests on the trunk, feet may drag
            continue
        for s in ("left", "right"):
            if a["planted"][s] and b["planted"][s]:
                worst = max(worst, float(np.linalg.norm(b["foot"][s] - a["foot"][s])))
    assert worst < 0.01, worst


@pytest.mark.parametrize("name", ["getup_prone", "getup_supine"])
def test_getups_start_lying_end_standing(clips, name):
    f, kin = clips[name]
    assert f[0, 2] < 0.3 and f[-1, 2] > 0.7
    assert kin[0]["trunk"]
    assert all(kin[-1]["planted"].values())
    up = 1 - 2 * (f[-1, 3] ** 2 + f[-1, 4] ** 2)  # pelvis z-axis . world z
    assert up > 0.98
    np.testing.assert_allclose(f[-1, 7:], g1.DEFAULT_JOINT_POS, atol=0.6)


def test_dance_stays_standing(clips):
    f, kin = clips["dance_default"]
    assert f[:, 2].min() > 0.6
    assert all(not k["trunk"] for k in kin)
    # at least one foot flat on the floor in every frame
    assert all(any(k["planted"].values()) for k in kin)


def test_stand_holds_the_default_pose(clips):
    """The static-standing command: every frame the default joint pose (the PD targets of action
    0), root upright at xy 0, lowest geom on the floor (5 mm), both soles flat; > a 20 s episode."""
    f, kin = clips["stand"]
    assert (len(f) - 1) / FPS >= 21.0
    assert np.all(f == f[0])  # constant
    np.testing.assert_allclose(f[0, 7:], g1.DEFAULT_JOINT_POS, atol=1e-6)
    np.testing.assert_allclose(f[0, :2], 0.0)
    np.testing.assert_allclose(f[0, 3:7], [0.0, 0.0, 0.0, 1.0])  # x y z w: upright, heading +x
    assert abs(kin[0]["low"]) < 0.005, kin[0]["low"]
    assert all(kin[0]["planted"].values())
    assert abs(f[0, 2] - g1.STAND_HEIGHT) < 0.005
