"""Checkpoints of a training run, their healing, and what a run path points at.

Two on-disk forms of a ``TrainingState`` (``stablemimic_jax.learning.ppo``):

* **checkpoints** ``<run>/checkpoints/ckpt_<iteration>/`` (orbax, its own tmp dir + rename) with a
  JSON sidecar ``ckpt_<iteration>.json`` written atomically after the orbax directory is final. A
  checkpoint counts as complete only when both exist, so a process killed mid-save leaves the
  previous one as the latest. It holds everything, env states included (~360 MB at 4096 envs), so
  a resume from it continues bit-exactly.

* **the resume artifact** ``<run>/artifact/`` (manifest + npz parts, everything except the env
  states): :mod:`stablemimic_jax.runs.artifact`, which builds on ``runs.files`` (errors, file helpers,
  finiteness check).

Neither form is ever written with a non-finite params / optimizer / normalizer / sampler value
(``NonFiniteStateError``). Restoring a run folder's checkpoint heals: a complete checkpoint that
fails to read (truncated or damaged file) is reported in one ``warning:`` line on stderr and the
previous complete one is used.

The entry points that take either form, ``load_checkpoint_params`` (the deployable params, used
by export and evaluation) and ``resume_source`` / ``resume_config`` / ``run_folder_of`` (what
``--resume PATH`` continues from), live here. What both forms share (errors, atomic writes, the
finiteness check, the deployable part by leaf path) is :mod:`stablemimic_jax.runs.files`, so
``artifact`` does not import this module.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import re
import secrets
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from stablemimic_jax.config import config_from_dict, config_to_dict
from stablemimic_jax.learning.state import STEP_BASE, all_finite, env_steps_of, strong_types  # noqa: F401  (re-exported)
from stablemimic_jax.runs.files import (  # noqa: F401  (re-exported: the errors and helpers both saved forms share)
    FINITE_FIELDS, CheckpointError, NonFiniteStateError, StructureError, atomic_write_text, check_finite,
    deployable_from_lookup, nonfinite_fields, short_reason)

CKPT_RE = re.compile(r"^ckpt_(\d+)$")



def _warn(msg: str) -> None:
    print(f"warning: {msg}", file=sys.stderr, flush=True)


# ====================================================================== orbax, with its event loops closed properly
def _run_sync_draining(coro):
    """orbax's ``asyncio_utils._run_sync_via_new_loop`` (a fresh event loop per save / restore),
    except that the loop is closed only once its tasks are done. orbax closes the loop as soon as
    the first read fails, leaving every other read's task pending in a closed loop; those then
    die one by one at garbage collection, each with a page of traceback ("Exception ignored in:
    <coroutine ...>", "Event loop is closed", GeneratorExit): thousands of lines for one damaged
    checkpoint. Here the other reads finish (or fail, their errors collected) first, then the
    loop's async generators are shut down and the loop is closed; the first error is raised."""
    import asyncio

    loop = asyncio.new_event_loop()
    try:
        asyncio.set_event_loop(loop)
        return loop.run_until_complete(coro)
    finally:
        try:
            pending = [t for t in asyncio.all_tasks(loop) if not t.done()]
            if pending:
                _, late = loop.run_until_complete(asyncio.wait(pending, timeout=120.0))
                for t in late:  # a read that hangs: cancel it rather than hang here
                    t.cancel()
                if late:
                    loop.run_until_complete(asyncio.gather(*late, return_exceptions=True))
                for t in pending:  # retrieved: no "Task exception was never retrieved"
                    if not t.cancelled():
                        t.exception()
            loop.run_until_complete(loop.shutdown_asyncgens())
        finally:
            asyncio.set_event_loop(None)
            loop.close()


def _orbax():
    """``orbax.checkpoint``, its fresh-loop runner replaced by ``_run_sync_draining`` (once)."""
    import orbax.checkpoint as ocp
    from orbax.checkpoint._src import asyncio_utils

    if getattr(asyncio_utils, "_run_sync_via_new_loop", None) is not _run_sync_draining:
        asyncio_utils._run_sync_via_new_loop = _run_sync_draining
    return ocp


# ====================================================================== small file helpers
def leaf_paths(tree) -> list[str]:
    return [jax.tree_util.keystr(path) for path, _ in jax.tree_util.tree_flatten_with_path(tree)[0]]


def _nonempty(leaves) -> dict[str, Any]:
    """orbax cannot store zero-size arrays (mjx.Data has some): they are rebuilt on restore."""
    return {f"leaf_{i:05d}": x for i, x in enumerate(leaves) if int(np.prod(x.shape)) > 0}


# ====================================================================== checkpoints
def new_run_id() -> str:
    """A fresh run's id (UTC start time + random hex), recorded in ``config.json``, every
    checkpoint sidecar and the artifact manifest; a resume keeps it."""
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()) + "-" + secrets.token_hex(4)


def save_checkpoint(run_dir: str | os.PathLike, ts, cfg, keep: int = 0, run_id: str | None = None) -> Path:
    """``<run>/checkpoints/ckpt_<it>`` (orbax, tmp dir + rename) then its JSON sidecar (atomic).

    The orbax item is ``{"leaf_<i>": array}`` over the flattened TrainingState (zero-size leaves
    left out); the sidecar holds iteration, env steps, config and the leaf paths (checked on
    restore, so a structure change gives a clear error instead of a silent mix-up) and ``run_id``
    (``new_run_id``; None for none). ``keep`` > 0
    then deletes all but the newest ``keep`` complete checkpoints. A state with a non-finite
    value raises ``NonFiniteStateError`` before anything is written."""
    ocp = _orbax()

    it = int(jax.device_get(ts.iteration))
    root = Path(run_dir).resolve() / "checkpoints"
    path = root / f"ckpt_{it:08d}"
    check_finite(ts, str(path))
    root.mkdir(parents=True, exist_ok=True)
    sidecar = path.with_suffix(".json")
    sidecar.unlink(missing_ok=True)  # re-saving an iteration: never "complete" while rewritten
    ckptr = ocp.StandardCheckpointer()
    ckptr.save(path, _nonempty(jax.tree.leaves(ts)), force=True)
    ckptr.wait_until_finished()
    ckptr.close()
    meta = dict(iteration=it, env_steps=env_steps_of(ts), time=time.time(), run_id=run_id,
                config=config_to_dict(cfg), leaf_paths=leaf_paths(ts))
    atomic_write_text(sidecar, json.dumps(meta, indent=1))
    if keep > 0:
        for old in complete_checkpoints(root)[:-keep]:
            old.with_suffix(".json").unlink()  # sidecar first: a half-deleted one is never "complete"
            shutil.rmtree(old, ignore_errors=True)
    return path


def complete_checkpoints(path: str | os.PathLike) -> list[Path]:
    """Complete checkpoints (directory + JSON sidecar) under a run folder or its checkpoints/
    folder, by iteration. orbax tmp dirs and checkpoints without a sidecar are ignored."""
    root = Path(path)
    if (root / "checkpoints").is_dir():
        root = root / "checkpoints"
    found = []
    if root.is_dir():
        for d in root.iterdir():
            mt = CKPT_RE.match(d.name)
            if mt and d.is_dir() and d.with_suffix(".json").is_file():
                found.append((int(mt.group(1)), d))
    return [d for _, d in sorted(found)]


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """A checkpoint dir itself, or the latest complete checkpoint of a run folder."""
    p = Path(path)
    if CKPT_RE.match(p.name) and p.is_dir():
        if not p.with_suffix(".json").is_file():
            raise FileNotFoundError(f"{p}: incomplete checkpoint (no {p.name}.json sidecar)")
        return p
    ckpts = complete_checkpoints(p)
    if not ckpts:
        raise FileNotFoundError(f"{p}: no complete checkpoint found (expected checkpoints/ckpt_<iteration>/ "
                                "with its .json sidecar)")
    return ckpts[-1]


def _candidates(path: str | os.PathLike) -> list[Path]:
    """Checkpoints to try, newest first: an explicit checkpoint dir alone, else every complete
    checkpoint of the run folder (the healing fallback)."""
    p = Path(path)
    if CKPT_RE.match(p.name) and p.is_dir():
        return [resolve_checkpoint(p)]
    ckpts = complete_checkpoints(p)
    if not ckpts:
        resolve_checkpoint(p)  # raises the "no complete checkpoint" error
    return ckpts[::-1]


def _sidecar(ck: Path) -> dict:
    try:
        return json.loads(ck.with_suffix(".json").read_text())
    except (OSError, ValueError) as e:
        raise CheckpointError(f"{ck.with_suffix('.json')}: unreadable sidecar ({short_reason(e)})") from None


def _heal(path: str | os.PathLike, load: Callable[[Path], Any], warn: Callable[[str], None] = _warn):
    """``(checkpoint, load(checkpoint))`` for the newest candidate that loads; a failing one is
    reported in one line and the previous complete one is tried. ``StructureError`` (a state
    layout of another trainer version) is not corruption and is raised at once."""
    cands = _candidates(path)
    first_err = None
    for k, ck in enumerate(cands):
        try:
            return ck, load(ck.resolve())
        except StructureError:
            raise
        except Exception as e:  # noqa: BLE001 - any read failure of one checkpoint
            reason = short_reason(e)
            if k + 1 < len(cands):
                warn(f"{ck}: cannot restore ({reason}); using {cands[k + 1]}")
                first_err = first_err or (ck, reason)
            else:
                if first_err is None:
                    raise CheckpointError(f"{ck}: cannot restore ({reason})") from e
                raise CheckpointError(f"{first_err[0]}: cannot restore ({first_err[1]}), nor can any older "
                                      f"checkpoint (the oldest, {ck}: {reason})") from e
    raise AssertionError("unreachable")


def checkpoint_config(path: str | os.PathLike):
    ck = resolve_checkpoint(path)
    return config_from_dict(_sidecar(ck)["config"])


def checkpoint_iteration(path: str | os.PathLike) -> int:
    return int(_sidecar(resolve_checkpoint(path))["iteration"])


def _restore_one(ck: Path, target):
    ocp = _orbax()

    saved_paths = _sidecar(ck).get("leaf_paths")
    paths = leaf_paths(target)
    if saved_paths is not None and saved_paths != paths:
        diff = sorted(set(saved_paths) ^ set(paths))[:5]
        raise StructureError(f"{ck}: checkpoint structure differs from this trainer's TrainingState "
                             f"(e.g. {diff})")
    leaves, treedef = jax.tree.flatten(target)
    sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    abstract = {k: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)
                for k, x in _nonempty(leaves).items()}
    ckptr = ocp.StandardCheckpointer()
    try:
        restored = ckptr.restore(ck, abstract)
    finally:
        ckptr.close()
    out = [restored.get(f"leaf_{i:05d}", None) for i in range(len(leaves))]
    out = [jnp.zeros(x.shape, x.dtype) if o is None else o for o, x in zip(out, leaves)]
    return strong_types(jax.tree.unflatten(treedef, out))


def restore_latest(path: str | os.PathLike, target, warn: Callable[[str], None] = _warn):
    """``(checkpoint used, TrainingState)``: the newest complete checkpoint of a run folder that
    restores (see ``_heal``), or exactly the given checkpoint dir."""
    return _heal(path, lambda ck: _restore_one(ck, target), warn)


def restore_checkpoint(path: str | os.PathLike, target):
    """Restore into the structure of ``target`` (arrays or ShapeDtypeStructs); a run folder's
    unreadable newest checkpoint falls back to the previous complete one (one warning line)."""
    return restore_latest(path, target)[1]


def _deployable_from_checkpoint(ck: Path, actor: str = "ema"):
    ocp = _orbax()

    meta = _sidecar(ck)
    cfg = config_from_dict(meta["config"])
    saved = {p: i for i, p in enumerate(meta["leaf_paths"])}
    ckptr = ocp.StandardCheckpointer()
    try:
        arrays = ckptr.restore(ck)  # the flat {"leaf_<i>": array} item
    finally:
        ckptr.close()
    def lookup(key):
        if key not in saved:
            raise StructureError(f"{ck}: checkpoint has no {key} (saved by another version of the trainer?)")
        return arrays.get(f"leaf_{saved[key]:05d}")

    return deployable_from_lookup(cfg, lookup, ck, actor)


def load_checkpoint_params(path: str | os.PathLike, actor: str = "ema"):
    """The deployable part of a run, without building the env: ``(actor kind, params,
    normalizer params, gate tau)``. ``path``: a checkpoint dir, a run folder (its newest readable
    checkpoint, healing as ``restore_checkpoint``), or a resume artifact / a folder holding one
    (used when there is no ``checkpoints/``). Used by export and evaluation. ``actor``: "ema" (the
    deployed one) or "online" (a ``--learner wm`` run's online actor; ``files.deployable_from_lookup``)."""
    from stablemimic_jax.runs import artifact as A
    from stablemimic_jax.runs.files import check_actor

    check_actor(actor)  # here, before _heal, which would take a bad name for a corrupt checkpoint
    p = Path(path)
    if not (CKPT_RE.match(p.name) and p.is_dir()) and not complete_checkpoints(p):
        art = A.find_artifact(p)
        if art is not None:
            return A.deployable_from_artifact(art, actor)
    return _heal(p, functools.partial(_deployable_from_checkpoint, actor=actor))[1]


# ====================================================================== what --resume points at
@dataclasses.dataclass(frozen=True)
class ResumeSource:
    kind: str          # "checkpoint" or "artifact"
    path: Path         # the run folder / checkpoint dir, or the artifact folder
    iteration: int     # as recorded (the newest checkpoint's sidecar / the manifest)


def resume_source(path: str | os.PathLike) -> ResumeSource:
    """What ``--resume PATH`` continues from: a checkpoint dir, a run folder with complete
    checkpoints, else an artifact folder or a folder holding ``artifact/`` (e.g. a shipped policy
    folder without ``checkpoints/``). FileNotFoundError when it is none of these."""
    from stablemimic_jax.runs import artifact as A

    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: not found (expected a run folder, a checkpoint or a resume artifact)")
    if (CKPT_RE.match(p.name) and p.is_dir()) or complete_checkpoints(p):
        ck = resolve_checkpoint(p)
        try:
            it = int(_sidecar(ck)["iteration"])
        except (CheckpointError, KeyError, TypeError, ValueError):
            it = int(CKPT_RE.match(ck.name).group(1))
        return ResumeSource("checkpoint", p, it)
    art = A.find_artifact(p)
    if art is not None:
        return ResumeSource("artifact", art, int(A.read_manifest(art)[1]["iteration"]))
    raise FileNotFoundError(f"{p}: no complete checkpoint found (expected checkpoints/ckpt_<iteration>/ with its "
                            f".json sidecar) and no resume artifact ({A.ARTIFACT_DIR}/{A.MANIFEST})")


def checkpoint_run_id(ck: str | os.PathLike) -> str | None:
    """The run id in a checkpoint's sidecar (None: written before run ids existed)."""
    try:
        return _sidecar(Path(ck)).get("run_id")
    except CheckpointError:
        return None


def source_run_id(src: ResumeSource) -> str | None:
    """The run id of what a resume continues from: the newest checkpoint's sidecar or the
    artifact manifest (None: written before run ids existed)."""
    from stablemimic_jax.runs import artifact as A

    if src.kind == "checkpoint":
        return checkpoint_run_id(resolve_checkpoint(src.path))
    try:
        return A.read_manifest(src.path)[1].get("run_id")
    except (CheckpointError, FileNotFoundError):
        return None


def folder_run(path: str | os.PathLike) -> tuple[list[str], set[str]]:
    """What run a folder holds: ``(files and folders of a run found there, run ids they
    record)``. The run files: ``checkpoints/`` with a complete checkpoint, ``artifact/``,
    ``config.json``, ``metrics.csv``; ids from ``config.json``, the checkpoint sidecars and the
    artifact manifest (files written before run ids existed add none)."""
    from stablemimic_jax.runs import artifact as A

    p = Path(path)
    found, ids = [], set()
    ckpts = complete_checkpoints(p) if p.is_dir() else []
    if ckpts:
        found.append(f"checkpoints up to {ckpts[-1].name}")
        ids.update(i for i in (checkpoint_run_id(ck) for ck in ckpts) if i)
    art = A.find_artifact(p) if p.is_dir() else None
    if art is not None:
        found.append(f"a resume artifact ({art.name}/)")
        try:
            ids.update(i for i in [A.read_manifest(art)[1].get("run_id")] if i)
        except (CheckpointError, FileNotFoundError):
            pass
    if (p / "config.json").is_file():
        found.append("config.json")
        try:
            rid = json.loads((p / "config.json").read_text()).get("run_id")
        except (OSError, ValueError, AttributeError):
            rid = None
        if rid:
            ids.add(rid)
    if (p / "metrics.csv").is_file() and (p / "metrics.csv").stat().st_size > 0:
        found.append("metrics.csv")
    return found, ids


def resume_config(path: str | os.PathLike):
    from stablemimic_jax.runs.artifact import artifact_config

    src = resume_source(path)
    return checkpoint_config(src.path) if src.kind == "checkpoint" else artifact_config(src.path)


def run_folder_of(path: str | os.PathLike) -> Path:
    """The run folder a resume of ``path`` writes into by default: the folder above
    ``checkpoints/ckpt_<it>`` or above an ``artifact/``, else ``path`` itself."""
    from stablemimic_jax.runs.artifact import MANIFEST

    r = Path(path).resolve()
    if CKPT_RE.match(r.name):
        return r.parent.parent
    if (r / MANIFEST).is_file():
        return r.parent
    return r
