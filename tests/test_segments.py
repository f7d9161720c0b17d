"""Get-up segmentation: fall-to-stand segments of the LAFAN1 get-up clips, the embedded get-ups,
toy pelvis-height profiles, the segmented MotionLibrary / env terminal frame, the trainer switch.

Real-data tests read the LAFAN1 G1 CSVs through the `lafan` fixture (skipped when absent).
"""

from __future__ import annotations

import functools
import re
from pathlib import Path

import numpy as np
import pytest

from stablemimic_jax.robots import g1
from stablemimic_jax.motion import getup_segments as S
from stablemimic_jax.motion import library as M
from stablemimic_jax.motion import io as MIO

REPO = Path(__file__).resolve().parents[1]
FPS = 50.0
HOLD = int(round(S.SEGMENT_STAND_HOLD_S * FPS))
TAIL = int(round(S.SEGMENT_TAIL_S * FPS))


@functools.cache
def _convert(path: Path) -> dict:
    return M.convert(M.load_csv(path), name=path.stem)


@pytest.fixture(scope="module")
def real(lafan):
    """{clip: (motion, segments)} for the six LAFAN1 get-up clips."""
    return {n: (m, S.find_getup_segments(m))
            for n in M.SUBSETS["getup"] for m in [_convert(lafan / f"{n}.csv")]}


def _signals(m):
    return S._segment_signals(S._validated(m))


def _is_standing(sig, k):
    return sig["height"][k] >= S.SEGMENT_STAND_HEIGHT and sig["up_z"][k] >= S.SEGMENT_STAND_UPRIGHT


# ----------------------------------------------------------------------------- real clips
def test_real_segments_start_down_end_standing_inside_clip(real):
    for name, (m, segs) in real.items():
        sig = _signals(m)
        h, num = sig["height"], len(m["joint_pos"])
        assert len(segs) >= 10, (name, len(segs))
        prev_end = -1
        for i, s in enumerate(segs):
            assert s.source == name and s.index == i and s.name == f"{name}:seg{i:02d}"
            assert s.fps == FPS and s.source_frames == num
            assert prev_end < s.start <= s.stand <= s.end < num, s  # in bounds, ordered, disjoint
            prev_end = s.end
            assert h[s.start] < S.SEGMENT_DOWN_HEIGHT, s  # starts down (landed)
            assert s.start_height == pytest.approx(h[s.start])
            # ends in a stable stand: standing from `stand` to the end, held and slow
            stand = np.arange(s.stand, s.end + 1)
            assert all(_is_standing(sig, k) for k in stand), s
            assert s.end - s.stand + 1 == TAIL or s.end == num - 1 or not _is_standing(sig, s.end + 1), s
            assert all(_is_standing(sig, k) for k in range(s.stand, s.stand + HOLD)), s
            assert sig["speed"][s.stand:s.stand + HOLD].mean() <= S.SEGMENT_STAND_MAX_SPEED, s
            assert S.SEGMENT_MIN_S <= s.duration_s <= S.SEGMENT_MAX_S, s
            # never a new fall inside: no down frame after the first standing frame
            inside = np.arange(s.start, s.end + 1)
            st = inside[(h[inside] >= S.SEGMENT_STAND_HEIGHT) & (sig["up_z"][inside] >= S.SEGMENT_STAND_UPRIGHT)]
            assert not np.any(h[st[0]:s.end + 1] < S.SEGMENT_DOWN_HEIGHT), s
            # the kind follows the start pose
            f = sig["forward_z"][s.start]
            lying = h[s.start] < S.SEGMENT_LYING_HEIGHT
            want = "prone" if lying and f <= -S.SEGMENT_FACING else "supine" if lying and f >= S.SEGMENT_FACING else "other"
            assert s.kind == want, s


def test_real_segment_table_counts_and_sums(real):
    segs = [s for _, ss in real.values() for s in ss]
    rows = S.segment_table(segs)
    assert [r["clip"] for r in rows] == [*M.SUBSETS["getup"], "all"]
    for r in rows:
        assert r["prone"] + r["supine"] + r["other"] == r["count"] == len(r["durations"])
        assert r["min_s"] == min(r["durations"]) and r["max_s"] == max(r["durations"])
        assert r["mean_s"] == pytest.approx(np.mean(r["durations"]))
        assert r["total_s"] == pytest.approx(sum(r["durations"]))
        assert 0.0 < r["coverage"] < 1.0
    total = rows[-1]
    assert total["count"] == sum(r["count"] for r in rows[:-1]) == len(segs)
    for k in S.SEGMENT_KINDS:
        assert total[k] == sum(r[k] for r in rows[:-1]) > 0, k
    for r, (name, (m, ss)) in zip(rows, real.items()):
        assert r["count"] == len(ss)
        assert r["durations"] == tuple(s.duration_s for s in ss)
        assert r["source_s"] == pytest.approx((len(m["joint_pos"]) - 1) / FPS)
        assert r["coverage"] == pytest.approx(sum(s.end - s.start + 1 for s in ss) / len(m["joint_pos"]))
    # far shorter than the clips: an episode no longer follows a clip into new falls
    assert 1.0 <= total["min_s"] and total["max_s"] <= 15.0 and total["mean_s"] < 10.0


def test_committed_segment_table_matches_the_code(real):
    """docs/getup_segments.md holds the table this code computes for the six clips."""
    doc = (REPO / "docs" / "getup_segments.md").read_text()
    got = re.search(r"<!-- segment-table:begin -->\n(.*?)<!-- segment-table:end -->", doc, re.S)
    assert got, "docs/getup_segments.md lacks the segment-table markers"
    segs = [s for _, ss in real.values() for s in ss]
    assert got.group(1) == S.segment_table_markdown(segs)


def test_segment_motions_are_slices_named_by_segment(real):
    m, segs = real["fallAndGetUp1_subject1"]
    motions, meta = S.segment_getups([m])
    assert meta == segs and len(motions) == len(segs)
    for seg, sm in zip(segs, motions):
        assert sm["clip_name"] == seg.name
        for k in MIO.MOTION_ARRAYS:
            np.testing.assert_array_equal(sm[k], m[k][seg.start:seg.end + 1])


# ----------------------------------------------------------------------------- embedded clips
@pytest.mark.parametrize("name,kind", [("getup_prone", "prone"), ("getup_supine", "supine")])
def test_embedded_getups_are_one_segment_each(name, kind):
    m = _convert(REPO / "motions" / f"{name}.csv")
    num = len(m["joint_pos"])
    (seg,) = S.find_getup_segments(m)
    assert seg.kind == kind and seg.start == 0
    assert num - 1 - seg.end <= round(0.2 * FPS), (seg, num)  # the whole clip but its last 0.2 s at most
    motions, meta = S.segment_getups([m])
    assert meta == [seg] and len(motions[0]["joint_pos"]) == seg.num_frames


# ----------------------------------------------------------------------------- toy profiles
def _toy(keys, *, speed=None, name="toy"):
    """A motion dict with every body at the pelvis trajectory: `keys` = [(frame, height, pitch)]
    piecewise linear (pitch about y, rad: +pi/2 lies face down, -pi/2 face up); `speed` (T,) the
    horizontal speed along x (m/s, default still)."""
    frames, heights, pitches = (np.array(c, dtype=np.float64) for c in zip(*keys))
    num = int(frames[-1]) + 1
    k = np.arange(num)
    h, pitch = np.interp(k, frames, heights), np.interp(k, frames, pitches)
    v = np.zeros(num) if speed is None else np.asarray(speed, np.float64)
    pos = np.stack([np.cumsum(v) / FPS, np.zeros(num), h], -1)
    quat = np.stack([np.cos(pitch / 2), np.zeros(num), np.sin(pitch / 2), np.zeros(num)], -1)
    nb = len(MIO.model_body_names())
    tile = lambda a: np.repeat(a[:, None], nb, axis=1).astype(np.float32)
    return {
        "fps": np.array([FPS]), "joint_pos": np.zeros((num, 29), np.float32),
        "joint_vel": np.zeros((num, 29), np.float32), "body_pos_w": tile(pos),
        "body_quat_w": tile(quat), "body_lin_vel_w": tile(np.gradient(pos, 1 / FPS, axis=0)),
        "body_ang_vel_w": np.zeros((num, nb, 3), np.float32), "clip_name": name,
    }


UP, DOWN_FACE, UP_FACE = 0.0, np.pi / 2, -np.pi / 2
STAND_H, LIE_H = 0.78, 0.10


def _first_standing(rise_start, rise_len):
    """Frame at which a linear rise from (LIE_H, lying) to (STAND_H, upright) becomes standing."""
    k = np.arange(rise_len + 1)
    frac = k / rise_len
    h = LIE_H + (STAND_H - LIE_H) * frac
    up = np.cos(np.pi / 2 * (1 - frac))
    return rise_start + int(np.flatnonzero((h >= S.SEGMENT_STAND_HEIGHT) & (up >= S.SEGMENT_STAND_UPRIGHT))[0])


def test_toy_down_up_down_up_gives_two_segments():
    # stand | fall (5 frames) | lie face down | rise (50) | stand | fall | lie face up | rise | stand
    m = _toy([(0, STAND_H, UP), (100, STAND_H, UP), (105, LIE_H, DOWN_FACE), (200, LIE_H, DOWN_FACE),
              (250, STAND_H, UP), (400, STAND_H, UP), (405, LIE_H, UP_FACE), (500, LIE_H, UP_FACE),
              (550, STAND_H, UP), (699, STAND_H, UP)])
    a, b = S.find_getup_segments(m)
    s0, s1 = _first_standing(200, 50), _first_standing(500, 50)
    assert (a.start, a.stand, a.end, a.kind) == (105, s0, s0 + TAIL - 1, "prone")
    assert (b.start, b.stand, b.end, b.kind) == (405, s1, s1 + TAIL - 1, "supine")
    assert a.start_height == pytest.approx(LIE_H, abs=1e-6)
    assert a.duration_s == pytest.approx((s0 + TAIL - 1 - 105) / FPS)


def test_toy_start_is_the_landing_and_kind_other_when_sitting():
    # a slow slide down to the floor (sitting: trunk upright), then up again
    m = _toy([(0, STAND_H, UP), (50, STAND_H, UP), (150, 0.15, UP), (250, 0.15, UP),
              (300, STAND_H, UP), (400, STAND_H, UP)])
    (s,) = S.find_getup_segments(m)
    h = 0.15 + (STAND_H - 0.15) * (1 - (np.arange(50, 151) - 50) / 100)
    land = 50 + int(np.flatnonzero(h <= 0.15 + S.SEGMENT_LAND_TOL)[0])
    assert s.start == land and s.kind == "other"


def test_toy_clip_starting_on_the_floor_and_ending_standing():
    m = _toy([(0, LIE_H, UP_FACE), (60, LIE_H, UP_FACE), (110, STAND_H, UP), (160, STAND_H, UP)])
    (s,) = S.find_getup_segments(m)
    stand = _first_standing(60, 50)
    assert (s.start, s.stand, s.kind) == (0, stand, "supine")
    assert s.end == min(stand + TAIL, 161) - 1


def test_toy_get_up_into_a_sprint_is_no_stable_stand():
    """Rise, sprint at 3 m/s, fall again, rise, stand still: only the second fall is a segment, and
    it does not start at the first fall."""
    keys = [(0, STAND_H, UP), (50, STAND_H, UP), (55, LIE_H, DOWN_FACE), (120, LIE_H, DOWN_FACE),
            (170, STAND_H, UP), (260, STAND_H, UP), (265, LIE_H, UP_FACE), (330, LIE_H, UP_FACE),
            (380, STAND_H, UP), (480, STAND_H, UP)]
    speed = np.zeros(481)
    speed[165:262] = 3.0
    (s,) = S.find_getup_segments(_toy(keys, speed=speed))
    assert s.start == 265 and s.stand == _first_standing(330, 50) and s.kind == "supine"
    # the same profile without the sprint has both
    assert [x.start for x in S.find_getup_segments(_toy(keys))] == [55, 265]


def test_toy_short_stand_between_falls_is_not_a_segment_end():
    # up for 0.3 s only (< SEGMENT_STAND_HOLD_S), down again, then a real stand
    keys = [(0, STAND_H, UP), (50, STAND_H, UP), (55, LIE_H, DOWN_FACE), (120, LIE_H, DOWN_FACE),
            (170, STAND_H, UP), (185, STAND_H, UP), (190, LIE_H, DOWN_FACE), (260, LIE_H, DOWN_FACE),
            (310, STAND_H, UP), (420, STAND_H, UP)]
    (s,) = S.find_getup_segments(_toy(keys))
    assert s.start == 190 and s.stand == _first_standing(260, 50)


def test_toy_duration_limits_drop_segments():
    too_long = _toy([(0, STAND_H, UP), (50, STAND_H, UP), (55, LIE_H, DOWN_FACE),
                     (55 + int(20 * FPS), LIE_H, DOWN_FACE), (105 + int(20 * FPS), STAND_H, UP),
                     (200 + int(20 * FPS), STAND_H, UP)])
    assert S.find_getup_segments(too_long) == []
    # a brief dip below the down height and straight back up: 1.06 s with the tail < SEGMENT_MIN_S
    dip = _toy([(0, STAND_H, UP), (50, STAND_H, UP), (55, 0.40, UP), (60, STAND_H, UP), (200, STAND_H, UP)])
    assert S.find_getup_segments(dip) == []
    # the same dip held 0.5 s on the floor is kept (start at the lowest point, 55)
    held = _toy([(0, STAND_H, UP), (50, STAND_H, UP), (55, 0.40, UP), (80, 0.40, UP), (85, STAND_H, UP),
                 (200, STAND_H, UP)])
    (s,) = S.find_getup_segments(held)
    assert s.start == 55 and s.duration_s >= S.SEGMENT_MIN_S


def test_no_segment_and_bad_input_raise_clear_errors():
    standing = _toy([(0, STAND_H, UP), (200, STAND_H, UP)], name="just_standing")
    assert S.find_getup_segments(standing) == []
    with pytest.raises(M.MotionFormatError, match="just_standing.*no fall-to-stand segment"):
        S.segment_getups([standing])
    with pytest.raises(M.MotionFormatError, match="no motions"):
        S.segment_getups([])
    bad = {k: v for k, v in standing.items() if k != "body_pos_w"}
    with pytest.raises(M.MotionFormatError, match="body_pos_w"):
        S.find_getup_segments(bad)
    short = dict(standing, body_quat_w=standing["body_quat_w"][:10])
    with pytest.raises(M.MotionFormatError, match="body_quat_w"):
        S.find_getup_segments(short)
    seg = S.GetupSegment(source="just_standing", index=0, start=150, end=250, stand=200, kind="other",
                         start_height=0.1, fps=FPS, source_frames=201)
    with pytest.raises(M.MotionFormatError, match="150..250 are outside clip 'just_standing' of 201"):
        S.cut_segment(standing, seg)
    with pytest.raises(ValueError, match="no segments"):
        S.segment_table([])


# ----------------------------------------------------------------------------- library / env / trainer
def test_library_of_segments_ends_each_clip_at_the_segment_end(real, tmp_path):
    m, segs = real["fallAndGetUp1_subject1"]
    motions, _ = S.segment_getups([m])
    lib = M.MotionLibrary.from_motions(motions, body_names=g1.KEY_BODIES)
    lengths = np.array([s.num_frames for s in segs])
    np.testing.assert_array_equal(np.asarray(lib.lengths), lengths)
    np.testing.assert_array_equal(np.asarray(lib.offsets), np.concatenate([[0], np.cumsum(lengths)[:-1]]))
    assert lib.clip_names == tuple(s.name for s in segs)
    root = MIO.model_body_names().index(g1.ROOT_BODY)
    clips = np.arange(len(segs))
    last = lib.frame(clips, lib.lengths - 1)  # the terminal target of each clip
    first = lib.frame(clips, 0)
    np.testing.assert_array_equal(np.asarray(last.body_pos_w[:, lib.root_id]),
                                  m["body_pos_w"][[s.end for s in segs], root])
    np.testing.assert_array_equal(np.asarray(first.body_pos_w[:, lib.root_id]),
                                  m["body_pos_w"][[s.start for s in segs], root])
    np.testing.assert_array_equal(np.asarray(last.joint_pos), m["joint_pos"][[s.end for s in segs]])
    # the multi-clip npz keeps the segmentation
    path = tmp_path / "getup_segments.npz"
    MIO.save_library_npz(path, motions)
    loaded = M.load_motions(path)
    assert [x["clip_name"] for x in loaded] == [s.name for s in segs]
    assert [len(x["joint_pos"]) for x in loaded] == lengths.tolist()


def test_env_samples_recovery_frames_inside_segments_and_targets_their_end(real):
    """G1Env (not compiled): the get-up bins lie inside one segment each, and the terminal
    reference of a clip (`_get_ref(clip, length - 1)`, as in `step`) is the segment's end frame."""
    from stablemimic_jax.envs.env import G1Env

    m, segs = real["fallAndGetUp1_subject1"]
    motions, _ = S.segment_getups([m])
    get = M.MotionLibrary.from_motions(motions, body_names=g1.KEY_BODIES)
    cmd = M.MotionLibrary.from_motions([_convert(REPO / "motions" / "dance_default.csv")], body_names=g1.KEY_BODIES)
    env = G1Env(cmd, get)
    bins = env.get_bins
    start, length, clip = (np.asarray(x) for x in (bins.start, bins.length, bins.clip))
    off, lens = np.asarray(get.offsets), np.asarray(get.lengths)
    assert np.all(start >= off[clip]) and np.all(start + length <= off[clip] + lens[clip])
    assert set(clip.tolist()) == set(range(len(segs)))
    np.testing.assert_array_equal(np.asarray(env.get_clip_of_frame)[start], clip)
    root = MIO.model_body_names().index(g1.ROOT_BODY)
    for c in (0, len(segs) // 2, len(segs) - 1):
        ref = env._get_ref(c, get.lengths[c] - 1)
        np.testing.assert_array_equal(np.asarray(ref["pos"][0]), m["body_pos_w"][segs[c].end, root])


def test_trainer_load_libraries_segments_getups_by_default(lafan):
    from stablemimic_jax import config as T
    from stablemimic_jax.learning.common import load_libraries

    clip = str(lafan / "fallAndGetUp1_subject1.csv")
    dance = str(REPO / "motions" / "dance_default.csv")
    cfg = T.make_config("moe", "smoke", motions=(dance,), getup_motions=(clip,))
    assert cfg.segment_getups is True
    _, get = load_libraries(cfg)
    segs = S.find_getup_segments(_convert(Path(clip)))
    assert get.clip_names == tuple(s.name for s in segs)
    np.testing.assert_array_equal(np.asarray(get.lengths), [s.num_frames for s in segs])
    _, whole = load_libraries(T.make_config("moe", "smoke", ["segment_getups=false"],
                                            motions=(dance,), getup_motions=(clip,)))
    assert whole.clip_names == ("fallAndGetUp1_subject1",) and int(whole.lengths[0]) == 8411
    # clip_frames truncates each segment
    _, short = load_libraries(T.make_config("moe", "smoke", motions=(dance,), getup_motions=(clip,),
                                            clip_frames=120))
    np.testing.assert_array_equal(np.asarray(short.lengths), np.minimum([s.num_frames for s in segs], 120))


# ----------------------------------------------------------------------------- CLI
def _cli(*args: str):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "experiments.prepare_motions", *args],
                          cwd=REPO, capture_output=True, text=True, timeout=300)


def test_cli_print_segments_needs_lafan_dir(tmp_path):
    csv = REPO / "motions" / "getup_prone.csv"
    res = _cli("--csv", str(csv), "--out", str(tmp_path / "x.npz"), "--print-segments")
    assert res.returncode == 2 and "--print-segments needs --lafan-dir" in res.stderr
    assert not (tmp_path / "x.npz").exists()


def test_cli_lafan_dir_writes_segment_library_and_table(lafan, tmp_path):
    import shutil

    out = tmp_path / "lib"
    res = _cli("--lafan-dir", str(lafan), "--out-dir", str(out), "--print-segments")
    try:
        assert res.returncode == 0, res.stderr
        table = (out / "getup_segments.md").read_text()
        doc = (REPO / "docs" / "getup_segments.md").read_text()
        assert table in doc and table in res.stdout  # the committed table, also printed
        segs = M.load_motions(out / "getup_segments.npz")
        names = re.findall(r"^\| `(\S+:seg\d\d)` \|", table, re.M)
        assert [m["clip_name"] for m in segs] == names and len(names) > 50
        assert {p.name for p in out.iterdir()} == {"dance.npz", "getup.npz", "getup_segments.npz",
                                                   "getup_segments.md"}
    finally:
        shutil.rmtree(out, ignore_errors=True)  # ~260 MB of converted LAFAN1 data
