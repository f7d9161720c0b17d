"""The evaluation's metrics (pure numpy): the paper's tracking errors, the fall detector and the
recovery analysis of a rollout (fall, recovery success, post-fall window metrics), and the
paper's reported numbers.

Tracking metrics (``mpbpe``, ``mjae``, ``mjave``, ``accel_error``) are pure numpy functions on
trajectories (the first ``INIT_SECONDS`` of a clip excluded: :func:`tracking_metrics`):

* MPBPE (mm), the paper's formula ``1/B sum_b ||p_b - p_b_ref||`` with B = 14 key bodies, the
  pelvis included: positions relative to each side's own pelvis, rotated into that pelvis's yaw
  (heading) frame (the pelvis is the origin of both frames, so its term is zero but it counts in
  B); insensitive to a global translation/yaw of the robot trajectory (drift does not count).
  ``mpbpe_13`` is the same sum over the 13 non-pelvis bodies divided by 13 (= 14/13 x MPBPE);
* MJAE (1e-3 rad): mean |q - q_ref| over the 29 joints;
* MJAVE (1e-3 rad/s): mean |qd - qd_ref| over the 29 joints (reference: the motion's joint_vel);
* acceleration error (mm/frame^2): ``1/B sum_b || d2(p_rel_robot) - d2(p_rel_ref) ||`` with
  ``d2(p)[k] = p[k+1] - 2 p[k] + p[k-1]``, B = 14 as MPBPE (``accel_13``: over the 13).

Recovery analysis of one trial of the recovery protocol (``eval_protocol``):

* Fall: first frame (k >= 1) with pelvis height < 0.50 m or pelvis tilt (angle of the pelvis z
  axis to the vertical) > 60 deg, where the command's own pelvis is not (a crouch or floor move
  of the dance), or is and the robot's pelvis is more than 0.25 m below it (:func:`fallen`).
  ``fell_before_push`` flags a fall before the push onset.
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
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from stablemimic_jax import math as M
from stablemimic_jax.evaluation.protocol import (DT, FALL_BELOW_COMMAND_M, FALL_HEIGHT, FALL_TILT_DEG, INIT_SECONDS,
                                           LIMBS, RECOVER_HEIGHT_FRACTION, RECOVER_MPBPE_MM, RECOVER_WINDOW_S, ROOT,
                                           SIM_DT, WINDOW_STEPS, Reference)

if TYPE_CHECKING:
    from stablemimic_jax.evaluation.protocol import Push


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


# ====================================================================== metrics (pure numpy)
def pelvis_relative(pos: np.ndarray, root_quat: np.ndarray, root: int = ROOT) -> np.ndarray:
    """(T, B, 3) body positions relative to body ``root``, rotated into its yaw frame."""
    pos = np.asarray(pos, np.float64)
    d = pos - pos[:, root:root + 1]
    yaw = M.np_yaw_of(np.asarray(root_quat, np.float64))[:, None]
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


def fallen(root_pos, root_quat, cmd_root_pos=None, cmd_root_quat=None) -> np.ndarray:
    """Per-frame fall criterion: pelvis height < 0.50 m or pelvis tilt > 60 deg.

    Given the command's pelvis at the same frames (``cmd_root_pos``, ``cmd_root_quat``: the
    frames the robot was shown), a frame in which the command itself meets that criterion (the
    dance's deep crouches and floor moves: the LAFAN1 dance clips reach 0.13 m and 142 deg) is a
    fall only if the robot's pelvis is also more than ``FALL_BELOW_COMMAND_M`` (0.25 m) below the
    command's: a robot that follows its command to the floor has not fallen."""
    z = np.asarray(root_pos)[..., 2]
    out = (z < FALL_HEIGHT) | (pelvis_tilt_deg(root_quat) > FALL_TILT_DEG)
    if cmd_root_pos is None:
        return out
    cz = np.asarray(cmd_root_pos)[..., 2]
    cmd_down = (cz < FALL_HEIGHT) | (pelvis_tilt_deg(cmd_root_quat) > FALL_TILT_DEG)
    return out & (~cmd_down | (cz - z > FALL_BELOW_COMMAND_M))


def rollout_fallen(rec: Mapping[str, Any], ref: Reference) -> np.ndarray:
    """:func:`fallen` per frame of a rollout, against the command frames it was shown
    (``rec["cmd_frame"]``)."""
    cmd = rec["cmd_frame"]
    return fallen(rec["root_pos"], rec["root_quat"], ref.key_pos[cmd, ROOT], ref.key_quat[cmd, ROOT])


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
    fall = rollout_fallen(rec, ref)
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
