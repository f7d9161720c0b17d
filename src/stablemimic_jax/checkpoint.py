"""Checkpoints and the compact resume artifact of a training run.

Two on-disk forms of a ``TrainingState`` (``stablemimic_jax.trainer``):

* **checkpoints** ``<run>/checkpoints/ckpt_<iteration>/`` (orbax, its own tmp dir + rename) with a
  JSON sidecar ``ckpt_<iteration>.json`` written atomically after the orbax directory is final. A
  checkpoint counts as complete only when both exist, so a process killed mid-save leaves the
  previous one as the latest. It holds everything, env states included (~360 MB at 4096 envs), so
  a resume from it continues bit-exactly.

* **the resume artifact** ``<run>/artifact/``: everything except the env states (params,
  optimizer state, normalizer, sampler table, lr, iteration, env steps, rng) plus the config,
  ~27 MB for the paper's networks whatever the env count. Files:

    ``manifest.json``  format/version, iteration, env_steps, time, the config (as ``config.json``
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
  from the full checkpoint's only through those fresh episodes.

Neither form is ever written with a non-finite params / optimizer / normalizer / sampler value
(``NonFiniteStateError``). Restoring a run folder's checkpoint heals: a complete checkpoint that
fails to read (truncated or damaged file) is reported in one ``warning:`` line on stderr and the
previous complete one is used.
"""

from __future__ import annotations

import dataclasses
import hashlib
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

CKPT_RE = re.compile(r"^ckpt_(\d+)$")
ARTIFACT_DIR = "artifact"
MANIFEST = "manifest.json"
ARTIFACT_FORMAT = "stablemimic-jax resume artifact"
ARTIFACT_VERSION = 1
PART_LIMIT = 16 * 2**20          # bytes per part file
ARTIFACT_RESET_SALT = 0x5E5E7     # fold_in salt of the env re-reset seed
_PART_SLACK = 64 * 1024           # zip directory + end record of one npz
_ENTRY_SLACK = 1024               # .npy header + zip entry headers of one array
# Fields of the TrainingState left out of the artifact (re-created on load).
ARTIFACT_SKIP = ("env_state",)
# Fields whose float leaves must be finite before anything is saved.
FINITE_FIELDS = ("params", "opt_state", "normalizer", "sampler", "lr")


class NonFiniteStateError(ValueError):
    """The training state holds NaN/Inf; it is never written."""


class CheckpointError(ValueError):
    """A checkpoint or artifact that cannot be read (the message names the file)."""


class StructureError(CheckpointError):
    """The saved leaf layout differs from this trainer's TrainingState."""


def _warn(msg: str) -> None:
    print(f"warning: {msg}", file=sys.stderr, flush=True)


def short_reason(e: BaseException, limit: int = 240) -> str:
    """One line from an exception chain: the innermost cause's first line (tensorstore errors
    carry a page-long spec after the useful part)."""
    x = e
    while x.__cause__ is not None or (x.__context__ is not None and not x.__suppress_context__):
        x = x.__cause__ or x.__context__
    text = (str(x) or type(x).__name__).strip().splitlines()[0].split(" See full TensorStore details")[0]
    text = f"{type(x).__name__}: {text}" if type(x).__name__ not in ("Exception", "ValueError") else text
    return text if len(text) <= limit else text[:limit - 3] + "..."


# ====================================================================== small file helpers
def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``path`` through a hidden tmp file + os.replace; errors name ``path`` itself."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(3)}")
    try:
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        if e.errno is None:
            raise OSError(f"cannot write {path}: {e}") from None
        raise type(e)(e.errno, f"cannot write {path}: {e.strerror or e}") from None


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


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


STEP_BASE = 1 << 30  # env_steps is stored as two int32 words (hi, lo): hi * STEP_BASE + lo


def strong_types(tree):
    """Drop weak types so that restored checkpoints match the compiled signatures exactly."""
    return jax.tree.map(lambda x: x.astype(x.dtype) if isinstance(x, jax.Array) else x, tree)


def env_steps_of(ts) -> int:
    """The training state's env-step counter as a Python int."""
    hi, lo = (int(v) for v in np.asarray(jax.device_get(ts.env_steps)))
    return hi * STEP_BASE + lo


def leaf_paths(tree) -> list[str]:
    return [jax.tree_util.keystr(path) for path, _ in jax.tree_util.tree_flatten_with_path(tree)[0]]


def _nonempty(leaves) -> dict[str, Any]:
    """orbax cannot store zero-size arrays (mjx.Data has some): they are rebuilt on restore."""
    return {f"leaf_{i:05d}": x for i, x in enumerate(leaves) if int(np.prod(x.shape)) > 0}


# ====================================================================== finiteness
def all_finite(tree) -> jax.Array:
    """() bool: every floating leaf of ``tree`` is finite (traceable: the trainer's in-jit NaN
    guard uses it too)."""
    flags = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack(flags)) if flags else jnp.bool_(True)


@jax.jit
def _finite_flags(groups: dict) -> dict:
    return {k: all_finite(v) for k, v in groups.items()}


def nonfinite_fields(ts) -> list[str]:
    """Names of the TrainingState fields (of ``FINITE_FIELDS``) holding a NaN/Inf; one jitted
    all-finite reduction per field, one small device->host transfer."""
    groups = {k: getattr(ts, k) for k in FINITE_FIELDS if hasattr(ts, k)}
    flags = jax.device_get(_finite_flags(groups))
    return [k for k in groups if not bool(flags[k])]


def check_finite(ts, what: str) -> None:
    bad = nonfinite_fields(ts)
    if bad:
        raise NonFiniteStateError(f"{what}: the training state at iteration {int(jax.device_get(ts.iteration))} "
                                  f"has non-finite values in {', '.join(bad)}; not saved")


# ====================================================================== checkpoints
def save_checkpoint(run_dir: str | os.PathLike, ts, cfg, keep: int = 0) -> Path:
    """``<run>/checkpoints/ckpt_<it>`` (orbax, tmp dir + rename) then its JSON sidecar (atomic).

    The orbax item is ``{"leaf_<i>": array}`` over the flattened TrainingState (zero-size leaves
    left out); the sidecar holds iteration, env steps, config and the leaf paths (checked on
    restore, so a structure change gives a clear error instead of a silent mix-up). ``keep`` > 0
    then deletes all but the newest ``keep`` complete checkpoints. A state with a non-finite
    value raises ``NonFiniteStateError`` before anything is written."""
    import orbax.checkpoint as ocp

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
    meta = dict(iteration=it, env_steps=env_steps_of(ts), time=time.time(), config=config_to_dict(cfg),
                leaf_paths=leaf_paths(ts))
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
    import orbax.checkpoint as ocp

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


def _deployable_from_checkpoint(ck: Path):
    import orbax.checkpoint as ocp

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

    return _deployable(cfg, lookup, ck)


def _deployable(cfg, lookup: Callable[[str], Any], where: Path):
    """``(actor kind, params, normalizer, gate tau)`` of a config, each leaf read by its path
    (``.params['actor']...``) through ``lookup``; a missing or mis-shaped leaf: StructureError."""
    out = {}
    for field_name, tree in _deployable_shapes(cfg).items():
        flat, treedef = jax.tree_util.tree_flatten_with_path(tree)
        leaves = []
        for kp, x in flat:
            key = f".{field_name}{jax.tree_util.keystr(kp)}"
            a = lookup(key)
            if a is None or tuple(a.shape) != tuple(x.shape):
                raise StructureError(f"{where}: {key} is missing or has shape "
                                     f"{None if a is None else tuple(a.shape)}, expected {tuple(x.shape)}")
            leaves.append(jnp.asarray(a, x.dtype))
        out[field_name] = jax.tree.unflatten(treedef, leaves)
    return cfg.actor, out["params"], out["normalizer"], cfg.ppo.gate_tau


def _deployable_shapes(cfg) -> dict:
    from stablemimic_jax import networks as N
    from stablemimic_jax import obs as O

    layout = O.make_layout(history=cfg.env.history)
    nets = N.make_networks(cfg.actor, gate_tau=cfg.ppo.gate_tau, init_std=cfg.ppo.init_std, layout=layout)
    return {"params": jax.eval_shape(nets.init, jax.random.PRNGKey(0)),
            "normalizer": jax.eval_shape(lambda: N.init_normalizer_params(
                std_eps=cfg.ppo.normalizer_std_eps, layout=layout))}


def load_checkpoint_params(path: str | os.PathLike):
    """The deployable part of a run, without building the env: ``(actor kind, params,
    normalizer params, gate tau)``. ``path``: a checkpoint dir, a run folder (its newest readable
    checkpoint, healing as ``restore_checkpoint``), or a resume artifact / a folder holding one
    (used when there is no ``checkpoints/``). Used by export and evaluation."""
    p = Path(path)
    if not (CKPT_RE.match(p.name) and p.is_dir()) and not complete_checkpoints(p):
        art = find_artifact(p)
        if art is not None:
            return _deployable_from_artifact(art)
    return _heal(p, _deployable_from_checkpoint)[1]


# ====================================================================== resume artifact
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
    return ts.replace(**{k: None for k in ARTIFACT_SKIP})


def _dtype_name(dt) -> str:
    return np.dtype(dt).str if np.dtype(dt).kind != "V" else str(dt)


def save_artifact(run_dir: str | os.PathLike, ts, cfg, part_limit: int | None = None) -> Path:
    """Write ``<run>/artifact/`` (see the module docstring); returns its path. The previous
    artifact stays in place until the new one is complete. Non-finite state: NonFiniteStateError."""
    part_limit = part_limit or PART_LIMIT
    run = Path(run_dir).resolve()
    final = run / ARTIFACT_DIR
    check_finite(ts, str(final))
    run.mkdir(parents=True, exist_ok=True)
    state = _state_without_env(ts)
    flat = jax.tree_util.tree_flatten_with_path(state)[0]
    host = [(jax.tree_util.keystr(kp), np.asarray(jax.device_get(x))) for kp, x in flat]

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
            part_meta.append(dict(file=name, bytes=size, sha256=_sha256(tmp / name)))
        manifest = dict(
            format=ARTIFACT_FORMAT, version=ARTIFACT_VERSION,
            iteration=int(jax.device_get(ts.iteration)), env_steps=env_steps_of(ts), time=time.time(),
            omitted=list(ARTIFACT_SKIP),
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
        if _sha256(f) != pm["sha256"]:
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
    return strong_types(ts)


def _deployable_from_artifact(art: Path):
    _, arrays = read_artifact(art, only=(".params", ".normalizer"))
    return _deployable(artifact_config(art), arrays.get, art)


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
    art = find_artifact(p)
    if art is not None:
        return ResumeSource("artifact", art, int(read_manifest(art)[1]["iteration"]))
    raise FileNotFoundError(f"{p}: no complete checkpoint found (expected checkpoints/ckpt_<iteration>/ with its "
                            f".json sidecar) and no resume artifact ({ARTIFACT_DIR}/{MANIFEST})")


def resume_config(path: str | os.PathLike):
    src = resume_source(path)
    return checkpoint_config(src.path) if src.kind == "checkpoint" else artifact_config(src.path)


def run_folder_of(path: str | os.PathLike) -> Path:
    """The run folder a resume of ``path`` writes into by default: the folder above
    ``checkpoints/ckpt_<it>`` or above an ``artifact/``, else ``path`` itself."""
    r = Path(path).resolve()
    if CKPT_RE.match(r.name):
        return r.parent.parent
    if (r / MANIFEST).is_file():
        return r.parent
    return r
