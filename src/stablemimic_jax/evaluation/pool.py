"""The evaluation's process pool: tracking clips and recovery trials of one policy run on
spawned worker processes, each with its own :class:`evaluation.Runner` (:func:`run_tasks`)."""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from stablemimic_jax.evaluation.policy import load_policy, policy_layout
from stablemimic_jax.evaluation.protocol import Reference, read_references, save_references
from stablemimic_jax.evaluation.runner import Runner, mujoco_log_to

_WORKER: dict[str, Any] = {}


def _worker_init(policy_spec: str, refs_path: str, log_dir: str | None = None) -> None:
    """One worker: MuJoCo's log into ``log_dir`` (:func:`mujoco_log_to`, entered for the
    process's lifetime), the policy, and a runner building the policy's history length."""
    if log_dir is not None:
        stack = contextlib.ExitStack()
        stack.enter_context(mujoco_log_to(log_dir))
        _WORKER["log"] = stack  # kept open until the worker exits
    policy = load_policy(policy_spec)
    _WORKER["runner"] = Runner(policy, read_references(refs_path), layout=policy_layout(policy))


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
