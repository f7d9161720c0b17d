"""Failure-adaptive reset sampler (the paper's "failure-adaptive sampler").

Every clip of a motion library is cut into phase bins of `bin_seconds`. Each bin keeps an
exponential moving average of its failure rate: failures that happened while the reference was
in the bin, per control step spent in the bin (the "failed phase bins": a failure is credited
to the bin where it happened, as BeyondMimic's adaptive sampling does, not to the bin the
episode started in). Reset frames are drawn from
p(bin) = (1 - mix) * uniform-over-frames + mix * failure-weighted,  then uniformly inside the
bin. The state lives in the training state and is updated after every rollout.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class BinTable:
    """Static phase bins of one motion library (global frame indices)."""

    start: jax.Array   # (n_bins,) int32 first global frame of the bin
    length: jax.Array  # (n_bins,) int32 frames in the bin
    clip: jax.Array    # (n_bins,) int32 clip of the bin
    frame_bin: jax.Array  # (total_frames,) int32 bin of each global frame

    @property
    def num_bins(self) -> int:
        return int(self.start.shape[0])

    @staticmethod
    def build(offsets, lengths, frames_per_bin: int) -> "BinTable":
        offsets = np.asarray(offsets, dtype=np.int64)
        lengths = np.asarray(lengths, dtype=np.int64)
        starts, lens, clips = [], [], []
        for c, (o, n) in enumerate(zip(offsets, lengths)):
            for s in range(0, int(n), frames_per_bin):
                starts.append(o + s)
                lens.append(min(frames_per_bin, int(n) - s))
                clips.append(c)
        total = int(offsets[-1] + lengths[-1])
        frame_bin = np.zeros(total, dtype=np.int32)
        for b, (s, n) in enumerate(zip(starts, lens)):
            frame_bin[s:s + n] = b
        return BinTable(jnp.asarray(starts, jnp.int32), jnp.asarray(lens, jnp.int32),
                        jnp.asarray(clips, jnp.int32), jnp.asarray(frame_bin))


@struct.dataclass
class SamplerState:
    """Per-bin failure-rate EMA for the command (tracking) and get-up (recovery) libraries."""

    cmd_failure: jax.Array  # (n_cmd_bins,)
    get_failure: jax.Array  # (n_get_bins,)

    @staticmethod
    def init(cmd_bins: BinTable, get_bins: BinTable) -> "SamplerState":
        return SamplerState(jnp.zeros(cmd_bins.num_bins), jnp.zeros(get_bins.num_bins))


def last_frames(table: BinTable, offsets, lengths, frames: int) -> BinTable:
    """The bins cut to the last ``frames`` frames of each clip (earlier bins get length 0, so they
    are never drawn): the draw table of a start window. ``frame_bin`` is unchanged, so failures
    are still credited to the full bins."""
    ends = jnp.asarray(offsets)[table.clip] + jnp.asarray(lengths)[table.clip]
    lo = jnp.maximum(table.start, ends - frames)
    return table.replace(start=lo.astype(jnp.int32),
                         length=jnp.maximum(table.start + table.length - lo, 0).astype(jnp.int32))


def bin_probabilities(failure: jax.Array, table: BinTable, mix: float) -> jax.Array:
    """p = (1 - mix) * frames/total + mix * failure-weighted; sums to 1."""
    uniform = table.length / jnp.sum(table.length)
    f = failure + 1e-6
    weighted = f * table.length / jnp.sum(f * table.length)
    return (1.0 - mix) * uniform + mix * weighted


def sample_frame(rng: jax.Array, probs: jax.Array, table: BinTable) -> tuple[jax.Array, jax.Array]:
    """Draw (global frame, bin) with bin ~ probs and the frame uniform inside the bin."""
    k1, k2 = jax.random.split(rng)
    b = jax.random.categorical(k1, jnp.log(probs))
    u = jax.random.uniform(k2)
    frame = table.start[b] + jnp.minimum((u * table.length[b]).astype(jnp.int32), table.length[b] - 1)
    return frame, b


def update_failures(failure: jax.Array, bins: jax.Array, visited: jax.Array, failed: jax.Array,
                    ema: float) -> jax.Array:
    """Move each bin's failure EMA toward its failure rate in this batch of steps.

    ``bins``: the bin each step was in; ``visited``: 1 for steps counted in this library;
    ``failed``: 1 where the episode failed on that step. rate = failures / visited steps."""
    visited = visited.astype(jnp.float32).reshape(-1)
    n = jnp.zeros_like(failure).at[bins.reshape(-1)].add(visited)
    k = jnp.zeros_like(failure).at[bins.reshape(-1)].add(visited * failed.astype(jnp.float32).reshape(-1))
    rate = k / jnp.maximum(n, 1.0)
    return jnp.where(n > 0, failure + ema * (rate - failure), failure)


def update_from_rollout(state: SamplerState, info: dict, ema: float) -> SamplerState:
    """Sampler update from a rollout's per-step ``info`` (``sampler_library`` 0 command / 1 get-up,
    ``sampler_bin``, ``failed``): each library's bins get the failures that happened in them."""
    lib, b, failed = info["sampler_library"], info["sampler_bin"], info["failed"]
    on_cmd, on_get = lib == 0, lib == 1
    return SamplerState(
        cmd_failure=update_failures(state.cmd_failure, jnp.where(on_cmd, b, 0), on_cmd, failed, ema),
        get_failure=update_failures(state.get_failure, jnp.where(on_get, b, 0), on_get, failed, ema))
