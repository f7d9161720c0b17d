"""Motion files: the LAFAN1 G1 CSV, the motion dict and its ``.npz`` files, and their validation.

A LAFAN1-retargeted G1 CSV (:func:`load_csv`, validated; :func:`find_csvs`) is 30 fps, no header,
36 columns: root position x, y, z; root quaternion x, y, z, w; 29 joint angles in
:data:`g1.JOINT_NAMES` order. ``motion_convert.convert`` turns it into a *motion dict* with the
BeyondMimic/mjlab motion-file keys::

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

Arrays are float32. :func:`save_npz` / :func:`load_npz` store one motion per ``.npz``; every
motion read or written is validated and reordered to the model's joints and bodies by name
(:func:`validate_motion`, errors are :class:`MotionFormatError`).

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

import mujoco
import numpy as np

from stablemimic_jax.robots import get_robot
from stablemimic_jax.robots.spec import RobotSpec

PathLike = str | os.PathLike[str]
Motion = dict[str, Any]

CSV_FPS = 30.0
MOTION_FPS = 50.0
QUAT_NORM_TOL = 0.05
JOINT_RANGE_SLACK = 0.2  # rad a CSV joint value may exceed the model's range by

MOTION_ARRAYS: tuple[str, ...] = (
    "joint_pos", "joint_vel", "body_pos_w", "body_quat_w", "body_lin_vel_w", "body_ang_vel_w")
BODY_WIDTH = {"body_pos_w": 3, "body_quat_w": 4, "body_lin_vel_w": 3, "body_ang_vel_w": 3}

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


def csv_columns(robot: RobotSpec | None = None) -> int:
    """Columns of the robot's CSV layout: root pos (3) + root quat xyzw (4) + its joints (36 for the G1)."""
    return 7 + (robot or get_robot()).num_joints


def model_info(robot: RobotSpec | None = None) -> _ModelInfo:
    """The robot's scene model (default the G1) with its root and joint addresses (cached per spec)."""
    return _model_info(robot or get_robot())


@functools.lru_cache(maxsize=8)
def _model_info(robot: RobotSpec) -> _ModelInfo:
    model = robot.mj_model()
    body_names = tuple(
        mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(1, model.nbody))
    root_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, robot.root_body)
    root_joint = model.body_jntadr[root_body]
    if root_joint < 0 or model.jnt_type[root_joint] != mujoco.mjtJoint.mjJNT_FREE:
        raise RuntimeError(f"{robot.name}: body {robot.root_body!r} has no free joint")
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in robot.joint_names]
    missing = [n for n, i in zip(robot.joint_names, ids) if i < 0]
    if missing:
        raise RuntimeError(f"{robot.name}: joints missing from the model: {missing}")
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
    return model_info(robot).body_names


# ----------------------------------------------------------------------------- CSV

def check_frames(arr: np.ndarray, source: str, robot: RobotSpec | None = None) -> None:
    """Validate a (T, 7 + J) CSV-layout array of ``robot`` (default the G1: 36 columns); rows /
    columns in messages are 1-based."""
    robot = robot or get_robot()
    cols = csv_columns(robot)
    if arr.ndim != 2 or arr.shape[1] != cols:
        raise MotionFormatError(
            f"{source}: expected an array of shape (T, {cols}), got {arr.shape}")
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
    rng = model_info(robot).joint_range
    joints = arr[:, 7:]
    excess = np.maximum(rng[:, 0] - joints, joints - rng[:, 1])
    bad = np.argwhere(excess > JOINT_RANGE_SLACK)
    if len(bad):
        r, j = bad[0]
        raise MotionFormatError(
            f"{source}: row {r + 1}, column {j + 8} ({robot.joint_names[j]}): {joints[r, j]:.4f} rad "
            f"is more than {JOINT_RANGE_SLACK} rad outside the joint range "
            f"[{rng[j, 0]:.4f}, {rng[j, 1]:.4f}]")


def load_csv(path: PathLike, robot: RobotSpec | None = None) -> np.ndarray:
    """Read a LAFAN1 G1 CSV (or ``robot``'s CSV layout) into a float64 array of shape (T, 36).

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
    robot = robot or get_robot()
    cols = csv_columns(robot)
    if not lines:
        raise MotionFormatError(f"{path}: file is empty, expected rows of {cols} numbers")
    rows: list[list[float]] = []
    for r, line in enumerate(lines, start=1):
        cells = line.split(",")
        if len(cells) != cols:
            raise MotionFormatError(
                f"{path}: row {r}: expected {cols} comma-separated columns (root pos x,y,z; "
                f"root quat x,y,z,w; {robot.num_joints} joint angles), got {len(cells)}")
        try:
            rows.append([float(c) for c in cells])
        except ValueError:
            c = next(i for i, cell in enumerate(cells) if not _is_float(cell))
            hint = " (the LAFAN1 G1 CSV has no header row)" if r == 1 else ""
            raise MotionFormatError(
                f"{path}: row {r}, column {c + 1}: expected a number, got {cells[c]!r}{hint}"
            ) from None
    arr = np.asarray(rows, dtype=np.float64)
    check_frames(arr, str(path), robot)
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


def validate_motion(data: Mapping[str, Any], source: str, default_name: str,
                     robot: RobotSpec | None = None) -> Motion:
    """Check fields and shapes, reorder joints/bodies to the model by name, return a motion dict
    (``robot``: whose joints and bodies, default the G1)."""
    joint_names = (robot or get_robot()).joint_names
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
            f"expected {len(joint_names)} in the robot's joint order")
    bp = arrays["body_pos_w"]
    if bp.ndim != 3 or bp.shape[0] != num_frames or bp.shape[2] != 3:
        raise MotionFormatError(
            f"{source}: field 'body_pos_w' must have shape ({num_frames}, B, 3), got {bp.shape}")
    num_bodies = bp.shape[1]
    expected = {"joint_vel": (num_frames, num_joints)}
    expected.update({k: (num_frames, num_bodies, w) for k, w in BODY_WIDTH.items()})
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
        for key in BODY_WIDTH:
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
    m = validate_motion(motion, f"motion {motion.get('clip_name', '?')!r}", Path(path).stem)
    _atomic_savez(path, {**m, "clip_name": np.array(m["clip_name"])})


def open_npz(path: PathLike) -> dict[str, np.ndarray]:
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
    data = open_npz(path)
    if "clip_lengths" in data:
        raise MotionFormatError(f"{path}: is a multi-clip library; read it with load_motions")
    return validate_motion(data, str(path), Path(path).stem)


def save_library_npz(path: PathLike, motions: Sequence[Mapping[str, Any]]) -> None:
    """Write several motions into one multi-clip ``.npz`` (format in the module docstring)."""
    if not motions:
        raise MotionFormatError(f"{path}: no motions to save")
    clips = [validate_motion(m, f"motion {i} ({m.get('clip_name', '?')})", f"clip{i}")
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


def split_library(data: Mapping[str, np.ndarray], path: Path) -> list[Motion]:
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
        motions.append(validate_motion({**shared, **clip, "clip_name": name}, f"{path} [clip {name}]", name))
    return motions
