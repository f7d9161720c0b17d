"""Where the repository's files live: the repo root, the embedded default motions, the LAFAN1
clips and the robot folders (one place for every module, CLI and test that needs a path)."""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
MOTIONS_DIR = REPO_ROOT / "motions"
ROBOTS_DIR = REPO_ROOT / "robots"

# The embedded default clips (strings: they are stored in TrainConfig / config.json as such).
DEFAULT_MOTIONS = (str(MOTIONS_DIR / "dance_default.csv"),)
DEFAULT_GETUP_MOTIONS = (str(MOTIONS_DIR / "getup_prone.csv"), str(MOTIONS_DIR / "getup_supine.csv"))
# The static-standing command (the ``stand`` preset): the default joint pose, held for 25 s.
STAND_MOTION = str(MOTIONS_DIR / "stand.csv")


def lafan_dir() -> Path:
    """The LAFAN1 G1 clips: ``$STABLEMIMIC_LAFAN_DIR``, else ``../shared/data/lafan1_g1`` beside the repo."""
    env = os.environ.get("STABLEMIMIC_LAFAN_DIR")
    return Path(env) if env else REPO_ROOT.parent / "shared" / "data" / "lafan1_g1"


def default_robot_dir(name: str = "g1") -> Path:
    """``robots/<name>`` of the repo (the MJCF folder of one robot; no override, no existence check)."""
    return ROBOTS_DIR / name
