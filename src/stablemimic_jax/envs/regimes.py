"""The regime ids and names (the paper's three regimes): one home for env, rewards, observations,
the trainer's per-regime metrics and the run log."""

TRACKING, RECOVERY, TRANSITION = 0, 1, 2  # regime ids
REGIME_NAMES = ("tracking", "recovery", "transition")  # indexed by the regime ids
