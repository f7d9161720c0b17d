"""The matched evaluation protocol: its numbers, the command clips it runs, the disturbance set.

Constants of the protocol (shared by the runner ``evaluation``, the metrics ``eval_metrics`` and
the CLIs), the command clip reduced to what the evaluation needs (:class:`Reference`, loaded by
:func:`load_references`) and the recovery disturbance set (:func:`make_disturbances`).

Tracking protocol (``evaluation.Runner.tracking_clip``): every clip of the dance subset from its first to its last
frame; the first ``INIT_SECONDS`` = 1.0 s (50 frames, the common initialization interval) are
excluded from all metrics (``eval_metrics``).

Recovery protocol (``evaluation.Runner.recovery_trial``, disturbances from ``make_disturbances``, stored in
``stablemimic_jax/evaluation/disturbances.json``, package data): 100 trials, 25 per direction (+x, -x, +y, -y in the torso's
heading frame at the push onset, i.e. +x pushes the robot forward), a 0.2 s horizontal force
(``xfrc_applied`` on ``torso_link``, world-fixed direction during the push) with magnitude
stratified over [525, 575] N (25 strata of 2 N per direction, one uniform draw in each), dance
clip (balanced over the 8 dance clips) and a random start frame in [0, 5000) (clamped so the
rollout fits the clip); the push starts ``PUSH_ONSET_S`` = 2.0 s after the start frame; the
rollout then runs ``HORIZON_S`` = 20 s more (22 s total), never resetting policy or command.

* ``command="held"``: the command frame freezes at the push onset instead of advancing.

A policy of the ``stand`` preset is evaluated against its static-standing command
(``motions/stand.csv``, ``--motions stand``; the CLI picks it for such a run by itself): the
push lands on a still standing robot, and recovery means standing in that pose again.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stablemimic_jax import math as M
from stablemimic_jax import paths
from stablemimic_jax.robots import get_robot
from stablemimic_jax.config import ResetConfig
from stablemimic_jax.motion.library import ReferenceFrame
from stablemimic_jax.robots.spec import RobotSpec

REPO = paths.REPO_ROOT
DEFAULT_MOTIONS = Path(paths.DEFAULT_MOTIONS[0])
DISTURBANCES_FILE = Path(__file__).with_name("disturbances.json")  # package data (`write_disturbances` makes it)

ROBOT = get_robot()  # the protocol's robot, the paper's G1 (the Runner takes another)
DT = ROBOT.control_dt
SIM_DT = ROBOT.sim_dt
N_SUBSTEPS = ROBOT.n_substeps
INIT_SECONDS = 1.0
PUSH_ONSET_S = 2.0
PUSH_DURATION_S = 0.2
HORIZON_S = 20.0
FALL_HEIGHT = 0.50
FALL_TILT_DEG = 60.0
# A frame in which the command itself is below FALL_HEIGHT or tilted past FALL_TILT_DEG (a deep
# crouch, a floor move of the dance) is a fall only when the robot's pelvis is also this far below
# the command's (BeyondMimic's anchor-height termination, 0.25 m): following the command down is
# not falling.
FALL_BELOW_COMMAND_M = 0.25
RECOVER_HEIGHT_FRACTION = 0.8
RECOVER_MPBPE_MM = 100.0
RECOVER_WINDOW_S = 1.0
POST_FALL_S = 3.0
WINDOW_STEPS = int(round(POST_FALL_S / DT))  # 150
FLOOR_MARGIN = ResetConfig().floor_margin  # the env's reset lift

# Divergence (module docstring). Thresholds far beyond anything physical: a pushed G1 falling
# flat reaches |qacc| ~ 5e3 and |qvel| ~ 20 (measured, zero / random-init policies).
DIVERGE_QACC = 1e6
DIVERGE_DISTANCE_M = 100.0
DIVERGE_JOINT_RAD = 1.0
MUJOCO_BAD_WARNINGS = ("mjWARN_BADQACC", "mjWARN_BADQPOS", "mjWARN_BADQVEL", "mjWARN_BADCTRL")

DISTURBANCE_SEED = 20240601
DIRECTIONS: dict[str, tuple[float, float]] = {"+x": (1.0, 0.0), "-x": (-1.0, 0.0),
                                              "+y": (0.0, 1.0), "-y": (0.0, -1.0)}
PER_DIRECTION = 25
FORCE_RANGE = (525.0, 575.0)
MAX_START_FRAME = 5000  # 100 s: every LAFAN1 dance clip (>= 131 s) fits start + 22 s

ROOT = ROBOT.root_key
ANCHOR = ROBOT.anchor_key
LIMBS = ROBOT.limb_keys  # hands (wrist_yaw links), then feet (ankle_roll links)


# ====================================================================== references
@dataclasses.dataclass
class Reference:
    """One command clip reduced to what the evaluation needs (key bodies only, float32, numpy);
    ``frame(k)`` is its frame ``k`` as a `motion.ReferenceFrame`, the env's form."""

    name: str
    joint_pos: np.ndarray     # (T, J)
    joint_vel: np.ndarray     # (T, J)
    key_pos: np.ndarray       # (T, K, 3) world
    key_quat: np.ndarray      # (T, K, 4) world, w x y z
    key_lin_vel: np.ndarray   # (T, K, 3) world
    key_ang_vel: np.ndarray   # (T, K, 3) world

    @property
    def length(self) -> int:
        return len(self.joint_pos)

    @property
    def root_lin_vel(self) -> np.ndarray:  # (T, 3) world
        return self.key_lin_vel[:, ROOT]

    @property
    def root_ang_vel(self) -> np.ndarray:  # (T, 3) world
        return self.key_ang_vel[:, ROOT]

    def frame(self, k) -> ReferenceFrame:
        """Frame(s) ``k`` (an int or an index array) of the clip."""
        return ReferenceFrame(joint_pos=self.joint_pos[k], joint_vel=self.joint_vel[k], pos=self.key_pos[k],
                              quat=self.key_quat[k], lin_vel=self.key_lin_vel[k], ang_vel=self.key_ang_vel[k])

    @classmethod
    def from_motion(cls, m: Mapping[str, Any], robot: RobotSpec = ROBOT) -> Reference:
        if abs(float(np.asarray(m["fps"]).reshape(-1)[0]) - robot.control_hz) > 1e-6:
            raise ValueError(f"motion {m.get('clip_name')}: evaluation needs {robot.control_hz:g} fps motions")
        names = [str(b) for b in m["body_names"]]
        kb = [names.index(b) for b in robot.key_bodies]
        f = lambda a: np.ascontiguousarray(a, np.float32)
        return cls(str(m["clip_name"]), f(m["joint_pos"]), f(m["joint_vel"]), f(m["body_pos_w"][:, kb]),
                   f(m["body_quat_w"][:, kb]), f(m["body_lin_vel_w"][:, kb]), f(m["body_ang_vel_w"][:, kb]))


# Embedded command clips by name (``--motions stand``): the static-standing command of the
# ``stand`` preset.
EMBEDDED_COMMANDS: dict[str, str] = {"stand": paths.STAND_MOTION}


def resolve_motion_paths(motions: Sequence[str] | str | None) -> list[str]:
    """``None`` -> the embedded default dance; ``"dance"``/``"getup"`` -> that LAFAN1 subset of
    ``../shared/data/lafan1_g1`` (or ``$STABLEMIMIC_LAFAN_DIR``); ``"stand"`` -> the embedded
    ``motions/stand.csv`` (``EMBEDDED_COMMANDS``); anything else is passed to
    ``motion.load_motions``."""
    from stablemimic_jax.motion import library as motion

    if motions is None:
        motions = [str(DEFAULT_MOTIONS)]
    if isinstance(motions, str):
        motions = [motions]
    out: list[str] = []
    for item in motions:
        if item in motion.SUBSETS:
            d = paths.lafan_dir()
            out += [str(d / f"{n}.csv") for n in motion.SUBSETS[item]]
        elif item in EMBEDDED_COMMANDS:
            out.append(EMBEDDED_COMMANDS[item])
        else:
            out.append(str(item))
    return out


def load_references(motions: Sequence[str] | str | None = None) -> list[Reference]:
    from stablemimic_jax.motion import library as motion

    return [Reference.from_motion(m) for m in motion.load_motions(resolve_motion_paths(motions))]


def save_references(path: str | os.PathLike, refs: Sequence[Reference]) -> None:
    arrays: dict[str, Any] = {"names": np.array([r.name for r in refs])}
    for i, r in enumerate(refs):
        for f in dataclasses.fields(Reference):
            if f.name != "name":
                arrays[f"{i}/{f.name}"] = getattr(r, f.name)
    np.savez(path, **arrays)


def read_references(path: str | os.PathLike) -> list[Reference]:
    with np.load(path) as z:
        names = [str(n) for n in z["names"]]
        return [Reference(n, *(z[f"{i}/{f.name}"] for f in dataclasses.fields(Reference)[1:]))
                for i, n in enumerate(names)]

# ====================================================================== disturbances
def make_disturbances(seed: int = DISTURBANCE_SEED, clips: Sequence[str] | None = None) -> dict:
    """The 100-trial recovery disturbance set (deterministic in ``seed``); see the module doc.

    Trial ``i`` has direction ``DIRECTIONS[i % 4]``; per direction the 25 magnitude strata
    [525 + 2 j, 527 + 2 j) N are visited in a random order with one uniform draw inside each, so
    every prefix of the list is roughly balanced in direction and magnitude (``--trials N``).
    """
    from stablemimic_jax.motion import library as motion

    clips = tuple(clips or motion.SUBSETS["dance"])
    rng = np.random.default_rng(seed)
    dirs = list(DIRECTIONS)
    n = PER_DIRECTION * len(dirs)
    lo, hi = FORCE_RANGE
    width = (hi - lo) / PER_DIRECTION
    strata = {d: rng.permutation(PER_DIRECTION) for d in dirs}
    clip_of = rng.permutation(np.arange(n) % len(clips))
    trials = []
    for i in range(n):
        d = dirs[i % len(dirs)]
        j = int(strata[d][i // len(dirs)])
        mag = lo + (j + rng.uniform()) * width
        trials.append({
            "id": i, "direction": d, "direction_heading_frame": list(DIRECTIONS[d]),
            "magnitude_n": round(float(mag), 3), "stratum": j,
            "clip": clips[int(clip_of[i])], "clip_index": int(clip_of[i]),
            "start_frame": int(rng.integers(0, MAX_START_FRAME)),
        })
    return {
        "version": 1,
        "seed": seed,
        "generator": "stablemimic_jax.evaluation.protocol.make_disturbances(seed)",
        "body": ROBOT.anchor_body,
        "duration_s": PUSH_DURATION_S,
        "onset_s_after_start": PUSH_ONSET_S,
        "horizon_s_after_onset": HORIZON_S,
        "force_range_n": list(FORCE_RANGE),
        "strata_per_direction": PER_DIRECTION,
        "directions": "torso heading (yaw) frame at the push onset; +x forward, +y left",
        "start_frame": f"uniform integer in [0, {MAX_START_FRAME}) at 50 fps; clamped to "
                       "max(0, clip_length - 1 - rollout_steps) for shorter clips",
        "clip": "by name; when the evaluated motions lack it, clip_index modulo the number of clips",
        "trials": trials,
    }


@dataclasses.dataclass
class Push:
    step: int             # first control step (0-based) with the force on
    steps: int            # number of control steps
    direction: tuple[float, float]  # in the torso heading frame at the onset
    magnitude: float      # N

    def world_force(self, torso_quat: np.ndarray) -> np.ndarray:
        """(3,) world force: ``direction`` in the heading (yaw) frame of ``torso_quat`` (w x y z),
        horizontal, of ``magnitude`` N (fixed at the onset for the whole push)."""
        yaw = M.np_yaw_of(np.asarray(torso_quat))
        c, s = np.cos(yaw), np.sin(yaw)
        dx, dy = self.direction
        return self.magnitude * np.array([c * dx - s * dy, s * dx + c * dy, 0.0])


def load_disturbances(path: str | os.PathLike = DISTURBANCES_FILE) -> dict:
    return json.loads(Path(path).read_text())


def write_disturbances(path: str | os.PathLike = DISTURBANCES_FILE, seed: int = DISTURBANCE_SEED) -> None:
    """One trial per line (diff-friendly); ``load_disturbances`` reads it back to ``make_disturbances``."""
    d = make_disturbances(seed)
    head = json.dumps({k: v for k, v in d.items() if k != "trials"}, indent=1)[:-2]
    rows = ",\n  ".join(json.dumps(t) for t in d["trials"])
    Path(path).write_text(f'{head},\n "trials": [\n  {rows}\n ]\n}}\n')
