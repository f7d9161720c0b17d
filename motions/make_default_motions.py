"""Author the embedded default motions (our own keyframes; no third-party motion data).

    .venv/bin/python motions/make_default_motions.py            # writes motions/*.csv
    .venv/bin/python motions/make_default_motions.py --inspect  # per-key contact/balance report
    MUJOCO_GL=egl .venv/bin/python motions/make_default_motions.py --render docs/default_motions_strip.png

Output: LAFAN1-G1 CSVs (30 fps, no header, 36 columns: root pos xyz, root quat x y z w, the 29
joints in g1.JOINT_NAMES order). ``stand.csv`` (the static-standing command of the ``stand``
preset) is not keyed: ``stand_frames`` holds the default joint pose, upright, on the floor.

Method: joint-space keyframes (few named joints per key, mirrored left/right where a key says
so) interpolated with a monotone cubic (PCHIP: C1, no overshoot, so joint ranges hold); root
orientation keyed as roll/pitch/yaw and interpolated the same way (between keys that differ in
one axis this is the slerp path). Then, per frame, with MuJoCo FK:
  * feet marked flat get the ankle pitch/roll that makes the sole parallel to the floor,
  * the root height puts the lowest collision-geom point on the floor (z = 0),
  * the root xy is shifted so the planted support does not slide: the trunk while it lies on
    the floor, else the lower foot when a foot is on the floor, else a hand, else a knee.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np
from scipy.interpolate import PchipInterpolator

from stablemimic_jax.robots import g1

FPS = 30
HERE = Path(__file__).resolve().parent
JI = {n[: -len("_joint")]: i for i, n in enumerate(g1.JOINT_NAMES)}
# joints whose mirror image flips sign (rotations about x or z)
_ODD = ("hip_roll", "hip_yaw", "ankle_roll", "shoulder_roll", "shoulder_yaw", "wrist_roll", "wrist_yaw")

DEBUG = False
CONTACT_TOL = 0.01  # a geom group within 1 cm of the floor is "on the floor"

# ----------------------------------------------------------------------------- poses


def pose(base: np.ndarray | None = None, **kw: float) -> np.ndarray:
    """Joint vector from a base and overrides. ``m_<joint>`` sets both sides mirror-symmetric
    (left value as given), ``<side>_<joint>`` one side, ``waist_*`` the waist."""
    q = (g1.DEFAULT_JOINT_POS if base is None else base).astype(np.float64).copy()
    for k, v in kw.items():
        if k.startswith("m_"):
            name = k[2:]
            q[JI["left_" + name]] = v
            q[JI["right_" + name]] = -v if name in _ODD else v
        else:
            q[JI[k]] = v
    return q


STAND = pose(m_shoulder_pitch=0.15, m_shoulder_roll=0.15, m_elbow=1.1)  # arms relaxed


@dataclass
class Key:
    t: float
    q: np.ndarray
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)  # pelvis roll, pitch (+ = lean forward), yaw
    flat: tuple[float, float] = (1.0, 1.0)  # weight of the flat-sole ankle solution per foot
    note: str = field(default="")
    # key solving (see solve_key): support groups that must all touch the floor, whether the COM
    # must lie over the feet, and which DOFs may move to get there
    contacts: tuple[str, ...] = ()
    balance: bool = False
    adjust: tuple[str, ...] = ()
    anchor: str | None = None  # "feet": from this key to the next, planted feet beat the trunk


# ----------------------------------------------------------------------------- kinematics


class Kin:
    def __init__(self) -> None:
        self.m = mujoco.MjModel.from_xml_path(str(g1.scene_xml()))
        self.d = mujoco.MjData(self.m)
        m = self.m
        self.robot_geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] != 0]
        gid = lambda n: m.geom(n).id  # noqa: E731
        self.groups = {
            # lying: the body rests on the pelvis, torso, head or thighs
            "trunk": [gid("pelvis_collision"), gid("torso_collision"), gid("head_collision"),
                      gid("left_thigh_collision"), gid("right_thigh_collision")],
            "left_foot": [gid("left_foot_in_collision"), gid("left_foot_out_collision")],
            "right_foot": [gid("right_foot_in_collision"), gid("right_foot_out_collision")],
            "left_hand": [gid("left_hand_collision")],
            "right_hand": [gid("right_hand_collision")],
            "left_knee": [gid("left_shin_collision")],
            "right_knee": [gid("right_shin_collision")],
        }
        self.anchor_site = {"left_foot": m.site("left_foot").id, "right_foot": m.site("right_foot").id,
                            "left_hand": m.site("left_palm").id, "right_hand": m.site("right_palm").id}
        self.anchor_body = {"trunk": m.body("pelvis").id, "left_knee": m.body("left_knee_link").id,
                            "right_knee": m.body("right_knee_link").id}
        self.knee = {"left": m.body("left_knee_link").id, "right": m.body("right_knee_link").id}
        self.lo = m.jnt_range[1:, 0] + 1e-3
        self.hi = m.jnt_range[1:, 1] - 1e-3

    def fk(self, root_pos, quat_wxyz, q) -> None:
        self.d.qpos[:3] = root_pos
        self.d.qpos[3:7] = quat_wxyz
        self.d.qpos[7:] = q
        mujoco.mj_kinematics(self.m, self.d)

    def geom_low(self, g: int) -> float:
        m, d = self.m, self.d
        p, R, s = d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3), m.geom_size[g]
        t = m.geom_type[g]
        if t == mujoco.mjtGeom.mjGEOM_SPHERE:
            return p[2] - s[0]
        if t == mujoco.mjtGeom.mjGEOM_CAPSULE:
            return p[2] - abs(R[2, 2]) * s[1] - s[0]
        if t == mujoco.mjtGeom.mjGEOM_BOX:
            return p[2] - np.abs(R[2, :]) @ s[:3]
        raise ValueError(f"non-primitive geom {g}")

    def lowest(self) -> float:
        return min(self.geom_low(g) for g in self.robot_geoms)

    def group_low(self) -> dict[str, float]:
        return {k: min(self.geom_low(g) for g in gs) for k, gs in self.groups.items()}

    def anchor_point(self, name: str) -> np.ndarray:
        if name in self.anchor_site:
            return self.d.site_xpos[self.anchor_site[name]].copy()
        return self.d.xpos[self.anchor_body[name]].copy()

    def planted_feet(self) -> set[str]:
        """Feet whose sole (heel and toe of both capsules) is within CONTACT_TOL of the floor."""
        out = set()
        for side in ("left", "right"):
            zs = []
            for g in self.groups[f"{side}_foot"]:
                p, R, s = self.d.geom_xpos[g], self.d.geom_xmat[g].reshape(3, 3), self.m.geom_size[g]
                zs += [p[2] + R[2, 2] * s[1] - s[0], p[2] - R[2, 2] * s[1] - s[0]]
            if max(zs) < CONTACT_TOL:
                out.add(f"{side}_foot")
        return out

    def flat_ankles(self, side: str) -> tuple[float, float]:
        """Ankle pitch/roll that make the sole parallel to the floor (shin orientation given)."""
        v = self.d.xmat[self.knee[side]].reshape(3, 3).T @ np.array([0.0, 0.0, 1.0])
        return float(np.arctan2(v[0], v[2])), float(-np.arcsin(np.clip(v[1], -1, 1)))


def rpy_to_quat(r: float, p: float, y: float) -> np.ndarray:
    """wxyz of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr, cp, sp, cy, sy = np.cos(r / 2), np.sin(r / 2), np.cos(p / 2), np.sin(p / 2), np.cos(y / 2), np.sin(y / 2)
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


def choose_anchor(low: dict[str, float], planted: set[str], prefer: str | None = None) -> str | None:
    """Support that must not slide between this frame and the next: the trunk while it lies on
    the floor, else the lower flat-planted foot, else the lower hand, knee, or touching foot."""
    on = {k for k, v in low.items() if v < CONTACT_TOL}
    if prefer == "feet" and planted:
        return min(planted, key=lambda k: low[k])
    if "trunk" in on:
        return "trunk"
    for cand in ([k for k in planted], [k for k in ("left_hand", "right_hand") if k in on],
                 [k for k in ("left_knee", "right_knee") if k in on],
                 [k for k in ("left_foot", "right_foot") if k in on]):
        if cand:
            return min(cand, key=lambda k: low[k])
    return None


IA = {s: (JI[f"{s}_ankle_pitch"], JI[f"{s}_ankle_roll"]) for s in ("left", "right")}


def place(kin: Kin, q: np.ndarray, rpy, flat) -> tuple[np.ndarray, np.ndarray]:
    """Flat-sole ankles, clipping, and root height so the lowest geom point is at z = 0. Leaves
    kin at the placed pose (root xy 0); returns (joints, quat wxyz)."""
    quat = rpy_to_quat(*rpy)
    q = np.clip(q, kin.lo, kin.hi)
    if max(flat) > 0:
        kin.fk(np.zeros(3), quat, q)
        for j, s in enumerate(("left", "right")):
            if flat[j] > 0:
                ap, ar = kin.flat_ankles(s)
                q[IA[s][0]] = flat[j] * ap + (1 - flat[j]) * q[IA[s][0]]
                q[IA[s][1]] = flat[j] * ar + (1 - flat[j]) * q[IA[s][1]]
        q = np.clip(q, kin.lo, kin.hi)
    kin.fk(np.zeros(3), quat, q)
    z = -kin.lowest()
    kin.fk(np.array([0.0, 0.0, z]), quat, q)
    return q, quat


def _expand(groups) -> list[str]:
    out = []
    for g in groups:
        one = {"feet": "foot", "hands": "hand", "knees": "knee"}.get(g)
        out += [f"left_{one}", f"right_{one}"] if one else [g]
    return out


def solve_key(k: Key, kin: Kin) -> Key:
    """Move the key's `adjust` DOFs (least squares, staying close to the authored values) so the
    `contacts` groups all rest on the floor and, with `balance`, the COM is over the feet."""
    if not k.adjust:
        return k
    from scipy.optimize import least_squares

    groups = _expand(k.contacts)

    def unpack(x):
        q, rpy = k.q.copy(), list(k.rpy)
        for v, name in zip(x, k.adjust):
            if name in ("roll", "pitch", "yaw"):
                rpy[("roll", "pitch", "yaw").index(name)] = v
            elif name.startswith("m_"):
                q = pose(q, **{name: v})
            elif name.startswith("pair_"):
                q[JI["left_" + name[5:]]] = v
                q[JI["right_" + name[5:]]] = v
            else:
                q[JI[name]] = v
        return q, tuple(rpy)

    def x_of(q, rpy):
        out = []
        for name in k.adjust:
            if name in ("roll", "pitch", "yaw"):
                out.append(rpy[("roll", "pitch", "yaw").index(name)])
            elif name.startswith(("m_", "pair_")):
                out.append(q[JI["left_" + name.split("_", 1)[1]]])
            else:
                out.append(q[JI[name]])
        return np.array(out)

    x0 = x_of(k.q, k.rpy)
    def joint_of(n):  # joint index whose range bounds DOF n (None for root angles)
        if n in ("roll", "pitch", "yaw"):
            return None
        return JI["left_" + n.split("_", 1)[1]] if n.startswith(("m_", "pair_")) else JI[n]

    lo = np.array([-np.pi if joint_of(n) is None else kin.lo[joint_of(n)] for n in k.adjust])
    hi = np.array([np.pi if joint_of(n) is None else kin.hi[joint_of(n)] for n in k.adjust])
    x0 = np.clip(x0, lo + 1e-6, hi - 1e-6)

    def resid(x):
        q, rpy = unpack(x)
        place(kin, q, rpy, k.flat)
        low = kin.group_low()
        r = [low[g] for g in groups]
        if k.balance:
            com, sup = com_support(kin, [g for g in groups if g.endswith("foot")] or groups)
            r += list(0.5 * (com - sup))
        r += list(0.02 * (x - x0))
        return np.array(r)

    sol = least_squares(resid, x0, bounds=(lo, hi), diff_step=1e-4)
    if DEBUG:
        print(f"   solve {k.note or k.contacts}: {dict(zip(k.adjust, np.round(sol.x, 3)))} "
              f"resid {np.round(resid(sol.x), 3)}")
    q, rpy = unpack(sol.x)
    q, _ = place(kin, q, rpy, k.flat)
    return Key(k.t, q, rpy, k.flat, k.note, k.contacts, k.balance, (), k.anchor)


def synthesize(keys: list[Key], kin: Kin) -> np.ndarray:
    """Frames (N, 36) in LAFAN1-G1 layout: xyz, quat xyzw, 29 joints."""
    ts = np.array([k.t for k in keys])
    n = int(round(ts[-1] * FPS)) + 1
    tf = np.arange(n) / FPS
    qj = PchipInterpolator(ts, np.stack([k.q for k in keys]), axis=0)(tf)
    rpy = PchipInterpolator(ts, np.array([k.rpy for k in keys]), axis=0)(tf)
    flat = np.clip(PchipInterpolator(ts, np.array([k.flat for k in keys]), axis=0)(tf), 0, 1)
    out = np.zeros((n, 36))
    offset = np.zeros(2)
    prev = None  # (anchor name, anchor point at zero offset) of the previous frame
    for i in range(n):
        q, quat = place(kin, qj[i], rpy[i], flat[i])
        z = kin.d.qpos[2]
        if prev is not None and prev[0] is not None:
            offset += (prev[1] - kin.anchor_point(prev[0]))[:2]
        seg = keys[int(np.searchsorted(ts, tf[i], side="right")) - 1]
        anchor = choose_anchor(kin.group_low(), kin.planted_feet(), seg.anchor)
        prev = (anchor, kin.anchor_point(anchor) if anchor else None)
        out[i, :3] = [offset[0], offset[1], z]
        out[i, 3:7] = [quat[1], quat[2], quat[3], quat[0]]
        out[i, 7:] = q
    return out


# ----------------------------------------------------------------------------- the clips


def dance_keys(kin: Kin) -> list[Key]:
    """~17 s: weight shifts, arm waves, torso twists, steps in place, small squats."""
    K: list[Key] = []
    add = lambda t, q, rpy=(0, 0, 0), note="": K.append(Key(t, q, rpy, (1, 1), note))  # noqa: E731
    add(0.0, STAND, note="stand")
    add(0.8, STAND)
    # 1) weight shifts with swaying arms (both hip rolls equal: the pelvis slides over a foot)
    for t0 in (1.3, 2.3):
        add(t0, pose(STAND, left_hip_roll=0.12, right_hip_roll=0.12, m_shoulder_roll=0.15,
                     left_shoulder_roll=0.5, right_shoulder_roll=0.1, waist_roll=-0.1, m_elbow=0.9),
            note="shift right")
        add(t0 + 0.5, pose(STAND, left_hip_roll=-0.12, right_hip_roll=-0.12,
                           right_shoulder_roll=-0.5, left_shoulder_roll=-0.1, waist_roll=0.1, m_elbow=0.9),
            note="shift left")
    add(3.3, STAND)
    # 2) right arm wave overhead with a torso twist, then the left
    up_r = dict(right_shoulder_pitch=-1.2, right_shoulder_roll=-1.9, right_shoulder_yaw=0.0)
    add(4.0, pose(STAND, **up_r, right_elbow=0.3, waist_yaw=-0.35, waist_roll=0.1), note="right wave")
    add(4.4, pose(STAND, **up_r, right_elbow=-0.6, waist_yaw=-0.4, waist_roll=0.1))
    add(4.8, pose(STAND, **up_r, right_elbow=0.3, waist_yaw=-0.35, waist_roll=0.1))
    add(5.2, pose(STAND, **up_r, right_elbow=-0.6, waist_yaw=-0.4, waist_roll=0.1))
    up_l = dict(left_shoulder_pitch=-1.2, left_shoulder_roll=1.9, left_shoulder_yaw=0.0)
    add(6.0, pose(STAND, **up_l, left_elbow=0.3, waist_yaw=0.35, waist_roll=-0.1), note="left wave")
    add(6.4, pose(STAND, **up_l, left_elbow=-0.6, waist_yaw=0.4, waist_roll=-0.1))
    add(6.8, pose(STAND, **up_l, left_elbow=0.3, waist_yaw=0.35, waist_roll=-0.1))
    add(7.2, pose(STAND, **up_l, left_elbow=-0.6, waist_yaw=0.4, waist_roll=-0.1))
    add(7.8, STAND)
    # 3) steps in place: shift the COM over the stance foot (equal hip rolls + a waist lean,
    #    solved so the COM is over that foot with the other knee up), lift, put down, shift back
    t = 8.3
    for rep in range(2):
        for side, sg in (("left", 1), ("right", -1)):
            other = "right" if side == "left" else "left"
            arms = {f"{side}_shoulder_pitch": 0.35, f"{other}_shoulder_pitch": -0.35}  # counter-swing
            up = solve_key(Key(0, pose(STAND, **arms, left_hip_roll=0.15 * sg, right_hip_roll=0.15 * sg,
                                       waist_roll=-0.1 * sg, **{f"{side}_hip_pitch": -0.7, f"{side}_knee": 1.5}),
                               contacts=(f"{other}_foot",), balance=True,
                               adjust=("pair_hip_roll", "waist_roll")), kin)
            hr, wr = up.q[JI["left_hip_roll"]], up.q[JI["waist_roll"]]
            shift = pose(STAND, left_hip_roll=hr, right_hip_roll=hr, waist_roll=wr)
            add(t, shift, note=f"over {other} foot")
            add(t + 0.35, up.q, note=f"{side} knee up")
            add(t + 0.7, shift)
            t += 0.95
    add(t + 0.1, STAND)
    t += 0.1
    # 4) two small squats, arms reaching forward, then a side-bend and twist with open arms
    sq = solve_key(Key(0, pose(STAND, m_hip_pitch=-0.85, m_knee=1.45, waist_pitch=0.2, m_shoulder_pitch=-1.1,
                                m_shoulder_roll=0.1, m_elbow=1.1), (0, 0.15, 0),
                       contacts=("feet",), balance=True, adjust=("pitch",)), kin)
    for rep in range(2):
        add(t + 0.6, sq.q, rpy=sq.rpy, note="squat")
        add(t + 1.2, STAND)
        t += 1.2
    open_ = dict(m_shoulder_pitch=-0.2, m_shoulder_roll=1.3, m_elbow=0.9)
    add(t + 0.6, pose(STAND, **open_, waist_yaw=0.5, waist_roll=0.2), note="open arms, twist left")
    add(t + 1.3, pose(STAND, **open_, waist_yaw=-0.5, waist_roll=-0.2), note="twist right")
    add(t + 2.0, STAND)
    add(t + 2.5, STAND, note="end")
    return K


P2 = np.pi / 2
SQUAT = pose(STAND, m_hip_pitch=-1.7, m_knee=2.1, waist_pitch=0.35, m_shoulder_pitch=-1.3,
             m_shoulder_roll=0.1, m_elbow=0.6)
HALF = pose(STAND, m_hip_pitch=-1.0, m_knee=1.5, waist_pitch=0.2, m_shoulder_pitch=-0.7, m_elbow=0.8)


def _rise(t0: float) -> list[Key]:
    """Deep squat -> half squat -> stand, COM over the feet."""
    bal = dict(contacts=("feet",), balance=True, adjust=("pitch",))
    return [
        Key(t0, SQUAT, (0, 0.45, 0), (1, 1), "deep squat", **bal),
        Key(t0 + 0.9, HALF, (0, 0.2, 0), (1, 1), "rising", **bal),
        Key(t0 + 1.8, STAND, (0, 0, 0), (1, 1), "stand"),
        Key(t0 + 2.3, STAND, (0, 0, 0), (1, 1), "end"),
    ]


def getup_prone_keys(kin: Kin) -> list[Key]:
    """Face down -> hands under shoulders -> push up to hands and knees -> step the feet in one at
    a time -> deep squat -> stand."""
    lie = pose(np.zeros(29), m_knee=0.1, m_ankle_pitch=0.4, m_elbow=1.45, m_shoulder_roll=0.15,
               m_shoulder_pitch=-0.05)
    lie = solve_key(Key(0, lie, (0, P2, 0), (0, 0), contacts=("trunk", "hands"), adjust=("m_shoulder_pitch",)), kin).q
    hands = pose(lie, m_shoulder_pitch=0.6, m_shoulder_roll=0.7, m_shoulder_yaw=0.3, m_elbow=0.1)
    push = pose(np.zeros(29), m_hip_pitch=-0.5, m_knee=0.9, m_ankle_pitch=0.5, waist_pitch=-0.1,
                m_shoulder_pitch=-0.6, m_shoulder_roll=0.3, m_elbow=1.2)
    quad = pose(np.zeros(29), m_hip_pitch=-1.5, m_knee=1.9, m_ankle_pitch=0.5,
                m_shoulder_pitch=-1.3, m_shoulder_roll=0.15, m_elbow=1.45)
    lift_l = pose(quad, left_hip_pitch=-2.0, left_knee=2.6, left_ankle_pitch=0.0)
    step_l = pose(quad, left_hip_pitch=-2.1, left_knee=2.3)
    lift_r = pose(step_l, right_hip_pitch=-2.0, right_knee=2.6, right_ankle_pitch=0.0)
    crouch = pose(np.zeros(29), m_hip_pitch=-2.1, m_knee=2.3, waist_pitch=0.3,
                  m_shoulder_pitch=-1.3, m_shoulder_roll=0.15, m_elbow=1.45)
    return [
        Key(0.0, lie, (0, P2, 0), (0, 0), "lying face down"),
        Key(0.5, lie, (0, P2, 0), (0, 0)),
        Key(1.3, hands, (0, P2, 0), (0, 0), "hands under shoulders",
            contacts=("trunk", "hands"), adjust=("m_shoulder_pitch", "m_elbow")),
        Key(2.2, push, (0, 1.1, 0), (0, 0), "push up onto the knees",
            contacts=("hands", "knees", "feet"), adjust=("pitch", "m_shoulder_pitch", "m_hip_pitch")),
        Key(3.0, quad, (0, 1.3, 0), (0, 0), "hands and knees",
            contacts=("hands", "knees", "feet"), adjust=("pitch", "m_shoulder_pitch", "m_knee")),
        Key(3.4, lift_l, (0, 1.2, 0), (0, 0), "left knee comes forward",
            contacts=("hands", "right_knee"), adjust=("pitch", "m_shoulder_pitch")),
        Key(3.8, step_l, (0, 1.1, 0), (1, 0), "left foot planted",
            contacts=("hands", "right_knee", "right_foot", "left_foot"),
            adjust=("pitch", "m_shoulder_pitch", "left_hip_pitch", "left_knee", "right_knee")),
        Key(4.2, lift_r, (0, 1.0, 0), (1, 0), "right knee comes forward",
            contacts=("hands", "left_foot"), adjust=("pitch", "m_shoulder_pitch")),
        Key(4.6, crouch, (0, 0.9, 0), (1, 1), "feet under, hands on floor",
            contacts=("hands", "feet"), adjust=("pitch", "m_shoulder_pitch")),
    ] + _rise(5.4)


def getup_supine_keys(kin: Kin) -> list[Key]:
    """On the back -> knees up -> sit up on the hands -> rock forward onto the feet -> stand."""
    lie = pose(np.zeros(29), m_knee=0.1, m_elbow=1.45, m_shoulder_roll=0.15, m_shoulder_pitch=0.15)
    hook = pose(lie, m_hip_pitch=-1.0, m_knee=1.9, m_shoulder_pitch=0.3, m_shoulder_roll=0.25, m_elbow=1.3)
    sit = pose(np.zeros(29), m_hip_pitch=-1.4, m_knee=2.3, waist_pitch=0.3, m_shoulder_pitch=0.7,
               m_shoulder_roll=0.2, m_elbow=1.45)
    reach = pose(np.zeros(29), m_hip_pitch=-2.1, m_knee=2.5, waist_pitch=0.45, m_shoulder_pitch=-1.0,
                 m_shoulder_roll=0.15, m_elbow=1.2)
    return [
        Key(0.0, lie, (0, -P2, 0), (0, 0), "lying on the back"),
        Key(0.5, lie, (0, -P2, 0), (0, 0)),
        Key(1.4, hook, (0, -P2, 0), (1, 1), "knees up, feet flat",
            contacts=("trunk", "feet", "hands"), adjust=("m_hip_pitch", "m_shoulder_pitch")),
        Key(2.6, sit, (0, -0.6, 0), (1, 1), "sit up on the hands",
            contacts=("trunk", "feet", "hands"), adjust=("pitch", "m_hip_pitch", "m_shoulder_pitch"),
            anchor="feet"),
        Key(3.7, reach, (0, 0.3, 0), (1, 1), "rock forward onto the feet",
            contacts=("feet",), balance=True, adjust=("pitch",)),
    ] + _rise(4.5)


STAND_SECONDS = 25.0  # > the 20 s episode and the evaluation's 22 s recovery trial


def stand_frames(kin: Kin, seconds: float = STAND_SECONDS) -> np.ndarray:
    """The static-standing command: ``g1.DEFAULT_JOINT_POS`` exactly (the pose of action 0, so the
    PD targets of a zero action are the reference), root upright at xy 0, the root height putting
    the lowest collision-geom point on the floor; constant for ``seconds``. No flat-foot ankle
    correction: the default pose's hip pitch + knee + ankle pitch sum to -0.006 rad, so the soles
    are flat to ~1 mm as they are."""
    quat = np.array([1.0, 0.0, 0.0, 0.0])
    q = g1.DEFAULT_JOINT_POS.astype(np.float64)
    kin.fk(np.zeros(3), quat, q)
    z = -kin.lowest()
    n = int(round(seconds * FPS)) + 1
    row = np.r_[0.0, 0.0, z, quat[1], quat[2], quat[3], quat[0], q]
    return np.tile(row, (n, 1))


CLIPS = {
    "dance_default": dance_keys,
    "getup_prone": getup_prone_keys,
    "getup_supine": getup_supine_keys,
}
# Clips written frame by frame instead of from keys.
FRAME_CLIPS = {"stand": stand_frames}


# ----------------------------------------------------------------------------- checks / output


def com_support(kin: Kin, groups=None) -> tuple[np.ndarray, np.ndarray]:
    """(COM xy, centroid xy of the support geoms) at the current kinematics. Support: the given
    groups, else every group on the floor (flat-planted feet only, when any)."""
    mujoco.mj_comPos(kin.m, kin.d)
    com = kin.d.subtree_com[kin.m.body("pelvis").id][:2].copy()
    if groups is None:
        low = kin.group_low()
        groups = [k for k, v in low.items() if v < CONTACT_TOL]
        feet = [g for g in groups if g.endswith("foot")]
        if feet and "trunk" not in groups and not any("hand" in g for g in groups):
            groups = feet
    pts = [kin.d.geom_xpos[g][:2] for k in groups for g in kin.groups[k]]
    return com, (np.mean(pts, axis=0) if pts else com)


def inspect(name: str, frames: np.ndarray, keys: list[Key], kin: Kin) -> None:
    print(f"== {name}: {len(frames)} frames, {(len(frames) - 1) / FPS:.2f} s")
    for k in keys:
        i = int(round(k.t * FPS))
        f = frames[i]
        kin.fk(f[:3], np.r_[f[6], f[3:6]], f[7:])
        low = kin.group_low()
        com, sup = com_support(kin)
        on = ",".join(k2 for k2, v in low.items() if v < CONTACT_TOL)
        print(f"  t={k.t:4.1f} {k.note:28s} pelvis z={f[2]:.3f} com-support=({com[0] - sup[0]:+.3f},"
              f"{com[1] - sup[1]:+.3f}) on floor: {on}")


def slips(frames: np.ndarray, kin: Kin) -> dict[str, tuple[float, int]]:
    """Max per-frame horizontal displacement of each support while it is on the floor."""
    worst: dict[str, float] = {}
    prev = None
    for i, f in enumerate(frames):
        kin.fk(f[:3], np.r_[f[6], f[3:6]], f[7:])
        low = kin.group_low()
        pts = {k: kin.anchor_point(k) for k in ("left_foot", "right_foot", "left_hand", "right_hand")}
        on = {k for k, v in low.items() if v < CONTACT_TOL and not k.endswith("foot")} | kin.planted_feet()
        trunk = "trunk" in on
        if prev is not None:
            for k in pts:
                if k in on and k in prev[1] and not prev[2]:
                    v = float(np.linalg.norm((pts[k] - prev[0][k])[:2]))
                    if v > worst.get(k, (0.0, 0))[0]:
                        worst[k] = (round(v, 4), i)
        prev = (pts, on, trunk)
    return worst


def write_csv(path: Path, frames: np.ndarray, fmt: str = "%.6f") -> None:
    np.savetxt(path, frames, delimiter=",", fmt=fmt)


def render_strip(path: Path, clips: dict[str, np.ndarray], kin: Kin, n: int = 8) -> None:
    """One row of ``n`` evenly spaced 240x320 frames per clip (``stablemimic_jax.viz.render.qpos_strip``)."""
    from stablemimic_jax.viz.render import qpos_from_csv, qpos_strip

    qpos_strip(path, [qpos_from_csv(fr) for fr in clips.values()], n=n, width=240, height=320, model=kin.m,
               distance=3.2, elevation=-12.0, azimuth=135.0, lookat_z=0.55)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--inspect", action="store_true")
    ap.add_argument("--render", type=Path, default=None)
    ap.add_argument("--only", default=None)
    args = ap.parse_args()
    global DEBUG
    DEBUG = args.inspect
    kin = Kin()
    clips = {}
    for name, fn in CLIPS.items():
        if args.only and name != args.only:
            continue
        keys = [solve_key(k, kin) for k in fn(kin)]
        frames = synthesize(keys, kin)
        clips[name] = frames
        if args.inspect:
            inspect(name, frames, keys, kin)
            print("  max slip per frame while on the floor:",
                  slips(frames, kin), "(m, frame)")
        else:
            write_csv(HERE / f"{name}.csv", frames)
            print(f"wrote motions/{name}.csv: {len(frames)} frames ({(len(frames) - 1) / FPS:.2f} s)")
    for name, fn in FRAME_CLIPS.items():
        if args.only and name != args.only:
            continue
        frames = fn(kin)
        clips[name] = frames
        if args.inspect:
            kin.fk(frames[0, :3], np.r_[frames[0, 6], frames[0, 3:6]], frames[0, 7:])
            print(f"== {name}: {len(frames)} frames, {(len(frames) - 1) / FPS:.2f} s, constant; pelvis "
                  f"z={frames[0, 2]:.4f}, lowest geom {kin.lowest():+.4f}, planted: {sorted(kin.planted_feet())}")
        else:
            write_csv(HERE / f"{name}.csv", frames, fmt="%.6g")  # constant: short numbers keep the file small
            print(f"wrote motions/{name}.csv: {len(frames)} frames ({(len(frames) - 1) / FPS:.2f} s)")
    if args.render:
        render_strip(args.render, clips, kin)


if __name__ == "__main__":
    main()
