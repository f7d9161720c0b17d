"""The host loop of a StableMimic PPO run: ``train(cfg, out_dir, resume=None)``.

The learner (state, rollout, update) is ``stablemimic_jax.learning.ppo.Trainer``, or with
``learner="wm"`` the world-model learner ``stablemimic_jax.learning.wm.WMTrainer`` (the same
interface; one host call may run ``wm.iterations_per_call`` iterations); the config
``stablemimic_jax.config``; the files ``stablemimic_jax.runs.checkpoint`` and
``stablemimic_jax.runs.artifact``; the log ``stablemimic_jax.runs.runlog``; signals and the non-finite
guard ``stablemimic_jax.runs.runctl``.

``train`` times rollout and update separately (block_until_ready), logs a plain text progress
line, TensorBoard scalars (tensorboardX) and ``metrics.csv``, and writes orbax checkpoints
``<run>/checkpoints/ckpt_<iteration>`` plus the compact resume artifact ``<run>/artifact/``
(both atomic, never with a non-finite value). It stops cleanly on SIGINT/SIGTERM (checkpoint,
then ``Interrupted``) and after ``max_nonfinite`` skipped non-finite updates in a row.

Python API:
  cfg = make_config("moe", size="smoke", overrides=["ppo.entropy_coef=0.01"])   # config.py
  train(cfg, out_dir, resume=None)  # the full loop with logging and checkpoints
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax

from stablemimic_jax.runs.artifact import find_artifact, restore_artifact, save_artifact
from stablemimic_jax.runs.checkpoint import (
    CheckpointError,
    StructureError,
    atomic_write_text,
    checkpoint_run_id,
    complete_checkpoints,
    env_steps_of,
    folder_run,
    new_run_id,
    nonfinite_fields,
    restore_latest,
    resume_source,
    run_folder_of,
    save_checkpoint,
    source_run_id,
)
from stablemimic_jax.config import TrainConfig, config_to_dict, validate_config
from stablemimic_jax.runs.runctl import (
    DIAG_PREFIX,
    GUARD_METRIC,
    Interrupted,
    NonfiniteGuard,
    StopSignals,
    TrainingError,
    nonfinite_advice,
)
from stablemimic_jax.runs.runlog import RunLogger
from stablemimic_jax.learning.common import compile_ahead
from stablemimic_jax.learning.ppo import Trainer, TrainingState
from stablemimic_jax.learning.wm import make_trainer


class ResumeError(ValueError):
    """A run folder / resume request that cannot go on as asked (CLI: ``error:``, status 2)."""


# ====================================================================== loop
def _refuse_existing_run(run_dir: Path) -> None:
    """A fresh run must not write over another run's checkpoints / artifact."""
    ckpts = complete_checkpoints(run_dir)
    art = find_artifact(run_dir)
    if ckpts or art is not None:
        what = f"checkpoints up to {ckpts[-1].name}" if ckpts else f"a resume artifact ({art})"
        raise ResumeError(f"{run_dir} already holds a run ({what}); continue it with --resume {run_dir} "
                          "or choose another --out")


def _refuse_other_run(run_dir: Path, resume, run_id: str | None) -> None:
    """A resume writes only into the resumed run's own folder, an empty folder, or a folder
    holding the same run (the same run id); never into another run's folder."""
    own = run_folder_of(resume)
    if run_dir.resolve() == own:
        return
    found, ids = folder_run(run_dir)
    if not found or (run_id is not None and ids == {run_id}):
        return
    whose = (f"run {', '.join(sorted(ids))}" if ids else "a run without a run id") + f": {', '.join(found)}"
    mine = f"run {run_id}" if run_id else "a run without a run id"
    raise ResumeError(f"--out {run_dir} holds another run ({whose}) than the resumed {resume} ({mine}); "
                      f"resume into the run's own folder (leave out --out: {own}) or into an empty --out")


def _check_horizon(cfg: TrainConfig, iteration: int, where) -> None:
    if iteration > cfg.iterations:
        raise ResumeError(f"iterations ({cfg.iterations}) is below the run's current iteration {iteration} "
                          f"({where}); ask for --iterations >= {iteration}")


def train(cfg: TrainConfig, out_dir: str | os.PathLike, resume: str | os.PathLike | None = None,
          trainer: Trainer | None = None, tensorboard: bool = True, stream=None,
          max_minutes: float | None = None, artifact_minutes: float | None = None) -> TrainingState:
    """Run (or continue from ``resume``) up to ``cfg.iterations``; returns the final state.

    ``resume``: a run folder (its newest readable complete checkpoint; an unreadable one is
    reported and the previous one used), a checkpoint dir, or a resume artifact (the folder, or a
    folder holding ``artifact/`` and no ``checkpoints/``; env states re-reset, see
    ``stablemimic_jax.runs.artifact``). ``metrics.csv`` / TensorBoard are cut back to the restored
    iteration. ``max_minutes``: stop after the iteration that passes this wall time (from the
    start of the call) with a checkpoint, so long runs go in chunks. ``artifact_minutes``: also
    write the compact resume artifact every that many minutes of wall time (besides the one with
    every checkpoint), so a machine taken back loses at most that much training.

    Every checkpoint is followed by the compact artifact ``<run>/artifact/``. Nothing non-finite
    is ever saved. Stops by exception:
      * ``Interrupted`` after SIGINT/SIGTERM (the iteration under way finishes, then a checkpoint
        and artifact are written; ``.exit_code`` 130 / 143);
      * ``TrainingError`` after ``cfg.max_nonfinite`` skipped (non-finite) updates in a row, or a
        non-finite state from an update that did not skip itself;
      * ``ResumeError`` (ValueError) before anything is written: ``cfg.iterations`` below the
        run's iteration, a fresh run into a folder that already holds one, or a resume into a
        folder holding another run (only the run's own folder, an empty one or one holding the
        same run id are written to).

    Every run has an id (``checkpoint.new_run_id``; a resume keeps it), recorded in
    ``config.json``, every checkpoint sidecar and the artifact manifest. A call ends on
    ``final_summary`` (what was done, the next commands); resuming a finished run writes nothing
    and says "nothing to do".
    """
    stream = stream or sys.stdout
    validate_config(cfg)
    trainer = trainer or make_trainer(cfg)
    with StopSignals() as stop:  # from here on (restore / init compile included)
        return _train(cfg, Path(out_dir), resume, trainer, tensorboard, stream, max_minutes, stop,
                      artifact_minutes)


@dataclasses.dataclass
class _Run:
    """What the loop's phases share: the run's files and clock, and where it stands."""

    cfg: TrainConfig
    run_dir: Path
    trainer: Trainer
    stream: Any
    t0: float
    it: int = 0                       # the state's iteration
    last_saved: Path | None = None    # the newest checkpoint written or restored
    saved_it: int | None = None       # the iteration of last_saved
    ran: int = 0                      # iterations run by this call
    artifact_t: float = 0.0           # the artifact clock: last artifact written (or the loop's start)
    run_id: str | None = None         # the run's id (checkpoint.new_run_id; a resume keeps it)
    prev_it: int = 0                  # the state's iteration before the last host call


class _Step(NamedTuple):
    """What the guard phase makes of one iteration."""

    new_it: int        # the state's iteration after the update
    row_it: int        # the iteration this update was (a skipped one may not advance the state)
    progressed: bool   # the iteration counter moved
    skipped: bool      # the update skipped itself (non-finite)
    stop_now: bool     # max_nonfinite skips in a row: the run stops after logging this row


def _train(cfg: TrainConfig, run_dir: Path, resume, trainer: Trainer, tensorboard: bool, stream,
           max_minutes: float | None, stop: StopSignals, artifact_minutes: float | None = None) -> TrainingState:
    """The loop as named phases: start (resume or init), then per iteration: iterate (timed
    rollout + update), guard (non-finite), log, stop on non-finite, save or stop; then the summary."""
    run = _Run(cfg, run_dir, trainer, stream, time.perf_counter())
    ts, todo = _start(run, resume)
    if not todo:
        return ts
    logger = RunLogger(run_dir, cfg.iterations, tensorboard=tensorboard, stream=stream, start_iteration=run.it)
    if logger.dropped_rows:
        print(f"metrics.csv: dropped {logger.dropped_rows} row(s) logged after iteration {run.it}", file=stream,
              flush=True)
    guard = NonfiniteGuard(cfg.max_nonfinite, stream)
    run.artifact_t = time.perf_counter()
    try:
        while run.it < cfg.iterations:
            _refuse_stop_before_first(run, stop)
            ts, metrics, times = _iterate(run, ts)
            step = _guard(run, ts, metrics, guard)
            host_m = None
            # a skipped iteration's row is always written (with its guard flag): no gap in metrics.csv
            if (step.progressed and (_crossed(run.it, step.new_it, cfg.log_every) or step.new_it == cfg.iterations)) or \
                    (step.skipped and (step.progressed or step.stop_now)):
                host_m = _log(run, logger, ts, metrics, times, guard, step.row_it)
            if step.stop_now:
                _stop_nonfinite(run, ts, guard, step, host_m)
            run.prev_it, run.it = run.it, step.new_it
            if _save_or_stop(run, ts, step.progressed, max_minutes, stop, artifact_minutes):
                break
    finally:
        logger.close()
    print(final_summary(run_dir, run.it, cfg.iterations, env_steps_of(ts), time.perf_counter() - run.t0,
                        logger.last.get("rollout/reward"), run.last_saved), file=stream, flush=True)
    return ts


def _start(run: _Run, resume) -> tuple[TrainingState, bool]:
    """The state to continue from (a checkpoint, else the artifact) or a fresh one, the run id,
    the config; ``(state, False)`` when the resumed run is already finished (nothing written)."""
    cfg, trainer, stream = run.cfg, run.trainer, run.stream
    if resume is not None:
        src = resume_source(resume)
        _check_horizon(cfg, src.iteration, src.path)
        run.run_id = source_run_id(src)
        _refuse_other_run(run.run_dir, resume, run.run_id)
        ts = None
        if src.kind == "checkpoint":
            try:
                run.last_saved, ts = restore_latest(src.path, trainer.abstract_state())
            except CheckpointError as e:
                art = find_artifact(run_folder_of(src.path))
                if isinstance(e, StructureError) or art is None:
                    raise
                print(f"warning: {e}; using the resume artifact {art}", file=sys.stderr, flush=True)
                src = resume_source(art)
        if ts is None:
            ts = restore_artifact(src.path, trainer)
        elif run.last_saved is not None:  # healing may have fallen back to an older checkpoint
            run.run_id = checkpoint_run_id(run.last_saved) or run.run_id
        run.run_id = run.run_id or new_run_id()  # a run saved before run ids existed gets one now
        run.it = int(jax.device_get(ts.iteration))
        _check_horizon(cfg, run.it, run.last_saved or src.path)
        how = " (env states re-reset)" if run.last_saved is None else ""
        print(f"resumed from {run.last_saved or src.path} at iteration {run.it}{how}", file=stream, flush=True)
        if run.it >= cfg.iterations:  # nothing is written
            print(f"nothing to do: the run is at iteration {run.it} of {cfg.iterations} (continue it with "
                  f"--iterations N > {run.it})", file=stream, flush=True)
            return ts, False
        compile_ahead(trainer, ts)  # the loop's programs, side by side (a fresh run's init does this itself)
    else:
        _refuse_existing_run(run.run_dir)
        run.run_id = new_run_id()
        ts = trainer.init()
        jax.block_until_ready(ts)
        run.it = 0
        print(f"init (env reset of {cfg.ppo.num_envs} envs): compile {trainer.compile_s.get('init', 0):.1f}s, "
              f"total {time.perf_counter() - run.t0:.1f}s", file=stream, flush=True)
    run.run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run.run_dir / "config.json", json.dumps({"run_id": run.run_id, **config_to_dict(cfg)}, indent=2))
    run.saved_it = run.it if run.last_saved is not None else None
    return ts, True


def _refuse_stop_before_first(run: _Run, stop: StopSignals) -> None:
    if stop.signum is not None and run.ran == 0:
        msg = (f"stopped by {signal.Signals(stop.signum).name} before the first iteration of this call: "
               f"nothing new to save")
        print(msg, file=run.stream, flush=True)
        raise Interrupted(stop.signum, run.it, None, msg)


def _crossed(before: int, after: int, every: int) -> bool:
    """A multiple of ``every`` lies in (before, after]: one host call may run several iterations."""
    return bool(every) and after // every > before // every


def steps_per_call(cfg: TrainConfig) -> int:
    """Env steps one host call of the learner collects."""
    if cfg.learner == "wm":
        return cfg.ppo.num_envs * cfg.wm.collect_steps * cfg.wm.iterations_per_call
    return cfg.ppo.num_envs * cfg.ppo.rollout_steps


def _iterate(run: _Run, ts):
    """One rollout and one update, each timed apart (first-call compile time left out); a learner
    that runs several iterations per host call (``iterations_per_call`` > 1) runs its fused
    ``train_step`` (the time is then all counted as update)."""
    trainer = run.trainer
    if getattr(trainer, "iterations_per_call", 1) > 1:
        first = trainer.train_step._exe is None
        ta = time.perf_counter()
        ts, metrics = trainer.train_step(ts)
        jax.block_until_ready(metrics)
        run.ran += 1
        t = time.perf_counter() - ta - ((trainer.train_step.waited_s or 0.0) if first else 0.0)
        if first:
            print(f"compiled train_step ({trainer.iterations_per_call} iterations per call) in "
                  f"{trainer.compile_s.get('train_step', 0):.1f}s", file=run.stream, flush=True)
        return ts, metrics, (0.0, t)
    first_roll, first_upd = trainer.rollout._exe is None, trainer.update._exe is None
    ta = time.perf_counter()
    ts, traj = trainer.rollout(ts)
    jax.block_until_ready(traj)
    tb = time.perf_counter()
    ts, metrics = trainer.update(ts, traj)
    jax.block_until_ready(metrics)
    tc = time.perf_counter()
    run.ran += 1
    comp = trainer.compile_s
    t_roll = (tb - ta) - ((trainer.rollout.waited_s or 0.0) if first_roll else 0.0)
    t_upd = (tc - tb) - ((trainer.update.waited_s or 0.0) if first_upd else 0.0)
    if first_roll or first_upd:
        waited = (trainer.rollout.waited_s or 0.0) + (trainer.update.waited_s or 0.0)
        print(f"compiled rollout in {comp.get('rollout', 0):.1f}s, update in {comp.get('update', 0):.1f}s "
              f"(side by side: their first calls waited {waited:.1f}s)", file=run.stream, flush=True)
    return ts, metrics, (t_roll, t_upd)


def _guard(run: _Run, ts, metrics, guard: NonfiniteGuard) -> _Step:
    """Non-finite: a skipped update (the update's guard) or a state that went bad (raises at
    once). Counts the skip; ``run.it`` is advanced by the loop after the row is logged."""
    it = run.it
    guard_m = {GUARD_METRIC: float(jax.device_get(metrics[GUARD_METRIC]))} if GUARD_METRIC in metrics else {}
    bad = nonfinite_fields(ts)
    if bad:
        raise TrainingError(
            f"the update of iteration {it + 1} left non-finite values in {', '.join(bad)} (it was not "
            f"skipped); nothing saved; last good checkpoint: {run.last_saved or 'none'}")
    new_it = int(jax.device_get(ts.iteration))
    row_it = max(new_it, it + 1)  # the iteration this update was (a skip may not count it)
    stop_now = guard.observe(row_it, guard_m)
    return _Step(new_it, row_it, new_it > it, NonfiniteGuard.skipped(guard_m), stop_now)


def _log(run: _Run, logger: RunLogger, ts, metrics, times, guard: NonfiniteGuard, row_it: int) -> dict:
    """The row of iteration ``row_it`` (the trainer's diag/first_step/* metrics left out); returns
    every metric on the host (the diagnostics included, for the non-finite stop's advice)."""
    cfg, (t_roll, t_upd) = run.cfg, times
    host_m = {k: float(v) for k, v in jax.device_get(metrics).items()}
    m = {k: v for k, v in host_m.items() if not k.startswith(DIAG_PREFIX)}
    m["guard/nonfinite_total"] = float(guard.total)
    m["time/rollout_s"] = t_roll
    m["time/update_s"] = t_upd
    m["time/iteration_s"] = t_roll + t_upd
    m["time/compile_s"] = sum(run.trainer.compile_s.values())
    m["perf/env_steps_per_s"] = steps_per_call(cfg) / max(t_roll + t_upd, 1e-9)
    m["perf/env_steps_per_s_per_device"] = m["perf/env_steps_per_s"] / cfg.devices
    logger.log(row_it, env_steps_of(ts), m)
    return host_m


def _stop_nonfinite(run: _Run, ts, guard: NonfiniteGuard, step: _Step, host_m: dict | None) -> None:
    """``max_nonfinite`` skipped updates in a row: save the last good (finite) state, then
    TrainingError naming the setting most likely at fault (``runctl.nonfinite_advice``)."""
    cfg, run_dir = run.cfg, run.run_dir
    if run.saved_it != step.new_it:  # the state is finite (checked by _guard); keep=0: older ones stay
        run.last_saved = save_checkpoint(run_dir, ts, cfg, keep=0, run_id=run.run_id)
        run.saved_it = step.new_it
        save_artifact(run_dir, ts, cfg, run_id=run.run_id)
    advice = nonfinite_advice(cfg, host_m or {}, run_dir)
    raise TrainingError(
        f"{guard.in_row} updates in a row were non-finite and skipped (iterations "
        f"{guard.first_in_row}-{step.row_it}; limit max_nonfinite={cfg.max_nonfinite}); "
        f"stopped. The last good state is saved as {run.last_saved} (older checkpoints kept); "
        f"{advice} (the skipped rows are in {run_dir / 'metrics.csv'})")


def _save_or_stop(run: _Run, ts, progressed: bool, max_minutes: float | None, stop: StopSignals,
                  artifact_minutes: float | None = None) -> bool:
    """Checkpoint + artifact when due, out of time or stopping (else the artifact alone when its
    clock says so); Interrupted on a signal; True when the time budget is spent (the loop ends)."""
    cfg, it, stream = run.cfg, run.it, run.stream
    out_of_time = max_minutes is not None and time.perf_counter() - run.t0 > 60.0 * max_minutes
    stopping = stop.signum is not None
    due = progressed and (_crossed(run.prev_it, it, cfg.checkpoint_every) or it == cfg.iterations)
    if (due or out_of_time or stopping) and run.saved_it != it:
        path = save_checkpoint(run.run_dir, ts, cfg, keep=cfg.keep_checkpoints, run_id=run.run_id)
        art = save_artifact(run.run_dir, ts, cfg, run_id=run.run_id)
        print(f"saved {path} (+ {art.name}/)", file=stream, flush=True)
        run.last_saved, run.saved_it = path, it
        run.artifact_t = time.perf_counter()
    elif artifact_minutes and progressed and time.perf_counter() - run.artifact_t >= 60.0 * artifact_minutes:
        tw = time.perf_counter()
        art = save_artifact(run.run_dir, ts, cfg, run_id=run.run_id)
        run.artifact_t = time.perf_counter()
        print(f"artifact at iteration {it} ({art}, every {artifact_minutes:g} min): written in "
              f"{run.artifact_t - tw:.2f}s", file=stream, flush=True)
    if stopping:
        name = signal.Signals(stop.signum).name
        print(f"stopped by {name} at iteration {it}: {run.last_saved} is the checkpoint to continue from; "
              f"continue with: python -m experiments.train --resume {run.run_dir}", file=stream, flush=True)
        raise Interrupted(stop.signum, it, run.last_saved)
    if out_of_time:
        print(f"stopping after {max_minutes} min at iteration {it}; continue with --resume {run.run_dir}",
              file=stream, flush=True)
        return True
    return False


def final_summary(run_dir: Path, iteration: int, total: int, env_steps: int, seconds: float,
                  reward: float | None, checkpoint: Path | None) -> str:
    """The lines a finished (or time-limited) call ends on: what was done, where the run is,
    and the next commands."""
    r = f"{reward:+.4f}" if reward is not None and reward == reward else "-"
    where = f"{run_dir} (latest checkpoint {checkpoint.name}, artifact/)" if checkpoint else str(run_dir)
    more = f" (continue: python -m experiments.train --resume {run_dir})" if iteration < total else ""
    return "\n".join([
        f"done: iteration {iteration} of {total}{more}, {env_steps:,} env steps, {seconds / 60:.1f} min in this "
        f"call, reward per step {r} (last logged iteration)",
        f"run: {where}",
        "next:",
        f"  python -m experiments.export {run_dir} --out {run_dir / 'policy.onnx'}",
        f"  python -m experiments.evaluate --policy {run_dir} --out {run_dir / 'eval'} --protocol all",
        f"  python -m experiments.render --policy {run_dir} --out {run_dir / 'rollout.mp4'}",
        f"  python -m experiments.train --resume {run_dir} --iterations {max(total, iteration) * 2}"])
