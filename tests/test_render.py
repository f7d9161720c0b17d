"""Offscreen rendering: kinematic replay to a video and a strip, closed-loop rollout with the
reference ghost and overlay, video fallbacks, the CLI. Skipped only if no offscreen GL context can
be made (the reason is the skip message)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # only effective if mujoco is not imported yet

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from stablemimic_jax.viz import render as R  # noqa: E402
from stablemimic_jax.viz import rollouts as RR  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
GETUP = REPO / "motions" / "getup_prone.csv"
W, H = 160, 120


@pytest.fixture(scope="module", autouse=True)
def _gl():
    try:
        r = R.make_renderer(R.load_model(), 32, 32)
        r.close()
    except Exception as e:  # noqa: BLE001
        pytest.skip(f"offscreen rendering unavailable (MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {e}")


def _scene(img: np.ndarray) -> np.ndarray:
    """The part of a frame below the overlay box (top-left text)."""
    return img[img.shape[0] // 2:].astype(np.int16)


def _check_frames(frames, n, w=W, h=H):
    assert len(frames) == n
    for f in frames:
        assert f.shape == (h, w, 3) and f.dtype == np.uint8
        assert f.mean() > 20 and f.std() > 10, "frame looks blank"
    scenes = [_scene(f) for f in frames]
    changed = lambda a, b: float((np.abs(a - b).max(-1) > 30).mean())  # noqa: E731 (fraction of pixels)
    diffs = [changed(a, b) for a, b in zip(scenes, scenes[1:])]
    # a still standing robot gives exactly 0; the moving clips here change ~0.3-1 % per frame
    assert max(diffs) > 0.002 and changed(scenes[0], scenes[-1]) > 0.005, f"frames identical below the overlay: {diffs}"


def test_kinematic_replay_video_and_strip(tmp_path):
    out, png = tmp_path / "replay.mp4", tmp_path / "strip.png"
    res = R.render_motion(GETUP, out, start_s=0.5, width=W, height=H, fps=10, strip_path=png, strip_frames=5,
                          max_frames=10)
    _check_frames(res["frames"], 10)
    video = Path(res["video"])
    assert video.exists() and video.stat().st_size > 1000
    if video.suffix == ".mp4":
        import imageio.v2 as iio

        with iio.get_reader(video) as rd:
            back = [f for f in rd]
        assert len(back) == 10 and back[0].shape == (H, W, 3)
        assert np.abs(back[0].astype(int) - res["frames"][0].astype(int)).mean() < 8  # lossy, but the same picture
    from PIL import Image

    im = np.asarray(Image.open(png))
    assert im.shape == (H, 5 * W, 3)
    tiles = [im[:, i * W:(i + 1) * W] for i in range(5)]
    _check_frames(tiles, 5)


def test_gif_and_png_fallbacks(tmp_path, monkeypatch):
    from PIL import Image

    frames = [np.full((24, 32, 3), v, np.uint8) for v in (10, 120, 240)]
    monkeypatch.setattr(R, "have_ffmpeg", lambda: False)
    got = R.write_video(frames, tmp_path / "v.mp4", fps=5)
    assert got == tmp_path / "v.gif" and Image.open(got).n_frames == 3
    d = R.write_video(frames, tmp_path / "frames", fps=5)
    assert sorted(p.name for p in d.iterdir()) == ["frame_00000.png", "frame_00001.png", "frame_00002.png"]
    with pytest.raises(ValueError, match="unsupported"):
        R.write_video(frames, tmp_path / "v.avi1")


def test_parse_push():
    assert RR.parse_push("+x:550") == ((1.0, 0.0), 550.0, "+x")
    assert RR.parse_push("-y:300.5")[:2] == ((0.0, -1.0), 300.5)
    assert RR.parse_push(None) is None
    for bad in ("x:5", "+x", "+x:abc"):
        with pytest.raises(ValueError):
            RR.parse_push(bad)


def test_push_rollout_ghost_and_overlay(tmp_path):
    ro = RR.push_rollout("random-moe", seconds=1.0, push="-y:550", onset_s=0.2)
    T = 51
    assert ro.qpos.shape == (T, 36) and ro.ref_qpos.shape == (T, 36) and ro.qvel.shape == (T, 35)
    assert ro.push_on.sum() == 10 and ro.push_on[10] and not ro.push_on[9]
    np.testing.assert_allclose(np.linalg.norm(ro.push_force[ro.push_on], axis=1), 550.0, rtol=1e-6)
    assert np.allclose(ro.gate.sum(1), 1.0, atol=1e-5) and ro.kind == "moe"
    assert set(ro.state) <= set(RR.STATE_NAMES) and ro.state[0] == "tracking"
    assert (np.array(ro.state) == "fallen").tolist() == (ro.fallen & ~np.isin(ro.state, ["recovered"])).tolist()
    # the recorded qpos is the runner's state: its root matches the runner's own record
    np.testing.assert_allclose(ro.qpos[:, :3], ro.rec["root_pos"], atol=1e-9)

    with R.SceneRenderer(None, W, H) as sr:
        k = 30
        plain = sr.render(ro.qpos[k])
        ghosted = sr.render(ro.qpos[k], ro.ref_qpos[k])
        pushed = sr.render(ro.qpos[12], None, push_world=ro.push_force[12])
        assert np.abs(plain.astype(int) - ghosted).mean() > 0.5, "ghost not drawn"
        assert np.abs(sr.render(ro.qpos[12]).astype(int) - pushed).mean() > 0.05, "push arrow not drawn"

    res = RR.render_rollout(ro, tmp_path / "ro.gif", width=W, height=H, fps=10, strip_path=tmp_path / "s.png",
                            strip_frames=4, strip_size=(W, H))
    _check_frames(res["frames"], 11)
    from PIL import Image

    assert np.asarray(Image.open(res["strip"])).shape == (H, 4 * W, 3)
    assert Image.open(res["video"]).n_frames == 11

    terms = RR.kernel_terms(ro)
    assert terms["K"].shape == (T,) and np.all((terms["K"] >= 0) & (terms["K"] <= 1 + 1e-6))
    assert terms["K"][0] > 0.9  # starts on the reference (lifted by <= 2 mm, zero velocity error)
    # the plotted reward is the env's per-step tracking term (reward table x dt), not lambda_cmd K
    from stablemimic_jax.config import RewardConfig
    rc = RewardConfig()
    np.testing.assert_allclose(terms["reward_tracking"], rc.lambda_cmd * terms["K"] * rc.kernel.total_weight * 0.02,
                               rtol=1e-5, atol=1e-7)
    fig = RR.plot_rollout(ro, terms, path=tmp_path / "plot.png")
    assert len(fig.axes) == 3 and (tmp_path / "plot.png").stat().st_size > 10_000


def test_zero_policy_has_no_gate():
    ro = RR.push_rollout("zero", seconds=0.2, push=None)
    assert np.isnan(ro.gate).all() and not ro.push_on.any() and ro.push_label == ""


def test_cli(tmp_path, capsys, monkeypatch):
    monkeypatch.syspath_prepend(str(REPO))  # `experiments` is a top-level folder of the repo, not installed
    from experiments.render import main

    assert main(["--motion", str(GETUP), "--seconds", "0.4", "--fps", "10", "--width", str(W), "--height", str(H),
                 "--strip", str(tmp_path / "m.png"), "--strip-frames", "3"]) == 0
    assert (tmp_path / "m.png").exists()
    assert main(["--policy", "zero", "--seconds", "0.4", "--push", "+x:500", "--push-onset", "0.1", "--width",
                 str(W), "--height", str(H), "--strip", str(tmp_path / "p.png"), "--plot",
                 str(tmp_path / "g.png")]) == 0
    assert (tmp_path / "p.png").exists() and (tmp_path / "g.png").exists()
    assert main(["--motion", str(tmp_path / "missing.csv"), "--strip", str(tmp_path / "x.png")]) == 2
    assert "error:" in capsys.readouterr().err
    assert main(["--policy", "zero", "--push", "up:5", "--strip", str(tmp_path / "x.png")]) == 2


class _NanAfter:
    """Zero actions, then NaN from call ``n`` on (a policy that blows up mid-rollout)."""

    kind, name = "zero", "nan-after"

    def __init__(self, n):
        self.n, self.calls = n, 0

    def __call__(self, obs):
        self.calls += 1
        a = np.zeros((len(obs), 29), np.float32)
        return (a * np.nan if self.calls > self.n else a), None


def test_diverged_rollout_stops_and_says_so(tmp_path):
    ro = RR.push_rollout(_NanAfter(10), seconds=1.0, push="+x:300", onset_s=0.1)
    assert ro.diverged and ro.divergence["frame"] == 11 and "non-finite" in ro.divergence["reason"]
    assert len(ro.time) == ro.qpos.shape[0] == len(ro.state) == 11 and ro.gate.shape == (11, 2)
    assert ro.summary["diverged"] and not ro.summary["success"]
    lines, _ = RR.overlay_lines(ro, 10)
    assert any("DIVERGED" in (ln if isinstance(ln, str) else ln[0]) for ln in lines)
    res = RR.render_rollout(ro, tmp_path / "d.gif", width=W, height=H, fps=25, strip_path=tmp_path / "d.png",
                            strip_frames=3, strip_size=(W, H))
    assert len(res["frames"]) == 6 and res["strip"].exists()
    RR.plot_rollout(ro, path=tmp_path / "d_plot.png")
    assert (tmp_path / "d_plot.png").exists()
