"""tools/wheel_parts.py: split / join round trip, corruption and missing parts (small fake wheels)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TOOL = REPO / "tools" / "wheel_parts.py"


def _run(*args):
    return subprocess.run([sys.executable, str(TOOL), *map(str, args)], capture_output=True, text=True)


@pytest.fixture
def wheels(tmp_path):
    d = tmp_path / "wheels"
    d.mkdir()
    # 2.5 MB of non-repeating bytes (split at 1 MB: 3 parts), and one wheel smaller than a part.
    (d / "big-1.0-py3-none-any.whl").write_bytes(os.urandom(5 * (1 << 19)))
    (d / "small-1.0-py3-none-any.whl").write_bytes(b"tiny wheel")
    return d


def test_round_trip_byte_identical(wheels, tmp_path):
    parts = tmp_path / "parts"
    r = _run("split", wheels, parts, "--max-mb", 1)
    assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in parts.iterdir())
    assert names == ["MANIFEST.json", "big-1.0-py3-none-any.whl.part000", "big-1.0-py3-none-any.whl.part001",
                     "big-1.0-py3-none-any.whl.part002", "small-1.0-py3-none-any.whl.part000"]
    assert all((parts / n).stat().st_size <= 1 << 20 for n in names)
    out = tmp_path / "out"
    r = _run("join", parts, out)
    assert r.returncode == 0, r.stderr
    for w in wheels.iterdir():
        assert (out / w.name).read_bytes() == w.read_bytes()
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in wheels.iterdir())


def test_parts_copied_in_batches_missing_named(wheels, tmp_path):
    parts = tmp_path / "parts"
    assert _run("split", wheels, parts, "--max-mb", 1).returncode == 0
    dest = tmp_path / "dest"
    dest.mkdir()
    # First copy: the manifest and two of the four parts.
    for n in ("MANIFEST.json", "big-1.0-py3-none-any.whl.part000", "small-1.0-py3-none-any.whl.part000"):
        (dest / n).write_bytes((parts / n).read_bytes())
    out = tmp_path / "out"
    r = _run("join", dest, out)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:")
    assert "big-1.0-py3-none-any.whl.part001 missing" in lines[0]
    assert "big-1.0-py3-none-any.whl.part002 missing" in lines[0]
    assert "part000" not in lines[0]
    assert not out.exists() or not list(out.iterdir())
    # Second copy brings the rest: join now succeeds.
    for n in ("big-1.0-py3-none-any.whl.part001", "big-1.0-py3-none-any.whl.part002"):
        (dest / n).write_bytes((parts / n).read_bytes())
    r = _run("join", dest, out)
    assert r.returncode == 0, r.stderr
    assert (out / "big-1.0-py3-none-any.whl").read_bytes() == (wheels / "big-1.0-py3-none-any.whl").read_bytes()


def test_corruption_caught_nothing_half_written(wheels, tmp_path):
    parts = tmp_path / "parts"
    assert _run("split", wheels, parts, "--max-mb", 1).returncode == 0
    p = parts / "big-1.0-py3-none-any.whl.part001"
    data = bytearray(p.read_bytes())
    data[100] ^= 0xFF  # same size, one byte flipped
    p.write_bytes(bytes(data))
    truncated = parts / "big-1.0-py3-none-any.whl.part002"
    truncated.write_bytes(truncated.read_bytes()[:-1])
    out = tmp_path / "out"
    r = _run("join", parts, out)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:")
    assert "part001 sha256 mismatch" in lines[0] and "part002 has" in lines[0]
    assert not out.exists() or not list(out.iterdir())


def test_bad_input_one_error_line(tmp_path):
    for args in (("split", tmp_path / "nope", tmp_path / "o", "--max-mb", 1),
                 ("join", tmp_path, tmp_path / "o"),
                 ("split", tmp_path, tmp_path / "o", "--max-mb", 0)):
        r = _run(*args)
        assert r.returncode == 2
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error:"), r.stderr


def test_install_runs_pip_offline_on_rebuilt_wheels(wheels, tmp_path):
    """`install` hands the verified wheels to `PY -m pip install --no-deps --no-index` (a fake PY
    that records its arguments; a real pip would reject the fake wheels)."""
    parts = tmp_path / "parts"
    assert _run("split", wheels, parts, "--max-mb", 1).returncode == 0
    log = tmp_path / "args.txt"
    fake = tmp_path / "fakepy"
    fake.write_text(f"#!/bin/sh\nfor a in \"$@\"; do echo \"$a\"; done > {log}\n"
                    f"for a in \"$@\"; do case \"$a\" in *.whl) cmp -s \"$a\" {wheels}/$(basename \"$a\") "
                    "|| exit 7;; esac; done\n")
    fake.chmod(0o755)
    r = _run("install", parts, "--python", fake)
    assert r.returncode == 0, r.stderr + r.stdout
    args = log.read_text().split()
    assert args[:5] == ["-m", "pip", "install", "--no-deps", "--no-index"]
    assert sorted(Path(a).name for a in args[5:]) == sorted(p.name for p in wheels.iterdir())
