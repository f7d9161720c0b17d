"""LAFAN1 G1 CSV -> motion dict: resampling to 50 Hz, MuJoCo forward kinematics, velocities.

:func:`convert` resamples a (T, 36) CSV-layout array (``motion_io.load_csv``) to 50 Hz (linear for
positions and joints, slerp for the root rotation), runs MuJoCo forward kinematics for every body
and differentiates; the result is a motion dict (keys: ``motion_io``)."""

from __future__ import annotations

import mujoco
import numpy as np

from stablemimic_jax import math as M
from stablemimic_jax.robots import RobotSpec, get_robot
from stablemimic_jax.motion.io import CSV_FPS, MOTION_FPS, Motion, check_frames, model_info


def _angular_velocity(quat: np.ndarray, dt: float) -> np.ndarray:
    """World-frame angular velocity of (T, B, 4) body quaternions, same stencil as np.gradient.

    Interior frames use log(q[k+1] q[k-1]^*) / 2dt, the ends one-sided differences.
    """
    prev = np.concatenate([quat[:1], quat[:-2], quat[-2:-1]])
    nxt = np.concatenate([quat[1:2], quat[2:], quat[-1:]])
    span = np.full((len(quat), 1, 1), 2.0 * dt)
    span[0] = span[-1] = dt
    return M.np_quat_log(M.np_quat_mul(nxt, M.np_quat_conj(prev))) / span


# ----------------------------------------------------------------------------- conversion

def num_output_frames(num_input: int, fps_in: float = CSV_FPS, fps_out: float = MOTION_FPS) -> int:
    """Frames at ``fps_out`` for times k/fps_out up to the last input time (num_input-1)/fps_in."""
    return int(np.floor((num_input - 1) * fps_out / fps_in + 1e-9)) + 1


def convert(csv_array: np.ndarray, fps_in: float = CSV_FPS, fps_out: float = MOTION_FPS,
            name: str = "motion", robot: RobotSpec | None = None) -> Motion:
    """Resample a (T, 36) CSV-layout array to ``fps_out`` and compute FK and velocities.

    Output times are t = k / fps_out for every k with t <= (T-1) / fps_in. Root position and joints
    are linearly interpolated, the root rotation slerped (CSV quaternions are x, y, z, w). Body
    poses come from ``mujoco.mj_kinematics`` on the robot's scene (default the G1), for all bodies
    but the world.
    Returns a motion dict (see the module docstring).
    """
    robot = robot or get_robot()
    arr = np.asarray(csv_array, dtype=np.float64)
    check_frames(arr, name, robot)
    if not (fps_in > 0 and fps_out > 0):
        raise ValueError(f"{name}: fps must be positive, got fps_in={fps_in}, fps_out={fps_out}")
    num_in = arr.shape[0]
    n = num_output_frames(num_in, fps_in, fps_out)
    # Fractional input index of each output frame (exact at shared timestamps).
    s = np.minimum(np.arange(n) * fps_in / fps_out, num_in - 1)
    i0 = np.minimum(np.floor(s).astype(np.int64), num_in - 2)
    a = s - i0

    lin = arr[i0] * (1.0 - a)[:, None] + arr[i0 + 1] * a[:, None]
    quat_in = arr[:, [6, 3, 4, 5]]  # x y z w -> w x y z
    quat_in /= np.linalg.norm(quat_in, axis=1, keepdims=True)
    root_quat = M.np_slerp(quat_in[i0], quat_in[i0 + 1], a)
    root_pos = lin[:, 0:3]
    joint_pos = lin[:, 7:]

    info = model_info(robot)
    model = info.model
    data = mujoco.MjData(model)
    qpos = np.tile(model.qpos0, (n, 1))
    qpos[:, info.root_qposadr:info.root_qposadr + 3] = root_pos
    qpos[:, info.root_qposadr + 3:info.root_qposadr + 7] = root_quat
    qpos[:, info.joint_qposadr] = joint_pos
    nb = model.nbody - 1
    body_pos = np.empty((n, nb, 3))
    body_quat = np.empty((n, nb, 4))
    for k in range(n):
        data.qpos[:] = qpos[k]
        mujoco.mj_kinematics(model, data)
        body_pos[k] = data.xpos[1:]
        body_quat[k] = data.xquat[1:]

    dt = 1.0 / fps_out
    f32 = np.float32
    return {
        "fps": np.array([fps_out], dtype=np.float64),
        "joint_pos": joint_pos.astype(f32),
        "joint_vel": np.gradient(joint_pos, dt, axis=0).astype(f32),
        "body_pos_w": body_pos.astype(f32),
        "body_quat_w": body_quat.astype(f32),
        "body_lin_vel_w": np.gradient(body_pos, dt, axis=0).astype(f32),
        "body_ang_vel_w": _angular_velocity(body_quat, dt).astype(f32),
        "joint_names": np.array(robot.joint_names),
        "body_names": np.array(info.body_names),
        "clip_name": name,
    }
