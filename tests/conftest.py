"""Shared, session-scoped fixtures: real LAFAN1 clips from ../shared, one compiled env batch.

Each new MJX batch shape is a fresh compile (tens of seconds on 2 CPU cores), so every env test
shares the one `env_batch` fixture below.

One persistent JAX compilation cache serves the whole session and every subprocess it starts
(``JAX_COMPILATION_CACHE_DIR`` is inherited): a program compiled once, in this process or in a
subprocess `train` / evaluator / notebook kernel, loads from the cache wherever it is compiled
again (jax's cache key strips debug info, so frozen copies of the code hit too). Its folder is a
fresh temporary one removed at exit, unless ``$JAX_COMPILATION_CACHE_DIR`` is already set.
"""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from pathlib import Path

from stablemimic_jax.xla_flags import add_xla_flags

# The tests are compile-bound (MJX programs, tiny batches, a few steps each): XLA's CPU backend at
# its lowest optimization level compiles them about a fifth faster (tests/test_wm.py's two learner
# tests, 425 -> 335 s on 2 cores) and the few steps they run do not notice. Set before jax starts
# its backend, and inherited by every subprocess (train, evaluate, the notebook kernel); a flag
# already in $XLA_FLAGS is kept as given. Tests only: training and evaluation keep XLA's defaults.
TEST_XLA_FLAGS = ("--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true")
add_xla_flags(*TEST_XLA_FLAGS)

import jax  # noqa: E402
import pytest  # noqa: E402

if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    _cache = tempfile.mkdtemp(prefix="stablemimic-test-jax-cache-")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
# only programs worth it (the env / trainer compiles take seconds to minutes; tiny jits don't)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))
COMPILE_CACHE = Path(os.environ["JAX_COMPILATION_CACHE_DIR"])

from stablemimic_jax.paths import lafan_dir  # noqa: E402  $STABLEMIMIC_LAFAN_DIR or ../shared/data/lafan1_g1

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


@pytest.fixture(scope="session")
def tiny():
    """(config, Trainer) of the tests' tiny config (tests/tiny_config.py), shared by test_learning
    and test_train: its init / rollout / update compile once per session."""
    from stablemimic_jax import config as Cfg
    from stablemimic_jax.learning import ppo as TR
    from tiny_config import TINY, motion_fields

    cfg = Cfg.make_config("moe", "smoke", TINY, iterations=1, clip_frames=300, checkpoint_every=0, **motion_fields())
    return cfg, TR.Trainer(cfg)


# ---------------------------------------------------------------------------------------------
# Parallel runs (pytest-xdist; pyproject's addopts: `-n auto --dist loadgroup`). Each worker is a
# process with its own session fixtures, so the tests that share a compiled program run on one
# worker: one group per module, test_learning + test_train together (the `tiny` trainer),
# test_env + test_physics_backend together (`env_batch`). Programs compiled by one worker load
# from the shared persistent cache above in the other. The longest groups are handed out first
# (the order below: measured in CI, slowest first), so the two workers end close together.
_SHARED_GROUPS = {"test_learning": "tiny_trainer", "test_train": "tiny_trainer",
                  "test_env": "env_batch", "test_physics_backend": "env_batch"}
_LONGEST_FIRST = ("tiny_trainer", "test_wm", "test_multidevice", "test_notebook", "env_batch", "test_stand",
                  "test_toy_robot", "test_model")
GB_PER_WORKER = 6  # peak resident memory of one worker (a trainer + its compiles) is about 4-5 GB


def _group_of(item) -> str:
    stem = Path(str(item.fspath)).stem
    return _SHARED_GROUPS.get(stem, stem)


def pytest_xdist_auto_num_workers(config) -> int:
    """`-n auto`: one worker per core, at most as many as the memory holds (GB_PER_WORKER each),
    at most 4 (the groups above do not balance over more)."""
    if os.environ.get("PYTEST_XDIST_AUTO_NUM_WORKERS"):
        return int(os.environ["PYTEST_XDIST_AUTO_NUM_WORKERS"])
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    try:
        mem_gb = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError, AttributeError):
        mem_gb = 2 * GB_PER_WORKER
    return max(1, min(cores, int(mem_gb // GB_PER_WORKER), 4))


def pytest_collection_modifyitems(config, items):
    # Collection happens in the workers, where xdist has set `dist` to "no": a worker is known by
    # its `workerinput`. A serial run (no workers) keeps the file order.
    if not hasattr(config, "workerinput"):
        return
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_group_of(item)))
    rank = {g: i for i, g in enumerate(_LONGEST_FIRST)}
    items.sort(key=lambda it: rank.get(_group_of(it), len(rank)))  # stable: file order within a group
