#!/usr/bin/env python3
"""Carry a folder of wheels to a machine without a package index, in parts of at most N MB.

    python tools/wheel_parts.py split WHEEL_DIR OUT_DIR --max-mb 50
    python tools/wheel_parts.py join PARTS_DIR OUT_DIR
    python tools/wheel_parts.py install PARTS_DIR [--python PY]

`split` writes ``<wheel>.partNNN`` files of at most ``--max-mb`` MB (1 MB = 2**20 bytes) and a
``MANIFEST.json`` with the sha256 and size of every part and of every whole wheel. The parts may
be copied in several batches into one folder on the other side; the manifest travels with them.

`join` checks every part it needs (present, size, sha256), rebuilds each wheel into a temporary
file, checks the whole wheel's sha256 and only then renames it into place: a missing or corrupt
part is one ``error:`` line naming every such part, and no half-written wheel is left behind.

`install` joins into a temporary folder and runs ``PY -m pip install --no-deps --no-index`` on
the rebuilt wheels (``--python`` defaults to this interpreter).

Standard library only, so it runs on the bare receiving machine.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

MANIFEST = "MANIFEST.json"
MB = 1 << 20
CHUNK = 1 << 20


class PartsError(Exception):
    """A problem the user can fix (missing part, checksum mismatch, bad arguments)."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(CHUNK), b""):
            h.update(block)
    return h.hexdigest()


def split(wheel_dir: Path, out_dir: Path, max_mb: float) -> dict:
    """Split every ``*.whl`` of ``wheel_dir`` into parts of at most ``max_mb`` MB in ``out_dir``."""
    if max_mb <= 0:
        raise PartsError(f"--max-mb must be > 0, got {max_mb}")
    max_bytes = int(max_mb * MB)
    if max_bytes < 1:
        raise PartsError(f"--max-mb {max_mb} is below one byte")
    if not wheel_dir.is_dir():
        raise PartsError(f"wheel folder {wheel_dir} does not exist")
    wheels = sorted(wheel_dir.glob("*.whl"))
    if not wheels:
        raise PartsError(f"no *.whl files in {wheel_dir}")
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest = {"format": 1, "max_bytes": max_bytes, "wheels": []}
    for w in wheels:
        entry = {"name": w.name, "size": w.stat().st_size, "sha256": _sha256(w), "parts": []}
        with open(w, "rb") as f:
            i = 0
            while True:
                data = f.read(max_bytes)
                if not data and i > 0:
                    break
                part = f"{w.name}.part{i:03d}"
                (out_dir / part).write_bytes(data)
                entry["parts"].append({"name": part, "size": len(data),
                                       "sha256": hashlib.sha256(data).hexdigest()})
                i += 1
                if len(data) < max_bytes:
                    break
        manifest["wheels"].append(entry)
    tmp = out_dir / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=1) + "\n")
    os.replace(tmp, out_dir / MANIFEST)
    return manifest


def _read_manifest(parts_dir: Path) -> dict:
    path = parts_dir / MANIFEST
    if not path.is_file():
        raise PartsError(f"{path} not found: copy {MANIFEST} from the split folder too")
    try:
        manifest = json.loads(path.read_text())
        if manifest.get("format") != 1 or not isinstance(manifest.get("wheels"), list):
            raise ValueError("unknown manifest format")
    except ValueError as e:
        raise PartsError(f"{path} is not a wheel_parts manifest ({e})") from None
    return manifest


def check_parts(parts_dir: Path, manifest: dict) -> list[str]:
    """Every problem with the parts in ``parts_dir``: missing, wrong size, sha256 mismatch."""
    problems = []
    for w in manifest["wheels"]:
        for p in w["parts"]:
            path = parts_dir / p["name"]
            if not path.is_file():
                problems.append(f"{p['name']} missing")
            elif path.stat().st_size != p["size"]:
                problems.append(f"{p['name']} has {path.stat().st_size} bytes, expected {p['size']} "
                                "(copy incomplete?)")
            elif _sha256(path) != p["sha256"]:
                problems.append(f"{p['name']} sha256 mismatch")
    return problems


def join(parts_dir: Path, out_dir: Path) -> list[Path]:
    """Rebuild and verify every wheel of the manifest into ``out_dir``; nothing partial is left."""
    manifest = _read_manifest(parts_dir)
    problems = check_parts(parts_dir, manifest)
    if problems:
        raise PartsError(f"{len(problems)} part(s) not usable in {parts_dir}: " + "; ".join(problems))
    out_dir.mkdir(parents=True, exist_ok=True)
    done = []
    for w in manifest["wheels"]:
        target = out_dir / w["name"]
        fd, tmp_name = tempfile.mkstemp(prefix=".joining-", suffix=".tmp", dir=out_dir)
        tmp = Path(tmp_name)
        try:
            h = hashlib.sha256()
            with os.fdopen(fd, "wb") as out:
                for p in w["parts"]:
                    with open(parts_dir / p["name"], "rb") as f:
                        for block in iter(lambda: f.read(CHUNK), b""):
                            h.update(block)
                            out.write(block)
            if h.hexdigest() != w["sha256"]:
                raise PartsError(f"{w['name']}: rebuilt wheel sha256 mismatch (parts changed while joining?)")
            os.replace(tmp, target)
        finally:
            if tmp.exists():
                tmp.unlink()
        done.append(target)
    return done


def install(parts_dir: Path, python: str) -> int:
    with tempfile.TemporaryDirectory(prefix="wheel_parts-") as d:
        wheels = join(parts_dir, Path(d))
        cmd = [python, "-m", "pip", "install", "--no-deps", "--no-index", *map(str, wheels)]
        print("+ " + " ".join(cmd), flush=True)
        return subprocess.call(cmd)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("split", help="split WHEEL_DIR/*.whl into parts of at most --max-mb MB")
    s.add_argument("wheel_dir", type=Path)
    s.add_argument("out_dir", type=Path)
    s.add_argument("--max-mb", type=float, required=True)
    j = sub.add_parser("join", help="rebuild and verify the wheels")
    j.add_argument("parts_dir", type=Path)
    j.add_argument("out_dir", type=Path)
    i = sub.add_parser("install", help="join into a temp folder, then pip install --no-deps --no-index")
    i.add_argument("parts_dir", type=Path)
    i.add_argument("--python", default=sys.executable)
    args = p.parse_args(argv)
    try:
        if args.cmd == "split":
            m = split(args.wheel_dir, args.out_dir, args.max_mb)
            n = sum(len(w["parts"]) for w in m["wheels"])
            print(f"{len(m['wheels'])} wheel(s) -> {n} part(s) + {MANIFEST} in {args.out_dir}")
        elif args.cmd == "join":
            for w in join(args.parts_dir, args.out_dir):
                print(f"ok {w}")
        else:
            return install(args.parts_dir, args.python)
    except PartsError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
