"""Grow one training run across short, preemptible GPU stretches: a detached chunk runner.

    python -m experiments.chunk start [--minutes M] [--artifact-minutes N] [--home DIR] [--wheels DIR]
                                      [--source PATH] [--bundle DIR] [--cache DIR] [-- TRAIN ARGS...]
    python -m experiments.chunk poll SECONDS [--snapshots] [--home DIR]
    python -m experiments.chunk snapshots DIR [--max-mb 60] [--actor ema|online|both] [--since N] [--home DIR]
    python -m experiments.chunk stop [SECONDS] [--snapshots] [--home DIR]
    python -m experiments.chunk collect DIR [--home DIR] [--log-lines N]
    python -m experiments.chunk cache DIR [--home DIR]
    python -m experiments.chunk pack DIR --source RUN [--wheels DIR] [--clips DIR] [--cache DIR]

``start`` makes a machine ready and starts one chunk of training, detached:
  1. installs the missing packages from a folder of wheels (``--wheels``, default ``.whl/`` of
     the repo; ``pip install --no-deps --no-index``) when the machine has no package index;
  2. copies the committed code (``git archive HEAD``; without git, the tracked folders) to a
     frozen folder ``<home>/code-<tag>``, so that edits cannot reach the running job (the same
     code gives the same folder, so JAX's persistent compilation cache ``<home>/jax_cache`` hits
     for a second chunk on the same machine);
  3. starts ``python -m experiments.train`` in its own process session (``setsid``), logging to
     ``<home>/train_log.txt``, with ``--max-minutes M --artifact-minutes N --compile-cache``.
     Without TRAIN ARGS it continues the newest of: the run of an earlier chunk on this machine
     (``<home>/runs/moe_lafan``, exact), ``policies/moe_lafan/`` (its artifact) and any artifact
     under ``../shared/runs/`` whose config the current code reads; with none, a fresh ``moe``
     run on the 14 LAFAN1 clips (``paths.lafan_dir()``).
``poll SECONDS`` waits while the job runs (at most SECONDS), then prints its state, the last
progress line, GPU utilisation and memory (``nvidia-smi``), the iteration and age of the newest
artifact, and the run's signals from its metrics.csv with a ``warning:`` line for each sign of a
collapse (``watch``: time to stop an arm and keep its best snapshot). Exit status 0 while it runs or after it finished well, else the job's status. With
``--snapshots`` it also exports each new artifact's EMA and online actors to
``<home>/snapshots/it<N>_<actor>/`` (``policy.onnx`` + ``policy.json``, 5 MB each: an ``evaluate
--policy`` folder) while it waits, on the CPU, so a stretch keeps every 2 minutes' policy and not
only its last artifact.
``stop [SECONDS]`` ends the chunk now, as its ``--minutes`` would (SIGTERM to the train: it finishes
the iteration, saves a checkpoint and the artifact, exits 143), then polls until it has: the way to
end an arm whose ``watch`` warns (a ``pkill -f`` in the same device command matches that command's
own shell and ends it).
``snapshots DIR`` puts the snapshot folders that fit one return (60 MiB; evenly spaced iterations
when not all do) into ``DIR/snapshots_<k>.tar`` (at most 7 files of 16 MiB); ``--since N`` only
those after iteration N (what an earlier call did not bring back).
``collect DIR`` copies what must outlast the machine into DIR: ``artifact/`` (parts + manifest),
``metrics.csv``, ``config.json``, ``train_log_tail.txt`` and ``chunk.json`` (date, GPU, minutes,
iterations from -> to; the row ``publish_policy`` adds to the policy's chunk table): at most 8
files of at most 16 MiB. ``train --resume DIR`` continues from it on any machine.
``cache DIR`` puts the chunk's compile cache (``<home>/jax_cache``, written once the first compile
ends) into ``DIR/jax_cache_<k>.tar`` (at most 7 files of 16 MiB, newest entries first), and ``pack
--cache DIR`` carries them in the next bundle, which ``start`` unpacks into its home's cache: a
fresh machine then loads the programs instead of compiling them (374-518 s of every stretch so far)
where the code, shapes, jax version and device kind are the same.
``pack DIR --source RUN`` (here, before a stretch) makes one bundle of what a bare GPU machine
needs: the wheels installed and stripped (``site.tar.xz``), the clips (``clips.tar.xz``) and the
run to continue (``<run name>/``: its artifact and config), about 54 MB with a world-model artifact,
so a stretch is one device call (``start --bundle DIR``) instead of one to stage the wheels and
clips and a second to start.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tarfile
import time
from collections.abc import Sequence
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO / "src") not in sys.path:  # the package need not be installed (a bare GPU machine)
    sys.path.insert(0, str(REPO / "src"))
RUN_NAME = "moe_lafan"
POLICY_DIR = REPO / "policies" / RUN_NAME
SHARED_RUNS = REPO.parent / "shared" / "runs"
FROZEN_ITEMS = ("pyproject.toml", "src", "experiments", "robots", "motions")
# (trimesh: mujoco.mjx builds the G1's mesh collision data with it; a machine without it fails at the env build)
NEEDED_MODULES = ("jax", "mujoco", "mujoco.mjx", "brax", "flax", "optax", "orbax.checkpoint", "tensorboardX",
                  "trimesh")
MAX_FILES, MAX_FILE_BYTES = 8, 16 * 2**20
CALL_BYTES_FOR_SNAPSHOTS = 60 * 2**20  # a return brings at most 64 MiB
STOPPED_BY_SIGTERM = 143  # experiments.train's exit status after a SIGTERM's checkpoint
TAR_END_BYTES = 10240  # a ustar's two end blocks and the padding to its 10 KiB record, at most


class ChunkError(RuntimeError):
    """A chunk verb that cannot do what was asked (CLI: one ``error:`` line, status 2)."""


def default_home() -> Path:
    return Path(os.environ.get("STABLEMIMIC_CHUNK_HOME", "/tmp/stablemimic_chunk"))


# ====================================================================== start
def ensure_packages(wheels: Path | None, python: str = sys.executable, path: Sequence[Path] = ()) -> list[str]:
    """Install the wheels of ``wheels`` (no index, no deps) when a needed module is missing;
    returns the modules that were missing. ``path``: folders put first on the probe's PYTHONPATH
    (a bundle's unpacked site)."""
    probe = "import importlib, sys\nmissing=[]\nfor m in sys.argv[1:]:\n    try: importlib.import_module(m)\n" \
            "    except Exception: missing.append(m)\nprint('MISSING:' + ' '.join(missing))"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([*map(str, path), *filter(None, [os.environ.get("PYTHONPATH")])]))
    out = subprocess.run([python, "-c", probe, *NEEDED_MODULES], capture_output=True, text=True, check=True, env=env)
    # (importing mujoco.mjx may print its own lines, e.g. about warp, to stdout)
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("MISSING:")][-1]
    missing = line.removeprefix("MISSING:").split()
    if missing:
        whls = sorted(wheels.glob("*.whl")) if wheels is not None and wheels.is_dir() else []
        if not whls:
            raise ChunkError(f"missing module(s) {', '.join(missing)} and no wheels in {wheels} to install them from")
        print(f"installing {len(whls)} wheel(s) from {wheels} (missing: {', '.join(missing)})", flush=True)
        subprocess.run([python, "-m", "pip", "install", "-q", "--no-deps", "--no-index", *map(str, whls)], check=True)
    return missing


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(REPO), *args], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def _tree_hash(root: Path) -> str:
    h = hashlib.sha256()
    for item in FROZEN_ITEMS:
        base = root / item
        files = [base] if base.is_file() else sorted(p for p in base.rglob("*") if p.is_file()
                                                      and "__pycache__" not in p.parts)
        for f in files:
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:12]


def freeze_code(home: Path) -> Path:
    """Copy the committed code to ``<home>/code-<tag>`` (once per tag) and return it."""
    head = _git("rev-parse", "--short=12", "HEAD")
    tag = head or "tree-" + _tree_hash(REPO)
    dest = home / f"code-{tag}"
    if (dest / ".frozen").is_file():
        return dest
    tmp = home / f".code-{tag}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    if head:
        archive = tmp / ".head.tar"
        subprocess.run(["git", "-C", str(REPO), "archive", "--format=tar", "-o", str(archive), "HEAD",
                        *FROZEN_ITEMS], check=True)
        with tarfile.open(archive) as t:
            t.extractall(tmp, filter="data")
        archive.unlink()
    else:
        for item in FROZEN_ITEMS:
            src = REPO / item
            if src.is_dir():
                shutil.copytree(src, tmp / item, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
            elif src.is_file():
                shutil.copy2(src, tmp / item)
    (tmp / ".frozen").write_text(json.dumps({"tag": tag, "from": str(REPO), "time": time.time()}))
    shutil.rmtree(dest, ignore_errors=True)
    tmp.rename(dest)
    return dest


def _iteration_of(path: Path) -> int:
    """The iteration a resume source stands at (-1 when unreadable)."""
    from stablemimic_jax.runs.checkpoint import resume_source
    try:
        return resume_source(path).iteration
    except (OSError, ValueError):
        return -1


def _readable_config(art: Path) -> bool:
    """Whether the current code reads an artifact's config (manifest) as a valid run config."""
    from stablemimic_jax.runs.artifact import read_manifest
    from stablemimic_jax.config import config_from_dict, validate_config
    try:
        _, manifest = read_manifest(art)
        validate_config(config_from_dict(manifest["config"]))
    except (OSError, ValueError, KeyError, TypeError) as e:
        print(f"skipping {art}: its config does not fit this code ({' '.join(str(e).split())[:200]})", flush=True)
        return False
    return True


def resume_candidates(home: Path, policy_dir: Path | None = None, shared_runs: Path | None = None
                      ) -> list[tuple[int, Path]]:
    """(iteration, path) of every source a chunk could continue, newest first: this machine's
    earlier chunk run, the policy folder's artifact (default ``POLICY_DIR``), and the artifacts
    under ``shared_runs`` (default ``SHARED_RUNS``)."""
    policy_dir = POLICY_DIR if policy_dir is None else policy_dir
    shared_runs = SHARED_RUNS if shared_runs is None else shared_runs
    from stablemimic_jax.runs.artifact import find_artifact
    found: list[tuple[int, Path]] = []
    local = home / "runs" / RUN_NAME
    local_it = _iteration_of(local) if local.is_dir() else -1
    if local_it >= 0:
        found.append((local_it, local))
    arts = []
    if find_artifact(policy_dir) is not None:
        arts.append(policy_dir)
    if shared_runs.is_dir():
        arts += [d for d in sorted(shared_runs.iterdir()) if d.is_dir() and find_artifact(d) is not None]
    for a in arts:
        if _readable_config(find_artifact(a)):
            found.append((_iteration_of(a), a))
    # newest first; on a tie this machine's own run (exact env states) wins, as it was listed first
    order = {p: i for i, (_, p) in enumerate(found)}
    return sorted(found, key=lambda ip: (-ip[0], order[ip[1]]))


def default_train_args(home: Path, source: Path | None = None) -> list[str]:
    """Continue the newest resume source, else a fresh ``moe`` run on the 14 LAFAN1 clips. The run
    folder is ``<home>/runs/moe_lafan``, or for an explicit ``source`` one named after it
    (``--source policies/wm_trk_lafan``: ``runs/wm_trk_lafan``)."""
    name = RUN_NAME
    if source is not None:
        named = source.resolve()
        name = (named.parent if named.name == "artifact" else named).name
    out = home / "runs" / name
    if source is None:
        cands = resume_candidates(home)
        source = cands[0][1] if cands else None
    if source is not None:
        source = source.resolve()
        if source == out.resolve():
            return ["--resume", str(out)]
        if out.exists():  # a stale run of an older source: keep it aside, never mix two runs
            out.rename(out.with_name(f"{name}.old-{time.strftime('%Y%m%d-%H%M%S')}"))
        return ["--resume", str(source), "--out", str(out)]
    from stablemimic_jax.paths import lafan_dir
    lafan = lafan_dir().resolve()
    dance = sorted(lafan.glob("dance*.csv"))
    getup = sorted(lafan.glob("fallAndGetUp*.csv"))
    if len(dance) != 8 or len(getup) != 6:
        raise ChunkError(f"{lafan}: expected the 8 dance and 6 get-up LAFAN1 G1 clips, found {len(dance)} and "
                         f"{len(getup)} (set STABLEMIMIC_LAFAN_DIR)")
    if out.exists():
        out.rename(out.with_name(f"{RUN_NAME}.old-{time.strftime('%Y%m%d-%H%M%S')}"))
    return ["moe", "--motions", *map(str, dance), "--getup-motions", *map(str, getup), "--out", str(out)]


PATH_OPTIONS = ("--out", "--resume", "--compile-cache")  # train's options that take one path
PATHS_OPTIONS = ("--motions", "--getup-motions")        # and those that take several


def absolute_paths(train_args: Sequence[str], cwd: Path | None = None) -> list[str]:
    """``train_args`` with the paths of train's path options made absolute against ``cwd`` (the
    caller's folder): the chunk's ``train`` runs in the frozen code folder, where a relative
    ``--resume policies/wm_moe_lafan`` would name nothing."""
    cwd = Path.cwd() if cwd is None else cwd
    out, takes = [], 0  # takes: 1 = the next token is a path, 2 = every token up to the next option
    for tok in train_args:
        if tok.startswith("-"):
            name, eq, val = tok.partition("=")
            takes = 1 if name in PATH_OPTIONS else 2 if name in PATHS_OPTIONS else 0
            if eq and takes:
                tok, takes = f"{name}={cwd / Path(val).expanduser()}", 0
            out.append(tok)
            continue
        out.append(str(cwd / Path(tok).expanduser()) if takes else tok)
        takes = 0 if takes == 1 else takes
    return out


def start(home: Path, minutes: float, artifact_minutes: float, train_args: Sequence[str],
          wheels: Path | None = None, source: Path | None = None, python: str = sys.executable,
          bundle: Path | None = None, cache: Path | None = None) -> dict:
    """``bundle`` (a ``pack`` folder): its site goes first on the train's PYTHONPATH, its clips are
    ``STABLEMIMIC_LAFAN_DIR``, and without TRAIN ARGS or ``source`` its run is the one continued.
    ``cache``: a folder of `pack_cache`'s tars (staged by an earlier call when bundle and cache
    together are over what one call carries), unpacked into ``<home>/jax_cache`` first."""
    home.mkdir(parents=True, exist_ok=True)
    job = _read_job(home, missing_ok=True)
    if job and _alive(home, job):
        raise ChunkError(f"a chunk is already running (pid {job['pid']}, log {job['log']}); poll it or wait")
    if cache is not None:
        added = restore_cache(cache_tars(cache), home)
        print(f"compile cache: {added} entries added to {home / CACHE_DIR} from {cache}", flush=True)
    site: list[Path] = []
    if bundle is not None:
        b = unpack_bundle(bundle, home)
        site = [b["site"]]
        sys.path.insert(0, str(b["site"]))  # this process reads artifacts too (mujoco-free, but the same packages)
        # default_train_args' fresh-run branch reads it here, and the train inherits it
        os.environ["STABLEMIMIC_LAFAN_DIR"] = str(b["clips"])
        if source is None:
            source = b["run"]
    ensure_packages(wheels, python, site)
    code = freeze_code(home)
    args = absolute_paths(train_args) or default_train_args(home, source)
    out_dir = Path(args[args.index("--out") + 1]) if "--out" in args else None
    if out_dir is None and "--resume" in args:
        out_dir = Path(args[args.index("--resume") + 1])
    cmd = [python, "-m", "experiments.train", *args, "--max-minutes", f"{minutes:g}",
           "--artifact-minutes", f"{artifact_minutes:g}", "--compile-cache", str(home / "jax_cache")]
    log = home / "train_log.txt"
    rc_file = home / "job.rc"
    rc_file.unlink(missing_ok=True)
    env = train_env(code, site)
    shell = f'{" ".join(_q(c) for c in cmd)}; echo $? > {_q(str(rc_file))}'
    with open(log, "ab") as f:
        f.write(f"\n=== chunk start {time.strftime('%Y-%m-%d %H:%M:%S')}: {' '.join(cmd)}\n".encode())
        f.flush()
        proc = subprocess.Popen(["sh", "-c", shell], cwd=code, env=env, stdout=f, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)
    start_it = _iteration_of(Path(args[args.index("--resume") + 1])) if "--resume" in args else 0
    job = {"pid": proc.pid, "log": str(log), "rc_file": str(rc_file), "code": str(code), "cmd": cmd,
           "run_dir": str(out_dir) if out_dir else None, "started": time.time(), "minutes": minutes,
           "start_iteration": max(start_it, 0), "device": _gpu_name(), "site": [str(x) for x in site]}
    (home / "job.json").write_text(json.dumps(job, indent=2))
    print(f"started chunk: pid {proc.pid}, code {code.name}, run {out_dir}, log {log}", flush=True)
    print("  " + " ".join(cmd), flush=True)
    return job


def train_env(code: Path, site: Sequence[Path] = ()) -> dict[str, str]:
    """The chunk's ``train`` environment: the frozen code, then a bundle's site, on PYTHONPATH."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(code / "src"), str(code), *map(str, site)]),
               PYTHONUNBUFFERED="1")
    env.setdefault("MUJOCO_GL", "disable")
    return env


def _q(s: str) -> str:
    return "'" + s.replace("'", "'\"'\"'") + "'"


# ====================================================================== poll
def _read_job(home: Path, missing_ok: bool = False) -> dict | None:
    path = home / "job.json"
    if not path.is_file():
        if missing_ok:
            return None
        raise ChunkError(f"{path}: no chunk was started here (run `python -m experiments.chunk start` first)")
    return json.loads(path.read_text())


def _rc(job: dict) -> int | None:
    try:
        return int(Path(job["rc_file"]).read_text().strip())
    except (OSError, ValueError):
        return None


def _alive(home: Path, job: dict) -> bool:
    if _rc(job) is not None:
        return False
    try:
        stat = Path(f"/proc/{job['pid']}/stat").read_text()
        return stat.rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        try:
            os.kill(job["pid"], 0)
            return True
        except OSError:
            return False


def _gpu_name() -> str | None:
    out = _smi("name")
    return out[0] if out else None


def _smi(query: str) -> list[str]:
    try:
        r = subprocess.run(["nvidia-smi", f"--query-gpu={query}", "--format=csv,noheader"], capture_output=True,
                           text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return []
    return [ln.strip() for ln in r.stdout.splitlines() if ln.strip()] if r.returncode == 0 else []


def _last_lines(path: Path, n: int) -> list[str]:
    try:
        with open(path, "rb") as f:
            f.seek(0, 2)
            size = f.tell()
            f.seek(max(0, size - 400 * n - 4096))
            return f.read().decode(errors="replace").splitlines()[-n:]
    except OSError:
        return []


def _newest_artifact(job: dict) -> tuple[int, float] | None:
    if not job.get("run_dir"):
        return None
    from stablemimic_jax.runs.artifact import find_artifact
    art = find_artifact(Path(job["run_dir"]))
    if art is None:
        return None
    man = json.loads((art / "manifest.json").read_text())
    return int(man["iteration"]), time.time() - (art / "manifest.json").stat().st_mtime


# What `watch` reads: (column, short name). The seventh stretch's lr arm gave its collapse away
# about 600 iterations ahead: its world model's loss on recovery windows rose from 0.5-1.3 to
# 3.0-4.2 (the warning from iteration 2,393), then the gate's motion weight on get-up states went
# to 0.85 and the reward below 0 (~3,000). Over B's and the b2 arm's curves it fires with their
# crashes; over the calm CPU runs (`cpu_b2-0.95`, `cpu_gate-labels`) never.
WATCH = (("rollout/reward", "reward"), ("episode/length_tracking", "tracking episode"),
         ("wm/model_loss_recovery", "model loss on recovery windows"),
         ("gate/motion_weight_target_recovery", "gate motion weight on get-up states"))
WATCH_MODEL_RATIO = 2.5   # the last window's model loss on recovery windows over its lowest window
WATCH_GATE = 0.5          # the gate's motion weight on recovery-target states


def watch(metrics: Path, window: int = 100) -> list[str]:
    """The chunk's signals from its ``metrics.csv`` (what this run wrote): medians of its first and
    last ``window`` rows per `WATCH` column, then a ``warning:`` line for each sign of a collapse
    (the last window's model loss on recovery windows `WATCH_MODEL_RATIO` x the lowest median of
    the windows before it, the gate's motion weight on get-up states above `WATCH_GATE`, the reward
    below 0 in most of the last rows). A row the train is still writing, or a cell that is not a
    finite number, is left out; no file: no lines."""
    import csv
    import statistics

    from experiments.ablation_table import points, read_rows
    try:
        rows = read_rows(metrics)
    except (OSError, ValueError, csv.Error, UnicodeDecodeError):  # no file yet, or not a metrics CSV
        return []
    rows = [r for r in rows if None not in r and None not in r.values()]  # whole rows only

    def values(rs, key):
        return [v for _, v in points(rs, key)]
    if len(rows) < 2:
        return []
    w = max(1, min(window, len(rows) // 2))
    first, last = rows[:w], rows[-w:]
    med = {}
    cells = []
    for key, name in WATCH:
        a, b = values(first, key), values(last, key)
        if a and b:
            med[key] = (statistics.median(a), statistics.median(b))
            cells.append(f"{name} {med[key][0]:.3g} -> {med[key][1]:.3g}")
    if not cells:
        return []
    lines = [f"  watch ({len(rows)} rows; medians of the first and the last {w}): " + ", ".join(cells)]
    m = med.get("wm/model_loss_recovery")
    # against its lowest window median before the last window, not the start: a resume refills
    # the buffer and the model's first windows are high anyway
    lows = [statistics.median(v) for k in range(0, len(rows) - w, w)
            if (v := values(rows[k:k + w], "wm/model_loss_recovery"))]
    if m and lows and min(lows) > 0 and m[1] >= WATCH_MODEL_RATIO * min(lows):
        lines.append(f"  warning: the model loss on recovery windows is {m[1] / min(lows):.1f}x its lowest "
                     f"({min(lows):.3g}; in the seventh stretch it came with every crash and ~600 iterations before "
                     "the lr arm's collapse)")
    g = med.get("gate/motion_weight_target_recovery")
    if g and g[1] > WATCH_GATE:
        lines.append(f"  warning: the gate gives the motion expert {g[1]:.2f} of get-up states (the lr arm's "
                     "collapse: 0.85)")
    r = values(last, "rollout/reward")
    if r and sum(v < 0 for v in r) > len(r) / 2:
        lines.append(f"  warning: the reward is below 0 in {sum(v < 0 for v in r)} of the last {len(r)} rows")
    return lines


def poll(home: Path, seconds: float, stream=None, snapshots: bool = False) -> int:
    """``snapshots``: while waiting, export each new artifact's actors (``snapshot``); the last
    one also after the job ends, so the final artifact has its snapshot too."""
    stream = stream or sys.stdout
    job = _read_job(home)
    t_end = time.time() + seconds
    while _alive(home, job) and time.time() < t_end:
        if snapshots and t_end - time.time() > SNAPSHOT_SECONDS:
            snapshot(home, job, stream=stream)
        time.sleep(min(5.0, max(0.0, t_end - time.time())))
    rc = _rc(job)
    running = _alive(home, job)
    if snapshots and not running:
        snapshot(home, job, stream=stream)
    lines = _last_lines(Path(job["log"]), 400)
    progress = [ln for ln in lines if ln.startswith("it ")]
    state = "running" if running else (f"finished (exit {rc})" if rc is not None else "gone (no exit status)")
    print(f"chunk {state}; {(time.time() - job['started']) / 60:.1f} min since start", file=stream)
    print(f"  last progress: {progress[-1] if progress else '(none yet)'}", file=stream)
    if lines:
        print(f"  last log line: {lines[-1]}", file=stream)
    gpu = _smi("utilization.gpu,memory.used,memory.total")
    print(f"  GPU: {'; '.join(gpu) if gpu else 'no nvidia-smi'}", file=stream)
    art = _newest_artifact(job)
    print("  newest artifact: " + (f"iteration {art[0]}, {art[1]:.0f} s old" if art else "none yet"), file=stream,
          flush=True)
    for line in watch(Path(job["run_dir"]) / "metrics.csv") if job.get("run_dir") else []:
        print(line, file=stream, flush=True)
    if running or rc == 0:
        return 0
    return rc if rc is not None else 1


def _children(pid: int) -> list[int]:
    """The child processes of ``pid`` (Linux ``/proc``; else ``pgrep -P``)."""
    try:
        return [int(x) for x in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except (OSError, ValueError):
        r = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True)
        return [int(x) for x in r.stdout.split()]


def stop(home: Path, seconds: float, stream=None, snapshots: bool = False) -> int:
    """Stop the running chunk now (an arm whose ``watch`` warns): SIGTERM to the train process,
    which finishes its iteration, saves a checkpoint and the artifact, and exits with 143; then
    `poll` until it has (at most ``seconds``; ``snapshots``: the stop's artifact is exported too).
    The ``sh`` that started it stays, so its exit status is still written. 0 once stopped so."""
    import signal
    stream = stream or sys.stdout
    job = _read_job(home)
    if not _alive(home, job):
        print("chunk not running; nothing to stop", file=stream, flush=True)
    else:
        pids = _children(job["pid"])
        if not pids:
            raise ChunkError(f"chunk pid {job['pid']} has no train process to stop")
        for pid in pids:
            os.kill(pid, signal.SIGTERM)
        print(f"stop: SIGTERM to the train process {', '.join(map(str, pids))}: it saves a checkpoint and the "
              "artifact, then exits", file=stream, flush=True)
    rc = poll(home, seconds, stream=stream, snapshots=snapshots)
    return 0 if rc == STOPPED_BY_SIGTERM else rc


# ====================================================================== collect
def collect(home: Path, dest: Path, log_lines: int = 400) -> list[Path]:
    job = _read_job(home)
    from stablemimic_jax.runs.artifact import find_artifact, read_manifest
    run = Path(job["run_dir"]) if job.get("run_dir") else None
    art = find_artifact(run) if run is not None else None
    if art is None:
        raise ChunkError(f"{run}: no resume artifact yet; nothing to collect")
    _, manifest = read_manifest(art)  # checks every part's size and sha256
    files = [(p, Path("artifact") / p.name) for p in sorted(art.iterdir()) if p.is_file()]
    for name in ("metrics.csv", "config.json"):
        if (run / name).is_file():
            files.append((run / name, Path(name)))
    n_total = len(files) + 2  # + the log tail + chunk.json
    big = [str(p) for p, _ in files if p.stat().st_size > MAX_FILE_BYTES]
    if n_total > MAX_FILES or big:
        raise ChunkError(f"collect would bring {n_total} files (limit {MAX_FILES})"
                         + (f"; over {MAX_FILE_BYTES >> 20} MiB: {', '.join(big)}" if big else ""))
    tmp = dest.parent / f".{dest.name}.collect-tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "artifact").mkdir(parents=True)
    for src, rel in files:
        shutil.copy2(src, tmp / rel)
    (tmp / "train_log_tail.txt").write_text("\n".join(_last_lines(Path(job["log"]), log_lines)) + "\n")
    now = time.time()
    chunk = {"date": time.strftime("%Y-%m-%d", time.gmtime(job["started"])), "device": job.get("device"),
             "code": Path(job["code"]).name.removeprefix("code-"), "started": job["started"], "collected": now,
             "wall_minutes": round((now - job["started"]) / 60.0, 2), "iteration_from": job.get("start_iteration", 0),
             "iteration_to": int(manifest["iteration"]), "env_steps_to": int(manifest["env_steps"])}
    (tmp / "chunk.json").write_text(json.dumps(chunk, indent=2))
    if dest.exists():
        shutil.rmtree(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp.rename(dest)
    out = sorted(p for p in dest.rglob("*") if p.is_file())
    print(f"collected {len(out)} files into {dest} (iteration {chunk['iteration_to']}): "
          + ", ".join(str(p.relative_to(dest)) for p in out), flush=True)
    return out


# ====================================================================== snapshots
# The best policy of a stretch need not be its last: the seventh stretch's lr-3e-4 arm was at its
# best in plain MuJoCo 229 iterations in (6 of 8 clips at 31-42 mm) and had collapsed by its end,
# and only the artifact collected by chance at that moment kept it. Every artifact overwrites the
# one before, so `poll --snapshots` exports each new artifact's actors to ONNX as it comes (a few
# MB each, where an artifact is 39 MB), and `snapshots DIR` brings them back in one file, to be
# evaluated here in plain MuJoCo and the best one kept.
SNAPSHOT_DIR = "snapshots"
SNAPSHOT_SECONDS = 60.0  # poll starts no export with less than this left of its wait
SNAPSHOT_ACTORS = ("ema", "online")


def snapshot(home: Path, job: dict, actors: Sequence[str] = SNAPSHOT_ACTORS, python: str = sys.executable,
             stream=None) -> list[Path]:
    """Export the newest artifact's ``actors`` to ``<home>/snapshots/it<N>_<actor>/policy.onnx`` (+
    ``policy.json``: an ``evaluate --policy`` folder), once per iteration. The artifact is copied
    and checked first (``read_manifest``: every part's size and sha256), so one that the train swaps
    out meanwhile is skipped, not mixed; the export runs in a subprocess on the CPU
    (``JAX_PLATFORMS=cpu``: the GPU stays the train's) with the train's own code and packages. A
    failed export is reported and tried again at the next call; returns the folders made."""
    from stablemimic_jax.runs.artifact import find_artifact, read_manifest
    stream = stream or sys.stdout
    art = find_artifact(Path(job["run_dir"])) if job.get("run_dir") else None
    if art is None:
        return []
    try:
        it = int(json.loads((art / "manifest.json").read_text())["iteration"])
    except (OSError, ValueError, KeyError):
        return []
    root = home / SNAPSHOT_DIR
    todo = [a for a in actors if not (root / f"it{it:06d}_{a}" / "policy.onnx").is_file()]
    if not todo:
        return []
    tmp = root / f".copy-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        shutil.copytree(art, tmp / "artifact")
        _, man = read_manifest(tmp / "artifact")
    except (OSError, ValueError) as e:  # swapped out while copied: the next call sees the new one
        shutil.rmtree(tmp, ignore_errors=True)
        print(f"  snapshot: artifact of iteration {it} changed while copied ({' '.join(str(e).split())[:160]}); "
              "next time", file=stream, flush=True)
        return []
    it = int(man["iteration"])
    code = Path(job["code"])
    env = dict(train_env(code, [Path(x) for x in job.get("site", [])]), JAX_PLATFORMS="cpu")
    made = []
    for actor in todo:
        dest = root / f"it{it:06d}_{actor}"
        if (dest / "policy.onnx").is_file():
            continue
        part = root / f".{dest.name}.tmp"
        shutil.rmtree(part, ignore_errors=True)
        r = subprocess.run([python, "-m", "experiments.export", str(tmp / "artifact"), "--actor", actor,
                            "--out", str(part / "policy.onnx")], cwd=code, env=env, capture_output=True, text=True)
        if r.returncode != 0 or not (part / "policy.onnx").is_file():
            shutil.rmtree(part, ignore_errors=True)
            why = (r.stderr.strip().splitlines() or ["no output"])[-1]
            print(f"  snapshot: export of iteration {it} ({actor}) failed: {why[:200]}", file=stream, flush=True)
            continue
        part.rename(dest)
        made.append(dest)
    shutil.rmtree(tmp, ignore_errors=True)
    if made:
        print(f"  snapshot: iteration {it}: " + ", ".join(d.name for d in made), file=stream, flush=True)
    return made


def _file_tar_bytes(f: Path) -> int:
    """The bytes one file takes in a ustar: its header, its data padded to 512."""
    return 512 + -(-f.stat().st_size // 512) * 512


def _tar_bytes(folder: Path) -> int:
    """The bytes ``folder`` takes in a ustar: its own header and its files'."""
    return 512 + sum(_file_tar_bytes(f) for f in folder.iterdir() if f.is_file())


def _write_tars(parts: list[list[Path]], dest: Path, prefix: str, arcname, part_bytes: int,
                fmt: int = tarfile.USTAR_FORMAT) -> list[Path]:
    """One tar per part, ``dest/<prefix>_<k>.tar`` (the tars of an earlier pack with that prefix in
    ``dest`` removed first: they are not this one's), each written aside, checked against
    ``part_bytes`` (never hand back a file that cannot return) and renamed into place."""
    dest.mkdir(parents=True, exist_ok=True)
    for old in dest.glob(f"{prefix}_*.tar"):
        old.unlink()
    tars = []
    for n, part in enumerate(parts):
        out = dest / f"{prefix}_{n:02d}.tar"
        tmp = dest / f".{out.name}.tmp"
        with tarfile.open(tmp, "w", format=fmt) as t:
            for p in part:
                t.add(p, arcname=arcname(p))
        if (got := tmp.stat().st_size) > part_bytes:  # the count of the parts is wrong
            tmp.unlink()
            raise ChunkError(f"{out}: {got} bytes over {part_bytes}")
        tmp.rename(out)
        tars.append(out)
    return tars


def _parts(folders: list[Path], part_bytes: int) -> list[list[Path]] | None:
    """``folders`` in order, grouped into tars of at most ``part_bytes`` each (None: one is over)."""
    parts, cur, used = [], [], 0
    for d in folders:
        b = _tar_bytes(d)
        if b + TAR_END_BYTES > part_bytes:
            return None
        if cur and used + b + TAR_END_BYTES > part_bytes:
            parts.append(cur)
            cur, used = [], 0
        cur.append(d)
        used += b
    return parts + ([cur] if cur else [])


def pack_snapshots(home: Path, dest: Path, max_bytes: int = CALL_BYTES_FOR_SNAPSHOTS,
                   actors: Sequence[str] = SNAPSHOT_ACTORS, since: int = 0, part_bytes: int = MAX_FILE_BYTES,
                   max_parts: int = MAX_FILES - 1) -> tuple[list[Path], list[str]]:
    """``<dest>/snapshots_<k>.tar`` of the snapshot folders of ``actors``: all of them when they fit
    ``max_bytes`` in at most ``max_parts`` tars of at most ``part_bytes`` each (a return brings back
    8 files of 16 MiB: one is left for the metrics), else evenly spaced iterations, the first and
    the newest among them (one: the newest). ``since``: only iterations after it (a later call
    brings back only what an earlier one did not). Returns the tars and the folder names in them."""
    root = home / SNAPSHOT_DIR
    its = sorted({int(d.name[2:8]) for d in root.glob("it??????_*") if d.is_dir()
                  and d.name.split("_", 1)[1] in actors and (d / "policy.onnx").is_file()})
    if not its:
        raise ChunkError(f"{root}: no snapshots (poll --snapshots makes them while the chunk runs)")
    if not (its := [i for i in its if i > since]):
        raise ChunkError(f"{root}: no snapshots after iteration {since}")

    def folders(sel):
        return [d for i in sel for a in actors if (d := root / f"it{i:06d}_{a}").is_dir() and (d / "policy.onnx").is_file()]

    def fits(sel):
        parts = _parts(folders(sel), part_bytes)
        ok = parts is not None and len(parts) <= max_parts and \
            sum(_tar_bytes(d) for d in folders(sel)) + TAR_END_BYTES * len(parts) <= max_bytes
        return parts if ok else None

    k = len(its)
    pick, parts = its, None
    while k > 0:
        pick = its if k == len(its) else [its[-1]] if k == 1 else \
            sorted({its[round(j * (len(its) - 1) / (k - 1))] for j in range(k)})
        if (parts := fits(pick)) is not None:
            break
        k -= 1
    if k == 0:
        raise ChunkError(f"one snapshot is over {min(max_bytes, part_bytes) / 2**20:.1f} MiB; nothing packed")
    # ustar: no pax headers, so the sizes are as `_tar_bytes` counts them
    tars = _write_tars(parts, dest, "snapshots", lambda d: d.name, part_bytes)
    names = [d.name for part in parts for d in part]
    left = [f"it{i:06d}" for i in its if i not in pick]
    total = sum(t.stat().st_size for t in tars)
    print(f"packed {len(names)} snapshot folders into {len(tars)} tar(s) in {dest} ({total / 2**20:.1f} MiB): "
          + ", ".join(names) + (f"; left out (over {max_bytes / 2**20:.1f} MiB): {', '.join(left)}" if left else ""),
          flush=True)
    return tars, names


# ====================================================================== compile cache
# A fresh GPU machine compiles the train's programs from scratch: 374-518 s in every stretch so
# far (`time/compile_s`, summed over programs compiled side by side), up to a quarter of a 30-minute
# budget; a second chunk on the same machine, with JAX's persistent cache, took 154 s. On the CPU a
# cache carried this way took a smoke run's compile from 219 s to 48 s. `cache DIR` brings the
# chunk's cache back (tars of one returned file each) and `pack --cache DIR` puts them into the next
# bundle, which `start` unpacks into the chunk's cache folder. An entry hits only on the same code,
# shapes, jax/XLA version and flags, and device kind. With the 14 LAFAN1 clips the train's three
# programs are 89-230 MB each (the motion library baked in as constants: over a returned file) unless
# the train runs with JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS=true (1.3-5.1 MB on the CPU).
CACHE_DIR = "jax_cache"


def _cache_entry_bytes(f: Path) -> int:
    """An entry's bytes in a GNU tar, counted high: its key names run past ustar's 100 characters
    and take a long-name header (512) and the name's block (512, for names under 512)."""
    return _file_tar_bytes(f) + 1024


def pack_cache(home: Path, dest: Path, part_bytes: int = MAX_FILE_BYTES, max_parts: int = MAX_FILES - 1,
               stream=None) -> tuple[list[Path], list[str]]:
    """``<dest>/jax_cache_<k>.tar``: the entries of ``<home>/jax_cache``, at most ``max_parts`` tars of
    at most ``part_bytes`` each, oldest entries left out first when not all fit (each is whole or
    absent: a half entry would not load). Returns the tars and the entries left out."""
    stream = stream or sys.stdout
    root = home / CACHE_DIR
    files = sorted((f for f in root.rglob("*") if f.is_file()), key=lambda f: (-f.stat().st_mtime, str(f))) \
        if root.is_dir() else []
    if not files:
        raise ChunkError(f"{root}: no compile-cache entries (a chunk writes them once its first compile ends)")
    # newest first (the entries of this code's programs), filled into the parts in order, as
    # `_parts` would: an entry goes into the last part, or opens a new one while there are parts left
    parts, used, left = [], 0, []
    for f in files:
        b = _cache_entry_bytes(f)
        if b + TAR_END_BYTES > part_bytes:
            left.append(f)
        elif parts and used + b + TAR_END_BYTES <= part_bytes:
            parts[-1].append(f)
            used += b
        elif len(parts) < max_parts:
            parts.append([f])
            used = b
        else:
            left.append(f)
    if not parts:
        raise ChunkError(f"{root}: every entry is over {part_bytes / 2**20:.1f} MiB; nothing packed")
    tars = _write_tars(parts, dest, CACHE_DIR, lambda f: str(f.relative_to(root)), part_bytes,
                       fmt=tarfile.GNU_FORMAT)
    keep = [f for part in parts for f in part]
    total = sum(t.stat().st_size for t in tars)
    print(f"packed {len(keep)} compile-cache entries into {len(tars)} tar(s) in {dest} ({total / 2**20:.1f} MiB)"
          + (f"; left out {len(left)} ({sum(f.stat().st_size for f in left) / 2**20:.1f} MiB, over what one "
             "return brings)" if left else ""), file=stream, flush=True)
    return tars, [str(f.relative_to(root)) for f in left]


def cache_tars(folder: Path) -> list[Path]:
    """The `pack_cache` tars in ``folder`` (one error if there are none)."""
    tars = sorted(folder.glob(f"{CACHE_DIR}_*.tar")) if folder.is_dir() else []
    if not tars:
        raise ChunkError(f"{folder}: no compile-cache tars (jax_cache_*.tar, from `chunk cache DIR`)")
    return tars


def restore_cache(tars: Sequence[Path], home: Path) -> int:
    """Unpack compile-cache tars into ``<home>/jax_cache`` (entries already there are kept: the
    same key is the same program). Returns the number of entries added."""
    root = home / CACHE_DIR
    root.mkdir(parents=True, exist_ok=True)
    added = 0
    for tar in tars:
        with tarfile.open(tar) as t:
            for m in t.getmembers():
                if m.isfile() and not (root / m.name).exists():
                    t.extract(m, root, filter="data")
                    added += 1
    return added


# ====================================================================== bundle
# A device call carries at most 64 MiB. The wheels (21 MB), the 14 clips (25 MB of CSV) and a
# world-model artifact (39 MB) do not fit in one as they are, so a stretch took two calls: one to
# stage the wheels and the clips in /tmp, one to start. A machine taken back between them (two of
# the sixth stretch's three starts) lost the first. `pack` makes one call enough: the wheels are
# installed here and stripped of what training never imports, then xz-compressed with the clips.
BUNDLE_FILE = "bundle.json"
CALL_LIMIT_BYTES = 64 * 2**20
SITE_STRIP = ("mujoco/mjx/test_data", "mujoco/doc")  # 16 MB of test models and 2.6 MB of docs


def _sha256(path: Path) -> str:
    from stablemimic_jax.runs.artifact import sha256_file
    return sha256_file(path)


def _check_not_tracked(dest: Path) -> None:
    """A bundle holds the LAFAN1 clips (CC BY-NC-ND): inside this repo it must be a git-ignored path."""
    dest = dest.resolve()
    if not dest.is_relative_to(REPO.resolve()) or _git("rev-parse", "--git-dir") is None:
        return
    r = subprocess.run(["git", "-C", str(REPO), "check-ignore", "-q", str(dest)], capture_output=True)
    if r.returncode != 0:
        raise ChunkError(f"{dest}: not a git-ignored path; a bundle holds the LAFAN1 clips (CC BY-NC-ND), which "
                         f"must never be committed: pack under .carry/ (ignored)")


def _tree_bytes() -> int | None:
    """Bytes of what a device call sends of this tree besides carried paths (tracked and untracked,
    not ignored, files); None without git."""
    out = _git("ls-files", "-z", "--cached", "--others", "--exclude-standard")
    if out is None:
        return None
    return sum((REPO / f).stat().st_size for f in out.split("\0") if f and (REPO / f).is_file())


def pack(dest: Path, source: Path, wheels: Path, clips: Path, python: str = sys.executable,
         cache: Path | None = None) -> dict:
    """Write the bundle ``dest``: ``site.tar.xz`` (the wheels, pip-installed into one folder,
    without ``SITE_STRIP`` and ``__pycache__``), ``clips.tar.xz`` (``clips``' files), ``<name>/``
    (``source``'s artifact and config.json; name: the run's folder name), with ``cache`` (a folder
    of `pack_cache`'s ``jax_cache_<k>.tar``) those tars under ``jax_cache/``, and ``bundle.json``
    (each file's bytes and sha256). Returns bundle.json's content."""
    from stablemimic_jax.runs.artifact import find_artifact, read_manifest
    whls = sorted(wheels.glob("*.whl")) if wheels.is_dir() else []
    if not whls:
        raise ChunkError(f"{wheels}: no wheels (*.whl) to pack")
    csvs = sorted(clips.glob("*.csv")) if clips.is_dir() else []
    if not csvs:
        raise ChunkError(f"{clips}: no clips (*.csv) to pack (--clips, or set STABLEMIMIC_LAFAN_DIR)")
    art = find_artifact(source) if source.exists() else None
    if art is None:
        raise ChunkError(f"{source}: no resume artifact (artifact/manifest.json) to pack")
    _, manifest = read_manifest(art)  # every part's size and sha256
    carried = cache_tars(cache) if cache is not None else []
    for tar in carried:
        try:
            with tarfile.open(tar) as t:
                t.getmembers()
        except tarfile.TarError as e:
            raise ChunkError(f"{tar}: not a readable tar ({e})") from e
    _check_not_tracked(dest)
    named = source.resolve()
    name = (named.parent if named.name == "artifact" else named).name
    tmp = dest.parent / f".{dest.name}.pack-tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "site").mkdir(parents=True)
    subprocess.run([python, "-m", "pip", "install", "-q", "--no-deps", "--no-index", "--no-compile",
                    "--target", str(tmp / "site"), *map(str, whls)], check=True)
    for rel in SITE_STRIP:
        shutil.rmtree(tmp / "site" / rel, ignore_errors=True)
    for cache in sorted((tmp / "site").rglob("__pycache__"), reverse=True):
        shutil.rmtree(cache, ignore_errors=True)
    with tarfile.open(tmp / "site.tar.xz", "w:xz", preset=6) as t:
        t.add(tmp / "site", arcname="site")
    shutil.rmtree(tmp / "site")
    with tarfile.open(tmp / "clips.tar.xz", "w:xz", preset=6) as t:
        for f in sorted(p for p in clips.iterdir() if p.is_file()):
            t.add(f, arcname=f"clips/{f.name}")
    shutil.copytree(art, tmp / name / "artifact")
    folder = art.parent if art.name == "artifact" else None
    if folder is not None and (folder / "config.json").is_file():
        shutil.copy2(folder / "config.json", tmp / name / "config.json")
    for tar in carried:
        (tmp / CACHE_DIR).mkdir(exist_ok=True)
        shutil.copy2(tar, tmp / CACHE_DIR / tar.name)
    files = sorted(p for p in tmp.rglob("*") if p.is_file())
    info = {"run": name, "iteration": int(manifest["iteration"]), "source": str(named), "clips": str(clips.resolve()),
            "wheels": [w.name for w in whls], "created": time.strftime("%Y-%m-%d %H:%M:%S"),
            "files": {str(p.relative_to(tmp)): {"bytes": p.stat().st_size, "sha256": _sha256(p)} for p in files}}
    total = sum(f["bytes"] for f in info["files"].values())
    if total > CALL_LIMIT_BYTES:
        shutil.rmtree(tmp)
        raise ChunkError(f"bundle {total / 2**20:.1f} MiB: over the {CALL_LIMIT_BYTES >> 20} MiB one device call "
                         f"carries")
    (tmp / BUNDLE_FILE).write_text(json.dumps(info, indent=2))
    if dest.exists():
        shutil.rmtree(dest)
    tmp.rename(dest)
    for rel, f in info["files"].items():
        print(f"  {rel:<40s} {f['bytes'] / 2**20:7.2f} MiB", flush=True)
    tree = _tree_bytes()
    print(f"bundle {dest}: {total / 2**20:.1f} MiB (run {name} at iteration {info['iteration']})"
          + (f"; with the tree as it stands ({tree / 2**20:.1f} MiB) a call carries "
             f"{(total + tree) / 2**20:.1f} of its {CALL_LIMIT_BYTES >> 20} MiB" if tree is not None else ""),
          flush=True)
    return info


def unpack_bundle(bundle: Path, home: Path) -> dict[str, Path]:
    """Check a bundle's files against its bundle.json, unpack its site and clips under
    ``<home>/bundle-<tag>`` (once per bundle) and return the site, clips and run paths."""
    try:
        info = json.loads((bundle / BUNDLE_FILE).read_text())
        files, run = info["files"], info["run"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ChunkError(f"{bundle / BUNDLE_FILE}: not a readable bundle ({e}); make one with `chunk pack`") from e
    for rel, f in files.items():
        p = bundle / rel
        if not p.is_file() or p.stat().st_size != f["bytes"] or _sha256(p) != f["sha256"]:
            raise ChunkError(f"{p}: missing or not the file {BUNDLE_FILE} lists (size or sha256 differs)")
    tag = hashlib.sha256((bundle / BUNDLE_FILE).read_bytes()).hexdigest()[:12]
    dest = home / f"bundle-{tag}"
    if not (dest / ".unpacked").is_file():
        shutil.rmtree(dest, ignore_errors=True)
        dest.mkdir(parents=True)
        for name in ("site.tar.xz", "clips.tar.xz"):
            with tarfile.open(bundle / name) as t:
                t.extractall(dest, filter="data")
        (dest / ".unpacked").write_text(json.dumps({"bundle": str(bundle.resolve()), "time": time.time()}))
    tars = sorted(bundle / rel for rel in files if rel.startswith(f"{CACHE_DIR}/"))
    added = restore_cache(tars, home) if tars else 0
    print(f"bundle {bundle}: site and clips in {dest}; run {bundle / run}"
          + (f"; {added} compile-cache entries added to {home / CACHE_DIR}" if tars else ""), flush=True)
    return {"site": dest / "site", "clips": dest / "clips", "run": bundle / run}


# ====================================================================== CLI
def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    train_args: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, train_args = argv[:i], argv[i + 1:]
    ap = argparse.ArgumentParser(prog="python -m experiments.chunk", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--home", type=Path, default=None, help="chunk folder (default $STABLEMIMIC_CHUNK_HOME or "
                                                              "/tmp/stablemimic_chunk)")
    sub = ap.add_subparsers(dest="verb", required=True)
    s = sub.add_parser("start", help="start one detached chunk of training")
    s.add_argument("--minutes", type=float, default=10.0, help="train for M minutes, then checkpoint and stop")
    s.add_argument("--artifact-minutes", type=float, default=2.0, help="resume artifact every N minutes")
    s.add_argument("--wheels", type=Path, default=REPO / ".whl", help="folder of wheels for a machine without index")
    s.add_argument("--source", type=Path, help="continue this run / artifact instead of the newest found")
    s.add_argument("--bundle", type=Path, help="a `pack` folder: its packages, clips and (without --source or "
                                               "train args) its run")
    s.add_argument("--cache", type=Path, help="a folder of jax_cache_<k>.tar (`chunk cache`) for the compile cache")
    p = sub.add_parser("poll", help="wait while the chunk runs, then print its state")
    p.add_argument("seconds", type=float)
    p.add_argument("--snapshots", action="store_true",
                   help="export each new artifact's EMA and online actors to <home>/snapshots/ while waiting")
    n = sub.add_parser("snapshots", help="snapshots_<k>.tar in DIR: the snapshot folders that fit one return")
    n.add_argument("dest", type=Path)
    n.add_argument("--max-mb", type=float, default=CALL_BYTES_FOR_SNAPSHOTS / 2**20)
    n.add_argument("--actor", choices=("ema", "online", "both"), default="both")
    n.add_argument("--since", type=int, default=0, metavar="N", help="only snapshots of iterations after N")
    t = sub.add_parser("stop", help="SIGTERM the train (checkpoint + artifact, then exit), then poll")
    t.add_argument("seconds", type=float, nargs="?", default=120.0, help="wait at most this long for it to end")
    t.add_argument("--snapshots", action="store_true", help="export the stop's artifact as poll --snapshots does")
    j = sub.add_parser("cache", help="jax_cache_<k>.tar in DIR: the chunk's compile cache, for the next bundle")
    j.add_argument("dest", type=Path)
    c = sub.add_parser("collect", help="copy the newest artifact, metrics, config and log tail into DIR")
    c.add_argument("dest", type=Path)
    c.add_argument("--log-lines", type=int, default=400)
    k = sub.add_parser("pack", help="one bundle of wheels, clips and a run: a stretch in one device call")
    k.add_argument("dest", type=Path)
    k.add_argument("--source", type=Path, required=True, help="the run (or artifact) the stretch continues")
    k.add_argument("--wheels", type=Path, default=REPO / ".whl")
    k.add_argument("--clips", type=Path, default=None, help="the clips folder (default: paths.lafan_dir())")
    k.add_argument("--cache", type=Path, default=None, help="a folder of jax_cache_<k>.tar (`chunk cache`) to carry")
    args = ap.parse_args(argv)
    home = args.home or default_home()
    try:
        if args.verb == "start":
            if args.minutes <= 0 or args.artifact_minutes < 0:
                raise ChunkError("--minutes must be > 0 and --artifact-minutes >= 0")
            start(home, args.minutes, args.artifact_minutes, train_args, args.wheels, args.source, bundle=args.bundle,
                  cache=args.cache)
            return 0
        if train_args:
            raise ChunkError("train arguments after -- belong to `start`")
        if args.verb == "poll":
            return poll(home, args.seconds, snapshots=args.snapshots)
        if args.verb == "cache":
            pack_cache(home, args.dest)
            return 0
        if args.verb == "stop":
            return stop(home, args.seconds, snapshots=args.snapshots)
        if args.verb == "snapshots":
            actors = SNAPSHOT_ACTORS if args.actor == "both" else (args.actor,)
            pack_snapshots(home, args.dest, int(args.max_mb * 2**20), actors, since=args.since)
            return 0
        if args.verb == "pack":
            from stablemimic_jax.paths import lafan_dir
            pack(args.dest, args.source, args.wheels, args.clips or lafan_dir(), cache=args.cache)
            return 0
        collect(home, args.dest, args.log_lines)
        return 0
    except (ChunkError, OSError, ValueError, tarfile.TarError, subprocess.CalledProcessError) as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
