"""The tests' one tiny training config (4 envs x 4 steps, 1 epoch x 2 minibatches, clips cut to
300 frames): conftest's session fixture `tiny` compiles one Trainer of it for test_learning and
test_train together."""

from __future__ import annotations

from pathlib import Path

from stablemimic_jax import paths as P

REPO = Path(__file__).resolve().parents[1]
LAFAN = REPO.parent / "shared" / "data" / "lafan1_g1"
TINY = ["ppo.num_envs=4", "ppo.rollout_steps=4", "ppo.epochs=1", "ppo.minibatches=2"]


def motion_args() -> list[str]:
    """The embedded defaults once they exist, else two LAFAN clips."""
    if all(Path(p).is_file() for p in P.DEFAULT_MOTIONS + P.DEFAULT_GETUP_MOTIONS):
        return []
    return ["--motions", str(LAFAN / "dance1_subject1.csv"),
            "--getup-motions", str(LAFAN / "fallAndGetUp1_subject1.csv")]


def motion_fields() -> dict:
    a = motion_args()
    if not a:
        return {}
    return dict(motions=(a[1],), getup_motions=(a[3],))
