"""Offscreen videos and frame strips: a motion clip replayed kinematically, or a closed-loop
policy rollout (plain MuJoCo, the evaluator's runner) with a push and the reference as a ghost.

    python -m experiments.render --motion motions/getup_prone.csv --out getup.mp4 --strip getup.png
    python -m experiments.render --policy policy.onnx|POLICY_DIR|RUN_DIR|random-moe|zero --out rollout.mp4 \
        [--push +x:550] [--push-onset 2.0] [--seconds 6] [--command FILE] [--plot gate_plot.png]

``--policy`` takes what ``evaluation.load_policy`` takes: an ``.onnx`` file, a policy folder (a
folder with exactly one ``*.onnx``, e.g. ``policies/moe_lafan``), a training run folder (with
``checkpoints/``) or a checkpoint. The policy is checked before anything is written: a bad policy
file is one ``error:`` line and exit 2. A closed loop that diverges (``evaluation`` docstring)
stops there; the video ends at that frame, which says so, and a warning is printed. MuJoCo's log
(``MUJOCO_LOG.TXT``) goes to the folder of the first output (``--out``, ``--strip``, ``--plot``).

Common: ``--seconds S`` (motion: default the whole clip), ``--start S``, ``--width W --height H``
(default 640x480), ``--fps F`` (default 25, frames subsampled from 50 Hz), ``--strip PNG``
(``--strip-frames N`` frames side by side, 240x320 each), ``--clip NAME|INDEX`` (multi-clip npz /
directory), ``--distance/--elevation/--azimuth`` (free camera following the pelvis).

Rendering needs no display: ``MUJOCO_GL`` defaults to ``egl`` here (set before mujoco is
imported; ``MUJOCO_GL=osmesa`` for pure software rendering). ``.mp4`` needs ``imageio`` +
``imageio-ffmpeg``; without them an animated ``.gif`` is written instead (message on stderr).
The overlay's state (tracking / fallen / recovering / recovered) comes from the evaluator's fall
detector, not from the policy (a deployed policy has no regime). Errors: ``error: ...``, exit 2.
"""

from __future__ import annotations

import os
import sys

if sys.platform.startswith("linux"):
    os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco

import argparse  # noqa: E402
from collections.abc import Sequence  # noqa: E402
from pathlib import Path  # noqa: E402


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.render", description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--policy", help="ONNX file, policy folder, run dir / checkpoint, 'random-moe[:SEED]', "
                     "'random-mlp' or 'zero'")
    src.add_argument("--motion", type=Path, help="motion file to replay kinematically (CSV / npz / directory)")
    p.add_argument("--out", type=Path, default=None, help="video path (.mp4, .gif, or no suffix for PNG frames)")
    p.add_argument("--strip", type=Path, default=None, help="PNG frame strip")
    p.add_argument("--strip-frames", type=int, default=8)
    p.add_argument("--seconds", type=float, default=None, help="length (default: motion the whole clip, policy 6 s)")
    p.add_argument("--start", type=float, default=0.0, help="start time in the clip (s)")
    p.add_argument("--clip", default=None, help="clip name or index inside a multi-clip file")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--fps", type=float, default=25.0)
    p.add_argument("--distance", type=float, default=3.2)
    p.add_argument("--elevation", type=float, default=-12.0)
    p.add_argument("--azimuth", type=float, default=135.0)
    g = p.add_argument_group("closed loop (--policy)")
    g.add_argument("--command", type=Path, default=None, help="command clip (default motions/dance_default.csv)")
    g.add_argument("--push", default=None, help="DIR:N, e.g. +x:550 (DIR in +x -x +y -y, torso heading frame)")
    g.add_argument("--push-onset", type=float, default=2.0, help="push onset after the start (s, default 2.0)")
    g.add_argument("--push-duration", type=float, default=0.2, help="push duration (s, default 0.2)")
    g.add_argument("--no-ghost", action="store_true", help="do not draw the reference ghost")
    g.add_argument("--plot", type=Path, default=None, help="PNG: pelvis height and gate weights over time")
    g.add_argument("--plot-kernel", action="store_true", help="add the env's kernel reward terms to --plot")
    args = p.parse_args(argv)
    if args.out is None and args.strip is None and args.plot is None:
        p.error("nothing to write: give --out, --strip and/or --plot")
    if args.motion is not None and (args.push or args.plot or args.command):
        p.error("--push/--plot/--command need --policy (a motion replay is kinematic)")

    from stablemimic_jax.viz import render as R
    from stablemimic_jax.viz import rollouts as RR

    cam = dict(distance=args.distance, elevation=args.elevation, azimuth=args.azimuth)
    try:
        if args.motion is not None:
            R.render_motion(args.motion, args.out, seconds=args.seconds, start_s=args.start, width=args.width,
                            height=args.height, fps=args.fps, strip_path=args.strip,
                            strip_frames=args.strip_frames, clip=args.clip, **cam)
            return 0
        from stablemimic_jax.evaluation import runner as ev

        policy = ev.load_policy(args.policy)  # checked before anything is written
        RR.parse_push(args.push)
        first_out = next(x for x in (args.out, args.strip, args.plot) if x is not None)
        command = args.command.resolve() if args.command is not None else None
        args.out, args.strip, args.plot = (x.resolve() if x is not None else None
                                           for x in (args.out, args.strip, args.plot))
        with ev.mujoco_log_to(first_out.resolve().parent) as log:
            ro = RR.push_rollout(policy, command, seconds=args.seconds or 6.0, push=args.push,
                                 onset_s=args.push_onset, duration_s=args.push_duration, start_s=args.start,
                                 clip=args.clip)
        s = ro.summary
        print(f"{ro.label} on {ro.clip}: fell={s['fell']} fall_frame={s['fall_frame']} "
              f"recovered={s['success']} recovery_frame={s['recovery_frame']} diverged={ro.diverged} "
              f"(GL backend: {R.gl_backend()})")
        if ro.diverged:
            print(f"warning: the closed loop diverged at t = {ro.divergence['time_s']:.2f} s "
                  f"({ro.divergence['reason']}); the rollout stops there (MuJoCo's log: {log})", file=sys.stderr)
        RR.render_rollout(ro, args.out, width=args.width, height=args.height, fps=args.fps,
                          strip_path=args.strip, strip_frames=args.strip_frames, ghost=not args.no_ghost, **cam)
        if args.plot is not None:
            RR.plot_rollout(ro, RR.kernel_terms(ro) if args.plot_kernel else None, path=args.plot)
    except (FileNotFoundError, ValueError, KeyError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
