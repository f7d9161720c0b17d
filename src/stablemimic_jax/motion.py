"""Motion pipeline: LAFAN1 G1 CSV -> 50 Hz reference trajectories -> a jit-indexable library.

Three stages:

1. :func:`load_csv` reads and validates a LAFAN1-retargeted G1 CSV (30 fps, no header, 36
   columns: root position x, y, z; root quaternion x, y, z, w; 29 joint angles in
   :data:`g1.JOINT_NAMES` order).
2. :func:`convert` resamples to 50 Hz (linear for positions and joints, slerp for the root
   rotation), runs MuJoCo forward kinematics for every body and differentiates. The result is a
   *motion dict* with the BeyondMimic/mjlab motion-file keys::

       fps             (1,)          frames per second of the arrays below
       joint_pos       (T, 29)       rad, g1.JOINT_NAMES order
       joint_vel       (T, 29)       rad/s, np.gradient of joint_pos
       body_pos_w      (T, B, 3)     m, world frame
       body_quat_w     (T, B, 4)     (w, x, y, z), world frame
       body_lin_vel_w  (T, B, 3)     m/s, np.gradient of body_pos_w
       body_ang_vel_w  (T, B, 3)     rad/s, world frame, from consecutive body quaternions
       joint_names     (29,) str
       body_names      (B,) str      all model bodies except the world, in model order
       clip_name       str

   Arrays are float32. :func:`save_npz` / :func:`load_npz` store one motion per ``.npz``.
3. :class:`MotionLibrary` stacks clips into a pytree whose lookups are pure ``jnp`` (jit/vmap).

Get-up segmentation (:func:`find_getup_segments`, :func:`segment_getups`; pure numpy). The
LAFAN1 ``fallAndGetUp*`` clips last 102-168 s and hold 12-33 falls each; a recovery episode that
follows a whole clip runs into new falls and its terminal target (the clip's last frame) lies
minutes away. They are cut into *fall-to-stand segments*, each its own clip whose last frame is a
stable standing pose. On one motion at its fps, with the pelvis (``g1.ROOT_BODY``) height ``h``,
the torso (``g1.ANCHOR_BODY``) up-axis and forward-axis z components and the pelvis horizontal
speed (numbers: the ``SEGMENT_*`` constants below)::

    down      h < 0.45 m                                                  (fallen / on the floor)
    standing  h >= 0.68 m and torso up-axis z >= 0.9 (trunk tilt <= 25.8 deg)
    stable    the first frame s of a standing run from which 0.5 s of standing follows with a
              mean horizontal pelvis speed <= 1.5 m/s (upright; walking allowed, running not)

For each standing run R with a stable frame s: let d be the last down frame between the end of
the previous stable run (clip start for the first) and R. No such frame: no segment (R followed
standing without a fall). Else the fall is the down episode after the last standing frame before
d, up to d; the segment **starts** at its first frame whose pelvis is within 0.03 m of the
episode's lowest pelvis height (the robot has landed: lying, sitting or on all fours) and **ends**
1.0 s into the stable standing (frame ``min(s + 1.0 s, end of R) - 1``). A segment thus holds one
fall's ground phase, the get-up and a short stable tail, and never a new fall. Segments shorter
than 1.5 s (tail included: a brief dip and straight back up) or longer than 15 s are dropped.
The *kind* comes from the start frame: ``prone`` when the pelvis is below 0.25 m (lying) and
the torso forward axis points down (z <= -0.6, face down), ``supine`` when lying with it
pointing up (z >= 0.6, face up), else ``other`` (sitting, kneeling, on all fours, on the side). A segment is the clip's arrays sliced (velocities stay the
clip's central differences), named ``<clip>:segNN``. The embedded ``motions/getup_prone.csv`` and
``getup_supine.csv`` are one segment each (the whole clip but its last 0.12 s). The table for
the six LAFAN1 clips is ``docs/getup_segments.md``.

Multi-clip ``.npz`` (:func:`save_library_npz`): the six motion arrays of all clips concatenated
along time, plus ``fps`` (1,), ``joint_names``, ``body_names`` (shared by all clips),
``clip_names`` (N,) str and ``clip_lengths`` (N,) int64; clip ``i`` is rows
``sum(clip_lengths[:i]) : sum(clip_lengths[:i+1])``. The presence of ``clip_lengths`` tells it
apart from a single-clip file.
"""

from __future__ import annotations

import functools
import os
import secrets
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from stablemimic_jax import g1
from stablemimic_jax.robot import RobotSpec

PathLike = str | os.PathLike[str]
Motion = dict[str, Any]

CSV_COLUMNS = 7 + g1.NUM_JOINTS  # 36: root pos (3) + root quat xyzw (4) + the G1's 29 joints
CSV_FPS = 30.0
MOTION_FPS = 50.0
QUAT_NORM_TOL = 0.05
JOINT_RANGE_SLACK = 0.2  # rad a CSV joint value may exceed the model's range by

MOTION_ARRAYS: tuple[str, ...] = (
    "joint_pos", "joint_vel", "body_pos_w", "body_quat_w", "body_lin_vel_w", "body_ang_vel_w")
_BODY_WIDTH = {"body_pos_w": 3, "body_quat_w": 4, "body_lin_vel_w": 3, "body_ang_vel_w": 3}

SUBSETS: dict[str, tuple[str, ...]] = {
    "dance": (
        "dance1_subject1", "dance1_subject2", "dance1_subject3",
        "dance2_subject1", "dance2_subject2", "dance2_subject3", "dance2_subject4", "dance2_subject5",
    ),
    "getup": (
        "fallAndGetUp1_subject1", "fallAndGetUp1_subject4", "fallAndGetUp1_subject5",
        "fallAndGetUp2_subject2", "fallAndGetUp2_subject3", "fallAndGetUp3_subject1",
    ),
}


class MotionFormatError(ValueError):
    """A motion file or array is malformed; the message names the file, row/column or field."""


# ----------------------------------------------------------------------------- model

@dataclass(frozen=True)
class _ModelInfo:
    model: mujoco.MjModel
    body_names: tuple[str, ...]   # all bodies except the world, model order
    root_qposadr: int             # qpos address of the root free joint
    joint_qposadr: np.ndarray     # (29,) qpos address of each g1.JOINT_NAMES joint
    joint_range: np.ndarray       # (29, 2)


@functools.lru_cache(maxsize=1)
def _model_info() -> _ModelInfo:
    model = mujoco.MjModel.from_xml_path(str(g1.scene_xml()))
    body_names = tuple(
        mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(1, model.nbody))
    root_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, g1.ROOT_BODY)
    root_joint = model.body_jntadr[root_body]
    if root_joint < 0 or model.jnt_type[root_joint] != mujoco.mjtJoint.mjJNT_FREE:
        raise RuntimeError(f"{g1.scene_xml()}: body {g1.ROOT_BODY!r} has no free joint")
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in g1.JOINT_NAMES]
    missing = [n for n, i in zip(g1.JOINT_NAMES, ids) if i < 0]
    if missing:
        raise RuntimeError(f"{g1.scene_xml()}: joints missing from the model: {missing}")
    return _ModelInfo(
        model=model,
        body_names=body_names,
        root_qposadr=int(model.jnt_qposadr[root_joint]),
        joint_qposadr=model.jnt_qposadr[ids].copy(),
        joint_range=model.jnt_range[ids].copy(),
    )


def model_body_names(robot: RobotSpec | None = None) -> tuple[str, ...]:
    """All bodies of the robot's scene (default the G1) except the world, in model order (the
    motion body axis)."""
    if robot is None or robot is g1.SPEC:
        return _model_info().body_names
    return _robot_body_names(robot)


@functools.lru_cache(maxsize=8)
def _robot_body_names(robot: RobotSpec) -> tuple[str, ...]:
    m = robot.mj_model()
    return tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(1, m.nbody))


# ----------------------------------------------------------------------------- CSV

def _check_frames(arr: np.ndarray, source: str) -> None:
    """Validate a (T, 36) CSV-layout array; rows/columns in messages are 1-based."""
    if arr.ndim != 2 or arr.shape[1] != CSV_COLUMNS:
        raise MotionFormatError(
            f"{source}: expected an array of shape (T, {CSV_COLUMNS}), got {arr.shape}")
    if arr.shape[0] < 2:
        raise MotionFormatError(
            f"{source}: {arr.shape[0]} frame(s); a motion needs at least 2")
    bad = np.argwhere(~np.isfinite(arr))
    if len(bad):
        r, c = (int(i) for i in bad[0])
        raise MotionFormatError(
            f"{source}: row {r + 1}, column {c + 1}: value is {arr[r, c]}, expected a finite number")
    norm = np.linalg.norm(arr[:, 3:7], axis=1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > QUAT_NORM_TOL)
    if len(bad):
        r = bad[0]
        raise MotionFormatError(
            f"{source}: row {r + 1}, columns 4-7: root quaternion (x, y, z, w) has norm "
            f"{norm[r]:.4f}, expected 1 (within {QUAT_NORM_TOL})")
    rng = _model_info().joint_range
    joints = arr[:, 7:]
    excess = np.maximum(rng[:, 0] - joints, joints - rng[:, 1])
    bad = np.argwhere(excess > JOINT_RANGE_SLACK)
    if len(bad):
        r, j = bad[0]
        raise MotionFormatError(
            f"{source}: row {r + 1}, column {j + 8} ({g1.JOINT_NAMES[j]}): {joints[r, j]:.4f} rad "
            f"is more than {JOINT_RANGE_SLACK} rad outside the joint range "
            f"[{rng[j, 0]:.4f}, {rng[j, 1]:.4f}]")


def load_csv(path: PathLike) -> np.ndarray:
    """Read a LAFAN1 G1 CSV into a float64 array of shape (T, 36).

    Raises :class:`MotionFormatError` (naming the file and the 1-based row/column) for a missing
    or empty file, a wrong column count, a header or other non-numeric cell, NaN/Inf, a root
    quaternion whose norm is off by more than 0.05, a joint more than 0.2 rad outside the model's
    range, or fewer than 2 frames.
    """
    path = Path(path)
    if not path.is_file():
        raise MotionFormatError(f"{path}: file not found" if not path.exists()
                                else f"{path}: not a file")
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except UnicodeDecodeError as e:
        raise MotionFormatError(f"{path}: not a text CSV file ({e.reason})") from None
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise MotionFormatError(f"{path}: file is empty, expected rows of {CSV_COLUMNS} numbers")
    rows: list[list[float]] = []
    for r, line in enumerate(lines, start=1):
        cells = line.split(",")
        if len(cells) != CSV_COLUMNS:
            raise MotionFormatError(
                f"{path}: row {r}: expected {CSV_COLUMNS} comma-separated columns (root pos x,y,z; "
                f"root quat x,y,z,w; {g1.NUM_JOINTS} joint angles), got {len(cells)}")
        try:
            rows.append([float(c) for c in cells])
        except ValueError:
            c = next(i for i, cell in enumerate(cells) if not _is_float(cell))
            hint = " (the LAFAN1 G1 CSV has no header row)" if r == 1 else ""
            raise MotionFormatError(
                f"{path}: row {r}, column {c + 1}: expected a number, got {cells[c]!r}{hint}"
            ) from None
    arr = np.asarray(rows, dtype=np.float64)
    _check_frames(arr, str(path))
    return arr


def _is_float(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


def find_csvs(path: PathLike) -> list[Path]:
    """``[path]`` for a CSV file, the sorted ``*.csv`` of a directory (error if it has none)."""
    path = Path(path)
    if path.is_dir():
        files = sorted(path.glob("*.csv"))
        if not files:
            raise MotionFormatError(f"{path}: directory holds no .csv files")
        return files
    if not path.exists():
        raise MotionFormatError(f"{path}: file not found")
    return [path]


# ----------------------------------------------------------------------------- quaternions (numpy, w x y z)

def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def _quat_conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def _quat_log(q: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle) of unit quaternions, shortest rotation."""
    q = np.where(q[..., :1] < 0.0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    small = s < 1e-12
    scale = np.where(small, 2.0 / q[..., :1], 2.0 * np.arctan2(s, q[..., :1]) / np.where(small, 1.0, s))
    return v * scale


def _slerp(q0: np.ndarray, q1: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Spherical interpolation between unit quaternions (N, 4) with weights a (N,)."""
    dot = np.sum(q0 * q1, axis=-1)
    q1 = np.where(dot[:, None] < 0.0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin = np.sin(theta)
    near = sin < 1e-8
    safe = np.where(near, 1.0, sin)
    w0 = np.where(near, 1.0 - a, np.sin((1.0 - a) * theta) / safe)
    w1 = np.where(near, a, np.sin(a * theta) / safe)
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _angular_velocity(quat: np.ndarray, dt: float) -> np.ndarray:
    """World-frame angular velocity of (T, B, 4) body quaternions, same stencil as np.gradient.

    Interior frames use log(q[k+1] q[k-1]^*) / 2dt, the ends one-sided differences.
    """
    prev = np.concatenate([quat[:1], quat[:-2], quat[-2:-1]])
    nxt = np.concatenate([quat[1:2], quat[2:], quat[-1:]])
    span = np.full((len(quat), 1, 1), 2.0 * dt)
    span[0] = span[-1] = dt
    return _quat_log(_quat_mul(nxt, _quat_conj(prev))) / span


# ----------------------------------------------------------------------------- conversion

def num_output_frames(num_input: int, fps_in: float = CSV_FPS, fps_out: float = MOTION_FPS) -> int:
    """Frames at ``fps_out`` for times k/fps_out up to the last input time (num_input-1)/fps_in."""
    return int(np.floor((num_input - 1) * fps_out / fps_in + 1e-9)) + 1


def convert(csv_array: np.ndarray, fps_in: float = CSV_FPS, fps_out: float = MOTION_FPS,
            name: str = "motion") -> Motion:
    """Resample a (T, 36) CSV-layout array to ``fps_out`` and compute FK and velocities.

    Output times are t = k / fps_out for every k with t <= (T-1) / fps_in. Root position and joints
    are linearly interpolated, the root rotation slerped (CSV quaternions are x, y, z, w). Body
    poses come from ``mujoco.mj_kinematics`` on the G1 scene, for all bodies but the world.
    Returns a motion dict (see the module docstring).
    """
    arr = np.asarray(csv_array, dtype=np.float64)
    _check_frames(arr, name)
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
    root_quat = _slerp(quat_in[i0], quat_in[i0 + 1], a)
    root_pos = lin[:, 0:3]
    joint_pos = lin[:, 7:]

    info = _model_info()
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
        "joint_names": np.array(g1.JOINT_NAMES),
        "body_names": np.array(info.body_names),
        "clip_name": name,
    }


# ----------------------------------------------------------------------------- npz I/O

def _names(value: Any, source: str, field: str) -> list[str]:
    arr = np.asarray(value)
    if arr.dtype.kind not in "US":
        raise MotionFormatError(f"{source}: field {field!r} must be an array of strings, got {arr.dtype}")
    return [str(x) for x in arr.reshape(-1)]


def _reorder(arr: np.ndarray, names: list[str], wanted: Sequence[str], source: str, field: str,
             axis: int) -> np.ndarray:
    missing = [w for w in wanted if w not in names]
    if missing:
        raise MotionFormatError(f"{source}: {field} lacks {len(missing)} needed name(s): {missing}")
    return np.take(arr, [names.index(w) for w in wanted], axis=axis)


def _validate_motion(data: Mapping[str, Any], source: str, default_name: str,
                     robot: RobotSpec | None = None) -> Motion:
    """Check fields and shapes, reorder joints/bodies to the model by name, return a motion dict
    (``robot``: whose joints and bodies, default the G1)."""
    joint_names = (robot or g1.SPEC).joint_names
    missing = [k for k in ("fps", *MOTION_ARRAYS) if k not in data]
    if missing:
        raise MotionFormatError(
            f"{source}: missing field(s) {missing}; a motion needs fps, {', '.join(MOTION_ARRAYS)}")
    fps = np.asarray(data["fps"])
    if fps.size != 1 or fps.dtype.kind not in "iuf" or not float(fps.reshape(-1)[0]) > 0:
        raise MotionFormatError(f"{source}: field 'fps' must be one positive number, got {fps!r}")
    arrays: dict[str, np.ndarray] = {}
    for key in MOTION_ARRAYS:
        arr = np.asarray(data[key])
        if arr.dtype.kind not in "iuf":
            raise MotionFormatError(f"{source}: field {key!r} must be numeric, got dtype {arr.dtype}")
        arrays[key] = arr.astype(np.float32)
    jp = arrays["joint_pos"]
    if jp.ndim != 2 or jp.shape[0] < 1:
        raise MotionFormatError(f"{source}: field 'joint_pos' must have shape (T, J), got {jp.shape}")
    num_frames, num_joints = jp.shape
    # The joint count comes from joint_names when given, else the robot's: a joint_pos of another
    # width is reported as joint_pos (not as a joint_vel "mismatch" against joint_pos's width).
    jv = arrays["joint_vel"]
    if "joint_names" in data:
        names = _names(data["joint_names"], source, "joint_names")
        if num_joints != len(names):
            if jv.ndim == 2 and jv.shape[1] == num_joints:  # both arrays agree: the names are off
                raise MotionFormatError(
                    f"{source}: field 'joint_names' has {len(names)} names but joint_pos has {num_joints} columns")
            raise MotionFormatError(
                f"{source}: field 'joint_pos' has {num_joints} joint columns, expected {len(names)} "
                f"(one per joint_names entry), shape {jp.shape}")
    elif num_joints != len(joint_names):
        raise MotionFormatError(
            f"{source}: field 'joint_pos' has {num_joints} joints and no joint_names; "
            f"expected {len(joint_names)} in g1.JOINT_NAMES order")
    bp = arrays["body_pos_w"]
    if bp.ndim != 3 or bp.shape[0] != num_frames or bp.shape[2] != 3:
        raise MotionFormatError(
            f"{source}: field 'body_pos_w' must have shape ({num_frames}, B, 3), got {bp.shape}")
    num_bodies = bp.shape[1]
    expected = {"joint_vel": (num_frames, num_joints)}
    expected.update({k: (num_frames, num_bodies, w) for k, w in _BODY_WIDTH.items()})
    for key, shape in expected.items():
        if arrays[key].shape != shape:
            raise MotionFormatError(
                f"{source}: field {key!r} must have shape {shape}, got {arrays[key].shape}")
    for key, arr in arrays.items():
        bad = np.argwhere(~np.isfinite(arr))
        if len(bad):
            where = tuple(int(i) for i in bad[0])
            raise MotionFormatError(f"{source}: field {key!r} has a non-finite value at index {where}")

    if "joint_names" in data:
        for key in ("joint_pos", "joint_vel"):
            arrays[key] = _reorder(arrays[key], names, joint_names, source, "joint_names", axis=1)

    model_bodies = model_body_names(robot)
    if "body_names" in data:
        names = _names(data["body_names"], source, "body_names")
        if len(names) != num_bodies:
            raise MotionFormatError(
                f"{source}: field 'body_names' has {len(names)} names but body arrays have {num_bodies} bodies")
        for key in _BODY_WIDTH:
            arrays[key] = _reorder(arrays[key], names, model_bodies, source, "body_names", axis=1)
    elif num_bodies != len(model_bodies):
        raise MotionFormatError(
            f"{source}: body arrays have {num_bodies} bodies and there is no body_names field; "
            f"expected {len(model_bodies)} bodies in model order")

    norm = np.linalg.norm(arrays["body_quat_w"], axis=-1)
    bad = np.argwhere(np.abs(norm - 1.0) > QUAT_NORM_TOL)
    if len(bad):
        t, b = bad[0]
        raise MotionFormatError(
            f"{source}: field 'body_quat_w' frame {t}, body {model_bodies[b]!r}: norm {norm[t, b]:.4f}, expected 1")
    clip_name = str(np.asarray(data["clip_name"])) if "clip_name" in data else default_name
    return {
        "fps": np.array([float(fps.reshape(-1)[0])], dtype=np.float64),
        **arrays,
        "joint_names": np.array(joint_names),
        "body_names": np.array(model_bodies),
        "clip_name": clip_name,
    }


def _atomic_savez(path: PathLike, arrays: Mapping[str, Any]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        with open(tmp, "xb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def save_npz(path: PathLike, motion: Mapping[str, Any]) -> None:
    """Write one motion dict to ``path`` (validated first; temp file + os.replace)."""
    m = _validate_motion(motion, f"motion {motion.get('clip_name', '?')!r}", Path(path).stem)
    _atomic_savez(path, {**m, "clip_name": np.array(m["clip_name"])})


def _open_npz(path: PathLike) -> dict[str, np.ndarray]:
    path = Path(path)
    if not path.is_file():
        raise MotionFormatError(f"{path}: file not found" if not path.exists() else f"{path}: not a file")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (ValueError, OSError, EOFError) as e:
        raise MotionFormatError(f"{path}: cannot read as .npz ({e})") from None


def load_npz(path: PathLike) -> Motion:
    """Read a single-clip motion ``.npz`` (ours or one converted elsewhere, e.g. BeyondMimic).

    Joints are reordered to g1.JOINT_NAMES when ``joint_names`` is present, bodies selected and
    reordered to the model's bodies when ``body_names`` is present. Files without these names
    must already be in model order (BeyondMimic's Isaac Lab files are not: they need names).
    """
    data = _open_npz(path)
    if "clip_lengths" in data:
        raise MotionFormatError(f"{path}: is a multi-clip library; read it with load_motions")
    return _validate_motion(data, str(path), Path(path).stem)


def save_library_npz(path: PathLike, motions: Sequence[Mapping[str, Any]]) -> None:
    """Write several motions into one multi-clip ``.npz`` (format in the module docstring)."""
    if not motions:
        raise MotionFormatError(f"{path}: no motions to save")
    clips = [_validate_motion(m, f"motion {i} ({m.get('clip_name', '?')})", f"clip{i}")
             for i, m in enumerate(motions)]
    fps = {float(c["fps"][0]) for c in clips}
    if len(fps) != 1:
        raise MotionFormatError(f"{path}: clips have different fps {sorted(fps)}")
    out: dict[str, Any] = {key: np.concatenate([c[key] for c in clips]) for key in MOTION_ARRAYS}
    out.update(
        fps=clips[0]["fps"],
        joint_names=clips[0]["joint_names"],
        body_names=clips[0]["body_names"],
        clip_names=np.array([c["clip_name"] for c in clips]),
        clip_lengths=np.array([len(c["joint_pos"]) for c in clips], dtype=np.int64),
    )
    _atomic_savez(path, out)


def _split_library(data: Mapping[str, np.ndarray], path: Path) -> list[Motion]:
    for key in ("clip_names", "clip_lengths"):
        if key not in data:
            raise MotionFormatError(f"{path}: multi-clip library lacks field {key!r}")
    names = _names(data["clip_names"], str(path), "clip_names")
    lengths = np.asarray(data["clip_lengths"]).reshape(-1)
    if lengths.dtype.kind not in "iu" or len(lengths) != len(names) or np.any(lengths < 1):
        raise MotionFormatError(
            f"{path}: field 'clip_lengths' must hold {len(names)} positive integers, got {lengths}")
    total = int(lengths.sum())
    for key in MOTION_ARRAYS:
        if key in data and len(data[key]) != total:
            raise MotionFormatError(
                f"{path}: field {key!r} has {len(data[key])} frames, clip_lengths sum to {total}")
    bounds = np.concatenate([[0], np.cumsum(lengths)])
    shared = {k: data[k] for k in ("fps", "joint_names", "body_names") if k in data}
    motions = []
    for i, name in enumerate(names):
        clip = {k: data[k][bounds[i]:bounds[i + 1]] for k in MOTION_ARRAYS if k in data}
        motions.append(_validate_motion({**shared, **clip, "clip_name": name}, f"{path} [clip {name}]", name))
    return motions


def load_motions(paths: PathLike | Sequence[PathLike]) -> list[Motion]:
    """Load motions from one or several paths, each a ``.csv`` (converted to 50 Hz), a directory
    of CSVs, a single-clip ``.npz`` or a multi-clip ``.npz``. Returns motion dicts in order."""
    items = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
    motions: list[Motion] = []
    for item in items:
        path = Path(item)
        if path.suffix.lower() == ".npz":
            data = _open_npz(path)
            if "clip_lengths" in data:
                motions.extend(_split_library(data, path))
            else:
                motions.append(_validate_motion(data, str(path), path.stem))
        elif path.is_dir() or path.suffix.lower() == ".csv":
            motions.extend(convert(load_csv(f), name=f.stem) for f in find_csvs(path))
        else:
            raise MotionFormatError(f"{path}: unsupported motion file, expected .csv, .npz or a directory")
    return motions


# ----------------------------------------------------------------------------- library (jnp)

@struct.dataclass
class ReferenceFrame:
    """A reference frame (or a batch of frames: leading axes of the lookup): the one form used by
    the env, the evaluator and render. ``pos`` .. ``ang_vel`` are over a body axis: the key bodies
    (`MotionLibrary.reference`, `evaluation.Reference.frame`) or all stored bodies
    (`MotionLibrary.frame`). Items read like a dict (``ref["pos"]``), as the kernel functions do."""

    joint_pos: jax.Array  # (..., J)
    joint_vel: jax.Array  # (..., J)
    pos: jax.Array        # (..., B, 3) world
    quat: jax.Array       # (..., B, 4) world, w x y z
    lin_vel: jax.Array    # (..., B, 3) world
    ang_vel: jax.Array    # (..., B, 3) world

    def __getitem__(self, key: str):
        return getattr(self, key)

    # the motion-file names of the body arrays
    body_pos_w = property(lambda self: self.pos)
    body_quat_w = property(lambda self: self.quat)
    body_lin_vel_w = property(lambda self: self.lin_vel)
    body_ang_vel_w = property(lambda self: self.ang_vel)


@struct.dataclass
class MotionLibrary:
    """Clips stacked along time, as a pytree; lookups are pure jnp and work under jit/vmap.

    Clip ``c`` occupies rows ``offsets[c] : offsets[c] + lengths[c]`` of every array. Body
    indices (``key_body_ids``, ``anchor_id``, ``root_id``) refer to the stored body axis
    ``body_names`` and are static python ints.
    """

    joint_pos: jax.Array       # (N, J)
    joint_vel: jax.Array       # (N, J)
    body_pos_w: jax.Array      # (N, B, 3)
    body_quat_w: jax.Array     # (N, B, 4)
    body_lin_vel_w: jax.Array  # (N, B, 3)
    body_ang_vel_w: jax.Array  # (N, B, 3)
    offsets: jax.Array         # (num_clips,) int32
    lengths: jax.Array         # (num_clips,) int32
    fps: float = struct.field(pytree_node=False)
    clip_names: tuple[str, ...] = struct.field(pytree_node=False)
    body_names: tuple[str, ...] = struct.field(pytree_node=False)
    key_body_ids: tuple[int, ...] = struct.field(pytree_node=False)  # the robot's key bodies
    anchor_id: int = struct.field(pytree_node=False)                 # its anchor body
    root_id: int = struct.field(pytree_node=False)                   # its root body

    @classmethod
    def from_motions(cls, motions: Sequence[Mapping[str, Any]], body_names: Sequence[str] | None = None,
                     robot: RobotSpec | None = None) -> MotionLibrary:
        """Stack motion dicts (all at one fps). ``body_names`` picks and orders the stored bodies
        (default: all model bodies); it must contain the robot's key bodies. ``robot``: whose
        joints and bodies (default the G1; a motion with ``joint_names`` is reordered to it)."""
        if not motions:
            raise ValueError("MotionLibrary needs at least one motion")
        spec = robot or g1.SPEC
        clips = [_validate_motion(m, f"motion {i} ({m.get('clip_name', '?')})", f"clip{i}", spec)
                 for i, m in enumerate(motions)]
        fps = {float(c["fps"][0]) for c in clips}
        if len(fps) != 1:
            raise ValueError(f"motions have different fps {sorted(fps)}")
        model_bodies = model_body_names(spec)
        stored = tuple(body_names) if body_names is not None else model_bodies
        unknown = [b for b in stored if b not in model_bodies]
        if unknown:
            raise ValueError(f"unknown body name(s) {unknown}; model bodies are {model_bodies}")
        lacking = [b for b in spec.key_bodies if b not in stored]
        if lacking:
            raise ValueError(f"body_names must include the key bodies; missing {lacking}")
        body_idx = [model_bodies.index(b) for b in stored]
        cat = {}
        for key in MOTION_ARRAYS:
            parts = [c[key][:, body_idx] if key in _BODY_WIDTH else c[key] for c in clips]
            cat[key] = jnp.asarray(np.concatenate(parts), dtype=jnp.float32)
        lengths = np.array([len(c["joint_pos"]) for c in clips], dtype=np.int32)
        offsets = np.concatenate([[0], np.cumsum(lengths[:-1])]).astype(np.int32)
        return cls(
            **cat,
            offsets=jnp.asarray(offsets),
            lengths=jnp.asarray(lengths),
            fps=fps.pop(),
            clip_names=tuple(c["clip_name"] for c in clips),
            body_names=stored,
            key_body_ids=tuple(stored.index(b) for b in spec.key_bodies),
            anchor_id=stored.index(spec.anchor_body),
            root_id=stored.index(spec.root_body),
        )

    @property
    def num_clips(self) -> int:
        return len(self.clip_names)

    def num_frames(self, clip: jax.Array | int) -> jax.Array:
        """Frame count of clip(s) ``clip``."""
        return self.lengths[clip]

    def frame(self, clip: jax.Array | int, t: jax.Array | int) -> ReferenceFrame:
        """Frame ``t`` (integer, clipped to [0, length-1]) of clip ``clip``, all stored bodies.
        ``clip`` and ``t`` may be arrays of one shape: the result then has that shape as leading axes."""
        clip = jnp.asarray(clip, jnp.int32)
        t = jnp.clip(jnp.asarray(t, jnp.int32), 0, self.lengths[clip] - 1)
        i = self.offsets[clip] + t
        return ReferenceFrame(joint_pos=self.joint_pos[i], joint_vel=self.joint_vel[i], pos=self.body_pos_w[i],
                              quat=self.body_quat_w[i], lin_vel=self.body_lin_vel_w[i],
                              ang_vel=self.body_ang_vel_w[i])

    def reference(self, gidx: jax.Array | int) -> ReferenceFrame:
        """The key-body reference frame at a global frame index (rows of the stacked clips)."""
        kb = jnp.asarray(self.key_body_ids)
        return ReferenceFrame(
            joint_pos=self.joint_pos[gidx], joint_vel=self.joint_vel[gidx],
            pos=self.body_pos_w[gidx][kb], quat=self.body_quat_w[gidx][kb],
            lin_vel=self.body_lin_vel_w[gidx][kb], ang_vel=self.body_ang_vel_w[gidx][kb])

    def sample_frames(self, rng: jax.Array, clips: jax.Array) -> jax.Array:
        """Uniform random frame index in [0, length-1] for each entry of ``clips`` (int32)."""
        clips = jnp.asarray(clips, jnp.int32)
        return jax.random.randint(rng, clips.shape, 0, self.lengths[clips], dtype=jnp.int32)


# ----------------------------------------------------------------------------- get-up segments (numpy)
# The segmentation rule (module docstring), one constant per number.
SEGMENT_DOWN_HEIGHT = 0.45       # m: pelvis below this -> a "down" (fallen) frame
SEGMENT_STAND_HEIGHT = 0.68      # m: pelvis at or above this (and an upright trunk) -> standing
SEGMENT_STAND_UPRIGHT = 0.9      # torso up-axis z at least this for standing (tilt <= 25.8 deg)
SEGMENT_STAND_HOLD_S = 0.5       # s of standing that make a stable stand ...
SEGMENT_STAND_MAX_SPEED = 1.5    # ... with a mean horizontal pelvis speed (m/s) at most this
SEGMENT_TAIL_S = 1.0             # s of the stable stand kept at the end of a segment
SEGMENT_LAND_TOL = 0.03          # m: a segment starts within this of the fall's lowest pelvis
SEGMENT_MIN_S = 1.5              # s: shorter segments (1.0 s stable tail included) are dropped
SEGMENT_MAX_S = 15.0             # s: longer segments are dropped
SEGMENT_LYING_HEIGHT = 0.25      # m: prone/supine need the start pelvis below this
SEGMENT_FACING = 0.6             # torso forward-axis z <= -0.6: face down; >= 0.6: face up
SEGMENT_KINDS: tuple[str, ...] = ("prone", "supine", "other")


@dataclass(frozen=True)
class GetupSegment:
    """One fall-to-stand segment of a get-up clip; frames index the source clip (inclusive)."""

    source: str          # clip_name of the source motion
    index: int           # 0-based among the kept segments of the source
    start: int           # first frame (landed after the fall)
    end: int             # last frame (SEGMENT_TAIL_S into the stable stand); the terminal target
    stand: int           # first frame of the stable stand the segment ends in
    kind: str            # one of SEGMENT_KINDS
    start_height: float  # pelvis height at the start frame (m)
    fps: float
    source_frames: int   # frames of the source clip

    @property
    def name(self) -> str:
        return f"{self.source}:seg{self.index:02d}"

    @property
    def num_frames(self) -> int:
        return self.end - self.start + 1

    @property
    def duration_s(self) -> float:
        return (self.end - self.start) / self.fps


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of every maximal run of True in a 1-D bool array, stop exclusive."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


def _segment_signals(m: Motion) -> dict[str, np.ndarray]:
    """Per-frame pelvis height, torso up/forward-axis z, pelvis horizontal speed (validated m)."""
    names = [str(n) for n in m["body_names"]]
    pelvis, torso = names.index(g1.ROOT_BODY), names.index(g1.ANCHOR_BODY)
    w, x, y, z = np.moveaxis(m["body_quat_w"][:, torso].astype(np.float64), -1, 0)
    return {
        "height": m["body_pos_w"][:, pelvis, 2].astype(np.float64),
        "up_z": 1.0 - 2.0 * (x * x + y * y),      # z of the torso's local z axis in world
        "forward_z": 2.0 * (x * z - w * y),       # z of the torso's local x (forward) axis
        "speed": np.linalg.norm(m["body_lin_vel_w"][:, pelvis, :2].astype(np.float64), axis=-1),
    }


def _segment_kind(height: float, forward_z: float) -> str:
    if height < SEGMENT_LYING_HEIGHT:
        if forward_z <= -SEGMENT_FACING:
            return "prone"
        if forward_z >= SEGMENT_FACING:
            return "supine"
    return "other"


def _validated(motion: Mapping[str, Any]) -> Motion:
    if not isinstance(motion, Mapping):
        raise MotionFormatError(f"expected a motion dict, got {type(motion).__name__}")
    name = str(motion.get("clip_name", "motion"))
    return _validate_motion(motion, f"motion {name!r}", name)


def find_getup_segments(motion: Mapping[str, Any]) -> list[GetupSegment]:
    """Fall-to-stand segments of one get-up motion dict, in time order (rule: module docstring).

    Segments are non-overlapping, inside the clip, start on a down frame and end on a standing
    frame of a stable stand; those outside [SEGMENT_MIN_S, SEGMENT_MAX_S] are dropped. Raises
    :class:`MotionFormatError` for a malformed motion (naming the field).
    """
    m = _validated(motion)
    fps = float(m["fps"][0])
    sig = _segment_signals(m)
    h, up_z, fwd_z = sig["height"], sig["up_z"], sig["forward_z"]
    num = len(h)
    hold = max(1, int(round(SEGMENT_STAND_HOLD_S * fps)))
    tail = max(1, int(round(SEGMENT_TAIL_S * fps)))
    down = h < SEGMENT_DOWN_HEIGHT
    standing = (h >= SEGMENT_STAND_HEIGHT) & (up_z >= SEGMENT_STAND_UPRIGHT)
    csum = np.concatenate([[0.0], np.cumsum(sig["speed"])])
    win_speed = (csum[hold:] - csum[:-hold]) / hold  # mean speed of frames k .. k+hold-1
    segments: list[GetupSegment] = []
    prev = 0  # end of the previous stable standing run
    for r0, r1 in _runs(standing):
        slow = np.flatnonzero(win_speed[r0:max(r0, r1 - hold + 1)] <= SEGMENT_STAND_MAX_SPEED)
        if slow.size == 0:
            continue  # too short or too fast: not a stable stand
        stand = r0 + int(slow[0])
        downs = prev + np.flatnonzero(down[prev:r0])
        prev = r1
        if downs.size == 0:
            continue  # no fall since the last stable stand
        last_down = int(downs[-1])
        stood = np.flatnonzero(standing[:last_down])
        first_down = int(stood[-1]) + 1 if stood.size else 0
        first_down += int(np.flatnonzero(down[first_down:last_down + 1])[0])
        low = h[first_down:last_down + 1]
        start = first_down + int(np.flatnonzero(low <= low.min() + SEGMENT_LAND_TOL)[0])
        end = min(stand + tail, r1) - 1
        if not SEGMENT_MIN_S <= (end - start) / fps <= SEGMENT_MAX_S:
            continue
        segments.append(GetupSegment(
            source=m["clip_name"], index=len(segments), start=start, end=end, stand=stand,
            kind=_segment_kind(float(h[start]), float(fwd_z[start])),
            start_height=float(h[start]), fps=fps, source_frames=num))
    return segments


def cut_segment(motion: Mapping[str, Any], segment: GetupSegment) -> Motion:
    """The motion dict of one segment: the clip's arrays sliced to frames start..end, named
    ``segment.name`` (velocities are the clip's own, not re-differentiated at the cut)."""
    m = _validated(motion)
    num = len(m["joint_pos"])
    if not 0 <= segment.start <= segment.end < num:
        raise MotionFormatError(
            f"segment {segment.name}: frames {segment.start}..{segment.end} are outside clip "
            f"{m['clip_name']!r} of {num} frames")
    return {**m, **{k: m[k][segment.start:segment.end + 1] for k in MOTION_ARRAYS},
            "clip_name": segment.name}


def segment_getups(motions: Sequence[Mapping[str, Any]]) -> tuple[list[Motion], list[GetupSegment]]:
    """Replace each get-up motion by its fall-to-stand segments.

    Returns (segment motion dicts, their :class:`GetupSegment` metadata), aligned, in input and
    time order. A motion without any segment raises :class:`MotionFormatError` naming it (a get-up
    library entry that never falls and stands up again; train with ``segment_getups=False`` to use
    whole clips).
    """
    if not motions:
        raise MotionFormatError("segment_getups: no motions given")
    out: list[Motion] = []
    metas: list[GetupSegment] = []
    for motion in motions:
        m = _validated(motion)
        segs = find_getup_segments(m)
        if not segs:
            raise MotionFormatError(
                f"get-up motion {m['clip_name']!r}: no fall-to-stand segment (pelvis below "
                f"{SEGMENT_DOWN_HEIGHT} m, then >= {SEGMENT_STAND_HOLD_S} s standing with the pelvis "
                f">= {SEGMENT_STAND_HEIGHT} m, trunk upright, {SEGMENT_MIN_S}-{SEGMENT_MAX_S} s long)")
        out.extend(cut_segment(m, s) for s in segs)
        metas.extend(segs)
    return out, metas


def segment_table(segments: Sequence[GetupSegment]) -> list[dict[str, Any]]:
    """Per-source summary rows in first-seen order, then one ``clip="all"`` row. Keys: clip,
    source_s (source clip duration), count, prone, supine, other, min_s, mean_s, max_s, total_s
    (segment durations), coverage (fraction of the source frames inside segments), durations
    (tuple of the segment durations in s)."""
    if not segments:
        raise ValueError("segment_table: no segments")
    by_source: dict[str, list[GetupSegment]] = {}
    for s in segments:
        by_source.setdefault(s.source, []).append(s)

    def row(clip: str, segs: Sequence[GetupSegment], sources: Sequence[GetupSegment]) -> dict[str, Any]:
        d = np.array([s.duration_s for s in segs])
        return dict(
            clip=clip, source_s=sum((s.source_frames - 1) / s.fps for s in sources), count=len(segs),
            **{k: sum(s.kind == k for s in segs) for k in SEGMENT_KINDS},
            min_s=float(d.min()), mean_s=float(d.mean()), max_s=float(d.max()), total_s=float(d.sum()),
            coverage=sum(s.num_frames for s in segs) / sum(s.source_frames for s in sources),
            durations=tuple(float(x) for x in d))

    rows = [row(src, segs, segs[:1]) for src, segs in by_source.items()]
    rows.append(row("all", segments, [segs[0] for segs in by_source.values()]))
    return rows


def segment_table_markdown(segments: Sequence[GetupSegment]) -> str:
    """The segment table as Markdown: one summary row per source clip and a total, then one row
    per segment (frames at the clips' fps, times in s)."""
    rows = segment_table(segments)
    lines = [
        "| clip | clip s | segments | prone | supine | other | min s | mean s | max s | total s | coverage |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        clip = "**all**" if r["clip"] == "all" else f"`{r['clip']}`"
        lines.append(
            f"| {clip} | {r['source_s']:.1f} | {r['count']} | {r['prone']} | {r['supine']} | "
            f"{r['other']} | {r['min_s']:.2f} | {r['mean_s']:.2f} | {r['max_s']:.2f} | "
            f"{r['total_s']:.1f} | {100 * r['coverage']:.0f} % |")
    lines += [
        "",
        "| segment | kind | start frame | end frame | start s | duration s | start pelvis m |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for s in segments:
        lines.append(f"| `{s.name}` | {s.kind} | {s.start} | {s.end} | {s.start / s.fps:.2f} | "
                     f"{s.duration_s:.2f} | {s.start_height:.2f} |")
    return "\n".join(lines) + "\n"
