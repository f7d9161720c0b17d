"""Matched evaluation in plain MuJoCo (CPU): closed-loop runner, tracking and recovery protocols.

Closed loop (``Runner``), matched to training (``env.G1Env`` with ``EnvConfig().eval()``):

* the same robot (``g1.SPEC``: ``robots/g1/scene.xml``; physics dt 0.005 s, 4 substeps per 50 Hz
  control step), stepped with the C-MuJoCo functions of ``physics``;
* deterministic actions (the policy mean) from the deployed actor as it is: the exported ONNX
  graph clips the normalized observation to +-``obs_clip`` and the action mean to
  +-``action_clip`` (``export``; a checkpoint evaluated directly gets the same clips from its
  config); joint targets ``default + ACTION_SCALE * a`` (the runner adds no clip of its own);
* after the 4 ``mj_step`` calls, ``mj_kinematics``, ``mj_comPos``, ``mj_comVel`` (as
  ``physics.positions_and_velocities``) and the observation frame from the env's own pure functions
  (``features.robot_view`` and the layout's block producers, ``obs.ObsLayout.frame_from``), jitted once;
* frame ``[command 64 | get-up 64 zeros | proprio 93]``, a history of the policy's length
  (``policy.layout``: 4 frames by default, ``env.history`` of the checkpoint / ``policy.json``'s
  ``observation.history``) oldest first, at start filled with the first frame repeated (as
  ``G1Env.reset``);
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

Protocols: :meth:`Runner.tracking_clip` runs one clip of the tracking protocol,
:meth:`Runner.recovery_trial` one trial of the recovery protocol (both described in, and their
numbers, clips and disturbances from, ``eval_protocol``); the metrics and the fall / recovery
analysis are ``eval_metrics``, the policies ``eval_policy``, the process pool ``eval_pool``.
This module is the evaluator's public entry: it re-exports their public names (``ev.X``).
"""

from __future__ import annotations

import contextlib
import os
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from stablemimic_jax import math as M
from stablemimic_jax.envs import features as F
from stablemimic_jax.sim import physics as P
from stablemimic_jax.evaluation.metrics import (analyze_recovery, fallen, finite_mean, recovery_window,  # noqa: F401
                                               rollout_fallen, tracking_metrics)
from stablemimic_jax.evaluation.protocol import (DIVERGE_DISTANCE_M, DIVERGE_JOINT_RAD, DIVERGE_QACC, DT, FLOOR_MARGIN,
                                           HORIZON_S, MUJOCO_BAD_WARNINGS, PUSH_DURATION_S, PUSH_ONSET_S, ROBOT, ROOT,
                                           Reference)
from stablemimic_jax.envs.obs import ObsLayout, make_layout
from stablemimic_jax.robots.spec import RobotSpec

# The evaluator's public API, re-exported from where it lives (callers use ``ev.X``).
from stablemimic_jax.evaluation.metrics import (PAPER_METHODS, PAPER_ROWS, PAPER_SOURCE, WINDOW_METRICS,  # noqa: F401
                                          accel_error, aggregate_recovery, mjae, mjave, mpbpe, paper_label,
                                          pelvis_relative, pooled_window_metrics, window_metrics)
from stablemimic_jax.evaluation.policy import (JaxPolicy, OnnxPolicy, ZeroPolicy, describe_policy, load_policy,  # noqa: F401
                                         policy_layout, resolve_policy)
from stablemimic_jax.evaluation.protocol import (DEFAULT_MOTIONS, DIRECTIONS, Push, DISTURBANCES_FILE, FALL_HEIGHT,  # noqa: F401
                                           FALL_TILT_DEG, FORCE_RANGE, INIT_SECONDS, LIMBS, MAX_START_FRAME,
                                           N_SUBSTEPS, POST_FALL_S, RECOVER_HEIGHT_FRACTION, RECOVER_MPBPE_MM,
                                           RECOVER_WINDOW_S, SIM_DT, WINDOW_STEPS, load_disturbances,
                                           load_references, make_disturbances, resolve_motion_paths,
                                           write_disturbances)


@contextlib.contextmanager
def mujoco_log_to(folder: str | os.PathLike):
    """MuJoCo's log (``MUJOCO_LOG.TXT``: its instability warnings) goes to ``folder``, not the
    working directory, and not to the console (the CLIs report divergence themselves).

    Sets ``mujoco.MjLogConfig`` (``logfile``, ``logto_console`` off) and, for anything that still
    writes to the working directory (``mju_writeLog``), runs the block with ``folder`` as the
    working directory; both are restored on exit. Paths used inside must be absolute. The
    evaluation's worker processes enter it for their whole lifetime (``eval_pool``)."""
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


# ====================================================================== runner
class Runner:
    """Plain-MuJoCo closed loop for one policy (see the module docstring).

    ``layout``: the observation layout of the frames and of the history handed to the policy;
    default the policy's own (``policy.layout``: the history it was trained with), else
    ``obs.make_layout(robot)``. A ``layout`` whose actor observation differs from the policy's
    is a ValueError."""

    def __init__(self, policy, references: Sequence[Reference] = (), model: mujoco.MjModel | None = None,
                 robot: RobotSpec = ROBOT, layout: ObsLayout | None = None):
        self.policy = policy
        self.refs = list(references)
        self.robot = robot
        own = getattr(policy, "layout", None)
        if layout is not None and own is not None and layout.actor_size != own.actor_size:
            raise ValueError(f"layout of history {layout.history} (obs {layout.actor_size}), but the policy takes "
                             f"history {own.history} (obs {own.actor_size})")
        self.layout = layout or policy_layout(policy, make_layout(robot))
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
        self.robot_geoms, self.geom_r, self.geom_half = F.robot_geom_extent(m, robot.floor_geom)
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
        root = self.robot.root_key
        q = ref.key_quat[frame, root].astype(np.float64)
        q /= np.linalg.norm(q)
        d.qpos[:3] = ref.key_pos[frame, root]
        d.qpos[3:7] = q
        d.qpos[7:] = np.clip(ref.joint_pos[frame], self.joint_lo, self.joint_hi)
        d.qvel[:3] = ref.root_lin_vel[frame]
        ang = np.zeros(3)
        mujoco.mju_rotVecQuat(ang, ref.root_ang_vel[frame].astype(np.float64), M.np_quat_conj(q))
        d.qvel[3:6] = ang
        d.qvel[6:] = ref.joint_vel[frame]
        P.mj_kinematics(self.model, d)
        low = np.min(F.lowest_geom_z(d.geom_xpos[self.robot_geoms, 2], d.geom_xmat[self.robot_geoms, 8],
                                     self.geom_r, self.geom_half))
        d.qpos[2] += max(0.0, FLOOR_MARGIN - low)
        self.update_kinematics()
        d.ctrl[:] = d.qpos[7:]

    def update_kinematics(self) -> None:
        P.mj_positions_and_velocities(self.model, self.data)

    def frame(self, ref: Reference, cmd_frame: int, last_action: np.ndarray, held: bool = False):
        """(observation frame (221: ``layout.frame_size``), key-body world linear velocities (K, 3))
        of the current state.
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
        d = self.data
        self.set_state(ref, start)
        x0 = d.xpos.copy()
        last = np.zeros(self.robot.num_joints, np.float32)
        fr, lin = self.frame(ref, start, last)
        hist = np.tile(fr, (self.layout.history, 1))
        rec = self._empty_record(steps, record_state)
        self._record_frame(rec, 0, start, lin)
        force = np.zeros(3)
        why = None
        k = 0
        for k in range(steps):
            mean, gate = self.policy(hist.reshape(1, -1))
            a, why = self._checked_action(mean)
            if why is not None:
                break
            target = self.default + self.scale * a
            force, why = self._physics_step(k, target, push, force, rec, x0)
            if why is not None:
                break
            cmd, held = self._command_frame(ref, start, k, hold_from)
            fr, lin = self.frame(ref, cmd, a, held=held)
            hist = np.concatenate([hist[1:], fr[None]])
            rec["action"][k] = a
            rec["target"][k] = target
            if gate is not None:
                rec["gate"][k] = np.asarray(gate).reshape(-1)
            self._record_frame(rec, k + 1, cmd, lin)
        rec["divergence"] = None
        if why is not None:  # frames 0..k are valid; step k (-> frame k+1) is not
            self._cut_at_divergence(rec, k + 1, why)
        return rec

    # rollout phases ------------------------------------------------------
    def _empty_record(self, steps: int, record_state: bool) -> dict[str, Any]:
        nj, nk, nsub = self.robot.num_joints, self.robot.num_key_bodies, self.n_substeps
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
            rec["qpos"] = np.zeros((steps + 1, self.model.nq))
            rec["qvel"] = np.zeros((steps + 1, self.model.nv))
        return rec

    def _record_frame(self, rec: dict, k: int, cmd: int, lin) -> None:
        d = self.data
        rec["key_pos"][k] = d.xpos[self.key_body_ids]
        rec["key_lin_vel"][k] = lin
        rec["root_pos"][k] = d.qpos[:3]
        rec["root_quat"][k] = d.qpos[3:7]
        rec["joint_pos"][k] = d.qpos[7:]
        rec["joint_vel"][k] = d.qvel[6:]
        rec["cmd_frame"][k] = cmd
        if "qpos" in rec:
            rec["qpos"][k] = d.qpos
            rec["qvel"][k] = d.qvel

    def _checked_action(self, mean) -> tuple[np.ndarray, str | None]:
        """The policy's action, or the divergence reason for a malformed / non-finite one."""
        nj = self.robot.num_joints
        a = np.asarray(mean, np.float32).reshape(-1)
        if a.shape != (nj,) or not np.all(np.isfinite(a)):
            return a, (f"non-finite policy output ({int(np.sum(~np.isfinite(a)))} of {a.size} entries)"
                       if a.shape == (nj,) else f"policy output of shape {a.shape}")
        return a, None

    def _physics_step(self, k: int, target, push: Push | None, force, rec: dict, x0) -> tuple[np.ndarray, str | None]:
        """PD targets, the push force (fixed at its onset), the substeps (recording torque and
        joint speed), kinematics; the divergence reason if the state went bad."""
        m, d, nsub = self.model, self.data, self.n_substeps
        d.ctrl[:] = target
        if push is not None and k == push.step:
            force = push.world_force(d.xquat[self.torso_body])
        on = push is not None and push.step <= k < push.step + push.steps
        d.xfrc_applied[self.torso_body, :3] = force if on else 0.0
        why = None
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
        return force, why

    @staticmethod
    def _command_frame(ref: Reference, start: int, k: int, hold_from: int | None) -> tuple[int, bool]:
        """The command frame shown after step ``k`` (frozen from ``hold_from`` on) and whether it is held."""
        nxt = start + k + 1
        if hold_from is not None:
            nxt = start + min(k + 1, hold_from)
        return min(nxt, ref.length - 1), hold_from is not None and k + 1 >= hold_from

    def _cut_at_divergence(self, rec: dict, n: int, why: str) -> None:
        """Keep the frames, steps and substeps before frame ``n``; record the divergence."""
        per = {"frame": n, "step": n - 1, "substep": (n - 1) * self.n_substeps}
        for key, v in rec.items():
            if isinstance(v, np.ndarray):
                cut = per["substep"] if key in ("tau", "qdot") else per["step"] if key in (
                    "action", "target", "gate") else per["frame"]
                rec[key] = v[:cut]
        rec["divergence"] = {"frame": n, "time_s": n * self.dt, "reason": why}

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
        fall = rollout_fallen(rec, ref)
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


def make_frame_fn(key_body_ids: np.ndarray, root_body: int, robot: RobotSpec = ROBOT,
                  layout: ObsLayout | None = None) -> Callable:
    """Jitted actor observation frame from MuJoCo state arrays, built with the env's functions
    and assembled by the layout (the hidden get-up blocks zero, as the actor sees them)."""
    layout = layout or make_layout(robot)
    kb = np.asarray(key_body_ids)
    default = jnp.asarray(robot.default_joint_pos)
    anchor = robot.anchor_key

    @jax.jit
    def frame_fn(qpos, qvel, xpos, xquat, cvel, subtree_com, ref_jp, ref_jv, ref_quat, last_action):
        view = F.robot_view(qpos, qvel, xpos, xquat, cvel, subtree_com, kb, root_body)
        ref = {"joint_pos": ref_jp, "joint_vel": ref_jv, "quat": ref_quat}
        inputs = dict(view=view, command=ref, anchor=anchor, last_action=last_action, default_joint_pos=default)
        return layout.frame_from(inputs, actor=True), view["lin_vel"]

    return frame_fn
