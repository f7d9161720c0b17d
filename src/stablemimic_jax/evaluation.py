"""Matched evaluation in plain MuJoCo (CPU): closed-loop runner, tracking and recovery protocols.

Closed loop (``Runner``), matched to training (``env.G1Env`` with ``EnvConfig().eval()``):

* the same robot (``g1.SPEC``: ``robots/g1/scene.xml``; physics dt 0.005 s, 4 substeps per 50 Hz
  control step), stepped with the C-MuJoCo functions of ``physics``;
* deterministic actions (the policy mean) from the deployed actor as it is: the exported ONNX
  graph clips the normalized observation to +-``obs_clip`` and the action mean to
  +-``action_clip`` (``export``; a checkpoint evaluated directly gets the same clips from its
  config); joint targets ``default + ACTION_SCALE * a`` (the runner adds no clip of its own);
* after the 4 ``mj_step`` calls, ``mj_kinematics``, ``mj_comPos``, ``mj_comVel`` (as
  ``env.positions_and_velocities``) and the observation frame from the env's own pure functions
  (``env.robot_view``, ``env.command_features``, ``env.proprio_features``), jitted once;
* frame ``[command 64 | get-up 64 zeros | proprio 93]``, 4-frame history oldest first, at start
  filled with the first frame repeated (as ``G1Env.reset``);
* the robot starts exactly at the command's start frame (root pose and velocity, joint angles and
  velocities of the reference; lifted so its lowest collision point is >= 2 mm above the floor,
  as the env's reset), no noise, randomization, action delay or early termination;
* the live command advances one frame per control step (held at the clip's last frame).

Frame convention: frame ``k`` is the state after ``k`` control steps (``k = 0`` the initial
state); it is compared with command frame ``start + k``, the frame the observation of that state
shows (the env's successor-state convention).

Divergence (a rollout that cannot be trusted stops there): the rollout ends at the first control
step in which the policy output is not finite (MuJoCo would zero a NaN control and carry on; a
huge finite one it clamps to the actuator's ctrlrange without a warning), MuJoCo
raised one of its instability warnings (``mjWARN_BADQACC`` / ``BADQPOS`` / ``BADQVEL`` /
``BADCTRL``: MuJoCo then resets or zeroes the state and carries on), ``|qacc|`` of any DoF is
not finite or exceeds ``DIVERGE_QACC`` = 1e6 (falls reach ~5e3), a body is more than
``DIVERGE_DISTANCE_M`` = 100 m from where it started, or a joint is more than
``DIVERGE_JOINT_RAD`` = 1 rad outside its range. The record keeps the frames before that step and
``rec["divergence"]`` says where and why. A diverged clip or trial is a failure (tracking: fell;
recovery: fell, not recovered), is marked ``diverged`` and reports no metric (``None``); it stays
in the success-rate denominator and out of every mean. MuJoCo's own log (``MUJOCO_LOG.TXT``)
goes to the output folder (:func:`mujoco_log_to`).

Tracking protocol (``tracking_clip``): every clip of the dance subset from its first to its last
frame; the first ``INIT_SECONDS`` = 1.0 s (50 frames, the common initialization interval) are
excluded from all metrics. Metrics (``mpbpe``, ``mjae``, ``mjave``, ``accel_error``) are pure
numpy functions on trajectories:

* MPBPE (mm), the paper's formula ``1/B sum_b ||p_b - p_b_ref||`` with B = 14 key bodies, the
  pelvis included: positions relative to each side's own pelvis, rotated into that pelvis's yaw
  (heading) frame (the pelvis is the origin of both frames, so its term is zero but it counts in
  B); insensitive to a global translation/yaw of the robot trajectory (drift does not count).
  ``mpbpe_13`` is the same sum over the 13 non-pelvis bodies divided by 13 (= 14/13 x MPBPE);
* MJAE (1e-3 rad): mean |q - q_ref| over the 29 joints;
* MJAVE (1e-3 rad/s): mean |qd - qd_ref| over the 29 joints (reference: the motion's joint_vel);
* acceleration error (mm/frame^2): ``1/B sum_b || d2(p_rel_robot) - d2(p_rel_ref) ||`` with
  ``d2(p)[k] = p[k+1] - 2 p[k] + p[k-1]``, B = 14 as MPBPE (``accel_13``: over the 13).

Recovery protocol (``recovery_trial``, disturbances from ``make_disturbances``, stored in
``experiments/disturbances.json``): 100 trials, 25 per direction (+x, -x, +y, -y in the torso's
heading frame at the push onset, i.e. +x pushes the robot forward), a 0.2 s horizontal force
(``xfrc_applied`` on ``torso_link``, world-fixed direction during the push) with magnitude
stratified over [525, 575] N (25 strata of 2 N per direction, one uniform draw in each), dance
clip (balanced over the 8 dance clips) and a random start frame in [0, 5000) (clamped so the
rollout fits the clip); the push starts ``PUSH_ONSET_S`` = 2.0 s after the start frame; the
rollout then runs ``HORIZON_S`` = 20 s more (22 s total), never resetting policy or command.

* Fall: first frame (k >= 1) with pelvis height < 0.50 m or pelvis tilt (angle of the pelvis z
  axis to the vertical) > 60 deg. ``fell_before_push`` flags a fall before the push onset.
* Success (recovered): a window of ``RECOVER_WINDOW_S`` = 1.0 s (50 consecutive frames), entirely
  after the fall frame and after the push has ended, ending within the horizon, in which every
  frame has pelvis height >= 0.8 x the command's pelvis height and MPBPE (B = 14) against the
  live command frame < 100 mm. The recovery frame is the window's first frame. A trial in which
  the robot never falls succeeds if such a window occurs after the push has ended (``fell`` =
  False records it). All trials, diverged ones included, stay in the denominator of the success
  rate.
* Motion, control and load metrics use the fixed window of ``POST_FALL_S`` = 3.0 s after the
  first fallen frame ``f``: the 150 control steps producing frames ``f+1 .. f+150`` (their
  frames, their steps, their 600 physics substeps). A trial whose rollout ends before the window
  does (a fall in the last 3 s) has ``window_complete`` = False and no window metrics (counted in
  the tables). Per trial: limb speed (world speed of the hands (wrist_yaw links) and feet
  (ankle_roll links), 150 frames x 4 limbs), limb path (window integral of the speed of each
  limb, the four limbs SUMMED: the paper's 13.80 m in 3 s next to a limb-speed P95 of 4.91 m/s
  is ~4 limbs x 1.15 m/s x 3 s, whereas a per-limb mean would need a mean speed of 4.6 m/s, 94 %
  of the P95), joint speed |qd|, PD-target rate |d/dt (q_default + scale a)| (rad/s), executed
  actuator torque |tau| (``data.actuator_force`` per physics substep, after the force limits),
  positive mechanical energy ``sum max(tau * qdot, 0) * 0.005`` (J, per substep, all joints),
  pelvis horizontal displacement over the window, mean recovery gate weight over the window.
  Across all trials (the tables): a P95 is the 95th percentile of the pooled window samples of
  every trial with a complete window (:func:`recovery_window`); path, energy and displacement
  are means over those trials. Also per trial: ``pelvis_displacement_to_recovery_m`` (fall frame
  to recovery frame, or to the end).
* ``command="held"``: the command frame freezes at the push onset instead of advancing.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import sys
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from stablemimic_jax import env as E
from stablemimic_jax import g1
from stablemimic_jax import networks as N
from stablemimic_jax import paths
from stablemimic_jax import physics as P
from stablemimic_jax.config import ResetConfig
from stablemimic_jax.motion import ReferenceFrame
from stablemimic_jax.obs import ObsLayout, make_layout
from stablemimic_jax.robot import RobotSpec
from stablemimic_jax.export import (ACTION_CLIP, OBS_CLIP, PolicyFileError, actor_params_of, checkpoint_clips,
                                    inspect_onnx, kind_of, normalizer_mean_std)

REPO = paths.REPO_ROOT
DEFAULT_MOTIONS = Path(paths.DEFAULT_MOTIONS[0])
DISTURBANCES_FILE = REPO / "experiments" / "disturbances.json"

ROBOT = g1.SPEC  # the robot of the protocol (the Runner takes another)
DT = ROBOT.control_dt
SIM_DT = ROBOT.sim_dt
N_SUBSTEPS = ROBOT.n_substeps
INIT_SECONDS = 1.0
PUSH_ONSET_S = 2.0
PUSH_DURATION_S = 0.2
HORIZON_S = 20.0
FALL_HEIGHT = 0.50
FALL_TILT_DEG = 60.0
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

# ---------------------------------------------------------------------- the paper's numbers
# What the StableMimic paper reports, as far as this repository knows it: only values quoted
# here with a source are filled in; a missing value stays missing (None, "-" in the tables) and
# is never estimated. Keys are the evaluator's metric names, units as in our tables.
PAPER_SOURCE = ("the StableMimic paper, Sec. Experiments, as quoted in this project's issue text; the "
                "paper's tables themselves are not in the repository")
PAPER_METHODS = ("MoE", "BeyondMimic")
PAPER_ROWS: dict[str, dict[str, dict[str, Any]]] = {
    "tracking": {"MoE": {}, "BeyondMimic": {}},
    "recovery": {"MoE": {"limb_speed_p95": 4.91, "limb_path_length": 13.80}, "BeyondMimic": {}},
    "recovery_by_direction": {"MoE": {}, "BeyondMimic": {}},  # {direction: {metric: value}}
}


def paper_label(method: str) -> str:
    return f"{method}, paper (reported)"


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


def resolve_motion_paths(motions: Sequence[str] | str | None) -> list[str]:
    """``None`` -> the embedded default dance; ``"dance"``/``"getup"`` -> that LAFAN1 subset of
    ``../shared/data/lafan1_g1`` (or ``$STABLEMIMIC_LAFAN_DIR``); anything else is passed to
    ``motion.load_motions``."""
    from stablemimic_jax import motion

    if motions is None:
        motions = [str(DEFAULT_MOTIONS)]
    if isinstance(motions, str):
        motions = [motions]
    out: list[str] = []
    for item in motions:
        if item in motion.SUBSETS:
            d = paths.lafan_dir()
            out += [str(d / f"{n}.csv") for n in motion.SUBSETS[item]]
        else:
            out.append(str(item))
    return out


def load_references(motions: Sequence[str] | str | None = None) -> list[Reference]:
    from stablemimic_jax import motion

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


# ====================================================================== policies
class OnnxPolicy:
    """onnxruntime session of an exported actor; ``__call__(obs (B, 884)) -> (mean, gate | None)``.

    The file is checked first (``export.inspect_onnx``: a parseable model, input ``obs``
    ``(batch, 884)``, outputs ``action_mean`` (+ ``gate_weights`` for MoE), agreement with its
    metadata JSON) and run once on a zero batch; any failure is a ``PolicyFileError`` with a
    one-line message. The graph is used as it is (its own clips, ``obs_clip``/``action_clip``;
    ``None`` for a graph exported before clipping)."""

    def __init__(self, path: str | os.PathLike, threads: int = 1, metadata: str | os.PathLike | None = None):
        import onnxruntime as ort

        info = inspect_onnx(path, metadata)
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.log_severity_level = 3  # errors only: failures are raised, not printed
        try:
            self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
            self.outputs = [o.name for o in self.session.get_outputs()]
            probe = dict(zip(self.outputs, self.session.run(None, {"obs": np.zeros((2, N.ACTOR_OBS), np.float32)})))
        except Exception as e:  # noqa: BLE001 (onnxruntime raises its own exception types)
            raise PolicyFileError(f"{path}: onnxruntime cannot run it ({type(e).__name__}: "
                                  f"{' '.join(str(e).split())[:200]})") from None
        for name, width in (("action_mean", N.ACTION), ("gate_weights", 2)):
            if name in probe and probe[name].shape != (2, width):
                raise PolicyFileError(f"{path}: output {name!r} has shape {probe[name].shape} for a batch of 2, "
                                      f"expected (2, {width})")
        self.kind = info["kind"]
        self.obs_clip, self.action_clip = info["obs_clip"], info["action_clip"]
        self.metadata_path = info["metadata_path"]
        self.path = str(Path(path).resolve())
        self.name = f"onnx:{Path(path).name}"

    def __call__(self, obs: np.ndarray):
        res = dict(zip(self.outputs, self.session.run(None, {"obs": np.asarray(obs, np.float32)})))
        return res["action_mean"], res.get("gate_weights")


class JaxPolicy:
    """The flax actor with its observation normalizer, jitted; same call as ``OnnxPolicy``.
    Deployed as exported: ``clip((obs - mean) / std, +-obs_clip)`` in, the mean clipped to
    +-``action_clip`` out."""

    def __init__(self, kind: str, params: Mapping[str, Any], normalizer: Any = None, gate_tau: float = 1.0,
                 name: str = "jax", obs_clip: float = OBS_CLIP, action_clip: float = ACTION_CLIP):
        ap = actor_params_of(params)
        self.kind = kind or kind_of(ap)
        self.obs_clip, self.action_clip = float(obs_clip), float(action_clip)
        nets = N.make_networks(self.kind, gate_tau=gate_tau)
        mean, std = normalizer_mean_std(normalizer)
        mean, std = jnp.asarray(mean), jnp.asarray(std)
        actor = {"actor": ap}
        oc, ac = self.obs_clip, self.action_clip

        @jax.jit
        def apply(obs):
            m, _, aux = nets.actor_apply(actor, jnp.clip((obs - mean) / std, -oc, oc))
            return jnp.clip(m, -ac, ac), aux.get("gate_weights", jnp.zeros(obs.shape[:-1] + (0,)))

        self._apply = apply
        self.name = name

    def __call__(self, obs: np.ndarray):
        m, g = self._apply(jnp.asarray(obs, jnp.float32))
        return np.asarray(m), (np.asarray(g) if self.kind == "moe" else None)


class ZeroPolicy:
    """Always action 0: PD holding the default pose (a reference baseline, used by tests)."""

    kind = "zero"
    name = "zero"

    def __call__(self, obs: np.ndarray):
        return np.zeros((len(obs), ROBOT.num_joints), np.float32), None


def _is_checkpoint_dir(p: Path) -> bool:
    return p.is_dir() and ((p / "checkpoints").is_dir() or p.name.startswith("ckpt_"))


def resolve_policy(spec: str | os.PathLike) -> tuple[str, str]:
    """``(form, spec)`` of a ``--policy`` argument, without loading it.

    * ``zero``, ``random-moe[:SEED]``, ``random-mlp[:SEED]`` -> ``("builtin", spec)``;
    * an ``.onnx`` file -> ``("onnx", path)``;
    * a training run folder (it has ``checkpoints/``) or a checkpoint dir (``ckpt_<it>``) ->
      ``("checkpoint", path)`` (read by ``train.load_checkpoint_params``);
    * a policy folder, any other folder with exactly one ``*.onnx`` file in it (e.g.
      ``policies/moe_lafan/`` with ``policy.onnx`` + ``policy.json``) -> ``("onnx", that file)``.

    Anything else is a ``PolicyFileError`` (missing path, a file that is not ``.onnx``, a folder
    with no or several ``.onnx`` files and no ``checkpoints/``)."""
    s = str(spec)
    if s == "zero" or s.startswith("random-"):
        return "builtin", s
    p = Path(s)
    if not p.exists():
        raise PolicyFileError(f"{p}: no such policy (expected an .onnx file, a policy folder, a run dir or a "
                              "checkpoint)")
    if p.is_file():
        if p.suffix.lower() != ".onnx":
            raise PolicyFileError(f"{p}: not an .onnx file (a policy is an .onnx file, a policy folder, a run dir "
                                  "or a checkpoint)")
        return "onnx", str(p)
    if _is_checkpoint_dir(p):
        return "checkpoint", str(p)
    found = sorted(q for q in p.iterdir() if q.is_file() and q.suffix.lower() == ".onnx")
    if len(found) == 1:
        return "onnx", str(found[0])
    if not found:
        raise PolicyFileError(f"{p}: a folder with no .onnx file and no checkpoints/ (expected a policy folder "
                              "with one policy.onnx, or a training run folder)")
    raise PolicyFileError(f"{p}: {len(found)} .onnx files ({', '.join(q.name for q in found)}); pass the one to "
                          "evaluate")


def load_policy(path: str | os.PathLike):
    """A policy from an ``.onnx`` file, a policy folder, a training run dir / checkpoint, or a
    test spec (see :func:`resolve_policy`).

    * ``*.onnx`` -> :class:`OnnxPolicy` (checked; the graph as it is);
    * a run dir or checkpoint -> ``stablemimic_jax.train.load_checkpoint_params(path)``
      (``(kind, params, normalizer_params[, gate_tau])``) -> :class:`JaxPolicy` with the clips of
      the checkpoint's config (``export.checkpoint_clips``: ``ppo.obs_clip``, ``env.action_clip``,
      defaults 10 / 5 for configs without them);
    * ``zero`` -> :class:`ZeroPolicy`; ``random-moe`` / ``random-mlp`` (``random-moe:SEED``) ->
      a randomly initialized actor with an identity normalizer and the default clips.
    """
    form, spec = resolve_policy(path)
    if form == "builtin":
        if spec == "zero":
            return ZeroPolicy()
        kind, _, seed = spec[len("random-"):].partition(":")
        from stablemimic_jax.export import random_policy

        params, norm = random_policy(kind, int(seed or 0))
        return JaxPolicy(kind, params, norm, name=spec)
    p = Path(spec)
    if form == "onnx":
        return OnnxPolicy(p)
    from stablemimic_jax.checkpoint import load_checkpoint_params as loader  # checkpoint I/O, not the trainer

    out = loader(p)
    kind, params, norm = out[:3]
    tau = float(out[3]) if len(out) > 3 else 1.0
    obs_clip, action_clip = checkpoint_clips(p)
    return JaxPolicy(kind, params, norm, gate_tau=tau, name=f"checkpoint:{p.name}", obs_clip=obs_clip,
                     action_clip=action_clip)


def describe_policy(policy) -> dict:
    """What a summary should record about the deployed policy (kind, file, clips)."""
    return {"name": getattr(policy, "name", None), "kind": getattr(policy, "kind", None),
            "file": getattr(policy, "path", None), "metadata": getattr(policy, "metadata_path", None),
            "obs_clip": getattr(policy, "obs_clip", None), "action_clip": getattr(policy, "action_clip", None)}


@contextlib.contextmanager
def mujoco_log_to(folder: str | os.PathLike):
    """MuJoCo's log (``MUJOCO_LOG.TXT``: its instability warnings) goes to ``folder``, not the
    working directory, and not to the console (the CLIs report divergence themselves).

    Sets ``mujoco.MjLogConfig`` (``logfile``, ``logto_console`` off) and, for anything that still
    writes to the working directory (``mju_writeLog``), runs the block with ``folder`` as the
    working directory; both are restored on exit. Paths used inside must be absolute."""
    folder = Path(folder).resolve()
    folder.mkdir(parents=True, exist_ok=True)
    cfg = mujoco.MjLogConfig.get()  # a copy; .set() installs it
    saved = (cfg.logfile, cfg.logto_console, cfg.logto_file)
    cfg.logfile, cfg.logto_console, cfg.logto_file = str(folder / "MUJOCO_LOG.TXT"), False, True
    cfg.set()
    cwd = os.getcwd()
    os.chdir(folder)
    try:
        yield folder / "MUJOCO_LOG.TXT"
    finally:
        os.chdir(cwd)
        cfg = mujoco.MjLogConfig.get()
        cfg.logfile, cfg.logto_console, cfg.logto_file = saved
        cfg.set()


# ====================================================================== metrics (pure numpy)
def _yaw(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def pelvis_relative(pos: np.ndarray, root_quat: np.ndarray, root: int = ROOT) -> np.ndarray:
    """(T, B, 3) body positions relative to body ``root``, rotated into its yaw frame."""
    pos = np.asarray(pos, np.float64)
    d = pos - pos[:, root:root + 1]
    yaw = _yaw(np.asarray(root_quat, np.float64))[:, None]
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], d[..., 2]], axis=-1)


def _bodies(b: int, root: int, exclude_root: bool) -> np.ndarray:
    return np.array([i for i in range(b) if not (exclude_root and i == root)])


def mpbpe(robot_pos, robot_root_quat, ref_pos, ref_root_quat, root: int = ROOT,
          exclude_root: bool = False) -> np.ndarray:
    """Per-frame mean per-body position error (mm), pelvis-relative in each pelvis's yaw frame.

    The paper's MPBPE: the mean over all B = 14 key bodies, the pelvis (zero error by
    construction) included. ``exclude_root=True``: the mean over the 13 other bodies."""
    r = pelvis_relative(robot_pos, robot_root_quat, root)
    f = pelvis_relative(ref_pos, ref_root_quat, root)
    idx = _bodies(r.shape[1], root, exclude_root)
    return 1000.0 * np.linalg.norm(r[:, idx] - f[:, idx], axis=-1).mean(-1)


def accel_error(robot_pos, robot_root_quat, ref_pos, ref_root_quat, root: int = ROOT,
                exclude_root: bool = False) -> np.ndarray:
    """Per-frame acceleration error (mm/frame^2) of the pelvis-relative bodies (B = 14 as MPBPE;
    ``exclude_root=True``: the 13 non-pelvis bodies); NaN at both ends."""
    r = pelvis_relative(robot_pos, robot_root_quat, root)
    f = pelvis_relative(ref_pos, ref_root_quat, root)
    idx = _bodies(r.shape[1], root, exclude_root)
    d2 = lambda p: p[2:] - 2 * p[1:-1] + p[:-2]
    out = np.full(len(r), np.nan)
    if len(r) >= 3:
        out[1:-1] = 1000.0 * np.linalg.norm(d2(r[:, idx]) - d2(f[:, idx]), axis=-1).mean(-1)
    return out


def mjae(q, q_ref) -> np.ndarray:
    """Per-frame mean absolute joint angle error (1e-3 rad)."""
    return 1000.0 * np.abs(np.asarray(q, np.float64) - np.asarray(q_ref, np.float64)).mean(-1)


def mjave(qd, qd_ref) -> np.ndarray:
    """Per-frame mean absolute joint velocity error (1e-3 rad/s)."""
    return 1000.0 * np.abs(np.asarray(qd, np.float64) - np.asarray(qd_ref, np.float64)).mean(-1)


def pelvis_tilt_deg(root_quat) -> np.ndarray:
    q = np.asarray(root_quat, np.float64)
    zz = 1.0 - 2.0 * (q[..., 1] ** 2 + q[..., 2] ** 2)
    return np.degrees(np.arccos(np.clip(zz, -1.0, 1.0)))


def fallen(root_pos, root_quat) -> np.ndarray:
    """Per-frame fall criterion: pelvis height < 0.50 m or pelvis tilt > 60 deg."""
    return (np.asarray(root_pos)[..., 2] < FALL_HEIGHT) | (pelvis_tilt_deg(root_quat) > FALL_TILT_DEG)


def first_run(mask: np.ndarray, length: int, start: int = 0) -> int | None:
    """First index i >= start with mask[i:i+length] all True (None if there is none)."""
    run = 0
    for i in range(start, len(mask)):
        run = run + 1 if mask[i] else 0
        if run >= length:
            return i - length + 1
    return None


def tracking_metrics(traj: Mapping[str, np.ndarray], ref: Reference, cmd_frames: np.ndarray,
                     init_frames: int = int(round(INIT_SECONDS / DT))) -> dict[str, np.ndarray]:
    """Per-frame metrics of a rollout against the command frames it was shown (NaN in the init
    interval): ``mpbpe``, ``accel`` (B = 14), ``mpbpe_13``, ``accel_13`` (13 non-pelvis bodies),
    ``mjae``, ``mjave``."""
    rp, rq = ref.key_pos[cmd_frames], ref.key_quat[cmd_frames, ROOT]
    kp, kq = traj["key_pos"], traj["root_quat"]
    out = {
        "mpbpe": mpbpe(kp, kq, rp, rq),
        "mpbpe_13": mpbpe(kp, kq, rp, rq, exclude_root=True),
        "mjae": mjae(traj["joint_pos"], ref.joint_pos[cmd_frames]),
        "mjave": mjave(traj["joint_vel"], ref.joint_vel[cmd_frames]),
        "accel": accel_error(kp, kq, rp, rq),
        "accel_13": accel_error(kp, kq, rp, rq, exclude_root=True),
    }
    for v in out.values():
        v[:init_frames] = np.nan
    return out


# ====================================================================== disturbances
def make_disturbances(seed: int = DISTURBANCE_SEED, clips: Sequence[str] | None = None) -> dict:
    """The 100-trial recovery disturbance set (deterministic in ``seed``); see the module doc.

    Trial ``i`` has direction ``DIRECTIONS[i % 4]``; per direction the 25 magnitude strata
    [525 + 2 j, 527 + 2 j) N are visited in a random order with one uniform draw inside each, so
    every prefix of the list is roughly balanced in direction and magnitude (``--trials N``).
    """
    from stablemimic_jax import motion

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
        "generator": "stablemimic_jax.evaluation.make_disturbances(seed)",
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


def load_disturbances(path: str | os.PathLike = DISTURBANCES_FILE) -> dict:
    return json.loads(Path(path).read_text())


def write_disturbances(path: str | os.PathLike = DISTURBANCES_FILE, seed: int = DISTURBANCE_SEED) -> None:
    """One trial per line (diff-friendly); ``load_disturbances`` reads it back to ``make_disturbances``."""
    d = make_disturbances(seed)
    head = json.dumps({k: v for k, v in d.items() if k != "trials"}, indent=1)[:-2]
    rows = ",\n  ".join(json.dumps(t) for t in d["trials"])
    Path(path).write_text(f'{head},\n "trials": [\n  {rows}\n ]\n}}\n')


# ====================================================================== runner
@dataclasses.dataclass
class Push:
    step: int             # first control step (0-based) with the force on
    steps: int            # number of control steps
    direction: tuple[float, float]  # in the torso heading frame at the onset
    magnitude: float      # N

    def world_force(self, torso_quat: np.ndarray) -> np.ndarray:
        """(3,) world force: ``direction`` in the heading (yaw) frame of ``torso_quat`` (w x y z),
        horizontal, of ``magnitude`` N (fixed at the onset for the whole push)."""
        yaw = _yaw(np.asarray(torso_quat))
        c, s = np.cos(yaw), np.sin(yaw)
        dx, dy = self.direction
        return self.magnitude * np.array([c * dx - s * dy, s * dx + c * dy, 0.0])


class Runner:
    """Plain-MuJoCo closed loop for one policy (see the module docstring)."""

    def __init__(self, policy, references: Sequence[Reference] = (), model: mujoco.MjModel | None = None,
                 robot: RobotSpec = ROBOT, layout: ObsLayout | None = None):
        self.policy = policy
        self.refs = list(references)
        self.robot = robot
        self.layout = layout or make_layout(robot)
        self.model = model or robot.mj_model()
        m = self.model
        if abs(m.opt.timestep - robot.sim_dt) > 1e-12:
            raise ValueError(f"model timestep {m.opt.timestep}, expected {robot.sim_dt}")
        self.data = mujoco.MjData(m)
        self.dt = robot.control_dt
        self.n_substeps = int(round(self.dt / m.opt.timestep))
        self.key_body_ids = np.array([m.body(n).id for n in robot.key_bodies])
        self.root_body = m.body(robot.root_body).id
        self.torso_body = m.body(robot.anchor_body).id
        self.robot_geoms, self.geom_r, self.geom_half = E.robot_geom_extent(m, robot.floor_geom)
        self.joint_lo, self.joint_hi = m.jnt_range[1:, 0], m.jnt_range[1:, 1]
        self.joint_limited = np.asarray(m.jnt_limited[1:], bool)
        self._bad_warnings = [(w, int(getattr(mujoco.mjtWarning, w))) for w in MUJOCO_BAD_WARNINGS]
        self.default = robot.default_joint_pos.astype(np.float64)
        self.scale = robot.action_scale.astype(np.float64)
        self._frame_fn = make_frame_fn(self.key_body_ids, self.root_body, robot, self.layout)

    # ------------------------------------------------------------------ state
    def set_state(self, ref: Reference, frame: int) -> None:
        """Robot at reference frame ``frame`` (as ``G1Env.reset`` without perturbation)."""
        d = self.data
        mujoco.mj_resetData(self.model, d)
        q = ref.key_quat[frame, ROOT].astype(np.float64)
        q /= np.linalg.norm(q)
        d.qpos[:3] = ref.key_pos[frame, ROOT]
        d.qpos[3:7] = q
        d.qpos[7:] = np.clip(ref.joint_pos[frame], self.joint_lo, self.joint_hi)
        d.qvel[:3] = ref.root_lin_vel[frame]
        ang = np.zeros(3)
        mujoco.mju_rotVecQuat(ang, ref.root_ang_vel[frame].astype(np.float64), _conj(q))
        d.qvel[3:6] = ang
        d.qvel[6:] = ref.joint_vel[frame]
        P.mj_kinematics(self.model, d)
        low = np.min(E.lowest_geom_z(d.geom_xpos[self.robot_geoms, 2], d.geom_xmat[self.robot_geoms, 8],
                                     self.geom_r, self.geom_half))
        d.qpos[2] += max(0.0, FLOOR_MARGIN - low)
        self.update_kinematics()
        d.ctrl[:] = d.qpos[7:]

    def update_kinematics(self) -> None:
        P.mj_positions_and_velocities(self.model, self.data)

    def frame(self, ref: Reference, cmd_frame: int, last_action: np.ndarray, held: bool = False):
        """(observation frame (221), key-body world linear velocities (K, 3)) of the current state.
        ``held``: the command is a frozen pose, so its joint velocities are zero."""
        d = self.data
        f32 = lambda a: np.asarray(a, np.float32)
        ref_vel = np.zeros_like(ref.joint_vel[cmd_frame]) if held else ref.joint_vel[cmd_frame]
        fr, lin = self._frame_fn(f32(d.qpos), f32(d.qvel), f32(d.xpos), f32(d.xquat), f32(d.cvel),
                                 f32(d.subtree_com), ref.joint_pos[cmd_frame], ref_vel,
                                 ref.key_quat[cmd_frame], f32(last_action))
        return np.asarray(fr), np.asarray(lin)

    # ------------------------------------------------------------------ divergence
    def _substep_divergence(self) -> str | None:
        """Why the state after an ``mj_step`` cannot be trusted (None if it can)."""
        d = self.data
        for name, i in self._bad_warnings:
            if d.warning[i].number > 0:  # set_state's mj_resetData zeroed the counters
                return f"MuJoCo {name} (at index {d.warning[i].lastinfo}): MuJoCo reset or zeroed the state"
        qacc = float(np.max(np.abs(d.qacc)))
        if not qacc <= DIVERGE_QACC:  # also catches NaN
            return f"|qacc| = {qacc:.3g} > {DIVERGE_QACC:g}"
        return None

    def _state_divergence(self, x0: np.ndarray, t_expected: float) -> str | None:
        """Why the state after a control step cannot be trusted (None if it can)."""
        d = self.data
        if not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
            return "non-finite qpos/qvel"
        if abs(d.time - t_expected) > 1e-6:
            return f"simulation time {d.time:.4f} s, expected {t_expected:.4f} s (MuJoCo reset the state)"
        dist = np.sqrt(np.sum(np.square(d.xpos - x0), axis=1))
        if dist.max() > DIVERGE_DISTANCE_M:
            b = int(np.argmax(dist))
            return f"body {self.model.body(b).name} {dist[b]:.3g} m from its start (> {DIVERGE_DISTANCE_M:g} m)"
        q = d.qpos[7:]
        excess = np.where(self.joint_limited, np.maximum(self.joint_lo - q, q - self.joint_hi), 0.0)
        if excess.max() > DIVERGE_JOINT_RAD:
            j = int(np.argmax(excess))
            return f"joint {self.robot.joint_names[j]} {excess[j]:.3g} rad outside its range (> {DIVERGE_JOINT_RAD:g} rad)"
        return None

    # ------------------------------------------------------------------ rollout
    def rollout(self, ref: Reference, start: int, steps: int, push: Push | None = None,
                hold_from: int | None = None, record_state: bool = False) -> dict[str, Any]:
        """Closed loop from ``ref`` frame ``start`` for ``steps`` control steps.

        Returns per-frame arrays (``steps + 1`` frames, frame 0 the initial state): ``key_pos``
        (K, 3), ``key_lin_vel`` (K, 3), ``root_pos``, ``root_quat``, ``joint_pos``,
        ``joint_vel``, ``cmd_frame`` (``record_state``: also the full ``qpos``, ``qvel``); per
        step (``steps``, entry ``k`` produced frame ``k+1``): ``action``, ``target``, ``gate``;
        per physics substep: ``tau``, ``qdot`` (before the substep). ``hold_from``: from that
        frame on the command is frozen (a still pose: its joint velocities read zero).

        ``divergence``: None, or ``{"frame", "time_s", "reason"}`` when the closed loop diverged
        (module docstring) in the step that would have produced ``frame``: the rollout stops
        there and every array holds only the frames (steps, substeps) before it.
        """
        m, d = self.model, self.data
        T = ref.length
        self.set_state(ref, start)
        x0 = d.xpos.copy()
        nj, nk = self.robot.num_joints, self.robot.num_key_bodies
        last = np.zeros(nj, np.float32)
        fr, lin = self.frame(ref, start, last)
        hist = np.tile(fr, (self.layout.history, 1))
        nsub = self.n_substeps
        rec: dict[str, Any] = {
            "key_pos": np.zeros((steps + 1, nk, 3), np.float32), "key_lin_vel": np.zeros((steps + 1, nk, 3), np.float32),
            "root_pos": np.zeros((steps + 1, 3)), "root_quat": np.zeros((steps + 1, 4)),
            "joint_pos": np.zeros((steps + 1, nj), np.float32), "joint_vel": np.zeros((steps + 1, nj), np.float32),
            "cmd_frame": np.zeros(steps + 1, np.int64),
            "action": np.zeros((steps, nj), np.float32), "target": np.zeros((steps, nj), np.float32),
            "gate": np.full((steps, 2), np.nan, np.float32),
            "tau": np.zeros((steps * nsub, nj), np.float32), "qdot": np.zeros((steps * nsub, nj), np.float32),
        }
        if record_state:
            rec["qpos"] = np.zeros((steps + 1, m.nq))
            rec["qvel"] = np.zeros((steps + 1, m.nv))

        def record(k, cmd, lin):
            rec["key_pos"][k] = d.xpos[self.key_body_ids]
            rec["key_lin_vel"][k] = lin
            rec["root_pos"][k] = d.qpos[:3]
            rec["root_quat"][k] = d.qpos[3:7]
            rec["joint_pos"][k] = d.qpos[7:]
            rec["joint_vel"][k] = d.qvel[6:]
            rec["cmd_frame"][k] = cmd
            if record_state:
                rec["qpos"][k] = d.qpos
                rec["qvel"][k] = d.qvel

        record(0, start, lin)
        force = np.zeros(3)
        why = None
        k = 0
        for k in range(steps):
            mean, gate = self.policy(hist.reshape(1, -1))
            a = np.asarray(mean, np.float32).reshape(-1)
            if a.shape != (nj,) or not np.all(np.isfinite(a)):
                why = (f"non-finite policy output ({int(np.sum(~np.isfinite(a)))} of {a.size} entries)"
                       if a.shape == (nj,) else f"policy output of shape {a.shape}")
                break
            target = self.default + self.scale * a
            d.ctrl[:] = target
            if push is not None and k == push.step:
                force = push.world_force(d.xquat[self.torso_body])
            on = push is not None and push.step <= k < push.step + push.steps
            d.xfrc_applied[self.torso_body, :3] = force if on else 0.0
            for s_ in range(nsub):
                rec["qdot"][k * nsub + s_] = d.qvel[6:]
                P.mj_step(m, d, 1)
                rec["tau"][k * nsub + s_] = d.actuator_force
                why = self._substep_divergence()
                if why is not None:
                    break
            d.xfrc_applied[self.torso_body, :3] = 0.0
            if why is None:
                self.update_kinematics()
                why = self._state_divergence(x0, (k + 1) * nsub * m.opt.timestep)
            if why is not None:
                break
            nxt = start + k + 1
            if hold_from is not None:
                nxt = start + min(k + 1, hold_from)
            cmd = min(nxt, T - 1)
            fr, lin = self.frame(ref, cmd, a, held=hold_from is not None and k + 1 >= hold_from)
            hist = np.concatenate([hist[1:], fr[None]])
            rec["action"][k] = a
            rec["target"][k] = target
            if gate is not None:
                rec["gate"][k] = np.asarray(gate).reshape(-1)
            record(k + 1, cmd, lin)
        rec["divergence"] = None
        if why is not None:  # frames 0..k are valid; step k (-> frame k+1) is not
            n = k + 1
            per = {"frame": n, "step": n - 1, "substep": (n - 1) * nsub}
            for key, v in rec.items():
                if isinstance(v, np.ndarray):
                    cut = per["substep"] if key in ("tau", "qdot") else per["step"] if key in (
                        "action", "target", "gate") else per["frame"]
                    rec[key] = v[:cut]
            rec["divergence"] = {"frame": n, "time_s": n * self.dt, "reason": why}
        return rec

    # ------------------------------------------------------------------ protocols
    def ref_by_name(self, name: str, index: int = 0) -> Reference:
        for r in self.refs:
            if r.name == name:
                return r
        return self.refs[index % len(self.refs)]

    def tracking_clip(self, i: int, max_seconds: float | None = None) -> dict:
        """One clip of the tracking protocol: ``{"summary", "trajectory"}``. A diverged clip has
        ``diverged`` True, ``fell`` True and no metric (None)."""
        ref = self.refs[i]
        steps = ref.length - 1
        if max_seconds is not None:
            steps = min(steps, int(round(max_seconds / DT)))
        t0 = time.perf_counter()
        rec = self.rollout(ref, 0, steps)
        wall = time.perf_counter() - t0
        div = rec["divergence"]
        met = tracking_metrics(rec, ref, rec["cmd_frame"])
        fall = fallen(rec["root_pos"], rec["root_quat"])
        fall_idx = np.flatnonzero(fall[1:])
        gate = rec["gate"][:, 1]
        summary = {
            "clip": ref.name, "frames": int(steps + 1), "simulated_frames": int(len(rec["root_pos"])),
            "diverged": div is not None, "diverged_frame": div["frame"] if div else None,
            "diverged_reason": div["reason"] if div else None,
            "evaluated_frames": 0 if div else int(np.sum(np.isfinite(met["mpbpe"]))),
            **{k: None if div else finite_mean(v) for k, v in met.items()},
            "fell": bool(len(fall_idx)) or div is not None,
            "first_fall_s": float((fall_idx[0] + 1) * DT) if len(fall_idx) else None,
            "gate_recovery_mean": None if div else finite_mean(gate),
            "wall_s": wall,
        }
        traj = {"robot_key_pos": rec["key_pos"], "ref_key_pos": ref.key_pos[rec["cmd_frame"]],
                "robot_root_quat": rec["root_quat"].astype(np.float32),
                "ref_root_quat": ref.key_quat[rec["cmd_frame"], ROOT],
                "joint_pos": rec["joint_pos"], "ref_joint_pos": ref.joint_pos[rec["cmd_frame"]],
                "gate": rec["gate"], **{f"per_frame_{k}": v.astype(np.float32) for k, v in met.items()}}
        return {"summary": summary, "trajectory": traj}

    def recovery_trial(self, trial: Mapping[str, Any], command: str = "live",
                       horizon_s: float = HORIZON_S, onset_s: float = PUSH_ONSET_S) -> dict:
        """One trial of the recovery protocol: ``{"summary"`` (``analyze_recovery``),
        ``"trajectory"``, ``"window"`` (``recovery_window`` samples, None without a complete
        window)``}``."""
        ref = self.ref_by_name(trial["clip"], trial.get("clip_index", 0))
        onset = int(round(onset_s / DT))
        steps = onset + int(round(horizon_s / DT))
        start = min(int(trial["start_frame"]), max(0, ref.length - 1 - steps))
        if ref.length - 1 - start < steps:
            warnings.warn(f"command clip {ref.name!r} ({ref.length} frames) is shorter than a recovery trial "
                          f"({steps} frames): the live command holds its last frame for the final "
                          f"{(steps - (ref.length - 1 - start)) * DT:.1f} s (use the LAFAN1 dance subset, "
                          "--motions dance, for the matched protocol)", stacklevel=2)
        push = Push(onset, int(round(PUSH_DURATION_S / DT)), tuple(trial["direction_heading_frame"]),
                    float(trial["magnitude_n"]))
        if command not in ("live", "held"):
            raise ValueError(f"command must be 'live' or 'held', got {command!r}")
        t0 = time.perf_counter()
        rec = self.rollout(ref, start, steps, push, hold_from=onset if command == "held" else None)
        wall = time.perf_counter() - t0
        res = analyze_recovery(rec, ref, push)
        window = recovery_window(rec, res["fall_frame"]) if (res["fell"] and not res["diverged"]) else None
        res.update({"id": trial.get("id"), "direction": trial.get("direction"),
                    "magnitude_n": float(trial["magnitude_n"]), "clip": ref.name, "start_frame": start,
                    "command": command, "horizon_s": horizon_s, "wall_s": wall})
        traj = {"robot_key_pos": rec["key_pos"], "ref_key_pos": ref.key_pos[rec["cmd_frame"]],
                "root_pos": rec["root_pos"].astype(np.float32), "root_quat": rec["root_quat"].astype(np.float32),
                "key_lin_vel": rec["key_lin_vel"], "joint_pos": rec["joint_pos"], "gate": rec["gate"],
                "cmd_frame": rec["cmd_frame"]}
        return {"summary": res, "trajectory": traj, "window": window}


def _conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def make_frame_fn(key_body_ids: np.ndarray, root_body: int, robot: RobotSpec = ROBOT,
                  layout: ObsLayout | None = None) -> Callable:
    """Jitted actor observation frame from MuJoCo state arrays, built with the env's functions
    and assembled by the layout (the hidden get-up blocks zero, as the actor sees them)."""
    layout = layout or make_layout(robot)
    kb = np.asarray(key_body_ids)
    default = jnp.asarray(robot.default_joint_pos)
    anchor = robot.anchor_key
    hidden = {g: jnp.zeros(layout.group_size(g)) for g in layout.groups
              if not any(b.actor for b in layout.frame_blocks if b.group == g)}

    @jax.jit
    def frame_fn(qpos, qvel, xpos, xquat, cvel, subtree_com, ref_jp, ref_jv, ref_quat, last_action):
        view = E.robot_view(qpos, qvel, xpos, xquat, cvel, subtree_com, kb, root_body)
        ref = {"joint_pos": ref_jp, "joint_vel": ref_jv, "quat": ref_quat}
        groups = {"command": E.command_features(ref, view, anchor),
                  "proprio": E.proprio_features(view, last_action, default), **hidden}
        return layout.frame(groups), view["lin_vel"]

    return frame_fn


# ====================================================================== recovery analysis
WINDOW_METRICS = ("limb_speed_p95", "limb_path_length", "joint_speed_p95", "pd_target_rate_p95", "torque_p95",
                  "positive_energy_j", "pelvis_displacement_m", "gate_recovery_mean_post_fall")
WINDOW_PERCENTILE_SAMPLES = {"limb_speed_p95": "limb_speed", "joint_speed_p95": "joint_speed",
                             "pd_target_rate_p95": "pd_target_rate", "torque_p95": "torque"}


def finite_mean(x) -> float | None:
    """Mean of the finite entries (None if there are none): never a NaN."""
    a = np.asarray(x, np.float64)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else None


def recovery_window(rec: Mapping[str, np.ndarray], fall_frame: int) -> dict[str, np.ndarray] | None:
    """The samples of the fixed ``POST_FALL_S`` window after the first fallen frame ``f``: the
    ``WINDOW_STEPS`` control steps producing frames ``f+1 .. f+150`` (None if the rollout ends
    before the window does).

    ``limb_speed`` (150, 4) m/s at those frames; ``limb_path`` (4,) m, each limb's path from
    frame ``f`` to ``f+150``; ``joint_speed`` (150, 29) rad/s; ``pd_target_rate`` (150, 29)
    rad/s of the steps ``f .. f+149``; ``torque`` (600, 29) |N m| of their physics substeps;
    ``positive_energy`` J and ``pelvis_displacement`` m (horizontal, frame ``f`` to ``f+150``)
    as 1-element arrays; ``gate_recovery`` (150,) (NaN for a policy without a gate)."""
    f0 = int(fall_frame)
    f1 = f0 + WINDOW_STEPS
    if f0 < 1 or f1 > len(rec["root_pos"]) - 1 or f1 > len(rec["target"]):
        return None
    limb = list(LIMBS)
    tgt = rec["target"]
    prev = np.concatenate([tgt[:1], tgt[:-1]])  # step k's previous target (k >= f0 >= 1: a real one)
    nsub = len(rec["tau"]) // len(rec["target"])
    tau = np.asarray(rec["tau"][f0 * nsub:f1 * nsub], np.float64)
    qd = np.asarray(rec["qdot"][f0 * nsub:f1 * nsub], np.float64)
    limb_p = np.asarray(rec["key_pos"][f0:f1 + 1, limb], np.float64)
    return {
        "limb_speed": np.linalg.norm(rec["key_lin_vel"][f0 + 1:f1 + 1, limb], axis=-1).astype(np.float32),
        "limb_path": np.linalg.norm(np.diff(limb_p, axis=0), axis=-1).sum(0),
        "joint_speed": np.abs(rec["joint_vel"][f0 + 1:f1 + 1]).astype(np.float32),
        "pd_target_rate": (np.abs(tgt - prev)[f0:f1] / DT).astype(np.float32),
        "torque": np.abs(tau).astype(np.float32),
        "positive_energy": np.array([np.sum(np.maximum(tau * qd, 0.0)) * SIM_DT]),
        "pelvis_displacement": np.array([np.linalg.norm(rec["root_pos"][f1, :2] - rec["root_pos"][f0, :2])]),
        "gate_recovery": np.asarray(rec["gate"][f0:f1, 1], np.float32),
    }


def window_metrics(w: Mapping[str, np.ndarray] | None) -> dict[str, float | None]:
    """Per-trial window metrics (module docstring) of ``recovery_window`` samples; all None
    without a window. ``limb_path_length`` is the SUM of the four limbs' paths."""
    if w is None:
        return {k: None for k in WINDOW_METRICS}
    out: dict[str, float | None] = {k: float(np.percentile(w[v], 95)) for k, v in WINDOW_PERCENTILE_SAMPLES.items()}
    out["limb_path_length"] = float(np.sum(w["limb_path"]))
    out["positive_energy_j"] = float(w["positive_energy"][0])
    out["pelvis_displacement_m"] = float(w["pelvis_displacement"][0])
    out["gate_recovery_mean_post_fall"] = finite_mean(w["gate_recovery"])
    return {k: out[k] for k in WINDOW_METRICS}


def pooled_window_metrics(windows: Sequence[Mapping[str, np.ndarray] | None]) -> dict[str, Any]:
    """Window metrics across trials (the tables): a P95 over the pooled samples of every
    complete window, path / energy / displacement / gate means over those trials; ``n_window``
    trials. All None when no trial has a complete window."""
    ws = [w for w in windows if w is not None]
    out: dict[str, Any] = {"n_window": len(ws)}
    for k, v in WINDOW_PERCENTILE_SAMPLES.items():
        out[k] = float(np.percentile(np.concatenate([w[v].reshape(-1) for w in ws]), 95)) if ws else None
    out["limb_path_length"] = finite_mean([np.sum(w["limb_path"]) for w in ws])
    out["positive_energy_j"] = finite_mean([w["positive_energy"][0] for w in ws])
    out["pelvis_displacement_m"] = finite_mean([w["pelvis_displacement"][0] for w in ws])
    gates = [finite_mean(w["gate_recovery"]) for w in ws]
    out["gate_recovery_mean_post_fall"] = finite_mean([g for g in gates if g is not None])
    return out


def aggregate_recovery(trials: Sequence[Mapping[str, Any]], windows: Sequence[Mapping[str, np.ndarray] | None],
                       **extra) -> dict[str, Any]:
    """One recovery-table row over ``trials`` (``analyze_recovery`` summaries) and their
    ``recovery_window`` samples (same order).

    Success and fall rates (%) have every trial in the denominator, diverged ones included (a
    diverged trial is a fall and not a recovery). Recovery time: mean / median over the trials
    that fell and recovered. Window metrics: :func:`pooled_window_metrics` over the trials with a
    complete window (never a diverged one); ``window_incomplete`` counts the falls without one."""
    if len(trials) != len(windows):
        raise ValueError(f"{len(trials)} trials but {len(windows)} windows")
    n = len(trials)
    rec_t = [t["recovery_time_s"] for t in trials if t["recovery_time_s"] is not None]
    row: dict[str, Any] = {
        **extra, "n": n,
        "success_rate": 100.0 * sum(bool(t["success"]) for t in trials) / n if n else None,
        "fell_rate": 100.0 * sum(bool(t["fell"]) for t in trials) / n if n else None,
        "fell_before_push": sum(bool(t["fell_before_push"]) for t in trials),
        "diverged": sum(bool(t["diverged"]) for t in trials),
        "recovery_time_s": finite_mean(rec_t),
        "recovery_time_median_s": float(np.median(rec_t)) if rec_t else None,
        "window_incomplete": sum(bool(t["fell"]) and not t["diverged"] and not t["window_complete"] for t in trials),
    }
    row.update(pooled_window_metrics([w if not t["diverged"] else None for t, w in zip(trials, windows)]))
    return row


def analyze_recovery(rec: Mapping[str, Any], ref: Reference, push: Push) -> dict:
    """Fall / success / window metrics of one recovery rollout (module docstring). A diverged
    rollout (``rec["divergence"]``) is a failure: ``diverged`` and ``fell`` True, ``success``
    False, no metric; its ``fall_frame`` is the detector's if it fired before the divergence."""
    nf = len(rec["root_pos"])
    div = rec.get("divergence")
    fall = fallen(rec["root_pos"], rec["root_quat"])
    fall[0] = False
    idx = np.flatnonzero(fall)
    fall_frame = int(idx[0]) if len(idx) else None
    base = {"diverged": div is not None, "diverged_frame": div["frame"] if div else None,
            "diverged_reason": div["reason"] if div else None,
            "fell_before_push": bool(fall_frame is not None and fall_frame < push.step),
            "fall_frame": fall_frame,
            "fall_time_after_push_s": (fall_frame - push.step) * DT if fall_frame is not None else None}
    if div is not None:
        return {**base, "fell": True, "success": False, "recovery_frame": None, "recovery_time_s": None,
                "min_pelvis_height": None, "final_mpbpe": None, "window_complete": False,
                "pelvis_displacement_to_recovery_m": None, **window_metrics(None)}
    cmd = rec["cmd_frame"]
    err = mpbpe(rec["key_pos"], rec["root_quat"], ref.key_pos[cmd], ref.key_quat[cmd, ROOT])
    ok = (rec["root_pos"][:, 2] >= RECOVER_HEIGHT_FRACTION * ref.key_pos[cmd, ROOT, 2]) & (err < RECOVER_MPBPE_MM)
    win = int(round(RECOVER_WINDOW_S / DT))
    fell = fall_frame is not None
    # Recovery counts only once the push is over (a fall before it cannot "recover" pre-push).
    after = max(fall_frame + 1, push.step + push.steps) if fell else push.step + push.steps
    rec_frame = first_run(ok, win, after)
    out: dict[str, Any] = {
        **base, "fell": fell,
        "success": rec_frame is not None, "recovery_frame": rec_frame,
        "recovery_time_s": (rec_frame - fall_frame) * DT if (fell and rec_frame is not None) else None,
        "min_pelvis_height": float(rec["root_pos"][push.step:, 2].min()) if nf > push.step else None,
        "final_mpbpe": float(err[-1]),
    }
    w = recovery_window(rec, fall_frame) if fell else None
    out["window_complete"] = w is not None if fell else None
    end = rec_frame if rec_frame is not None else nf - 1
    out["pelvis_displacement_to_recovery_m"] = (
        float(np.linalg.norm(rec["root_pos"][end, :2] - rec["root_pos"][fall_frame, :2])) if fell else None)
    out.update(window_metrics(w))
    return out


# ====================================================================== task pool
_WORKER: dict[str, Any] = {}


def _log_to(folder: str | None) -> None:
    """Worker processes: MuJoCo's log into ``folder`` (as :func:`mujoco_log_to`, for the
    process's lifetime)."""
    if folder is None:
        return
    cfg = mujoco.MjLogConfig.get()
    cfg.logfile, cfg.logto_console, cfg.logto_file = str(Path(folder) / "MUJOCO_LOG.TXT"), False, True
    cfg.set()
    os.chdir(folder)


def _worker_init(policy_spec: str, refs_path: str, log_dir: str | None = None) -> None:
    _log_to(log_dir)
    _WORKER["runner"] = Runner(load_policy(policy_spec), read_references(refs_path))


def _worker_run(task: tuple) -> tuple:
    kind, key, kwargs = task
    runner: Runner = _WORKER["runner"]
    if kind == "tracking":
        return task, runner.tracking_clip(key, **kwargs)
    return task, runner.recovery_trial(key, **kwargs)


def run_tasks(policy_spec: str, refs: Sequence[Reference], tasks: Sequence[tuple], workers: int | None = None,
              tmp_dir: str | os.PathLike | None = None, progress: bool = True,
              log_dir: str | os.PathLike | None = None) -> list[dict]:
    """Run ``("tracking", clip_index, kwargs)`` / ``("recovery", trial, kwargs)`` tasks on
    ``workers`` processes (spawned; each loads the policy once). Results in task order.
    ``log_dir``: MuJoCo's ``MUJOCO_LOG.TXT`` goes there (:func:`mujoco_log_to`), never to the
    working directory (``policy_spec`` must then be absolute or a builtin spec)."""
    import multiprocessing as mp
    import tempfile

    workers = max(1, min(workers or os.cpu_count() or 1, len(tasks)))
    log_dir = str(Path(log_dir).resolve()) if log_dir is not None else None
    if log_dir is not None:
        Path(log_dir).mkdir(parents=True, exist_ok=True)
    tmp_dir = str(Path(tmp_dir).resolve()) if tmp_dir is not None else None
    with tempfile.TemporaryDirectory(dir=tmp_dir) as td:
        refs_path = os.path.join(td, "refs.npz")
        save_references(refs_path, refs)
        results: dict[int, dict] = {}
        t0 = time.perf_counter()
        indexed = [(i, t) for i, t in enumerate(tasks)]

        tty = sys.stderr.isatty()
        every = max(1, len(tasks) // 10)

        def report(done):
            if progress and (tty or done % every == 0 or done == len(tasks)):
                el = time.perf_counter() - t0
                eta = el / done * (len(tasks) - done)
                print(f"{chr(13) if tty else ''}  {done}/{len(tasks)} done, {el:6.1f} s elapsed, ETA {eta:6.1f} s",
                      end="" if tty else "\n", file=sys.stderr, flush=True)

        if workers == 1:
            with (mujoco_log_to(log_dir) if log_dir is not None else contextlib.nullcontext()):
                _worker_init(policy_spec, refs_path)
                for n, (i, t) in enumerate(indexed, 1):
                    results[i] = _worker_run(t)[1]
                    report(n)
        else:
            ctx = mp.get_context("spawn")
            with ctx.Pool(workers, initializer=_worker_init, initargs=(policy_spec, refs_path, log_dir)) as pool:
                for n, (i, res) in enumerate(pool.imap_unordered(_indexed_run, indexed), 1):
                    results[i] = res
                    report(n)
        if progress and tty:
            print(file=sys.stderr)
    return [results[i] for i in range(len(tasks))]


def _indexed_run(item: tuple) -> tuple:
    i, task = item
    return i, _worker_run(task)[1]
