"""experiments/chunk.py pack / start --bundle: one device call's worth of wheels, clips and run.

A hand-made wheel and a hand-written artifact keep this free of JAX programs: what is tested is the
bundle (what goes in, what is stripped, the checks on the way out), not training."""

from __future__ import annotations

import base64
import hashlib
import io
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from experiments import chunk
from stablemimic_jax.runs import artifact as A
from stablemimic_jax.runs import checkpoint as C

REPO = Path(__file__).resolve().parents[1]


def _wheel(dest: Path) -> Path:
    """tinypkg 1.0: tinypkg/__init__.py (VALUE = 42) and tinypkg/test_data/big.bin (to be stripped)."""
    files = {"tinypkg/__init__.py": b"VALUE = 42\n", "tinypkg/test_data/big.bin": os.urandom(4096),
             "tinypkg-1.0.dist-info/METADATA": b"Metadata-Version: 2.1\nName: tinypkg\nVersion: 1.0\n",
             "tinypkg-1.0.dist-info/WHEEL": b"Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: true\n"
                                            b"Tag: py3-none-any\n"}
    record = [f"{n},sha256={base64.urlsafe_b64encode(hashlib.sha256(b).digest()).rstrip(b'=').decode()},{len(b)}"
              for n, b in files.items()] + ["tinypkg-1.0.dist-info/RECORD,,"]
    files["tinypkg-1.0.dist-info/RECORD"] = ("\n".join(record) + "\n").encode()
    dest.mkdir(parents=True, exist_ok=True)
    whl = dest / "tinypkg-1.0-py3-none-any.whl"
    with zipfile.ZipFile(whl, "w") as z:
        for n, b in files.items():
            z.writestr(n, b)
    return whl


def _run(dest: Path, iteration: int = 5) -> Path:
    """A run folder with a (hand-written) version-current artifact and a config.json."""
    art = dest / "artifact"
    art.mkdir(parents=True)
    with open(art / "part_000.npz", "wb") as f:
        np.savez(f, a00000_0=np.arange(10, dtype=np.float32))
    part = art / "part_000.npz"
    man = dict(format=A.ARTIFACT_FORMAT, version=A.ARTIFACT_VERSION, iteration=iteration, env_steps=0, config={},
               leaves=[], parts=[dict(file=part.name, bytes=part.stat().st_size,
                                      sha256=hashlib.sha256(part.read_bytes()).hexdigest())])
    (art / A.MANIFEST).write_text(json.dumps(man))
    (dest / "config.json").write_text("{}")
    return dest


@pytest.fixture
def parts(tmp_path):
    clips = tmp_path / "clips_src"
    clips.mkdir()
    for name in ("dance1_subject1.csv", "fallAndGetUp1_subject1.csv"):
        (clips / name).write_text("0,1,2\n3,4,5\n" * 50)
    (clips / "README.md").write_text("clips\n")
    return _wheel(tmp_path / "wheels").parent, clips, _run(tmp_path / "policies" / "wm_tiny")


def test_pack_unpack_round_trip(parts, tmp_path, monkeypatch):
    wheels, clips, run = parts
    monkeypatch.setattr(chunk, "SITE_STRIP", ("tinypkg/test_data",))
    info = chunk.pack(tmp_path / "b", run, wheels, clips)
    b = tmp_path / "b"
    assert info["run"] == "wm_tiny" and info["iteration"] == 5
    assert set(info["files"]) == {"site.tar.xz", "clips.tar.xz", "wm_tiny/config.json",
                                  "wm_tiny/artifact/manifest.json", "wm_tiny/artifact/part_000.npz"}
    assert json.loads((b / "bundle.json").read_text())["files"] == info["files"]
    # the bundled run is a resume source at the run's iteration
    assert C.resume_source(b / "wm_tiny").iteration == 5

    home = tmp_path / "home"
    got = chunk.unpack_bundle(b, home)
    assert got["run"] == b / "wm_tiny"
    assert (got["site"] / "tinypkg" / "__init__.py").is_file()
    assert not (got["site"] / "tinypkg" / "test_data").exists()  # stripped
    assert not list(got["site"].rglob("__pycache__"))
    for f in clips.iterdir():
        assert (got["clips"] / f.name).read_bytes() == f.read_bytes()
    # unpacked once per bundle: a second start on the machine finds it in place
    marker = next(home.glob("bundle-*/.unpacked"))
    mtime = marker.stat().st_mtime_ns
    chunk.unpack_bundle(b, home)
    assert marker.stat().st_mtime_ns == mtime

    # the train's environment imports from the bundle's site; the package probe sees it only through it
    monkeypatch.setenv("STABLEMIMIC_LAFAN_DIR", str(got["clips"]))  # as start sets it
    env = chunk.train_env(REPO, [got["site"]])
    r = subprocess.run([sys.executable, "-c", "import os, tinypkg; print(tinypkg.VALUE, os.environ['STABLEMIMIC_LAFAN_DIR'])"],
                       env=env, capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.split() == ["42", str(got["clips"])], r.stderr
    monkeypatch.setattr(chunk, "NEEDED_MODULES", ("tinypkg",))
    assert chunk.ensure_packages(None, sys.executable, [got["site"]]) == []
    with pytest.raises(chunk.ChunkError, match="missing module.*tinypkg"):
        chunk.ensure_packages(None, sys.executable)


def test_bundle_checks(parts, tmp_path, monkeypatch, capsys):
    wheels, clips, run = parts
    b = tmp_path / "b"
    chunk.pack(b, run, wheels, clips)
    # a file that is not what bundle.json lists: named, nothing unpacked
    data = bytearray((b / "clips.tar.xz").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (b / "clips.tar.xz").write_bytes(bytes(data))
    with pytest.raises(chunk.ChunkError, match=r"clips\.tar\.xz: missing or not the file bundle\.json lists"):
        chunk.unpack_bundle(b, tmp_path / "home")
    assert not (tmp_path / "home").exists()
    with pytest.raises(chunk.ChunkError, match="not a readable bundle"):
        chunk.unpack_bundle(tmp_path, tmp_path / "home")
    # over what one device call carries: refused, no bundle left behind
    monkeypatch.setattr(chunk, "CALL_LIMIT_BYTES", 1000)
    with pytest.raises(chunk.ChunkError, match="over the 0 MiB one device call carries"):
        chunk.pack(tmp_path / "big", run, wheels, clips)
    assert not (tmp_path / "big").exists() and not list(tmp_path.glob(".big*"))
    monkeypatch.undo()
    # inputs that are not there
    with pytest.raises(chunk.ChunkError, match="no wheels"):
        chunk.pack(tmp_path / "c", run, tmp_path / "nowheels", clips)
    with pytest.raises(chunk.ChunkError, match="no clips"):
        chunk.pack(tmp_path / "c", run, wheels, tmp_path)
    with pytest.raises(chunk.ChunkError, match="no resume artifact"):
        chunk.pack(tmp_path / "c", clips, wheels, clips)
    # inside the repo, a bundle (it holds the clips) must be git-ignored: one error line, nothing written
    dest = REPO / "src" / "not_ignored_bundle"
    rc = chunk.main(["pack", str(dest), "--source", str(run), "--wheels", str(wheels), "--clips", str(clips)])
    err = capsys.readouterr().err
    if chunk._git("rev-parse", "--git-dir") is not None:
        assert rc == 2 and err.startswith("error: ") and "not a git-ignored path" in err and err.count("\n") == 1
        assert not dest.exists() and not list(dest.parent.glob(f".{dest.name}*"))


def test_pack_snapshots_fits_one_return(tmp_path, capsys):
    """``chunk snapshots``: every folder when all fit, else evenly spaced iterations with the first
    and the newest; tars of at most one returned file's bytes, at most 7 of them; one actor alone;
    only those after an iteration; no snapshots or one too big: one error."""
    import tarfile
    home = tmp_path / "home"
    with pytest.raises(chunk.ChunkError, match="no snapshots"):
        chunk.pack_snapshots(home, tmp_path / "o")
    for it in (100, 200, 300, 400, 500):
        for actor in ("ema", "online"):
            d = home / "snapshots" / f"it{it:06d}_{actor}"
            d.mkdir(parents=True)
            (d / "policy.onnx").write_bytes(b"x" * 1000)
            (d / "policy.json").write_text("{}")
    (home / "snapshots" / ".it000600_ema.tmp").mkdir()  # an export in progress is not a snapshot

    def members(tars):
        out = []
        for tar in tars:
            with tarfile.open(tar) as t:
                out += sorted({m.name.split("/")[0] for m in t.getmembers()})
        return out
    tars, names = chunk.pack_snapshots(home, tmp_path / "all")
    assert len(names) == 10 and len(tars) == 1 and members(tars) == sorted(names)
    folder = chunk._tar_bytes(home / "snapshots" / "it000100_ema")  # 3 headers, 1,000 + 2 bytes padded to 512
    assert folder == 3 * 512 + 1024 + 512
    # one returned file holds 3 folders: 4 tars for all 10, each under its limit, nothing lost
    part = 3 * folder + chunk.TAR_END_BYTES
    tars, names = chunk.pack_snapshots(home, tmp_path / "parts", part_bytes=part)
    assert [t.name for t in tars] == [f"snapshots_0{k}.tar" for k in range(4)] and len(names) == 10
    assert all(t.stat().st_size <= part for t in tars) and members(tars) == names
    # at most max_parts files: evenly spaced iterations, the first and the newest among them
    _, names = chunk.pack_snapshots(home, tmp_path / "parts", part_bytes=part, max_parts=2)  # 6 folders
    assert names == [f"it000{i}00_{a}" for i in (1, 3, 5) for a in ("ema", "online")]
    assert sorted(p.name for p in (tmp_path / "parts").glob("*.tar")) == ["snapshots_00.tar", "snapshots_01.tar"]
    _, names = chunk.pack_snapshots(home, tmp_path / "three", max_bytes=6 * folder + chunk.TAR_END_BYTES)
    assert names == [f"it000{i}00_{a}" for i in (1, 3, 5) for a in ("ema", "online")]
    assert "left out" in capsys.readouterr().out
    _, names = chunk.pack_snapshots(home, tmp_path / "ema", max_bytes=2 * folder + chunk.TAR_END_BYTES, actors=("ema",))
    assert names == ["it000100_ema", "it000500_ema"]
    with pytest.raises(chunk.ChunkError, match="over"):
        chunk.pack_snapshots(home, tmp_path / "none", max_bytes=100)
    with pytest.raises(chunk.ChunkError, match="over"):
        chunk.pack_snapshots(home, tmp_path / "none", part_bytes=folder)
    assert chunk.main(["--home", str(home), "snapshots", str(tmp_path / "cli"), "--actor", "online"]) == 0
    assert (tmp_path / "cli" / "snapshots_00.tar").is_file()
    # --since: a later call brings back only the iterations an earlier one did not
    assert chunk.main(["--home", str(home), "snapshots", str(tmp_path / "later"), "--since", "300"]) == 0
    assert members([tmp_path / "later" / "snapshots_00.tar"]) == [f"it000{i}00_{a}" for i in (4, 5) for a in ("ema", "online")]
    with pytest.raises(chunk.ChunkError, match="after iteration 500"):
        chunk.pack_snapshots(home, tmp_path / "none", since=500)


def test_watch_warns_of_a_collapse_from_the_runs_curve(tmp_path):
    """`chunk poll`'s ``watch``: medians of the first and last rows of the run's metrics.csv; a
    warning for the model loss on recovery windows at 2.5x its lowest window, the gate on the motion
    expert on get-up states, and a reward mostly below 0; none on a calm curve; a half-written
    last row and non-numbers are left out; no file gives nothing."""
    from experiments import chunk

    def write(path, rows):
        head = "iteration,rollout/reward,episode/length_tracking,wm/model_loss_recovery,gate/motion_weight_target_recovery\n"
        path.write_text(head + "".join(f"{i},{r},{e},{m},{g}\n" for i, (r, e, m, g) in enumerate(rows, 1)))
        return path

    # a resume's first rows: the model's loss is high while the buffer refills; that is no warning
    calm = write(tmp_path / "calm.csv", [(0.05, 300, 4.0, 0.1)] * 100 + [(0.05, 400, 1.2, 0.15)] * 100)
    lines = chunk.watch(calm)
    assert len(lines) == 1 and "model loss on recovery windows 4 -> 1.2" in lines[0] and "200 rows" in lines[0], lines
    bad = write(tmp_path / "bad.csv", [(0.05, 300, 4.0, 0.1)] * 100 + [(0.05, 300, 1.0, 0.1)] * 100
                + [(-0.3, 20, 3.5, 0.9)] * 100)
    with open(bad, "a") as f:
        f.write("201,nan,x,")  # the row the train is writing
    lines = chunk.watch(bad)
    warn = [ln for ln in lines if ln.strip().startswith("warning:")]
    assert len(warn) == 3, lines
    assert "3.5x" in warn[0] and "0.90" in warn[1] and "100 of the last 100" in warn[2], warn
    assert chunk.watch(tmp_path / "none.csv") == []


def test_stop_ends_the_train_and_keeps_its_exit_status(tmp_path):
    """``chunk stop``: SIGTERM reaches the train process (not the ``sh`` that started it, which
    still writes the exit status); the train's 143 after its checkpoint counts as stopped (0);
    a second stop finds nothing to stop; no chunk here: one error."""
    import time
    home = tmp_path / "home"
    home.mkdir()
    with pytest.raises(chunk.ChunkError, match="no chunk was started"):
        chunk.stop(home, 1)
    train = ("import signal, sys, time\n"
             "def on_term(*_):\n"
             "    print('saved a checkpoint', flush=True); sys.exit(143)\n"
             "signal.signal(signal.SIGTERM, on_term)\n"
             "print('it 1', flush=True)\n"
             "time.sleep(60)\n")
    (tmp_path / "train.py").write_text(train)
    log, rc_file = home / "train_log.txt", home / "job.rc"
    with open(log, "ab") as f:
        proc = subprocess.Popen(["sh", "-c", f"{sys.executable} {tmp_path / 'train.py'}; echo $? > {rc_file}"],
                                stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
    job = {"pid": proc.pid, "log": str(log), "rc_file": str(rc_file), "code": str(tmp_path), "run_dir": None,
           "started": time.time()}
    (home / "job.json").write_text(json.dumps(job))
    t_end = time.time() + 30
    while "it 1" not in log.read_text() and time.time() < t_end:  # the handler is set before the print
        time.sleep(0.05)
    out = io.StringIO()
    assert chunk.stop(home, 30, stream=out) == 0, out.getvalue()
    proc.wait(timeout=10)
    assert rc_file.read_text().strip() == "143" and "saved a checkpoint" in log.read_text()
    assert "SIGTERM to the train process" in out.getvalue() and "finished (exit 143)" in out.getvalue()
    out = io.StringIO()
    assert chunk.stop(home, 1, stream=out) == 0 and "nothing to stop" in out.getvalue()


def test_compile_cache_travels_from_one_machine_to_the_next(parts, tmp_path):
    """``chunk cache``: the chunk's compile-cache entries (names past ustar's 100 characters, a
    subfolder) in tars of at most one returned file each, newest first, an entry whole or left out;
    ``pack --cache`` carries them (in bundle.json, sha256-checked) and unpacking the bundle puts
    them into the next home's cache, byte for byte, keeping entries already there."""
    import os
    import tarfile
    wheels, clips, run = parts
    home = tmp_path / "gpu1"
    root = home / "jax_cache"
    (root / "xla_gpu_kernel_cache").mkdir(parents=True)
    entries = {f"jit__train_step-{k:064x}-cache": bytes([k]) * (3000 + 700 * k) for k in range(6)}
    entries["xla_gpu_kernel_cache/kernels.bin"] = b"k" * 100
    for k, (name, data) in enumerate(entries.items()):
        (root / name).write_bytes(data)
        os.utime(root / name, (1000 + k, 1000 + k))  # the later, the newer
    with pytest.raises(chunk.ChunkError, match="no compile-cache entries"):
        chunk.pack_cache(tmp_path / "none", tmp_path / "o")
    out = io.StringIO()
    tars, left = chunk.pack_cache(home, tmp_path / "back", stream=out)
    assert left == [] and [t.name for t in tars] == ["jax_cache_00.tar"], out.getvalue()
    # two returned files of 16 KiB: the oldest entries stay behind, whole
    small = 16 * 1024
    tars, left = chunk.pack_cache(home, tmp_path / "small", part_bytes=small, max_parts=2, stream=out)
    assert len(tars) == 2 and all(t.stat().st_size <= small for t in tars)
    assert left and all(name.startswith("jit__train_step-") for name in left)
    packed = []
    for t in tars:
        with tarfile.open(t) as tf:
            packed += [m.name for m in tf.getmembers() if m.isfile()]
    assert sorted(packed + left) == sorted(entries)
    newest = sorted(entries, key=lambda n: (root / n).stat().st_mtime)[-1]
    assert newest in packed

    info = chunk.pack(tmp_path / "b", run, wheels, clips, cache=tmp_path / "back")
    assert "jax_cache/jax_cache_00.tar" in info["files"]
    with pytest.raises(chunk.ChunkError, match="no compile-cache tars"):
        chunk.pack(tmp_path / "b2", run, wheels, clips, cache=tmp_path / "none")
    home2 = tmp_path / "gpu2"
    (home2 / "jax_cache").mkdir(parents=True)
    (home2 / "jax_cache" / next(iter(entries))).write_bytes(b"already here")  # kept, not overwritten
    chunk.unpack_bundle(tmp_path / "b", home2)
    for name, data in list(entries.items())[1:]:
        assert (home2 / "jax_cache" / name).read_bytes() == data
    assert (home2 / "jax_cache" / next(iter(entries))).read_bytes() == b"already here"
    assert chunk.main(["--home", str(home), "cache", str(tmp_path / "cli")]) == 0
    assert (tmp_path / "cli" / "jax_cache_00.tar").is_file()


def test_start_restores_a_staged_compile_cache_first(tmp_path, monkeypatch):
    """``start --cache DIR``: the staged tars go into the home's cache before the train starts; a
    folder without tars is one error and nothing starts."""
    home = tmp_path / "gpu"
    src = tmp_path / "old" / "jax_cache"
    src.mkdir(parents=True)
    (src / ("jit_train-" + "a" * 64 + "-cache")).write_bytes(b"program")
    chunk.pack_cache(tmp_path / "old", tmp_path / "staged", stream=io.StringIO())
    started = []

    class Proc:
        pid = 4242

    def popen(cmd, **kw):
        started.append(((home / "jax_cache").is_dir() and sorted(p.name for p in (home / "jax_cache").iterdir()), cmd))
        return Proc()
    monkeypatch.setattr(chunk, "ensure_packages", lambda *a, **k: [])
    monkeypatch.setattr(chunk, "freeze_code", lambda h: tmp_path)
    monkeypatch.setattr(chunk, "_gpu_name", lambda: None)
    monkeypatch.setattr(chunk.subprocess, "Popen", popen)
    with pytest.raises(chunk.ChunkError, match="no compile-cache tars"):
        chunk.start(home, 1, 2, ["moe", "--out", str(tmp_path / "run")], cache=tmp_path / "empty")
    assert not started
    chunk.start(home, 1, 2, ["moe", "--out", str(tmp_path / "run")], cache=tmp_path / "staged")
    assert started and started[0][0] == ["jit_train-" + "a" * 64 + "-cache"]
    assert (home / "jax_cache" / ("jit_train-" + "a" * 64 + "-cache")).read_bytes() == b"program"
