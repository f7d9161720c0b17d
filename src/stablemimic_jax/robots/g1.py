"""Unitree G1 29-DoF: the robot's `RobotSpec` (`SPEC`), the one place for joint order, key bodies
and actuation. The module-level names (JOINT_NAMES, KP, ...) are the spec's fields.

Joint order is the LAFAN1->G1 CSV order (= the MJCF order of robots/g1/g1.xml, asserted in
tests). kp/kd/action scale follow BeyondMimic: kp = armature w^2, kd = 2 zeta armature w with
w = 2 pi 10 Hz and zeta = 2, action scale = 0.25 effort / kp.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from stablemimic_jax.paths import default_robot_dir
from stablemimic_jax.robots.spec import RobotSpec


def robot_dir() -> Path:
    """Folder holding g1.xml/scene.xml (override with STABLEMIMIC_ROBOT_DIR)."""
    env = os.environ.get("STABLEMIMIC_ROBOT_DIR")
    d = Path(env) if env else default_robot_dir("g1")
    if not (d / "scene.xml").exists():
        raise FileNotFoundError(f"G1 scene not found: {d / 'scene.xml'} (set STABLEMIMIC_ROBOT_DIR)")
    return d


def scene_xml() -> Path:
    return robot_dir() / "scene.xml"


JOINT_NAMES: tuple[str, ...] = (
    "left_hip_pitch_joint", "left_hip_roll_joint", "left_hip_yaw_joint", "left_knee_joint",
    "left_ankle_pitch_joint", "left_ankle_roll_joint",
    "right_hip_pitch_joint", "right_hip_roll_joint", "right_hip_yaw_joint", "right_knee_joint",
    "right_ankle_pitch_joint", "right_ankle_roll_joint",
    "waist_yaw_joint", "waist_roll_joint", "waist_pitch_joint",
    "left_shoulder_pitch_joint", "left_shoulder_roll_joint", "left_shoulder_yaw_joint",
    "left_elbow_joint", "left_wrist_roll_joint", "left_wrist_pitch_joint", "left_wrist_yaw_joint",
    "right_shoulder_pitch_joint", "right_shoulder_roll_joint", "right_shoulder_yaw_joint",
    "right_elbow_joint", "right_wrist_roll_joint", "right_wrist_pitch_joint", "right_wrist_yaw_joint",
)

# The 14 key bodies used by rewards, critic features and evaluation metrics (BeyondMimic order).
KEY_BODIES: tuple[str, ...] = (
    "pelvis",
    "left_hip_roll_link", "left_knee_link", "left_ankle_roll_link",
    "right_hip_roll_link", "right_knee_link", "right_ankle_roll_link",
    "torso_link",
    "left_shoulder_roll_link", "left_elbow_link", "left_wrist_yaw_link",
    "right_shoulder_roll_link", "right_elbow_link", "right_wrist_yaw_link",
)
ANCHOR_BODY = "torso_link"
ROOT_BODY = "pelvis"
END_EFFECTORS: tuple[str, ...] = (
    "left_ankle_roll_link", "right_ankle_roll_link", "left_wrist_yaw_link", "right_wrist_yaw_link")
FEET: tuple[str, ...] = ("left_ankle_roll_link", "right_ankle_roll_link")

# Default (knees-bent) pose, BeyondMimic's initial state for the G1.
_DEFAULT = {
    "hip_pitch": -0.312, "knee": 0.669, "ankle_pitch": -0.363, "elbow": 0.6,
    "left_shoulder_roll": 0.2, "right_shoulder_roll": -0.2, "shoulder_pitch": 0.2,
}


def _default_of(name: str) -> float:
    base = name[: -len("_joint")]
    if base in _DEFAULT:
        return _DEFAULT[base]
    for key, v in _DEFAULT.items():
        if base.endswith(key) and not key.startswith(("left", "right")):
            return v
    return 0.0


DEFAULT_JOINT_POS = np.array([_default_of(n) for n in JOINT_NAMES], dtype=np.float32)
STAND_HEIGHT = 0.756  # pelvis height of the default pose with the soles on the floor

# Actuation (BeyondMimic). Armature per motor class from Unitree's rotor inertias and gears.
def _reflected(rotor, gear):
    return rotor[0] * (gear[1] * gear[2]) ** 2 + rotor[1] * gear[2] ** 2 + rotor[2]


ARMATURE = {
    "5020": _reflected((0.139e-4, 0.017e-4, 0.169e-4), (1, 1 + 46 / 18, 1 + 56 / 16)),
    "7520_14": _reflected((0.489e-4, 0.098e-4, 0.533e-4), (1, 4.5, 1 + 48 / 22)),
    "7520_22": _reflected((0.489e-4, 0.109e-4, 0.738e-4), (1, 4.5, 5)),
    "4010": _reflected((0.068e-4, 0.0, 0.0), (1, 5, 5)),
}
ARMATURE["2x5020"] = 2 * ARMATURE["5020"]
EFFORT = {"5020": 25.0, "7520_14": 88.0, "7520_22": 139.0, "4010": 5.0, "2x5020": 50.0}
NATURAL_FREQ = 10 * 2.0 * 3.1415926535
DAMPING_RATIO = 2.0


def motor_class(joint: str) -> str:
    if any(k in joint for k in ("elbow", "shoulder_pitch", "shoulder_roll", "shoulder_yaw", "wrist_roll")):
        return "5020"
    if "hip_pitch" in joint or "hip_yaw" in joint or joint == "waist_yaw_joint":
        return "7520_14"
    if "hip_roll" in joint or "knee" in joint:
        return "7520_22"
    if "wrist_pitch" in joint or "wrist_yaw" in joint:
        return "4010"
    if joint in ("waist_pitch_joint", "waist_roll_joint") or "ankle" in joint:
        return "2x5020"
    raise KeyError(joint)


JOINT_ARMATURE = np.array([ARMATURE[motor_class(n)] for n in JOINT_NAMES], dtype=np.float32)
EFFORT_LIMIT = np.array([EFFORT[motor_class(n)] for n in JOINT_NAMES], dtype=np.float32)
KP = (JOINT_ARMATURE * NATURAL_FREQ**2).astype(np.float32)
KD = (2.0 * DAMPING_RATIO * JOINT_ARMATURE * NATURAL_FREQ).astype(np.float32)
ACTION_SCALE = (0.25 * EFFORT_LIMIT / KP).astype(np.float32)

CONTROL_DT = 0.02  # 50 Hz policy
SIM_DT = 0.005
N_SUBSTEPS = 4
NUM_COLLISION_GEOMS = 17  # capsules and spheres of robots/g1/g1.xml (checked against the MJCF by the env)

SPEC = RobotSpec(
    name="g1_29dof", joint_names=JOINT_NAMES, key_bodies=KEY_BODIES, anchor_body=ANCHOR_BODY,
    root_body=ROOT_BODY, end_effectors=END_EFFECTORS, feet=FEET, default_joint_pos=DEFAULT_JOINT_POS,
    kp=KP, kd=KD, action_scale=ACTION_SCALE, effort_limit=EFFORT_LIMIT, armature=JOINT_ARMATURE,
    stand_height=STAND_HEIGHT, control_dt=CONTROL_DT, sim_dt=SIM_DT, n_substeps=N_SUBSTEPS,
    num_collision_geoms=NUM_COLLISION_GEOMS, scene_xml=scene_xml)
NUM_JOINTS = SPEC.num_joints  # 29
