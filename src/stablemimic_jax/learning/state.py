"""Training-state helpers shared by the learners and by the run's checkpoint I/O (which sits
above the learners and imports these, never the reverse)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

GUARD_METRIC = "guard/nonfinite_update"  # 1.0 when an update skipped itself (non-finite); read by runs.runctl
# The first minibatch's loss terms and gradient norms (learning/ppo.py; read by runs.runctl.likely_cause)
DIAG_PREFIX = "diag/first_step/"
STEP_BASE = 1 << 30  # env_steps is stored as two int32 words (hi, lo): hi * STEP_BASE + lo


def strong_types(tree):
    """Drop weak types so that restored checkpoints match the compiled signatures exactly."""
    return jax.tree.map(lambda x: x.astype(x.dtype) if isinstance(x, jax.Array) else x, tree)


def env_steps_of(ts) -> int:
    """The training state's env-step counter as a Python int."""
    hi, lo = (int(v) for v in np.asarray(jax.device_get(ts.env_steps)))
    return hi * STEP_BASE + lo


def all_finite(tree) -> jax.Array:
    """() bool: every floating leaf of ``tree`` is finite (traceable: the trainer's in-jit NaN
    guard uses it too)."""
    flags = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack(flags)) if flags else jnp.bool_(True)
