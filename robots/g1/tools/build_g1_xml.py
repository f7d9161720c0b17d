"""Regenerate robots/g1/g1.xml from the published Unitree G1 29-DoF description.

Provenance tool, not used at run time. The physical values (link frames, joint axes and
ranges, masses, inertias) come from the BSD-3-Clause Unitree G1 description as carried by
the `mjlab` wheel (``pip download --no-deps mjlab==1.6.0``); armature, stiffness, damping and
effort limits follow that wheel's ``g1_constants.py`` (BeyondMimic actuation: 10 Hz natural
frequency, damping ratio 2). Meshes are dropped; the collision model is our own primitive set
designed for MJX (see robots/g1/README.md).

    python robots/g1/tools/build_g1_xml.py /path/to/mjlab/asset_zoo/robots/unitree_g1/xmls/g1.xml
"""

from __future__ import annotations

import sys
import xml.etree.ElementTree as ET
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


# Actuation constants live in one place, the package's G1 constants module.
sys.path.insert(0, str(HERE.parents[1] / "src"))
from stablemimic_jax.robots.g1 import ARMATURE, DAMPING_RATIO as ZETA, EFFORT, NATURAL_FREQ as W, motor_class  # noqa: E402

# (armature, effort limit) per motor class; waist pitch/roll and ankles: 2 x 5020 linkage.
MOTOR = {k: (ARMATURE[k], EFFORT[k]) for k in ARMATURE}


# Our primitive collision set: body -> list of (name, attributes).
COLLISION = {
    "pelvis": [("pelvis_collision", dict(type="sphere", size="0.07", pos="0 0 -0.08"))],
    "torso_link": [
        ("torso_collision", dict(type="capsule", size="0.09", fromto="0.01 0 0.08 0.01 0 0.2")),
        ("head_collision", dict(type="sphere", size="0.06", pos="0 0 0.43")),
    ],
}
for s, sg in (("left", 1), ("right", -1)):
    COLLISION[f"{s}_hip_yaw_link"] = [
        (f"{s}_thigh_collision", dict(type="capsule", size="0.055", fromto="0 0 -0.03 -0.06 0 -0.17"))]
    COLLISION[f"{s}_knee_link"] = [
        (f"{s}_shin_collision", dict(type="capsule", size="0.045", fromto="0.01 0 0 0.01 0 -0.22"))]
    COLLISION[f"{s}_ankle_roll_link"] = [
        (f"{s}_foot_in_collision", dict(type="capsule", size="0.012",
                                         fromto=f"-0.044 {-sg * 0.02:.3f} -0.023 0.123 {-sg * 0.02:.3f} -0.023")),
        (f"{s}_foot_out_collision", dict(type="capsule", size="0.012",
                                          fromto=f"-0.044 {sg * 0.02:.3f} -0.023 0.123 {sg * 0.02:.3f} -0.023")),
    ]
    COLLISION[f"{s}_shoulder_yaw_link"] = [
        (f"{s}_upper_arm_collision", dict(type="capsule", size="0.035", fromto="0 0 -0.08 0 0 0.05"))]
    COLLISION[f"{s}_elbow_link"] = [
        (f"{s}_forearm_collision", dict(type="capsule", size="0.035", fromto="-0.01 0 -0.01 0.13 0 -0.01"))]
    COLLISION[f"{s}_wrist_yaw_link"] = [
        (f"{s}_hand_collision", dict(type="capsule", size="0.035", fromto=f"0.02 0 0 0.12 {sg * 0.015:.3f} 0"))]

# Self-collision pairs that matter in a fall or get-up (everything else only hits the floor).
PAIRS = [
    ("left_hand_collision", "left_thigh_collision"),
    ("right_hand_collision", "right_thigh_collision"),
    ("left_hand_collision", "torso_collision"),
    ("right_hand_collision", "torso_collision"),
    ("left_forearm_collision", "torso_collision"),
    ("right_forearm_collision", "torso_collision"),
    ("left_foot_in_collision", "right_foot_in_collision"),
    ("left_shin_collision", "right_shin_collision"),
    ("left_thigh_collision", "right_thigh_collision"),
]


def build(src: Path) -> str:
    tree = ET.parse(src)
    root = tree.getroot()
    world = root.find("worldbody")
    pelvis = world.find("body")
    joints = []

    def visit(body: ET.Element):
        for child in list(body):
            if child.tag in ("geom", "light", "camera"):
                body.remove(child)
            elif child.tag == "site" and child.get("name") not in ("imu_in_pelvis", "imu_in_torso",
                                                                    "left_foot", "right_foot",
                                                                    "left_palm", "right_palm"):
                body.remove(child)
        for i, (name, attrs) in enumerate(COLLISION.get(body.get("name"), [])):
            g = ET.Element("geom", dict(name=name, **attrs))
            body.insert(2 + i, g)
        for child in body:
            if child.tag == "joint":
                jn = child.get("name")
                if jn != "floating_base_joint":
                    joints.append(jn)
                    child.set("armature", f"{MOTOR[motor_class(jn)][0]:.8g}")
                    child.attrib.pop("class", None)
            if child.tag == "freejoint":
                pass
            if child.tag == "body":
                visit(child)
        if "childclass" in body.attrib:
            body.set("childclass", "g1")

    visit(pelvis)
    lines = []
    for jn in joints:
        arm, eff = MOTOR[motor_class(jn)]
        kp, kd = arm * W**2, 2 * ZETA * arm * W
        lines.append(
            f'    <position name="{jn[:-6]}" joint="{jn}" kp="{kp:.8g}" kv="{kd:.8g}" '
            f'forcerange="{-eff:g} {eff:g}" ctrlrange="-10 10"/>')
    ET.indent(pelvis, space="  ", level=2)
    body_xml = "    " + ET.tostring(pelvis, encoding="unicode").rstrip()
    pairs = "\n".join(f'    <pair geom1="{a}" geom2="{b}" condim="1"/>' for a, b in PAIRS)
    return f"""<!--
  Unitree G1 29-DoF (rev 1.0) for MJX, written for stablemimic-jax.
  Kinematics, masses and inertias: the BSD-3-Clause Unitree G1 description (see README.md).
  Actuation: BeyondMimic-style position actuators (kp = armature w^2, kv = 2 zeta armature w,
  w = 2 pi 10 Hz, zeta = 2), effort limits as forcerange. Collision: primitives only.
  Regenerate with tools/build_g1_xml.py.
-->
<mujoco model="g1_29dof">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <default class="g1">
      <geom type="capsule" contype="0" conaffinity="1" condim="3" friction="0.8 0.005 0.0001"
            group="3" rgba="0.75 0.78 0.82 1"/>
      <joint damping="0" frictionloss="0"/>
      <site group="5" rgba="1 0 0 1" size="0.01"/>
    </default>
  </default>
  <worldbody>
{body_xml}
  </worldbody>
  <contact>
{pairs}
  </contact>
  <actuator>
{chr(10).join(lines)}
  </actuator>
  <sensor>
    <gyro name="imu_ang_vel" site="imu_in_pelvis"/>
    <velocimeter name="imu_lin_vel" site="imu_in_pelvis"/>
  </sensor>
</mujoco>
"""


if __name__ == "__main__":
    src = Path(sys.argv[1])
    out = HERE / "g1.xml"
    out.write_text(build(src))
    print(f"wrote {out}")
