"""Train a StableMimic G1 policy with PPO in MJX.

    python -m experiments.train {moe,mlp,tracking_only} [--preset smoke] [--num-envs N]
        [--iterations N] [--motions CMD_PATHS...] [--getup-motions PATHS...] [--out DIR]
        [--resume DIR] [--seed S] [--set key=value ...] [--dry-run]

Presets: ``moe`` (the paper's MoE actor and gate losses), ``mlp`` (Single-MLP actor, same
env/critic/PPO), ``tracking_only`` (BeyondMimic-style baseline: no recovery resets, MLP actor, no
gate losses); ``--preset smoke`` shrinks any of them to a few-minute CPU run (32 envs, 3
iterations). ``--set`` takes dotted config keys, e.g. ``--set ppo.entropy_coef=0.005
env.reset.recovery_fraction=0.3 clip_frames=500 checkpoint_every=100``.

Motions default to the embedded ``motions/dance_default.csv`` (command) and
``motions/getup_prone.csv`` + ``motions/getup_supine.csv`` (get-up library). Output goes to
``--out`` (default ``runs/<preset>[-smoke]-<timestamp>``): config.json, metrics.csv, tb/ and
checkpoints/. ``--resume DIR`` (a run folder or one of its checkpoints) continues that run
exactly from its latest complete checkpoint, with its saved config (``--iterations`` and
``--set`` may still change the loop, e.g. to train longer), writing into the same folder unless
``--out`` is given.

``--dry-run`` builds env and networks, prints the parameter counts and observation layout and
exits without compiling the training step. Bad configs and bad motion files print
``error: ...`` and exit with status 2 before anything is compiled.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from stablemimic_jax import train as T
from stablemimic_jax.motion import MotionFormatError


def observation_layout() -> str:
    from stablemimic_jax import env as E
    from stablemimic_jax import networks as N

    c, g, p = E.COMMAND_DIM, E.GETUP_DIM, E.PROPRIO_DIM
    lines = [
        f"actor obs {N.ACTOR_OBS} = {N.HISTORY} history frames (oldest first) x {N.FRAME}:",
        f"  [{0:>3}:{c:>3})  command {c}: ref joint pos 29, ref joint vel 29, ref anchor orientation 6D",
        f"  [{c:>3}:{c + g:>3})  get-up slots {g}: always zero for the actor (filled for the critic)",
        f"  [{c + g:>3}:{c + g + p:>3})  proprio {p}: base ang vel 3, projected gravity 3, joint pos 29, "
        "joint vel 29, last action 29",
        f"gate obs {N.GATE_OBS} = the proprio {p} of each of the {N.HISTORY} frames",
        f"critic obs {E.CRITIC_DIM}:",
    ]
    start = 0
    for name, n in E.CRITIC_LAYOUT:
        lines.append(f"  [{start:>4}:{start + n:>4})  {name} {n}")
        start += n
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m experiments.train", description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("method", nargs="?", choices=T.PRESETS,
                    help="method preset (optional with --resume: the run's own preset is used)")
    ap.add_argument("--preset", default="full", choices=T.SIZES, help="size preset (default full)")
    ap.add_argument("--num-envs", type=int, help="parallel envs (must be divisible by ppo.minibatches)")
    ap.add_argument("--iterations", type=int, help="total PPO iterations of the run")
    ap.add_argument("--motions", nargs="+", metavar="PATH", help="command motion files (.csv/.npz/dir)")
    ap.add_argument("--getup-motions", nargs="+", metavar="PATH", help="get-up motion files (.csv/.npz/dir)")
    ap.add_argument("--out", type=Path, help="run folder (default runs/<preset>[-smoke]-<timestamp>)")
    ap.add_argument("--resume", type=Path, metavar="DIR", help="run folder or checkpoint to continue")
    ap.add_argument("--seed", type=int)
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE", dest="overrides",
                    help="config overrides, e.g. ppo.entropy_coef=0.005")
    ap.add_argument("--devices", type=int, metavar="N",
                    help="shard envs and minibatches over N devices (data parallel; default 1)")
    ap.add_argument("--distributed", action="store_true",
                    help="multi-host: call jax.distributed.initialize() first (then --devices counts all hosts)")
    ap.add_argument("--coordinator", metavar="HOST:PORT", help="with --distributed (else JAX_COORDINATOR_ADDRESS)")
    ap.add_argument("--num-processes", type=int, help="with --distributed: number of hosts/processes")
    ap.add_argument("--process-id", type=int, help="with --distributed: this process's index")
    ap.add_argument("--max-minutes", type=float, metavar="M",
                    help="stop after M minutes of wall time with a checkpoint (resume later)")
    ap.add_argument("--dry-run", action="store_true", help="build env and networks, print, exit")
    ap.add_argument("--no-tensorboard", action="store_true", help="skip the TensorBoard event files")
    return ap


def _resolve(paths: Sequence[str]) -> tuple[str, ...]:
    return tuple(str(Path(p).expanduser().resolve()) for p in paths)


def build_config(args: argparse.Namespace) -> T.TrainConfig:
    """Config from the CLI (or from the checkpoint for --resume); raises ValueError."""
    fields: dict = {}
    if args.iterations is not None:
        fields["iterations"] = args.iterations
    if args.devices is not None:
        fields["devices"] = args.devices
    if args.resume is not None:
        fixed = [flag for flag, v in (("--num-envs", args.num_envs), ("--motions", args.motions),
                                       ("--getup-motions", args.getup_motions), ("--seed", args.seed))
                 if v is not None]
        if fixed:
            raise ValueError(f"{', '.join(fixed)} cannot change when resuming (the run's saved config is used)")
        try:
            cfg = T.checkpoint_config(args.resume)
        except FileNotFoundError as e:
            raise ValueError(str(e)) from None
        if args.method is not None and args.method != cfg.preset:
            raise ValueError(f"--resume {args.resume} is a {cfg.preset!r} run, not {args.method!r}")
        cfg = dataclasses.replace(cfg, **fields)
        cfg = T.apply_overrides(cfg, args.overrides)
        T.validate_config(cfg)
        return cfg
    if args.method is None:
        raise ValueError("give a method preset (moe, mlp or tracking_only) or --resume DIR")
    if args.seed is not None:
        fields["seed"] = args.seed
    if args.motions:
        fields["motions"] = _resolve(args.motions)
    if args.getup_motions:
        fields["getup_motions"] = _resolve(args.getup_motions)
    overrides = list(args.overrides)
    if args.num_envs is not None:
        overrides.insert(0, f"ppo.num_envs={args.num_envs}")
    return T.make_config(args.method, args.preset, overrides, **fields)


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.distributed:  # JAX's own multi-host runtime; must precede any other jax call
        import jax
        jax.distributed.initialize(coordinator_address=args.coordinator, num_processes=args.num_processes,
                                   process_id=args.process_id)
    try:
        cfg = build_config(args)
        t0 = time.perf_counter()
        trainer = T.Trainer(cfg)  # loads and checks the motions, builds env + networks; no compile
        build_s = time.perf_counter() - t0
    except (ValueError, MotionFormatError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    p = cfg.ppo
    cmd, get = trainer.env.cmd, trainer.env.get
    print(f"preset {cfg.preset} ({cfg.size}), actor {cfg.actor}: {p.num_envs} envs x {p.rollout_steps} steps, "
          f"{p.epochs} epochs x {p.minibatches} minibatches, {cfg.iterations} iterations, seed {cfg.seed}")
    print(f"command motions: {cmd.num_clips} clip(s), {int(cmd.lengths.sum())} frames "
          f"({', '.join(cmd.clip_names)}); get-up: {get.num_clips} clip(s), {int(get.lengths.sum())} frames "
          f"({', '.join(get.clip_names)}); recovery reset fraction {cfg.env.reset.recovery_fraction}")
    print(f"built env and networks in {build_s:.1f}s")
    if args.dry_run:
        from stablemimic_jax import networks as N
        print(N.summary(trainer.init_params()))
        print(observation_layout())
        print(json.dumps(T.config_to_dict(cfg)["ppo"], indent=None))
        return 0

    if args.out is not None:
        out = args.out
    elif args.resume is not None:
        r = args.resume.resolve()
        out = r.parent.parent if T._CKPT_RE.match(r.name) else r
    else:
        tag = cfg.preset + ("-smoke" if cfg.size == "smoke" else "")
        out = Path("runs") / f"{tag}-{time.strftime('%Y%m%d-%H%M%S')}"
    print(f"run folder: {out}")
    T.train(cfg, out, resume=args.resume, trainer=trainer, tensorboard=not args.no_tensorboard,
            max_minutes=args.max_minutes)
    return 0


if __name__ == "__main__":
    sys.exit(main())
