"""Export the deployable actor to ONNX (+ policy.json next to it).

    python -m experiments.export RUN_DIR_OR_CHECKPOINT --out policy.onnx
    python -m experiments.export RUN_DIR --actor online --out online.onnx  # a `--learner wm` run's online actor
    python -m experiments.export --random moe --out /tmp/policy.onnx   # random-init actor (tests)

A run dir / checkpoint is read with ``stablemimic_jax.runs.checkpoint.load_checkpoint_params(path)`` ->
``(kind, params, normalizer_params[, gate_tau])``; the deployed clips come from its saved config
(``ppo.obs_clip``, ``env.action_clip``; 10 and 5 for configs without them) and go into the graph
(``Clip`` nodes) and ``policy.json``, and so does its observation history (``env.history``, default
4: input ``obs`` ``(batch, history x 221)``, ``observation.history`` in ``policy.json``;
``--history`` for ``--random``). ``--actor online`` exports a ``--learner wm`` run's online actor
instead of its EMA (the default, the one the learner deploys): the EMA averages parameters across
the online actor's crashes and can land off both (the fifth GPU stretch's posture arm). Non-finite
parameters or normalizer statistics are refused.
Errors print one line ``error: <message>``, write nothing and exit 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.export",
                                     description="Write the deployable actor as ONNX plus policy.json.")
    parser.add_argument("checkpoint", nargs="?", type=Path, help="training run dir or checkpoint")
    parser.add_argument("--random", choices=("moe", "mlp"), help="export a randomly initialized actor")
    parser.add_argument("--seed", type=int, default=0, help="init seed for --random")
    parser.add_argument("--history", type=int, default=None,
                        help="observation history (frames) of --random (default 4; a checkpoint's is its config's)")
    parser.add_argument("--gate-tau", type=float, default=None,
                        help="gate temperature (default: from the checkpoint, else 1.0)")
    parser.add_argument("--actor", choices=("ema", "online"), default="ema",
                        help="which actor of a --learner wm run: its EMA (default; PPO's one actor) or its online actor")
    parser.add_argument("--out", type=Path, default=Path("policy.onnx"), help="output .onnx (default policy.onnx)")
    args = parser.parse_args(argv)
    if (args.checkpoint is None) == (args.random is None):
        parser.error("give either RUN_DIR_OR_CHECKPOINT or --random moe|mlp")
    if args.history is not None and args.random is None:
        parser.error("--history is for --random (a checkpoint's history is its config's env.history)")
    if args.actor != "ema" and args.random is not None:
        parser.error("--actor is for a run (a --random actor has no EMA)")

    from stablemimic_jax.deploy import export
    from stablemimic_jax.envs.obs import make_layout

    try:
        if args.random:
            kind, tau = args.random, args.gate_tau or 1.0
            layout = make_layout(history=4 if args.history is None else args.history)
            params, norm = export.random_policy(kind, args.seed, tau, layout=layout)
            clips = (export.OBS_CLIP, export.ACTION_CLIP)
        else:
            if not args.checkpoint.exists():
                raise FileNotFoundError(f"{args.checkpoint}: not found")
            from stablemimic_jax.runs.checkpoint import load_checkpoint_params, resume_config
            out = load_checkpoint_params(args.checkpoint, actor=args.actor)
            kind, params, norm = out[:3]
            tau = args.gate_tau or (float(out[3]) if len(out) > 3 else 1.0)
            cfg = resume_config(args.checkpoint)
            clips, layout = export.deploy_clips(cfg), export.deploy_layout(cfg)
        onnx_path, meta = export.export(params, norm, args.out, gate_tau=tau, kind=kind, obs_clip=clips[0],
                                        action_clip=clips[1], layout=layout)
    except (OSError, RuntimeError, ValueError, KeyError) as e:
        print("error: " + " ".join(str(e).split()), file=sys.stderr)
        return 2
    which = "" if args.random or args.actor == "ema" else f"{args.actor} "
    print(f"wrote {onnx_path} ({onnx_path.stat().st_size / 1e6:.2f} MB, {which}{kind} actor, obs {layout.actor_size} = "
          f"{layout.history} x {layout.frame_size}, obs clip +-{clips[0]:g}, action clip +-{clips[1]:g}) and {meta}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
