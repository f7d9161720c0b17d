"""Shared, session-scoped fixtures: real LAFAN1 clips from ../shared, one compiled env batch.

Each new MJX batch shape is a fresh compile (tens of seconds on 2 CPU cores), so every env test
shares the one `env_batch` fixture below.
"""

from __future__ import annotations

from pathlib import Path

import jax
import pytest

from stablemimic_jax.paths import lafan_dir  # $STABLEMIMIC_LAFAN_DIR or ../shared/data/lafan1_g1

REPO = Path(__file__).resolve().parents[1]
BATCH = 4


# The clips the real-data tests read; the data counts as present only when these files are.
LAFAN_CLIPS = ("dance1_subject1", "fallAndGetUp1_subject1")


def lafan_available(d: Path | None = None) -> bool:
    """One rule for every test module: the folder holds the clips the tests read (an existing but
    empty or partial folder counts as absent, so those tests skip instead of failing)."""
    d = lafan_dir() if d is None else d
    return all((d / f"{name}.csv").is_file() for name in LAFAN_CLIPS)


def lafan_missing_reason(d: Path | None = None) -> str:
    d = lafan_dir() if d is None else d
    return f"LAFAN1 G1 clips ({', '.join(LAFAN_CLIPS)}) not found in {d} (set STABLEMIMIC_LAFAN_DIR)"


@pytest.fixture(scope="session")
def lafan() -> Path:
    d = lafan_dir()
    if not lafan_available(d):
        pytest.skip(lafan_missing_reason(d))
    return d


@pytest.fixture(scope="session")
def libraries(lafan):
    """(command, get-up) libraries, key bodies only: one real dance clip, and one real get-up clip
    cut into its fall-to-stand segments (as the trainer's default ``segment_getups=True`` does)."""
    from stablemimic_jax.robots import g1
    from stablemimic_jax.motion import library as motion

    clip = lambda name: motion.convert(motion.load_csv(lafan / f"{name}.csv"), name=name)
    segments, _ = motion.segment_getups([clip("fallAndGetUp1_subject1")])
    return (motion.MotionLibrary.from_motions([clip("dance1_subject1")], body_names=g1.KEY_BODIES),
            motion.MotionLibrary.from_motions(segments, body_names=g1.KEY_BODIES))


class EnvBatch:
    """One G1Env with jitted, vmapped reset/step at batch BATCH, compiled once per session."""

    def __init__(self, libraries):
        from stablemimic_jax.envs.env import G1Env

        self.env = G1Env(*libraries)
        self.sampler = self.env.init_sampler()
        self.reset = jax.jit(jax.vmap(self.env.reset, in_axes=(0, None)))
        self.step = jax.jit(jax.vmap(self.env.step, in_axes=(0, 0, None)))
        self.state0 = self.reset(jax.random.split(jax.random.PRNGKey(0), BATCH), self.sampler)


@pytest.fixture(scope="session")
def env_batch(libraries) -> EnvBatch:
    return EnvBatch(libraries)
