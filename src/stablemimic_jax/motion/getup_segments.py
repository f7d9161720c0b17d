"""Get-up segmentation: LAFAN1 get-up clips cut into fall-to-stand segments (pure numpy).

:func:`find_getup_segments` (one motion dict), :func:`segment_getups` (a list). The
LAFAN1 ``fallAndGetUp*`` clips last 102-168 s and hold 12-33 falls each; a recovery episode that
follows a whole clip runs into new falls and its terminal target (the clip's last frame) lies
minutes away. They are cut into *fall-to-stand segments*, each its own clip whose last frame is a
stable standing pose. On one motion at its fps, with the pelvis (``RobotSpec.root_body``) height ``h``,
the torso (``RobotSpec.anchor_body``) up-axis and forward-axis z components and the pelvis horizontal
speed (numbers: the ``SEGMENT_*`` constants below)::

    down      h < 0.45 m                                                  (fallen / on the floor)
    standing  h >= 0.68 m and torso up-axis z >= 0.9 (trunk tilt <= 25.8 deg)
    stable    the first frame s of a standing run from which 0.5 s of standing follows with a
              mean horizontal pelvis speed <= 1.5 m/s (upright; walking allowed, running not)

For each standing run R with a stable frame s: let d be the last down frame between the end of
the previous stable run (clip start for the first) and R. No such frame: no segment (R followed
standing without a fall). Else the fall is the down episode after the last standing frame before
d, up to d; the segment **starts** at its first frame whose pelvis is within 0.03 m of the
episode's lowest pelvis height (the robot has landed: lying, sitting or on all fours) and **ends**
1.0 s into the stable standing (frame ``min(s + 1.0 s, end of R) - 1``). A segment thus holds one
fall's ground phase, the get-up and a short stable tail, and never a new fall. Segments shorter
than 1.5 s (tail included: a brief dip and straight back up) or longer than 15 s are dropped.
The *kind* comes from the start frame: ``prone`` when the pelvis is below 0.25 m (lying) and
the torso forward axis points down (z <= -0.6, face down), ``supine`` when lying with it
pointing up (z >= 0.6, face up), else ``other`` (sitting, kneeling, on all fours, on the side). A segment is the clip's arrays sliced (velocities stay the
clip's central differences), named ``<clip>:segNN``. The embedded ``motions/getup_prone.csv`` and
``getup_supine.csv`` are one segment each (the whole clip but its last 0.12 s). The table for
the six LAFAN1 clips is ``docs/getup_segments.md``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from stablemimic_jax.robots import RobotSpec, get_robot
from stablemimic_jax.motion.io import MOTION_ARRAYS, Motion, MotionFormatError, validate_motion

# The segmentation rule (module docstring), one constant per number.
SEGMENT_DOWN_HEIGHT = 0.45       # m: pelvis below this -> a "down" (fallen) frame
SEGMENT_STAND_HEIGHT = 0.68      # m: pelvis at or above this (and an upright trunk) -> standing
SEGMENT_STAND_UPRIGHT = 0.9      # torso up-axis z at least this for standing (tilt <= 25.8 deg)
SEGMENT_STAND_HOLD_S = 0.5       # s of standing that make a stable stand ...
SEGMENT_STAND_MAX_SPEED = 1.5    # ... with a mean horizontal pelvis speed (m/s) at most this
SEGMENT_TAIL_S = 1.0             # s of the stable stand kept at the end of a segment
SEGMENT_LAND_TOL = 0.03          # m: a segment starts within this of the fall's lowest pelvis
SEGMENT_MIN_S = 1.5              # s: shorter segments (1.0 s stable tail included) are dropped
SEGMENT_MAX_S = 15.0             # s: longer segments are dropped
SEGMENT_LYING_HEIGHT = 0.25      # m: prone/supine need the start pelvis below this
SEGMENT_FACING = 0.6             # torso forward-axis z <= -0.6: face down; >= 0.6: face up
SEGMENT_KINDS: tuple[str, ...] = ("prone", "supine", "other")


@dataclass(frozen=True)
class GetupSegment:
    """One fall-to-stand segment of a get-up clip; frames index the source clip (inclusive)."""

    source: str          # clip_name of the source motion
    index: int           # 0-based among the kept segments of the source
    start: int           # first frame (landed after the fall)
    end: int             # last frame (SEGMENT_TAIL_S into the stable stand); the terminal target
    stand: int           # first frame of the stable stand the segment ends in
    kind: str            # one of SEGMENT_KINDS
    start_height: float  # pelvis height at the start frame (m)
    fps: float
    source_frames: int   # frames of the source clip

    @property
    def name(self) -> str:
        return f"{self.source}:seg{self.index:02d}"

    @property
    def num_frames(self) -> int:
        return self.end - self.start + 1

    @property
    def duration_s(self) -> float:
        return (self.end - self.start) / self.fps


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of every maximal run of True in a 1-D bool array, stop exclusive."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


def _segment_signals(m: Motion, robot: RobotSpec | None = None) -> dict[str, np.ndarray]:
    """Per-frame pelvis height, torso up/forward-axis z, pelvis horizontal speed (validated m);
    pelvis and torso are the robot's root and anchor bodies (default the G1)."""
    robot = robot or get_robot()
    names = [str(n) for n in m["body_names"]]
    pelvis, torso = names.index(robot.root_body), names.index(robot.anchor_body)
    w, x, y, z = np.moveaxis(m["body_quat_w"][:, torso].astype(np.float64), -1, 0)
    return {
        "height": m["body_pos_w"][:, pelvis, 2].astype(np.float64),
        "up_z": 1.0 - 2.0 * (x * x + y * y),      # z of the torso's local z axis in world
        "forward_z": 2.0 * (x * z - w * y),       # z of the torso's local x (forward) axis
        "speed": np.linalg.norm(m["body_lin_vel_w"][:, pelvis, :2].astype(np.float64), axis=-1),
    }


def _segment_kind(height: float, forward_z: float) -> str:
    if height < SEGMENT_LYING_HEIGHT:
        if forward_z <= -SEGMENT_FACING:
            return "prone"
        if forward_z >= SEGMENT_FACING:
            return "supine"
    return "other"


def _validated(motion: Mapping[str, Any], robot: RobotSpec | None = None) -> Motion:
    if not isinstance(motion, Mapping):
        raise MotionFormatError(f"expected a motion dict, got {type(motion).__name__}")
    name = str(motion.get("clip_name", "motion"))
    return validate_motion(motion, f"motion {name!r}", name, robot=robot)


def find_getup_segments(motion: Mapping[str, Any], robot: RobotSpec | None = None) -> list[GetupSegment]:
    """Fall-to-stand segments of one get-up motion dict, in time order (rule: module docstring).

    Segments are non-overlapping, inside the clip, start on a down frame and end on a standing
    frame of a stable stand; those outside [SEGMENT_MIN_S, SEGMENT_MAX_S] are dropped. Raises
    :class:`MotionFormatError` for a malformed motion (naming the field).
    """
    m = _validated(motion, robot)
    fps = float(m["fps"][0])
    sig = _segment_signals(m, robot)
    h, up_z, fwd_z = sig["height"], sig["up_z"], sig["forward_z"]
    num = len(h)
    hold = max(1, int(round(SEGMENT_STAND_HOLD_S * fps)))
    tail = max(1, int(round(SEGMENT_TAIL_S * fps)))
    down = h < SEGMENT_DOWN_HEIGHT
    standing = (h >= SEGMENT_STAND_HEIGHT) & (up_z >= SEGMENT_STAND_UPRIGHT)
    csum = np.concatenate([[0.0], np.cumsum(sig["speed"])])
    win_speed = (csum[hold:] - csum[:-hold]) / hold  # mean speed of frames k .. k+hold-1
    segments: list[GetupSegment] = []
    prev = 0  # end of the previous stable standing run
    for r0, r1 in _runs(standing):
        slow = np.flatnonzero(win_speed[r0:max(r0, r1 - hold + 1)] <= SEGMENT_STAND_MAX_SPEED)
        if slow.size == 0:
            continue  # too short or too fast: not a stable stand
        stand = r0 + int(slow[0])
        downs = prev + np.flatnonzero(down[prev:r0])
        prev = r1
        if downs.size == 0:
            continue  # no fall since the last stable stand
        last_down = int(downs[-1])
        stood = np.flatnonzero(standing[:last_down])
        first_down = int(stood[-1]) + 1 if stood.size else 0
        first_down += int(np.flatnonzero(down[first_down:last_down + 1])[0])
        low = h[first_down:last_down + 1]
        start = first_down + int(np.flatnonzero(low <= low.min() + SEGMENT_LAND_TOL)[0])
        end = min(stand + tail, r1) - 1
        if not SEGMENT_MIN_S <= (end - start) / fps <= SEGMENT_MAX_S:
            continue
        segments.append(GetupSegment(
            source=m["clip_name"], index=len(segments), start=start, end=end, stand=stand,
            kind=_segment_kind(float(h[start]), float(fwd_z[start])),
            start_height=float(h[start]), fps=fps, source_frames=num))
    return segments


def cut_segment(motion: Mapping[str, Any], segment: GetupSegment) -> Motion:
    """The motion dict of one segment: the clip's arrays sliced to frames start..end, named
    ``segment.name`` (velocities are the clip's own, not re-differentiated at the cut)."""
    m = _validated(motion)
    num = len(m["joint_pos"])
    if not 0 <= segment.start <= segment.end < num:
        raise MotionFormatError(
            f"segment {segment.name}: frames {segment.start}..{segment.end} are outside clip "
            f"{m['clip_name']!r} of {num} frames")
    return {**m, **{k: m[k][segment.start:segment.end + 1] for k in MOTION_ARRAYS},
            "clip_name": segment.name}


def segment_getups(motions: Sequence[Mapping[str, Any]], robot: RobotSpec | None = None
                   ) -> tuple[list[Motion], list[GetupSegment]]:
    """Replace each get-up motion by its fall-to-stand segments.

    Returns (segment motion dicts, their :class:`GetupSegment` metadata), aligned, in input and
    time order. A motion without any segment raises :class:`MotionFormatError` naming it (a get-up
    library entry that never falls and stands up again; train with ``segment_getups=False`` to use
    whole clips).
    """
    if not motions:
        raise MotionFormatError("segment_getups: no motions given")
    out: list[Motion] = []
    metas: list[GetupSegment] = []
    for motion in motions:
        m = _validated(motion, robot)
        segs = find_getup_segments(m, robot)
        if not segs:
            raise MotionFormatError(
                f"get-up motion {m['clip_name']!r}: no fall-to-stand segment (pelvis below "
                f"{SEGMENT_DOWN_HEIGHT} m, then >= {SEGMENT_STAND_HOLD_S} s standing with the pelvis "
                f">= {SEGMENT_STAND_HEIGHT} m, trunk upright, {SEGMENT_MIN_S}-{SEGMENT_MAX_S} s long)")
        out.extend(cut_segment(m, s) for s in segs)
        metas.extend(segs)
    return out, metas


def segment_table(segments: Sequence[GetupSegment]) -> list[dict[str, Any]]:
    """Per-source summary rows in first-seen order, then one ``clip="all"`` row. Keys: clip,
    source_s (source clip duration), count, prone, supine, other, min_s, mean_s, max_s, total_s
    (segment durations), coverage (fraction of the source frames inside segments), durations
    (tuple of the segment durations in s)."""
    if not segments:
        raise ValueError("segment_table: no segments")
    by_source: dict[str, list[GetupSegment]] = {}
    for s in segments:
        by_source.setdefault(s.source, []).append(s)

    def row(clip: str, segs: Sequence[GetupSegment], sources: Sequence[GetupSegment]) -> dict[str, Any]:
        d = np.array([s.duration_s for s in segs])
        return dict(
            clip=clip, source_s=sum((s.source_frames - 1) / s.fps for s in sources), count=len(segs),
            **{k: sum(s.kind == k for s in segs) for k in SEGMENT_KINDS},
            min_s=float(d.min()), mean_s=float(d.mean()), max_s=float(d.max()), total_s=float(d.sum()),
            coverage=sum(s.num_frames for s in segs) / sum(s.source_frames for s in sources),
            durations=tuple(float(x) for x in d))

    rows = [row(src, segs, segs[:1]) for src, segs in by_source.items()]
    rows.append(row("all", segments, [segs[0] for segs in by_source.values()]))
    return rows


def segment_table_markdown(segments: Sequence[GetupSegment]) -> str:
    """The segment table as Markdown: one summary row per source clip and a total, then one row
    per segment (frames at the clips' fps, times in s)."""
    rows = segment_table(segments)
    lines = [
        "| clip | clip s | segments | prone | supine | other | min s | mean s | max s | total s | coverage |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        clip = "**all**" if r["clip"] == "all" else f"`{r['clip']}`"
        lines.append(
            f"| {clip} | {r['source_s']:.1f} | {r['count']} | {r['prone']} | {r['supine']} | "
            f"{r['other']} | {r['min_s']:.2f} | {r['mean_s']:.2f} | {r['max_s']:.2f} | "
            f"{r['total_s']:.1f} | {100 * r['coverage']:.0f} % |")
    lines += [
        "",
        "| segment | kind | start frame | end frame | start s | duration s | start pelvis m |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for s in segments:
        lines.append(f"| `{s.name}` | {s.kind} | {s.start} | {s.end} | {s.start / s.fps:.2f} | "
                     f"{s.duration_s:.2f} | {s.start_height:.2f} |")
    return "\n".join(lines) + "\n"
