"""The toy second robot of the tests (tests/toy_robot/scene.xml): its RobotSpec, registered by
name so that a config naming ``env.robot = "toy3"`` reads back with its sizes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stablemimic_jax.robots import get_robot, register
from stablemimic_jax.robots.spec import RobotSpec

SCENE = Path(__file__).with_name("toy_robot") / "scene.xml"


def toy_spec() -> RobotSpec:
    try:
        return get_robot("toy3")
    except ValueError:
        pass
    j = 2
    return register(RobotSpec(
        name="toy3", joint_names=("left_hip", "right_hip"), key_bodies=("base", "left_foot", "right_foot"),
        anchor_body="base", root_body="base", end_effectors=("left_foot", "right_foot"),
        feet=("left_foot", "right_foot"), default_joint_pos=np.zeros(j), kp=np.full(j, 20.0), kd=np.full(j, 1.0),
        action_scale=np.full(j, 0.25), effort_limit=np.full(j, 10.0), armature=np.full(j, 0.01),
        stand_height=0.45, control_dt=0.02, sim_dt=0.005, n_substeps=4, num_collision_geoms=3,
        scene_xml=lambda: SCENE))


def toy_csv(frames: int = 40) -> np.ndarray:
    """A (T, 7 + 2) CSV-layout array at 30 fps: the base standing at 0.45 m, the legs swinging."""
    t = np.arange(frames) / 30.0
    arr = np.zeros((frames, 9))
    arr[:, 2] = 0.45
    arr[:, 6] = 1.0  # quat x y z w
    arr[:, 7] = 0.3 * np.sin(2 * np.pi * t)
    arr[:, 8] = -0.3 * np.sin(2 * np.pi * t)
    return arr
