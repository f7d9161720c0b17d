"""Motion pipeline: CSV validation, 50 Hz conversion + FK, npz I/O, MotionLibrary, CLI.

Real-data tests read the LAFAN1 G1 CSVs from ../shared/data/lafan1_g1 next to the repository
(STABLEMIMIC_LAFAN_DIR overrides) and convert each clip at most once per session.
"""

from __future__ import annotations

import functools
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from conftest import lafan_available, lafan_dir, lafan_missing_reason
from stablemimic_jax.robots import g1
from stablemimic_jax.motion.library import SUBSETS, MotionLibrary, load_motions
from stablemimic_jax.motion.convert import convert
from stablemimic_jax.motion.io import (
    MOTION_ARRAYS, MotionFormatError, load_csv, load_npz, model_body_names, save_library_npz, save_npz,
)

REPO = Path(__file__).resolve().parents[1]
DATA = lafan_dir()
HAVE_DATA = lafan_available(DATA)
needs_data = pytest.mark.skipif(not HAVE_DATA, reason=lafan_missing_reason(DATA))
DANCE, GETUP = "dance1_subject1", "fallAndGetUp1_subject1"
DT = 1.0 / 50.0


@functools.cache
def _real(name: str) -> tuple[np.ndarray, dict]:
    csv = load_csv(DATA / f"{name}.csv")
    return csv, convert(csv, name=name)


@pytest.fixture(scope="session", params=[DANCE, GETUP])
def real_clip(request) -> tuple[np.ndarray, dict]:
    if not HAVE_DATA:
        pytest.skip(lafan_missing_reason(DATA))
    return _real(request.param)


def _model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(g1.scene_xml()))


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _synthetic_rows(n: int = 4) -> np.ndarray:
    """Valid CSV rows: the default pose walking slowly forward with a small yaw."""
    rows = np.zeros((n, 36))
    k = np.arange(n)
    rows[:, 0] = 0.01 * k
    rows[:, 2] = 0.78
    yaw = 0.05 * k
    rows[:, 5], rows[:, 6] = np.sin(yaw / 2), np.cos(yaw / 2)  # quat x, y, z, w
    rows[:, 7:] = g1.DEFAULT_JOINT_POS + 0.01 * k[:, None]
    return rows


def _write_csv(path: Path, rows: np.ndarray) -> Path:
    path.write_text("\n".join(",".join(f"{v:.6f}" for v in r) for r in rows) + "\n")
    return path


# ----------------------------------------------------------------------------- real data

def test_subsets_exist_in_data():
    assert len(SUBSETS["dance"]) == 8 and len(SUBSETS["getup"]) == 6
    if HAVE_DATA:
        assert all((DATA / f"{n}.csv").is_file() for names in SUBSETS.values() for n in names)


def test_model_order_matches_constants():
    m = _model()
    assert model_body_names() == tuple(
        mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(1, m.nbody))
    assert set(g1.KEY_BODIES) <= set(model_body_names())


@needs_data
def test_frame_count_keys_and_dtypes(real_clip):
    csv, m = real_clip
    t_out = (len(csv) - 1) * 50 // 30 + 1
    nb = len(model_body_names())
    assert set(m) == {"fps", *MOTION_ARRAYS, "joint_names", "body_names", "clip_name"}
    assert float(np.asarray(m["fps"]).reshape(-1)[0]) == 50.0
    assert m["joint_pos"].shape == m["joint_vel"].shape == (t_out, 29)
    for key, w in [("body_pos_w", 3), ("body_quat_w", 4), ("body_lin_vel_w", 3), ("body_ang_vel_w", 3)]:
        assert m[key].shape == (t_out, nb, w)
    assert all(m[k].dtype == np.float32 for k in MOTION_ARRAYS)
    assert tuple(m["joint_names"]) == g1.JOINT_NAMES
    assert tuple(m["body_names"]) == model_body_names()


@needs_data
def test_shared_timestamps_match_csv(real_clip):
    """Every 3rd input frame (t = j/10 s) is every 5th output frame: root and joints equal."""
    csv, m = real_clip
    ref = csv[::3]
    root = list(m["body_names"]).index(g1.ROOT_BODY)
    np.testing.assert_allclose(m["body_pos_w"][::5, root], ref[:, :3], atol=1e-4)
    np.testing.assert_allclose(m["joint_pos"][::5], ref[:, 7:], atol=1e-4)
    quat_csv = ref[:, [6, 3, 4, 5]] / np.linalg.norm(ref[:, 3:7], axis=1, keepdims=True)
    quat = m["body_quat_w"][::5, root]
    sign = np.sign(np.sum(quat * quat_csv, axis=1, keepdims=True))  # q and -q are one rotation
    np.testing.assert_allclose(quat * sign, quat_csv, atol=1e-4)


@needs_data
def test_interpolation_between_input_frames(real_clip):
    """Output frame 1 (t = 0.02 s) lies 0.6 of the way from input frame 0 to 1."""
    csv, m = real_clip
    np.testing.assert_allclose(m["joint_pos"][1], 0.4 * csv[0, 7:] + 0.6 * csv[1, 7:], atol=1e-5)


@needs_data
def test_velocities_match_finite_differences(real_clip):
    _, m = real_clip
    central = lambda x: (x[2:] - x[:-2]) / (2 * DT)  # noqa: E731
    np.testing.assert_allclose(m["joint_vel"][1:-1], central(m["joint_pos"].astype(np.float64)), atol=1e-3)
    np.testing.assert_allclose(m["body_lin_vel_w"][1:-1], central(m["body_pos_w"].astype(np.float64)), atol=1e-3)
    np.testing.assert_allclose(m["joint_vel"][0], (m["joint_pos"][1] - m["joint_pos"][0]) / DT, atol=1e-3)

    # Angular velocity: MuJoCo's own quaternion difference of q[k+1] q[k-1]^-1 over 2 dt.
    quat = m["body_quat_w"].astype(np.float64)
    for k in range(1, len(quat) - 1, 97):
        for b in range(quat.shape[1]):
            inv, diff, w = np.zeros(4), np.zeros(4), np.zeros(3)
            mujoco.mju_negQuat(inv, quat[k - 1, b])
            mujoco.mju_mulQuat(diff, quat[k + 1, b], inv)
            mujoco.mju_quat2Vel(w, diff, 2 * DT)
            np.testing.assert_allclose(m["body_ang_vel_w"][k, b], w, atol=2e-3)


@needs_data
def test_velocities_match_mujoco_kinematics(real_clip):
    """Finite-difference body velocities agree with MuJoCo's (world frame) for the same qvel."""
    _, m = real_clip
    model = _model()
    data = mujoco.MjData(model)
    root = list(m["body_names"]).index(g1.ROOT_BODY)
    qpos = np.concatenate(
        [m["body_pos_w"][:, root], m["body_quat_w"][:, root], m["joint_pos"]], axis=1).astype(np.float64)
    ang_err, lin_err = [], []
    for k in range(1, len(qpos) - 1, 11):
        mujoco.mj_differentiatePos(model, data.qvel, 2 * DT, qpos[k - 1], qpos[k + 1])
        data.qpos[:] = qpos[k]
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_comVel(model, data)
        w = data.cvel[1:, :3]
        v = data.cvel[1:, 3:] + np.cross(w, data.xpos[1:] - data.subtree_com[model.body_rootid[1:]])
        ang_err.append(np.abs(w - m["body_ang_vel_w"][k]).max())
        lin_err.append(np.abs(v - m["body_lin_vel_w"][k]).max())
    # Discretisation error only (peaks ~25 rad/s, ~5 m/s); a frame mix-up would be O(peaks).
    assert np.median(ang_err) < 0.15 and np.percentile(ang_err, 99) < 1.5
    assert np.median(lin_err) < 0.05 and np.percentile(lin_err, 99) < 0.5


@needs_data
def test_standing_feet_touch_the_floor():
    """Upright frames with pelvis z > 0.7 m: the lower foot's sole is within ~1 cm of z = 0.

    Sole = lowest point of the foot collision capsules. Measured on dance1_subject1: median
    +0.5 cm, 5th/95th percentile -0.3/+1.1 cm, worst -1.5 cm (penetration); the ankle_roll body
    origin itself sits at a median 4.8 cm (3.5 cm above the sole).
    """
    _, m = _real(DANCE)
    names = list(m["body_names"])
    pos, quat = m["body_pos_w"].astype(np.float64), m["body_quat_w"].astype(np.float64)
    root = names.index(g1.ROOT_BODY)
    upright = _rotate(quat[:, root], np.array([0.0, 0.0, 1.0]))[:, 2] > 0.9
    standing = (pos[:, root, 2] > 0.7) & upright
    assert standing.mean() > 0.8

    model = _model()
    soles = []
    for foot in g1.FEET:
        b = names.index(foot)
        bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, foot)
        for g in np.flatnonzero(model.geom_bodyid == bid):
            half = _rotate(model.geom_quat[g], np.array([0.0, 0.0, model.geom_size[g, 1]]))
            for end in (model.geom_pos[g] + half, model.geom_pos[g] - half):
                world = pos[:, b] + _rotate(quat[:, b], np.broadcast_to(end, pos[:, b].shape))
                soles.append(world[:, 2] - model.geom_size[g, 0])
    sole = np.min(soles, axis=0)[standing]
    ankle = np.min(pos[:, [names.index(f) for f in g1.FEET], 2], axis=1)[standing]
    assert abs(np.median(sole)) < 0.01
    assert np.percentile(sole, 5) > -0.01 and np.percentile(sole, 95) < 0.03
    assert sole.min() > -0.03
    assert 0.03 < np.median(ankle) < 0.06


@needs_data
def test_library_lookup_in_jit_vmap_matches_numpy():
    motions = [_real(DANCE)[1], _real(GETUP)[1]]
    lib = MotionLibrary.from_motions(motions)
    lengths = [len(m["joint_pos"]) for m in motions]
    assert lib.num_clips == 2 and lib.fps == 50.0 and lib.clip_names == (DANCE, GETUP)
    assert lib.body_names == model_body_names() and lib.root_id == 0
    assert [lib.body_names[i] for i in lib.key_body_ids] == list(g1.KEY_BODIES)
    assert lib.body_names[lib.anchor_id] == g1.ANCHOR_BODY

    rng = np.random.default_rng(0)
    clips = rng.integers(0, 2, 64)
    ts = rng.integers(-20, max(lengths) + 20, 64)
    ts[:4] = [-1, lengths[clips[1]] - 1, lengths[clips[2]], 10**6]  # clipping at both ends
    lookup = jax.jit(lambda lib, c, t: jax.vmap(lib.frame)(c, t))
    out = lookup(lib, jnp.asarray(clips), jnp.asarray(ts))
    for key in MOTION_ARRAYS:
        want = np.stack([motions[c][key][np.clip(t, 0, lengths[c] - 1)] for c, t in zip(clips, ts)])
        np.testing.assert_array_equal(np.asarray(getattr(out, key)), want)
    np.testing.assert_array_equal(jax.jit(lambda lib, c: jax.vmap(lib.num_frames)(c))(lib, jnp.asarray(clips)),
                                  np.array(lengths)[clips])

    frames = jax.jit(lib.sample_frames)(jax.random.key(1), jnp.asarray(clips))
    assert frames.dtype == jnp.int32 and frames.shape == clips.shape
    assert np.all((np.asarray(frames) >= 0) & (np.asarray(frames) < np.array(lengths)[clips]))


@needs_data
def test_library_key_body_subset():
    motion = _real(DANCE)[1]
    lib = MotionLibrary.from_motions([motion], body_names=g1.KEY_BODIES)
    assert lib.body_pos_w.shape[1] == len(g1.KEY_BODIES)
    assert lib.key_body_ids == tuple(range(len(g1.KEY_BODIES)))
    assert lib.anchor_id == g1.KEY_BODIES.index(g1.ANCHOR_BODY) and lib.root_id == 0
    idx = [model_body_names().index(b) for b in g1.KEY_BODIES]
    np.testing.assert_array_equal(np.asarray(lib.frame(0, 7).body_quat_w), motion["body_quat_w"][7, idx])
    with pytest.raises(ValueError, match="key bodies"):
        MotionLibrary.from_motions([motion], body_names=("pelvis",))


# ----------------------------------------------------------------------------- CSV validation

def _bad(rows: np.ndarray, r: int, c: int, value: float) -> np.ndarray:
    rows = rows.copy()
    rows[r - 1, c - 1] = value
    return rows


def _csv_text(rows: np.ndarray) -> str:
    return "\n".join(",".join(f"{v:.6f}" for v in r) for r in rows) + "\n"


def _with_cell(r: int, c: int, cell: str) -> str:
    """The synthetic CSV with the cell at 1-based row r, column c replaced by text."""
    lines = [line.split(",") for line in _GOOD.splitlines()]
    lines[r - 1][c - 1] = cell
    return "\n".join(",".join(line) for line in lines) + "\n"


_GOOD = _csv_text(_synthetic_rows())
_LINES = _GOOD.splitlines()
BAD_CSVS = {
    "columns": ("\n".join(_LINES[:1] + [",".join(_LINES[1].split(",")[:35])] + _LINES[2:]),
                ["row 2", "36", "got 35"]),
    "header": ("root_x," + ",".join(["c"] * 35) + "\n" + _GOOD, ["row 1, column 1", "header"]),
    "non_numeric": (_with_cell(3, 10, "abc"), ["row 3, column 10", "'abc'"]),
    "empty_cell": (_with_cell(2, 36, ""), ["row 2, column 36", "expected a number"]),
    "nan": (_csv_text(_bad(_synthetic_rows(), 3, 5, np.nan)), ["row 3, column 5", "finite"]),
    "inf": (_csv_text(_bad(_synthetic_rows(), 2, 1, np.inf)), ["row 2, column 1", "finite"]),
    "quat_norm": (_csv_text(_bad(_synthetic_rows(), 2, 7, 0.5)), ["row 2, columns 4-7", "norm"]),
    "joint_range": (_csv_text(_bad(_synthetic_rows(), 4, 11, 3.5)),
                    ["row 4, column 11", "left_knee_joint", "range"]),
    "one_frame": (_LINES[0] + "\n", ["1 frame", "at least 2"]),
    "empty": ("", ["empty"]),
    "blank_lines": ("\n\n", ["empty"]),
}


@pytest.mark.parametrize("case", sorted(BAD_CSVS))
def test_bad_csv_raises_with_location(tmp_path, case):
    text, fragments = BAD_CSVS[case]
    path = tmp_path / f"{case}.csv"
    path.write_text(text)
    with pytest.raises(MotionFormatError) as info:
        load_csv(path)
    msg = str(info.value)
    assert str(path) in msg
    for fragment in fragments:
        assert fragment in msg, (fragment, msg)


def test_missing_csv(tmp_path):
    with pytest.raises(MotionFormatError, match="not found"):
        load_csv(tmp_path / "nope.csv")
    assert issubclass(MotionFormatError, ValueError)


def test_joint_slack_allows_small_excess(tmp_path):
    """0.1 rad beyond a joint limit is accepted (retargeting noise), 0.3 rad is not."""
    hi = _model().jnt_range[4, 1]  # left_knee_joint (joint 0 is the free joint)
    load_csv(_write_csv(tmp_path / "ok.csv", _bad(_synthetic_rows(), 2, 11, hi + 0.1)))
    with pytest.raises(MotionFormatError):
        load_csv(_write_csv(tmp_path / "bad.csv", _bad(_synthetic_rows(), 2, 11, hi + 0.3)))


def test_convert_synthetic_and_angular_velocity():
    rows = _synthetic_rows(4)  # 0.1 s at 30 fps -> 6 frames at 50 Hz, yaw rate 1.5 rad/s
    m = convert(rows, name="synthetic")
    assert m["joint_pos"].shape == (6, 29) and m["clip_name"] == "synthetic"
    np.testing.assert_allclose(m["body_ang_vel_w"][:, 0], np.tile([0.0, 0.0, 1.5], (6, 1)), atol=1e-4)
    np.testing.assert_allclose(m["body_lin_vel_w"][:, 0, 0], 0.3, atol=1e-4)
    np.testing.assert_allclose(m["joint_vel"], 0.3, atol=1e-4)
    with pytest.raises(MotionFormatError, match="shape"):
        convert(rows[:, :30])


# ----------------------------------------------------------------------------- npz I/O

@pytest.fixture(scope="module")
def small_motion() -> dict:
    return convert(_synthetic_rows(7), name="small")


def test_npz_round_trip(tmp_path, small_motion):
    path = tmp_path / "clip.npz"
    save_npz(path, small_motion)
    assert not [p for p in tmp_path.iterdir() if p.name != "clip.npz"]  # no temp file left
    back = load_npz(path)
    assert back["clip_name"] == "small"
    for key in MOTION_ARRAYS:
        np.testing.assert_array_equal(back[key], small_motion[key])
    assert tuple(back["joint_names"]) == g1.JOINT_NAMES


def test_npz_reordered_names(tmp_path, small_motion):
    """A file converted elsewhere: joints and bodies in another order, extra bodies, no clip_name."""
    jperm = np.random.default_rng(0).permutation(29)
    bodies = list(model_body_names())[::-1]
    bperm = [model_body_names().index(b) for b in bodies]
    foreign = {k: small_motion[k] for k in ("fps", *MOTION_ARRAYS)}
    foreign["joint_pos"] = small_motion["joint_pos"][:, jperm]
    foreign["joint_vel"] = small_motion["joint_vel"][:, jperm]
    for k in ("body_pos_w", "body_quat_w", "body_lin_vel_w", "body_ang_vel_w"):
        foreign[k] = np.concatenate([small_motion[k][:, bperm], small_motion[k][:, :1]], axis=1)
    foreign["joint_names"] = np.array(g1.JOINT_NAMES)[jperm]
    foreign["body_names"] = np.array(bodies + ["extra_body"])
    path = tmp_path / "foreign.npz"
    np.savez(path, **foreign)
    back = load_npz(path)
    assert back["clip_name"] == "foreign"
    for key in MOTION_ARRAYS:
        np.testing.assert_array_equal(back[key], small_motion[key])


@pytest.mark.parametrize("case, fragment", [
    ("missing_key", "missing field(s) ['body_ang_vel_w']"),
    ("bad_shape", "field 'joint_vel' must have shape"),
    ("missing_body", "body_names lacks 1 needed name(s): ['torso_link']"),
    ("no_body_names", "no body_names field"),
    ("missing_joint", "joint_names lacks"),
    ("narrow_joint_pos", "field 'joint_pos' has 28 joint columns, expected 29"),
    ("narrow_joint_pos_no_names", "field 'joint_pos' has 28 joints and no joint_names"),
    ("few_joint_names", "field 'joint_names' has 28 names but joint_pos has 29 columns"),
    ("nan_joint_pos", "field 'joint_pos' has a non-finite value at index (5, 3)"),
])
def test_npz_errors_name_file_and_field(tmp_path, small_motion, case, fragment):
    d = {k: v for k, v in small_motion.items() if k != "clip_name"}
    if case == "missing_key":
        del d["body_ang_vel_w"]
    elif case == "bad_shape":
        d["joint_vel"] = d["joint_vel"][:, :28]
    elif case == "missing_body":
        keep = [i for i, b in enumerate(model_body_names()) if b != "torso_link"]
        d["body_names"] = d["body_names"][keep]
        for k in ("body_pos_w", "body_quat_w", "body_lin_vel_w", "body_ang_vel_w"):
            d[k] = d[k][:, keep]
    elif case == "no_body_names":
        del d["body_names"]
        for k in ("body_pos_w", "body_quat_w", "body_lin_vel_w", "body_ang_vel_w"):
            d[k] = d[k][:, :14]
    elif case == "missing_joint":
        d["joint_names"] = np.array(["waist_yaw_joint"] + list(g1.JOINT_NAMES[1:]))
    elif case == "narrow_joint_pos":  # joint_vel and joint_names agree on 29: joint_pos is the odd one
        d["joint_pos"] = d["joint_pos"][:, :28]
    elif case == "narrow_joint_pos_no_names":
        del d["joint_names"]
        d["joint_pos"] = d["joint_pos"][:, :28]
    elif case == "few_joint_names":
        d["joint_names"] = d["joint_names"][:28]
    elif case == "nan_joint_pos":
        d["joint_pos"] = d["joint_pos"].copy()
        d["joint_pos"][5, 3] = np.nan
    path = tmp_path / f"{case}.npz"
    np.savez(path, **d)
    with pytest.raises(MotionFormatError) as info:
        load_npz(path)
    assert str(path) in str(info.value) and fragment in str(info.value), str(info.value)


def test_library_npz_and_load_motions(tmp_path, small_motion):
    other = convert(_synthetic_rows(4), name="other")
    lib_path = tmp_path / "lib.npz"
    save_library_npz(lib_path, [small_motion, other])
    with np.load(lib_path) as z:
        assert list(z["clip_names"]) == ["small", "other"]
        assert list(z["clip_lengths"]) == [len(small_motion["joint_pos"]), 6]
    with pytest.raises(MotionFormatError, match="multi-clip"):
        load_npz(lib_path)

    csv_dir = tmp_path / "csvs"
    csv_dir.mkdir()
    _write_csv(csv_dir / "b.csv", _synthetic_rows(4))
    _write_csv(csv_dir / "a.csv", _synthetic_rows(7))
    save_npz(tmp_path / "single.npz", other)
    loaded = load_motions([lib_path, tmp_path / "single.npz", csv_dir, csv_dir / "b.csv"])
    assert [m["clip_name"] for m in loaded] == ["small", "other", "other", "a", "b", "b"]
    for got, want in zip(loaded, [small_motion, other, other, small_motion, other, other]):
        for key in MOTION_ARRAYS:
            np.testing.assert_allclose(got[key], want[key], atol=1e-3)  # CSV has 6 decimals
    with pytest.raises(MotionFormatError, match="unsupported"):
        load_motions(tmp_path / "x.txt")


# ----------------------------------------------------------------------------- CLI

def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "experiments.prepare_motions", *args],
                          cwd=REPO, capture_output=True, text=True, timeout=120)


def test_cli_bad_file_exits_2(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text(BAD_CSVS["nan"][0])
    res = _cli("--csv", str(bad), "--out", str(tmp_path / "out.npz"))
    assert res.returncode == 2
    assert any(line.startswith("error: ") and "row 3, column 5" in line
               for line in res.stderr.splitlines()), res.stderr
    assert "Traceback" not in res.stderr + res.stdout
    assert not (tmp_path / "out.npz").exists()

    res = _cli("--lafan-dir", str(tmp_path), "--out-dir", str(tmp_path / "lib"))
    assert res.returncode == 2 and "error: " in res.stderr and "dance1_subject1.csv" in res.stderr
    assert "Traceback" not in res.stderr


def test_cli_converts_csvs(tmp_path):
    _write_csv(tmp_path / "walk.csv", _synthetic_rows(7))
    out = tmp_path / "lib.npz"
    res = _cli("--csv", str(tmp_path / "walk.csv"), "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert "walk" in res.stdout and "frames out" in res.stdout
    (m,) = load_motions(out)
    assert m["clip_name"] == "walk" and len(m["joint_pos"]) == 11
