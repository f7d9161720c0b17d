"""The module layering: the CPU evaluator, export and checkpoint I/O sit below the trainer.

Each check runs in a fresh interpreter, so modules imported by other tests of the session
cannot hide (or fake) an import.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

TRAINER_MODULES = ("stablemimic_jax.train", "stablemimic_jax.trainer")


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=600)


def test_evaluator_export_and_checkpoint_io_do_not_import_the_trainer():
    code = (
        "import sys\n"
        "import stablemimic_jax.evaluation, stablemimic_jax.export, stablemimic_jax.checkpoint as C\n"
        "from stablemimic_jax.config import config_to_dict, make_config\n"
        "cfg = make_config('moe', 'smoke')\n"
        "assert C.config_from_dict(config_to_dict(cfg)) == cfg  # what reading a checkpoint's config runs\n"
        f"bad = [m for m in {TRAINER_MODULES!r} if m in sys.modules]\n"
        "assert not bad, bad\n"
        "print('OK')\n")
    r = _run(code)
    assert r.returncode == 0 and "OK" in r.stdout, r.stdout[-3000:] + r.stderr[-3000:]


def test_config_and_checkpoint_sources_name_no_trainer_import():
    """No lazy ``from stablemimic_jax.train(er) import`` hides inside a function either."""
    src = REPO / "src" / "stablemimic_jax"
    for name in ("config.py", "checkpoint.py", "paths.py", "export.py", "evaluation.py", "losses.py", "runlog.py"):
        text = (src / name).read_text()
        for mod in TRAINER_MODULES:
            short = mod.rsplit(".", 1)[1]
            assert f"from {mod} import" not in text and f"import {mod}" not in text, (name, mod)
            assert f"from stablemimic_jax import {short}" not in text, (name, mod)
