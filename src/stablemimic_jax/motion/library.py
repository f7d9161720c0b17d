"""Motion pipeline: LAFAN1 G1 CSV -> 50 Hz reference trajectories -> a jit-indexable library.

Three stages:

1. :func:`load_csv` reads and validates a LAFAN1-retargeted G1 CSV (30 fps, no header, 36
   columns: root position x, y, z; root quaternion x, y, z, w; 29 joint angles in
   :data:`g1.JOINT_NAMES` order).
2. :func:`convert` resamples to 50 Hz (linear for positions and joints, slerp for the root
   rotation), runs MuJoCo forward kinematics for every body and differentiates. The result is a
   *motion dict* (keys and files: ``motion_io``).
3. :class:`MotionLibrary` stacks clips into a pytree whose lookups are pure ``jnp`` (jit/vmap).

:func:`load_motions` reads motion dicts from CSV files, directories of them and ``.npz`` files;
``SUBSETS`` names the LAFAN1 clips of the dance and get-up subsets. Modules: ``motion_io`` (file
formats, validation, ``MotionFormatError``), ``motion_convert`` (CSV -> motion dict),
``getup_segments`` (get-up clips -> fall-to-stand segments), this one (loading, the library).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from stablemimic_jax.robots import get_robot
from stablemimic_jax.motion.io import (BODY_WIDTH, MOTION_ARRAYS, PathLike, open_npz, split_library,
                                       validate_motion, find_csvs, model_body_names)
from stablemimic_jax.robots.spec import RobotSpec

# The motion API's most used names, re-exported from where they live (callers use ``motion.X``).
from stablemimic_jax.motion.getup_segments import segment_getups  # noqa: F401
from stablemimic_jax.motion.convert import convert
from stablemimic_jax.motion.io import Motion, MotionFormatError, load_csv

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


def load_motions(paths: PathLike | Sequence[PathLike]) -> list[Motion]:
    """Load motions from one or several paths, each a ``.csv`` (converted to 50 Hz), a directory
    of CSVs, a single-clip ``.npz`` or a multi-clip ``.npz``. Returns motion dicts in order."""
    items = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
    motions: list[Motion] = []
    for item in items:
        path = Path(item)
        if path.suffix.lower() == ".npz":
            data = open_npz(path)
            if "clip_lengths" in data:
                motions.extend(split_library(data, path))
            else:
                motions.append(validate_motion(data, str(path), path.stem))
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
        spec = robot or get_robot()
        clips = [validate_motion(m, f"motion {i} ({m.get('clip_name', '?')})", f"clip{i}", spec)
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
            parts = [c[key][:, body_idx] if key in BODY_WIDTH else c[key] for c in clips]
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
