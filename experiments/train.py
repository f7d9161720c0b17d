"""Train a StableMimic G1 policy in MJX, with PPO (the paper's) or the world-model learner.

    python -m experiments.train {moe,mlp,tracking_only,stand} [--preset smoke] [--learner ppo|wm] [--num-envs N]
        [--iterations N] [--motions CMD_PATHS...] [--getup-motions PATHS...] [--out DIR]
        [--resume DIR] [--seed S] [--set key=value ...] [--dry-run]

Presets: ``moe`` (the paper's MoE actor and gate losses), ``mlp`` (Single-MLP actor, same
env/critic/PPO), ``tracking_only`` (BeyondMimic-style baseline: no recovery resets, MLP actor, no
gate losses), ``stand`` (the paper's static-standing extension: ``moe`` with the constant standing
pose ``motions/stand.csv`` as the command, recovery resets on); ``--preset smoke`` shrinks any of
them to a few-minute CPU run (32 envs, 3 iterations). ``--learner wm`` trains the same actor,
critic and gate losses with the world-model learner (``stablemimic_jax.learning.wm``; its numbers
are ``wm.*`` keys of ``--set``). ``--set`` takes dotted config keys, e.g. ``--set ppo.entropy_coef=0.005
env.reset.recovery_fraction=0.3 clip_frames=500 checkpoint_every=100``.

Motions default to the embedded ``motions/dance_default.csv`` (command; ``stand``:
``motions/stand.csv``) and
``motions/getup_prone.csv`` + ``motions/getup_supine.csv`` (get-up library). Output goes to
``--out`` (default ``runs/<preset>[-smoke]-<timestamp>``): config.json, metrics.csv, tb/,
checkpoints/ and artifact/ (the compact resume artifact: everything but the env states, parts of
at most 16 MiB; see ``stablemimic_jax.runs.artifact``). Without ``--preset`` (the full size) the
plan is printed first: envs, iterations and a rough time / memory estimate.

``--resume PATH`` continues a run with its saved config (``--iterations``, ``--max-minutes``,
``--set`` and ``--out`` still apply; ``--iterations`` below the run's iteration is an error),
writing into the same run folder unless ``--out`` is given (an ``--out`` holding another run, i.e.
another run id, is refused: only the run's own folder, an empty one or one holding the same run are
written to; a finished run with no larger ``--iterations`` is "nothing to do"). PATH: a run folder (its newest
readable complete checkpoint: exact), one checkpoint dir, or a resume artifact (an ``artifact/``
folder, or a folder holding one and no ``checkpoints/``, e.g. a copied ``policies/<name>/``: the
env states start from a fresh reset). metrics.csv and TensorBoard are cut back to the resumed
iteration.

Ctrl-C (SIGINT) or SIGTERM finishes the iteration under way, saves a checkpoint and the artifact,
prints the ``--resume`` command and exits with status 130 / 143; a second signal aborts at once.
A run whose updates stay non-finite (``max_nonfinite`` skipped updates in a row) stops with an
``error:`` line and status 1 that names the setting most likely at fault and the ``--resume RUN
--set KEY=VALUE`` command. A run ends on a summary and the next commands.

``--dry-run`` builds env and networks, prints the parameter counts and observation layout and
exits without compiling the training step. Bad configs, bad motion files, an unwritable ``--out``
and impossible resumes print ``error: ...`` and exit with status 2 before anything is compiled.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from stablemimic_jax.runs import checkpoint as C
from stablemimic_jax import config as Cfg
from stablemimic_jax.runs import train as T
from stablemimic_jax.learning import ppo as TR
from stablemimic_jax.learning.wm import make_trainer
from stablemimic_jax.motion.io import MotionFormatError
from stablemimic_jax.runs.runctl import Interrupted, TrainingError


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m experiments.train", description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("method", nargs="?", choices=Cfg.PRESETS,
                    help="method preset (optional with --resume: the run's own preset is used)")
    ap.add_argument("--preset", choices=Cfg.SIZES, help="size preset (default full)")
    ap.add_argument("--learner", choices=Cfg.CHOICES["learner"],
                    help="ppo (the paper's, default) or wm (the world-model learner, learning/wm.py)")
    ap.add_argument("--num-envs", type=int, help="parallel envs (must be divisible by ppo.minibatches)")
    ap.add_argument("--iterations", type=int, help="total PPO iterations of the run")
    ap.add_argument("--motions", nargs="+", metavar="PATH", help="command motion files (.csv/.npz/dir)")
    ap.add_argument("--getup-motions", nargs="+", metavar="PATH", help="get-up motion files (.csv/.npz/dir)")
    ap.add_argument("--out", type=Path, help="run folder (default runs/<preset>[-smoke]-<timestamp>)")
    ap.add_argument("--resume", type=Path, metavar="PATH",
                    help="run folder, checkpoint or resume artifact (folder) to continue")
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
    ap.add_argument("--artifact-minutes", type=float, default=2.0, metavar="N",
                    help="also write the compact resume artifact every N minutes of training (default 2; "
                         "0: only with the checkpoints), so a machine taken back loses at most N minutes")
    ap.add_argument("--compile-cache", type=Path, metavar="DIR",
                    help="JAX's persistent compilation cache folder (else $JAX_COMPILATION_CACHE_DIR): a second "
                         "run of the same code on the same machine skips the compile")
    ap.add_argument("--dry-run", action="store_true", help="build env and networks, print, exit")
    ap.add_argument("--no-tensorboard", action="store_true", help="skip the TensorBoard event files")
    return ap


def _resolve(paths: Sequence[str]) -> tuple[str, ...]:
    return tuple(str(Path(p).expanduser().resolve()) for p in paths)


def statistics_drift_note(saved: Cfg.TrainConfig, cfg: Cfg.TrainConfig) -> str | None:
    """A one-line note when a resume adds recovery resets to a run trained without them while the
    actor's observation statistics still take every step (``ppo.normalizer_from=all``, no
    ``ppo.freeze``): the get-up states then move the statistics the trained network was fit to.
    Measured (README "The third GPU stretch"): a GPU stage 1 that tracked 6 of 8 dance clips fell
    on 8 of 8 with its own weights and stage 2's statistics."""
    added = saved.env.reset.recovery_fraction == 0.0 < cfg.env.reset.recovery_fraction
    if not added or cfg.ppo.normalizer_from != "all" or cfg.ppo.freeze != "none":
        return None
    return ("note: this resume adds recovery resets to a run trained without them, and the actor's observation "
            "statistics take every step (ppo.normalizer_from=all): the get-up states will move the statistics the "
            "trained actor was fit to; --set ppo.normalizer_from=command keeps them on the command states "
            "(README \"The third GPU stretch\")")


def build_config(args: argparse.Namespace) -> Cfg.TrainConfig:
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
            src = C.resume_source(args.resume)
            cfg = C.resume_config(args.resume)
        except FileNotFoundError as e:
            raise ValueError(str(e)) from None
        if args.method is not None and args.method != cfg.preset:
            raise ValueError(f"--resume {args.resume} is a {cfg.preset!r} run, not {args.method!r}")
        if args.preset is not None and args.preset != cfg.size:
            raise ValueError(f"--resume {args.resume} is a {cfg.size!r}-size run; --preset cannot change when resuming")
        if args.learner is not None and args.learner != cfg.learner:
            raise ValueError(f"--resume {args.resume} is a {cfg.learner!r}-learner run; --learner cannot change "
                             "when resuming")
        cfg, moved = Cfg.relocate_motions(dataclasses.replace(cfg, **fields))
        if moved:
            print(f"motions: {len(moved)} file(s) not at their saved paths, found by name here "
                  f"(first: {moved[0]})", flush=True)
        saved = cfg
        cfg = Cfg.apply_overrides(cfg, args.overrides)
        Cfg.validate_config(cfg)
        note = statistics_drift_note(saved, cfg)
        if note:
            print(note, flush=True)
        if cfg.iterations < src.iteration:
            raise ValueError(f"--iterations {cfg.iterations} is below the run's current iteration {src.iteration} "
                             f"({src.path}); give --iterations >= {src.iteration}")
        return cfg
    if args.method is None:
        raise ValueError(f"give a method preset ({', '.join(Cfg.PRESETS)}) or --resume DIR")
    if args.seed is not None:
        fields["seed"] = args.seed
    if args.motions:
        fields["motions"] = _resolve(args.motions)
    if args.getup_motions:
        fields["getup_motions"] = _resolve(args.getup_motions)
    if args.learner is not None:
        fields["learner"] = args.learner
    cfg = Cfg.make_config(args.method, args.preset or "full", list(args.overrides), num_envs=args.num_envs,
                          **fields)
    if cfg.ppo.freeze != "none":
        raise ValueError(f"ppo.freeze={cfg.ppo.freeze} holds a trained motion expert and its observation statistics: "
                         "give it with --resume (a fresh run would hold an untrained expert and unwarmed statistics)")
    return cfg


# README "Measured": one H100, moe at 4096 envs x 24 steps: rollout 0.74 s + update 0.06 s.
H100_S_PER_ITERATION = 0.80
H100_REFERENCE_SAMPLES = 4096 * 24


def _nbytes(tree) -> int:
    import jax
    import numpy as np
    return sum(int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree))


def plan(cfg: Cfg.TrainConfig, trainer: TR.Trainer, start_iteration: int = 0) -> str:
    """What a run is about to do, with a rough time and memory estimate: the time scales the
    README's H100 figure by the batch size; the memory counts the arrays of the training state
    (env states, exact shapes), the per-rollout reset pool (one more env state per env) and the
    rollout buffers; XLA's working memory comes on top."""
    p = cfg.ppo
    samples = p.num_envs * p.rollout_steps
    s_it = H100_S_PER_ITERATION * samples / H100_REFERENCE_SAMPLES / cfg.devices
    left = cfg.iterations - start_iteration
    state = trainer.abstract_state()
    env_b = _nbytes(state.env_state)
    learner_b = _nbytes(state) - env_b
    # per sample: actor + critic obs, action, mean, log-std, ~10 scalars, gate target, ~10 info values
    lay = trainer.env.layout
    traj_b = samples * 4 * (lay.actor_size + lay.critic_size + 2 * lay.num_actions + 1 + 10 + 2 + 10)
    gib = 2.0 ** 30
    total = 2 * env_b + traj_b + 2 * learner_b
    hours = left * s_it / 3600.0
    return (f"plan: {p.num_envs} envs x {p.rollout_steps} steps, iterations {start_iteration + 1}..{cfg.iterations}"
            f"{f' on {cfg.devices} devices' if cfg.devices > 1 else ''}. Rough estimate, scaled from the README's "
            f"H100 figure ({H100_S_PER_ITERATION:.2f} s/iteration at 4096 envs x 24 steps): ~{s_it:.2f} s/iteration, "
            f"~{hours:.1f} h for {left} iterations on H100-class GPUs; device memory ~{total / gib:.1f} GiB "
            f"(env states {env_b / gib:.2f} GiB x2 with the reset pool, rollout buffers {traj_b / gib:.2f} GiB, "
            f"learner {learner_b / 2**20:.0f} MiB x2; XLA scratch on top). On a CPU use --preset smoke.")


def _check_out(out: Path) -> None:
    """Fail early, naming ``--out`` itself, when the run folder cannot be written."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-test-", dir=out)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise OSError(f"--out {out}: cannot write there ({e.strerror or e})") from None


def _names(names, most: int = 8) -> str:
    """Clip names for the startup line; segmented get-ups give dozens, so only the first few."""
    names = list(names)
    return ", ".join(names[:most]) + (f", ... ({len(names) - most} more)" if len(names) > most else "")


def enable_compile_cache(path: Path) -> None:
    """JAX's persistent compilation cache in ``path``: every compiled program (init, rollout,
    update) is stored there, so a later process with the same code, shapes and jax version on the
    same machine loads it instead of compiling (the chunk runner sets it for every chunk)."""
    import jax
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.artifact_minutes < 0:
        print(f"error: --artifact-minutes must be >= 0, got {args.artifact_minutes:g}", file=sys.stderr)
        return 2
    if args.compile_cache is not None:
        enable_compile_cache(args.compile_cache)
    if args.distributed:  # JAX's own multi-host runtime; must precede any other jax call
        import jax
        jax.distributed.initialize(coordinator_address=args.coordinator, num_processes=args.num_processes,
                                   process_id=args.process_id)
    try:
        cfg = build_config(args)
        if args.resume is not None and not args.dry_run:
            at = C.resume_source(args.resume).iteration
            if at >= cfg.iterations:  # before the env is built; nothing is written
                print(f"nothing to do: the run is at iteration {at} of {cfg.iterations} (continue it with "
                      f"--iterations N > {at})")
                return 0
        t0 = time.perf_counter()
        trainer = make_trainer(cfg)  # loads and checks the motions, builds env + networks; no compile
        build_s = time.perf_counter() - t0
    except (ValueError, MotionFormatError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted before training started", file=sys.stderr)
        return 130

    p = cfg.ppo
    cmd, get = trainer.env.cmd, trainer.env.get
    if cfg.learner == "wm":
        w = cfg.wm
        print(f"preset {cfg.preset} ({cfg.size}), actor {cfg.actor}, learner wm: {p.num_envs} envs x {w.collect_steps} "
              f"steps collected per iteration into a {w.buffer_size:,}-transition buffer, {w.model_fits} model fits "
              f"x {w.model_batch} windows of {w.model_window}, 1 policy step through {w.horizon} imagined steps "
              f"from {w.policy_batch} states, {w.critic_fits} critic fits; {cfg.iterations} iterations "
              f"({w.iterations_per_call} per call), seed {cfg.seed}")
    else:
        print(f"preset {cfg.preset} ({cfg.size}), actor {cfg.actor}: {p.num_envs} envs x {p.rollout_steps} steps, "
              f"{p.epochs} epochs x {p.minibatches} minibatches, {cfg.iterations} iterations, seed {cfg.seed}")
    print(f"command motions: {cmd.num_clips} clip(s), {int(cmd.lengths.sum())} frames "
          f"({_names(cmd.clip_names)}); get-up: {get.num_clips} clip(s), {int(get.lengths.sum())} frames "
          f"({_names(get.clip_names)}); recovery reset fraction {cfg.env.reset.recovery_fraction}")
    print(f"built env and networks in {build_s:.1f}s")
    if cfg.size == "full" and cfg.learner == "ppo":
        start = C.resume_source(args.resume).iteration if args.resume is not None else 0
        print(plan(cfg, trainer, start), flush=True)
    if args.dry_run:
        from stablemimic_jax.learning import networks as N
        print(N.summary(trainer.init_params()))
        print(trainer.env.layout.describe())
        print(json.dumps(Cfg.config_to_dict(cfg)["ppo"], indent=None))
        return 0

    if args.out is not None:
        out = args.out
    elif args.resume is not None:
        out = C.run_folder_of(args.resume)
    else:
        tag = cfg.preset + ("-smoke" if cfg.size == "smoke" else "")
        out = Path("runs") / f"{tag}-{time.strftime('%Y%m%d-%H%M%S')}"
    try:
        _check_out(out)
    except OSError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"run folder: {out}", flush=True)
    try:
        T.train(cfg, out, resume=args.resume, trainer=trainer, tensorboard=not args.no_tensorboard,
                max_minutes=args.max_minutes, artifact_minutes=args.artifact_minutes or None)
    except Interrupted as e:
        return e.exit_code
    except TrainingError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except (ValueError, MotionFormatError, FileNotFoundError) as e:  # ResumeError, CheckpointError, ...
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # a signal outside the loop's handlers (e.g. during the init compile)
        print("interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
