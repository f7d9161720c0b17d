"""Closed-loop push rollouts: record one, render it with the reference ghost, plot its reward terms.

Built on :mod:`stablemimic_jax.viz.render` (renderer, overlay, output; importing it first sets the
headless ``MUJOCO_GL`` backend, see there); ``experiments/render.py`` is the CLI.

* **closed-loop rollout** (:func:`push_rollout` + :func:`render_rollout`): the evaluator's
  plain-MuJoCo :class:`~stablemimic_jax.evaluation.runner.Runner` (deterministic policy, live command,
  optional ``xfrc_applied`` push on the torso), recorded as a :class:`Rollout`, then rendered with
  the command reference as a translucent green **ghost** and a text overlay: time, the push, the
  robot's state and the two gate weights (MoE policies).

  The state label (``tracking`` / ``fallen`` / ``recovering`` / ``recovered``) is *not* a regime
  of the policy (a deployed policy has none; it sees no regime flag): it comes from the
  evaluator's fall detector (:func:`evaluation.fallen`: pelvis below 0.50 m or tilted more than
  60 deg) and its success window (:func:`evaluation.analyze_recovery`): ``tracking`` before the
  first fall, ``fallen`` while the detector fires, ``recovering`` after a fall until the success
  window, ``recovered`` from the window's first frame on.

* **plots** of pelvis height, gate weights and the env's Gaussian-kernel reward terms along a
  rollout (:func:`kernel_terms`, :func:`plot_rollout`).
"""

from __future__ import annotations

import dataclasses
import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from stablemimic_jax.viz.render import (  # first: sets MUJOCO_GL before mujoco is imported
    ROBOT,
    SceneRenderer,
    annotate,
    load_model,
    load_motion,
    qpos_from_reference,
    save_png,
    write_video,
)

import mujoco  # noqa: E402  (after stablemimic_jax.viz.render)
import numpy as np  # noqa: E402

from stablemimic_jax.sim import physics as P  # noqa: E402
from stablemimic_jax.robots.spec import RobotSpec  # noqa: E402

DT = ROBOT.control_dt
STATE_NAMES = ("tracking", "fallen", "recovering", "recovered")
STATE_COLORS = {"tracking": (120, 220, 120), "fallen": (255, 90, 80), "recovering": (255, 200, 60),
                "recovered": (120, 200, 255)}


# ====================================================================== closed loop
def parse_push(spec: str | None) -> tuple[tuple[float, float], float, str] | None:
    """``"+x:550"`` -> ((1, 0), 550.0, "+x"); directions in the torso heading frame at the onset
    (``evaluation.DIRECTIONS``: +x forward, +y left)."""
    if spec is None or str(spec).lower() in ("", "none"):
        return None
    from stablemimic_jax.evaluation.protocol import DIRECTIONS

    d, sep, n = str(spec).partition(":")
    if not sep or d not in DIRECTIONS:
        raise ValueError(f"push {spec!r}: expected DIR:NEWTONS with DIR in {list(DIRECTIONS)}, e.g. +x:550")
    try:
        mag = float(n)
    except ValueError:
        raise ValueError(f"push {spec!r}: {n!r} is not a force in N") from None
    return DIRECTIONS[d], mag, d


@dataclasses.dataclass
class Rollout:
    """A recorded closed-loop rollout (frame ``k`` = state after ``k`` control steps)."""

    policy: str
    kind: str                 # "moe", "mlp", "zero"
    clip: str
    time: np.ndarray          # (T,) s from the start frame
    qpos: np.ndarray          # (T, nq)
    qvel: np.ndarray          # (T, nv)
    ref_qpos: np.ndarray      # (T, nq) command reference at the frame each observation showed
    cmd_frame: np.ndarray     # (T,)
    gate: np.ndarray          # (T, 2) gate weights of the action taken at frame k (last repeated); NaN if not MoE
    push_on: np.ndarray       # (T,) bool: the force acts during the step leaving frame k
    push_force: np.ndarray    # (T, 3) world force during that step
    push_label: str           # e.g. "+x 550 N" or ""
    fallen: np.ndarray        # (T,) bool evaluator fall criterion
    state: list[str]          # (T,) evaluator-derived label, see the module docstring
    summary: dict             # evaluation.analyze_recovery(...)
    rec: dict                 # the Runner's raw record
    motion: dict | None = None  # the command motion dict (for kernel_terms)
    divergence: dict | None = None  # the Runner's divergence record: the rollout stopped there

    @property
    def diverged(self) -> bool:
        return self.divergence is not None

    @property
    def label(self) -> str:
        """The policy, honestly named (a random-init actor is marked untrained)."""
        if self.policy.startswith("random-"):
            return f"untrained random-init {dict(moe='MoE', mlp='MLP').get(self.kind, self.kind)} ({self.policy})"
        if self.kind == "zero":
            return "zero action (PD to the default pose)"
        return f"{self.policy} ({self.kind})"

    @property
    def pelvis_height(self) -> np.ndarray:
        return self.qpos[:, 2]

    @property
    def ref_pelvis_height(self) -> np.ndarray:
        return self.ref_qpos[:, 2]


def push_rollout(policy: Any = "random-moe", command: str | os.PathLike | Mapping | None = None,
                 seconds: float = 6.0, push: str | None = "+x:550", onset_s: float = 2.0,
                 duration_s: float | None = None, start_s: float = 0.0, clip: str | int | None = None) -> Rollout:
    """Closed loop of ``policy`` (anything ``evaluation.load_policy`` accepts, or a policy object)
    on ``command`` (default: the embedded dance) with an optional push ``DIR:N`` at ``onset_s``.

    A diverged closed loop (``evaluation.Runner.rollout``) stops early: the Rollout then has
    fewer frames than asked and ``divergence`` says where and why."""
    from stablemimic_jax.evaluation import runner as ev

    pol = ev.load_policy(policy) if isinstance(policy, (str, os.PathLike)) else policy
    if command is None:
        command = ev.DEFAULT_MOTIONS
    m = dict(command) if isinstance(command, Mapping) else load_motion(command, clip)
    ref = ev.Reference.from_motion(m)
    steps = int(round(seconds / DT))
    start = min(int(round(start_s / DT)), max(0, ref.length - 1))
    duration_s = ev.PUSH_DURATION_S if duration_s is None else duration_s
    p = parse_push(push)
    onset = int(round(onset_s / DT))
    pobj = ev.Push(onset, int(round(duration_s / DT)), p[0], p[1]) if p else None
    runner = ev.Runner(pol, [ref])
    rec = runner.rollout(ref, start, steps, pobj, record_state=True)
    T = len(rec["root_pos"])  # steps + 1 unless the rollout diverged
    gate = np.full((T, 2), np.nan, np.float32)
    gate[:T - 1] = rec["gate"]
    if T > 1:
        gate[-1] = rec["gate"][-1]
    push_on = np.zeros(T, bool)
    force = np.zeros((T, 3))
    if pobj is not None:
        push_on[pobj.step:min(T, pobj.step + pobj.steps)] = True
        if pobj.step < T:
            # the runner fixes the world direction from the torso yaw at the onset frame
            force[push_on] = pobj.world_force(_torso_quat(runner.model, rec["qpos"][pobj.step], runner.robot))
    fallen = ev.rollout_fallen(rec, ref)
    fallen[0] = False
    summary = ev.analyze_recovery(rec, ref, pobj or ev.Push(0, 0, (1.0, 0.0), 0.0))
    state = state_labels(fallen, summary.get("recovery_frame") if summary["fell"] else None)
    name = getattr(pol, "name", str(policy))
    kind = getattr(pol, "kind", "?")
    return Rollout(policy=name, kind=kind, clip=ref.name, time=np.arange(T) * DT, qpos=rec["qpos"],
                   qvel=rec["qvel"], ref_qpos=qpos_from_reference(ref, rec["cmd_frame"]), cmd_frame=rec["cmd_frame"],
                   gate=gate, push_on=push_on, push_force=force,
                   push_label=f"{p[2]} {p[1]:g} N" if p else "", fallen=fallen, state=state, summary=summary,
                   rec=rec, motion=m, divergence=rec["divergence"])


def _torso_quat(model: mujoco.MjModel, qpos: np.ndarray, robot: RobotSpec = ROBOT) -> np.ndarray:
    d = mujoco.MjData(model)
    d.qpos[:] = qpos
    P.mj_kinematics(model, d)
    return d.xquat[model.body(robot.anchor_body).id].copy()


def state_labels(fallen: np.ndarray, recovery_frame: int | None) -> list[str]:
    """Per-frame label from the evaluator's fall detector (see the module docstring)."""
    out, fell = [], False
    for k, f in enumerate(fallen):
        fell = fell or bool(f)
        if recovery_frame is not None and k >= recovery_frame:
            out.append("recovered")
        elif f:
            out.append("fallen")
        elif fell:
            out.append("recovering")
        else:
            out.append("tracking")
    return out


def overlay_lines(ro: Rollout, k: int, compact: bool = False):
    st = ro.state[k]
    push = (f"PUSH {ro.push_label}", (255, 110, 90)) if ro.push_on[k] else None
    lines: list = [f"t = {ro.time[k]:5.2f} s" + ("" if compact else f"   cmd frame {int(ro.cmd_frame[k])}")]
    if push:
        lines.append(push)
    lines.append((f"state: {st}" if compact else f"state (fall detector): {st}", STATE_COLORS[st]))
    if ro.diverged and k == len(ro.time) - 1:
        lines.append(("DIVERGED: rollout stopped" if compact else
                      f"DIVERGED, rollout stopped: {ro.divergence['reason']}", (255, 60, 60)))
    bars = []
    if np.all(np.isfinite(ro.gate[k])):
        bars = [("gate motion  ", float(ro.gate[k, 0]), (120, 200, 255)),
                ("gate recovery", float(ro.gate[k, 1]), (255, 170, 60))]
    return lines, bars


def render_rollout(ro: Rollout, out: str | os.PathLike | None = None, width: int = 640, height: int = 480,
                   fps: float = 25.0, strip_path: str | os.PathLike | None = None, strip_frames: int = 8,
                   strip_size: tuple[int, int] = (240, 320), ghost: bool = True, follow: float = 0.1,
                   title: str | None = None, **camera) -> dict:
    """Video (and/or strip) of a recorded rollout: robot, reference ghost, push arrow, overlay.
    ``follow``: per-frame smoothing of the camera's pelvis-following lookat (1 = rigid)."""
    stride = max(1, int(round(1.0 / (DT * fps))))
    idx = np.arange(0, len(ro.time), stride)
    title = title or f"{ro.label} | {ro.clip}"
    foot = "ghost = reference; state from the evaluator's fall detector (the policy has no regime)"

    def frames_at(indices, w, h, compact):
        look = ro.qpos[0, :2].copy()
        imgs = []
        size = max(9, h // (24 if compact else 32))
        with SceneRenderer(None, w, h, **camera) as sr:
            want = set(int(i) for i in indices)
            for k in range(len(ro.time)):  # smooth the camera over every frame, render the wanted ones
                look += (1.0 if k == 0 else follow) * (ro.qpos[k, :2] - look)
                if k not in want:
                    continue
                img = sr.render(ro.qpos[k], ro.ref_qpos[k] if ghost else None, look,
                                ro.push_force[k] if ro.push_on[k] else None)
                lines, bars = overlay_lines(ro, k, compact)
                img = annotate(img, lines, "tl", size=size, bars=bars)
                if not compact:
                    img = annotate(img, [title], "tr", size=max(9, h // 40))
                    img = annotate(img, [foot], "bl", size=max(9, h // 48))
                elif not imgs:  # first strip tile: say which policy it is
                    img = annotate(img, [ro.label, "ghost = reference"], "bl", size=max(8, h // 30))
                imgs.append(img)
        return imgs

    res: dict[str, Any] = {"frames": None, "video": None, "strip": None}
    if out is not None:
        frames = frames_at(idx, width, height, compact=False)
        res["frames"] = frames
        res["video"] = write_video(frames, out, 1.0 / (DT * stride))
        print(f"wrote {res['video']} ({len(frames)} frames, {1.0 / (DT * stride):g} fps)")
    if strip_path is not None:
        sidx = np.linspace(0, len(ro.time) - 1, strip_frames).round().astype(int)
        if ro.push_on.any() and strip_frames >= 3:  # show the push: move the nearest tile onto it
            kp = int(np.flatnonzero(ro.push_on)[0]) + min(3, int(ro.push_on.sum()) - 1)
            j = 1 + int(np.argmin(np.abs(sidx[1:] - kp)))
            if kp not in sidx:
                sidx[j] = kp
                sidx = np.unique(sidx)
        tiles = frames_at(sidx, strip_size[0], strip_size[1], compact=True)
        res["strip"] = save_png(strip_path, np.concatenate(tiles, axis=1))
        print(f"wrote {res['strip']}")
    return res


# ====================================================================== reward terms / plots
def kernel_terms(ro: Rollout, kernel=None, robot: RobotSpec = ROBOT) -> dict[str, np.ndarray]:
    """The env's tracking kernel (``kernels.tracking_kernel``, full root position) of every rollout
    frame against the command frame it was shown: ``K`` (normalized by the total weight, in
    [0, 1]), the six per-family terms ``exp(-e / sigma^2)``, and ``reward_tracking``: the env's
    per-step tracking-regime task reward from the reward table (``rewards.task_reward_per_step``:
    lambda_cmd K x dt for per-second weights). Also ``K_height_only``: the recovery kernel form
    (root height only) against the same command frame."""
    import jax
    import jax.numpy as jnp

    from stablemimic_jax.envs import features as F
    from stablemimic_jax.envs import kernels as K
    from stablemimic_jax.envs import rewards as RW
    from stablemimic_jax.envs.regimes import TRACKING
    from stablemimic_jax.config import EnvConfig
    from stablemimic_jax.evaluation.protocol import Reference

    if ro.motion is None:
        raise ValueError("kernel_terms needs the command motion dict (Rollout.motion)")
    cfg = EnvConfig().rewards
    kc = kernel or cfg.kernel
    model = load_model(robot)
    d = mujoco.MjData(model)
    kb = np.array([model.body(n).id for n in robot.key_bodies])
    root = model.body(robot.root_body).id
    arrays = {k: [] for k in ("qpos", "qvel", "xpos", "xquat", "cvel", "subtree_com")}
    for qp, qv in zip(ro.qpos, ro.qvel):
        d.qpos[:], d.qvel[:] = qp, qv
        P.mj_positions_and_velocities(model, d)
        for k in arrays:
            arrays[k].append(np.array(getattr(d, k), np.float32))
    st = {k: jnp.asarray(np.stack(v)) for k, v in arrays.items()}
    # the command frames the rollout showed, as the env's reference frames (key bodies)
    ref = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32),
                       Reference.from_motion(ro.motion, robot).frame(ro.cmd_frame))
    anchor = robot.anchor_key

    @jax.jit
    @jax.vmap
    def one(qpos, qvel, xpos, xquat, cvel, subtree_com, r):
        view = F.robot_view(qpos, qvel, xpos, xquat, cvel, subtree_com, kb, root)
        k, terms = K.tracking_kernel(view, r, kc, anchor, height_only=False)
        kh, _ = K.tracking_kernel(view, r, kc, anchor, height_only=True)
        rew = RW.task_reward_per_step(jnp.int32(TRACKING), 1.0, k, 0.0, cfg, robot.control_dt)
        return k, kh, terms, rew

    k, kh, terms, rew = one(st["qpos"], st["qvel"], st["xpos"], st["xquat"], st["cvel"], st["subtree_com"], ref)
    out = {"K": np.asarray(k) / kc.total_weight, "K_height_only": np.asarray(kh) / kc.total_weight,
           "reward_tracking": np.asarray(rew)}
    out.update({n: np.asarray(v) for n, v in terms.items()})
    return out


def _shade(ax, ro: Rollout):
    t = ro.time
    for mask, color, label in ((ro.push_on, "tab:red", "push"), (ro.fallen, "0.6", "fallen (detector)")):
        if mask.any():
            ax.fill_between(t, 0, 1, where=mask, transform=ax.get_xaxis_transform(), color=color, alpha=0.18,
                            step="post", label=label, linewidth=0)


def plot_rollout(ro: Rollout, kernel: Mapping[str, np.ndarray] | None = None,
                 path: str | os.PathLike | None = None, title: str | None = None):
    """Pelvis height (with the fall threshold and the reference height), gate weights (MoE) and,
    with ``kernel`` (:func:`kernel_terms`), the kernel terms along the rollout. Returns the figure."""
    import matplotlib

    if path is not None and "matplotlib.pyplot" not in sys.modules:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stablemimic_jax.evaluation.protocol import FALL_HEIGHT

    has_gate = bool(np.any(np.isfinite(ro.gate)))
    n = 1 + has_gate + (kernel is not None)
    fig, axes = plt.subplots(n, 1, figsize=(9, 2.3 * n + 0.6), sharex=True, squeeze=False)
    axes = axes[:, 0]
    t = ro.time
    ax = axes[0]
    ax.plot(t, ro.pelvis_height, label="robot pelvis", color="k")
    ax.plot(t, ro.ref_pelvis_height, label="reference pelvis", color="tab:green", alpha=0.8, ls="--")
    ax.axhline(FALL_HEIGHT, color="tab:red", lw=0.8, ls=":", label=f"fall threshold {FALL_HEIGHT} m")
    _shade(ax, ro)
    ax.set_ylabel("height (m)")
    ax.set_ylim(0, max(1.0, float(np.nanmax(ro.pelvis_height)) + 0.05))
    ax.legend(loc="upper right", fontsize=7, ncol=3)
    i = 1
    if has_gate:
        ax = axes[i]
        i += 1
        ax.plot(t, ro.gate[:, 0], label="w_motion", color="tab:blue")
        ax.plot(t, ro.gate[:, 1], label="w_recovery", color="tab:orange")
        _shade(ax, ro)
        ax.set_ylim(-0.02, 1.02)
        ax.set_ylabel("gate weight")
        ax.legend(loc="upper right", fontsize=7, ncol=2)
    if kernel is not None:
        from stablemimic_jax.envs.kernels import KERNEL_TERMS

        ax = axes[i]
        for name in KERNEL_TERMS:
            ax.plot(t, kernel[name], lw=1, label=name)
        ax.plot(t, kernel["K"], color="k", lw=2, label="K_cmd / sum w")
        _shade(ax, ro)
        ax.set_ylim(-0.02, 1.02)
        ax.set_ylabel("kernel term")
        ax.legend(loc="upper right", fontsize=6, ncol=4)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(title or f"{ro.label} on {ro.clip}" + (f", push {ro.push_label}" if ro.push_label else ""),
                 fontsize=10)
    fig.tight_layout()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=120)
        print(f"wrote {path}")
    return fig
