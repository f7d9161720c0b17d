"""The compact resume artifact of a training run: manifest + npz parts, without the env states.

**The resume artifact** ``<run>/artifact/``: everything except the env states (params,
optimizer state, normalizer, sampler table, lr, iteration, env steps, rng) plus the config,
~27 MB for the paper's networks whatever the env count. Files:

  ``manifest.json``  format/version, iteration, env_steps, time, run_id, the config (as ``config.json``
                     of a run), ``leaves``: one record per array leaf ``{path, shape, dtype,
                     chunks: [{part, key, start, stop}]}`` (``path`` as in the checkpoint
                     sidecar's ``leaf_paths``, e.g. ``.params['actor']['gate']...``; ``start``/
                     ``stop`` index the flattened leaf, a leaf larger than one part is split),
                     and ``parts``: ``{file, bytes, sha256}`` of every part;
  ``part_000.npz`` ...  plain uncompressed ``np.savez`` files, each at most ``PART_LIMIT``
                     (16 MiB), filled in leaf order.

Written into ``<run>/.artifact.tmp-*`` (parts first, manifest last, fsynced), then swapped in:
the old ``artifact/`` is renamed away, the new one renamed to ``artifact/``, the old one deleted.
A crash inside the swap leaves a complete ``.artifact.*`` folder that ``find_artifact`` picks up.
Reading checks every part's size and sha256 against the manifest.

On load the env states are re-reset: ``trainer.init(seed=s).env_state``, the same vmapped reset
a fresh run starts with, with ``s`` drawn from ``fold_in(rng, ARTIFACT_RESET_SALT)`` of the
stored rng (the stored rng itself is kept, so the rollout keys after a resume are those of a
resume from the full checkpoint). Everything else is restored exactly; the next update differs
from the full checkpoint's only through those fresh episodes. (With the assist curriculum on, the
envs' assist levels are kept and put back: ``ASSIST_LEAF``.)

Like a checkpoint (:mod:`stablemimic_jax.runs.checkpoint`; the errors, atomic writes and finiteness
check of `runs.files` are shared), it is never written with a non-finite params / optimizer / normalizer / sampler
value (``NonFiniteStateError``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import secrets
import shutil
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from stablemimic_jax.learning.state import env_steps_of, strong_types
from stablemimic_jax.runs.files import (
    CheckpointError,
    StructureError,
    atomic_write_text,
    check_finite,
    deployable_from_lookup,
    short_reason,
)
from stablemimic_jax.config import config_from_dict, config_to_dict

ARTIFACT_DIR = "artifact"
MANIFEST = "manifest.json"
ARTIFACT_FORMAT = "stablemimic-jax resume artifact"
ARTIFACT_VERSION = 1
PART_LIMIT = 16 * 2**20          # bytes per part file
ARTIFACT_RESET_SALT = 0x5E5E7     # fold_in salt of the env re-reset seed
_PART_SLACK = 64 * 1024           # zip directory + end record of one npz
_ENTRY_SLACK = 1024               # .npy header + zip entry headers of one array
# Fields of the TrainingState left out of the artifact (re-created on load): the env states and
# the world-model learner's replay buffer (a resume re-collects it; ~GBs at 4096 envs).
ARTIFACT_SKIP = ("env_state", "buffer")
# The one env-state leaf an artifact keeps, and only with the assist curriculum on
# (``env.regime.assist_weight`` > 0): each env's level (`G1Env._assist_level`), which a re-reset
# would put back to 1. Restored into the re-reset env states when the env count matches.
ASSIST_LEAF = ".env_state.assist"


# ====================================================================== file helpers
def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# ====================================================================== write / read
def find_artifact(path: str | os.PathLike) -> Path | None:
    """The artifact folder of ``path`` (the artifact itself, or a folder holding ``artifact/``), or
    None. A folder left by a crash inside the swap (``.artifact.*`` with a manifest) counts when
    ``artifact/`` itself is missing (the newest by iteration)."""
    p = Path(path)
    if (p / MANIFEST).is_file():
        return p
    if (p / ARTIFACT_DIR / MANIFEST).is_file():
        return p / ARTIFACT_DIR
    if p.is_dir() and not (p / ARTIFACT_DIR).exists():
        left = []
        for d in p.glob(".artifact.*"):
            try:
                left.append((int(json.loads((d / MANIFEST).read_text())["iteration"]), d))
            except (OSError, ValueError, KeyError, TypeError):
                continue
        if left:
            return max(left)[1]
    return None


def _state_without_env(ts):
    return ts.replace(**{k: None for k in ARTIFACT_SKIP if hasattr(ts, k)})


def _dtype_name(dt) -> str:
    return np.dtype(dt).str if np.dtype(dt).kind != "V" else str(dt)


def save_artifact(run_dir: str | os.PathLike, ts, cfg, part_limit: int | None = None,
                  run_id: str | None = None) -> Path:
    """Write ``<run>/artifact/`` (see the module docstring; ``run_id``: the run's id,
    ``checkpoint.new_run_id``, recorded in the manifest); returns its path. The previous
    artifact stays in place until the new one is complete. Non-finite state: NonFiniteStateError."""
    part_limit = part_limit or PART_LIMIT
    run = Path(run_dir).resolve()
    final = run / ARTIFACT_DIR
    check_finite(ts, str(final))
    run.mkdir(parents=True, exist_ok=True)
    state = _state_without_env(ts)
    flat = jax.tree_util.tree_flatten_with_path(state)[0]
    host = [(jax.tree_util.keystr(kp), np.asarray(jax.device_get(x))) for kp, x in flat]
    if cfg.env.regime.assist_weight > 0.0 and getattr(ts, "env_state", None) is not None:
        host.append((ASSIST_LEAF, np.asarray(jax.device_get(ts.env_state.assist))))

    # pack leaves into parts (leaf order), splitting a leaf larger than what is left of a part
    budget = part_limit - _PART_SLACK
    parts: list[dict[str, np.ndarray]] = [{}]
    used = [0]
    records = []
    for i, (path, arr) in enumerate(host):
        if arr.dtype.kind not in "biuf":
            raise TypeError(f"artifact: leaf {path} has dtype {arr.dtype}, expected a plain number type")
        flat_arr = arr.reshape(-1)
        item = flat_arr.dtype.itemsize
        chunks, start = [], 0
        while True:
            room = (budget - used[-1] - _ENTRY_SLACK) // item
            if room <= 0 and parts[-1]:
                parts.append({})
                used.append(0)
                continue
            if room <= 0:
                raise ValueError(f"artifact: part limit {part_limit} bytes is too small")
            stop = min(flat_arr.size, start + room)
            key = f"a{i:05d}_{len(chunks)}"
            parts[-1][key] = flat_arr[start:stop]
            used[-1] += (stop - start) * item + _ENTRY_SLACK
            chunks.append(dict(part=len(parts) - 1, key=key, start=start, stop=stop))
            start = stop
            if start >= flat_arr.size:
                break
        records.append(dict(path=path, shape=list(arr.shape), dtype=_dtype_name(arr.dtype), chunks=chunks))

    tmp = run / f".artifact.tmp-{os.getpid()}-{secrets.token_hex(4)}"
    tmp.mkdir()
    try:
        part_meta = []
        for k, arrays in enumerate(parts):
            name = f"part_{k:03d}.npz"
            with open(tmp / name, "xb") as f:
                np.savez(f, **arrays)
                f.flush()
                os.fsync(f.fileno())
            size = (tmp / name).stat().st_size
            if size > part_limit:
                raise RuntimeError(f"artifact: {name} is {size} bytes, over the {part_limit}-byte part limit")
            part_meta.append(dict(file=name, bytes=size, sha256=sha256_file(tmp / name)))
        manifest = dict(
            format=ARTIFACT_FORMAT, version=ARTIFACT_VERSION,
            iteration=int(jax.device_get(ts.iteration)), env_steps=env_steps_of(ts), time=time.time(),
            run_id=run_id, omitted=[k for k in ARTIFACT_SKIP if hasattr(ts, k)],
            env_reset=("env states are not stored: on load they are re-reset with trainer.init(seed=s).env_state, "
                       f"s = randint(fold_in(rng, {ARTIFACT_RESET_SALT:#x}), 0, 2**31 - 1)"),
            part_limit=part_limit, config=config_to_dict(cfg), leaves=records, parts=part_meta)
        atomic_write_text(tmp / MANIFEST, json.dumps(manifest, indent=1))
        _fsync_dir(tmp)
        old = None
        if final.exists():
            old = run / f".artifact.old-{os.getpid()}-{secrets.token_hex(4)}"
            os.rename(final, old)
        os.rename(tmp, final)
        _fsync_dir(run)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return final


def read_manifest(path: str | os.PathLike) -> tuple[Path, dict]:
    """``(artifact folder, manifest)``; CheckpointError naming the file when it is not one."""
    art = find_artifact(path)
    if art is None:
        raise FileNotFoundError(f"{path}: no resume artifact (expected {MANIFEST} or {ARTIFACT_DIR}/{MANIFEST})")
    mf = art / MANIFEST
    try:
        manifest = json.loads(mf.read_text())
    except (OSError, ValueError) as e:
        raise CheckpointError(f"{mf}: unreadable manifest ({short_reason(e)})") from None
    if manifest.get("format") != ARTIFACT_FORMAT or manifest.get("version") != ARTIFACT_VERSION:
        raise CheckpointError(f"{mf}: not a version-{ARTIFACT_VERSION} {ARTIFACT_FORMAT} "
                              f"(format {manifest.get('format')!r}, version {manifest.get('version')!r})")
    for key in ("iteration", "config", "leaves", "parts"):
        if key not in manifest:
            raise CheckpointError(f"{mf}: no {key!r} entry")
    return art, manifest


def artifact_config(path: str | os.PathLike):
    return config_from_dict(read_manifest(path)[1]["config"])


def read_artifact(path: str | os.PathLike, only: tuple[str, ...] | None = None) -> tuple[dict, dict[str, np.ndarray]]:
    """``(manifest, {leaf path: array})`` with every part's size and sha256 checked; ``only``
    keeps leaves whose path starts with one of these prefixes (e.g. ``(".params",)``)."""
    art, manifest = read_manifest(path)
    parts = manifest["parts"]
    for pm in parts:
        f = art / pm["file"]
        if not f.is_file():
            raise CheckpointError(f"{f}: missing part of the artifact")
        if f.stat().st_size != pm["bytes"]:
            raise CheckpointError(f"{f}: {f.stat().st_size} bytes, the manifest says {pm['bytes']} "
                                  "(truncated or replaced)")
        if sha256_file(f) != pm["sha256"]:
            raise CheckpointError(f"{f}: sha256 differs from the manifest (damaged file)")
    loaded: dict[int, Any] = {}
    out = {}
    try:
        for rec in manifest["leaves"]:
            if only is not None and not rec["path"].startswith(only):
                continue
            pieces = []
            for ch in rec["chunks"]:
                if ch["part"] not in loaded:
                    loaded[ch["part"]] = np.load(art / parts[ch["part"]]["file"], allow_pickle=False)
                pieces.append(loaded[ch["part"]][ch["key"]])
            flat = np.concatenate(pieces) if len(pieces) > 1 else pieces[0]
            size = int(np.prod(rec["shape"], dtype=np.int64))
            if flat.size != size or flat.dtype != np.dtype(rec["dtype"]):
                raise CheckpointError(f"{art / MANIFEST}: leaf {rec['path']} has {flat.size} {flat.dtype} values, "
                                      f"expected shape {tuple(rec['shape'])} {rec['dtype']}")
            out[rec["path"]] = flat.reshape(rec["shape"])
    except (KeyError, OSError, ValueError) as e:
        if isinstance(e, CheckpointError):
            raise
        raise CheckpointError(f"{art}: cannot read the artifact ({short_reason(e)})") from None
    finally:
        for z in loaded.values():
            z.close()
    return manifest, out


def artifact_reset_seed(rng) -> int:
    """The seed of the env re-reset of an artifact resume, drawn from the stored rng."""
    key = jax.random.fold_in(jnp.asarray(rng), ARTIFACT_RESET_SALT)
    return int(jax.random.randint(key, (), 0, 2**31 - 1))


def restore_artifact(path: str | os.PathLike, trainer):
    """A TrainingState from a resume artifact: every stored field exactly, env states re-reset
    (``trainer.init(seed=artifact_reset_seed(rng)).env_state``; compiles the init if needed)."""
    art, _ = read_manifest(path)
    _, arrays = read_artifact(art)
    assist = arrays.pop(ASSIST_LEAF, None)
    target = _state_without_env(trainer.abstract_state())
    flat, treedef = jax.tree_util.tree_flatten_with_path(target)
    want = [jax.tree_util.keystr(kp) for kp, _ in flat]
    if sorted(want) != sorted(arrays):
        diff = sorted(set(want) ^ set(arrays))[:5]
        raise StructureError(f"{art}: artifact structure differs from this trainer's TrainingState (e.g. {diff})")
    leaves = []
    for (kp, x), name in zip(flat, want):
        a = arrays[name]
        if tuple(a.shape) != tuple(x.shape) or a.dtype != np.dtype(x.dtype):
            raise StructureError(f"{art}: leaf {name} is {tuple(a.shape)} {a.dtype}, this trainer expects "
                                 f"{tuple(x.shape)} {np.dtype(x.dtype)} (another config?)")
        leaves.append(jnp.asarray(a))
    stored = jax.tree.unflatten(treedef, leaves)
    fresh = trainer.init(seed=artifact_reset_seed(stored.rng), warmup=False)  # statistics are restored
    ts = fresh.replace(**{f.name: getattr(stored, f.name) for f in dataclasses.fields(stored)
                          if f.name not in ARTIFACT_SKIP})
    if assist is not None and tuple(assist.shape) == tuple(ts.env_state.assist.shape):
        ts = ts.replace(env_state=ts.env_state.replace(assist=jnp.asarray(assist, ts.env_state.assist.dtype)))
    return strong_types(ts)


def deployable_from_artifact(art: Path, actor: str = "ema"):
    """``(actor kind, params, normalizer params, gate tau)`` of an artifact folder (see
    ``checkpoint.load_checkpoint_params``)."""
    _, arrays = read_artifact(art, only=(".params", ".normalizer") + ((".actor",) if actor == "online" else ()))
    return deployable_from_lookup(artifact_config(art), arrays.get, art, actor)
