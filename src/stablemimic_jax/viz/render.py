"""Seeing it: the offscreen renderer, overlays, png/video/strip output, kinematic motion replay.

What it draws (``experiments/render.py`` is the CLI; closed-loop rollouts, their push and their
reward-term plots are :mod:`stablemimic_jax.viz.rollouts`, built on this module):

* **kinematic replay** of a motion clip (:func:`render_motion`): the clip's root pose and joint
  angles written into ``qpos`` frame by frame (no physics), 50 fps after ``motion.load_motions``;
* the scene (:class:`SceneRenderer`): the robot at a ``qpos``, optionally a translucent green
  **ghost** (a reference pose) and a red push arrow into the torso. The ghost: a second
  :class:`mujoco.MjData` of the same model holds the reference pose; its geoms are appended to
  the robot's scene with ``mjv_addGeoms`` and recoloured (alpha 0.35), so it never collides and
  costs no second model;
* text **overlays** (:func:`annotate`: lines and bars on a translucent box in a corner);
* frame **strips** (N frames side by side, :func:`strip`, :func:`qpos_strip`, which
  ``motions/make_default_motions.py`` uses for ``docs/default_motions_strip.png``).

Rendering backend (no display needed)
-------------------------------------
``mujoco.Renderer`` needs an OpenGL context; MuJoCo picks its backend from the environment
variable ``MUJOCO_GL`` **when ``mujoco`` is first imported**:

* ``MUJOCO_GL=egl`` (the default this module sets if ``mujoco`` is not imported yet, on Linux):
  headless EGL; uses the GPU driver's EGL on a GPU machine and Mesa's software ``llvmpipe`` EGL
  on a CPU-only machine (about 0.1 s per 640x480 frame on 2 cores);
* ``MUJOCO_GL=osmesa``: pure software OSMesa (needs ``libosmesa6``; sets
  ``PYOPENGL_PLATFORM=osmesa``), for machines without any EGL;
* ``MUJOCO_GL=glfw`` (MuJoCo's default): needs a display (``$DISPLAY``).

Set it before anything imports ``mujoco`` (``MUJOCO_GL=egl python -m experiments.render ...``;
first cell of a notebook). If ``mujoco`` was already imported with the default GLFW backend and
there is no display, :func:`make_renderer` switches the renderer's context class to EGL (with a
warning) instead of failing.

Video output (:func:`write_video`): ``.mp4`` (H.264) through ``imageio`` + ``imageio-ffmpeg``
(its bundled ffmpeg binary) when installed; otherwise an animated ``.gif`` next to it (Pillow),
with a message saying so. ``.gif`` writes a GIF; a path without a suffix gets PNG frames.
"""

from __future__ import annotations

import os
import sys

if "mujoco" not in sys.modules and sys.platform.startswith("linux"):
    os.environ.setdefault("MUJOCO_GL", "egl")

import warnings  # noqa: E402
from collections.abc import Mapping, Sequence  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from stablemimic_jax.robots import get_robot  # noqa: E402
from stablemimic_jax.robots.spec import RobotSpec  # noqa: E402

ROBOT = get_robot()  # the robot drawn by default, the G1 (functions take another)
GHOST_RGBA = (0.30, 0.90, 0.45, 0.35)
PUSH_RGBA = (0.95, 0.20, 0.15, 1.0)
DEFAULT_CAMERA = dict(distance=3.2, elevation=-12.0, azimuth=135.0, lookat_z=0.55)


# ====================================================================== backend / renderer
def gl_backend() -> str:
    """The OpenGL backend MuJoCo's Renderer will use (``egl``, ``osmesa``, ``glfw``...)."""
    try:
        from mujoco.rendering.classic import gl_context
    except ImportError:  # older layouts
        from mujoco import gl_context  # type: ignore[no-redef]
    cls = getattr(gl_context, "GLContext", None)
    mod = getattr(cls, "__module__", "") or ""
    for name in ("egl", "osmesa", "glfw", "cgl", "wgl"):
        if f".{name}" in mod:
            return name
    return getattr(gl_context, "_MUJOCO_GL", "") or "unknown"


def _ensure_headless_context() -> None:
    """If mujoco chose GLFW but there is no display (Linux), use EGL for the Renderer instead."""
    if not sys.platform.startswith("linux") or gl_backend() != "glfw":
        return
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return
    from mujoco.rendering.classic import gl_context

    try:
        from mujoco.egl import GLContext
    except Exception as e:  # noqa: BLE001
        raise RuntimeError(
            "mujoco was imported with the GLFW backend and there is no display, and EGL is not "
            f"available ({e}); set MUJOCO_GL=egl (or osmesa) before importing mujoco") from None
    warnings.warn("mujoco was imported before MUJOCO_GL was set and there is no display: rendering "
                  "with EGL (set MUJOCO_GL=egl before importing mujoco to silence this)", stacklevel=3)
    gl_context.GLContext = GLContext


def load_model(robot: RobotSpec = ROBOT) -> mujoco.MjModel:
    return robot.mj_model()


def make_renderer(model: mujoco.MjModel, width: int, height: int) -> mujoco.Renderer:
    """``mujoco.Renderer`` of ``width`` x ``height`` (the offscreen buffer is enlarged if needed)."""
    _ensure_headless_context()
    g = model.vis.global_
    g.offwidth, g.offheight = max(int(g.offwidth), width), max(int(g.offheight), height)
    return mujoco.Renderer(model, height, width)


class SceneRenderer:
    """Renders the G1 scene at given ``qpos`` (free camera following the pelvis), optionally
    with a translucent reference ghost and a push arrow. All geom groups are shown (the model
    has only collision primitives, in group 3)."""

    def __init__(self, model: mujoco.MjModel | None = None, width: int = 640, height: int = 480,
                 distance: float = DEFAULT_CAMERA["distance"], elevation: float = DEFAULT_CAMERA["elevation"],
                 azimuth: float = DEFAULT_CAMERA["azimuth"], lookat_z: float = DEFAULT_CAMERA["lookat_z"],
                 ghost_rgba: Sequence[float] = GHOST_RGBA, robot: RobotSpec = ROBOT):
        self.model = model or load_model(robot)
        self.width, self.height = int(width), int(height)
        self.renderer = make_renderer(self.model, self.width, self.height)
        self.data = mujoco.MjData(self.model)
        self.ghost = mujoco.MjData(self.model)
        self.opt = mujoco.MjvOption()
        self.opt.geomgroup[:] = 1
        self.cam = mujoco.MjvCamera()
        self.cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.cam.distance, self.cam.elevation, self.cam.azimuth = distance, elevation, azimuth
        self.lookat_z = lookat_z
        self.ghost_rgba = np.asarray(ghost_rgba, np.float32)
        self._pert = mujoco.MjvPerturb()
        self.torso = self.model.body(robot.anchor_body).id

    def close(self) -> None:
        self.renderer.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _pose(self, d: mujoco.MjData, qpos: np.ndarray) -> None:
        d.qpos[:] = qpos
        d.qvel[:] = 0.0
        mujoco.mj_forward(self.model, d)

    def render(self, qpos: np.ndarray, ghost_qpos: np.ndarray | None = None,
               lookat_xy: Sequence[float] | None = None, push_world: np.ndarray | None = None) -> np.ndarray:
        """(H, W, 3) uint8 image of the robot at ``qpos`` (nq,), the ghost at ``ghost_qpos``, a red
        arrow into the torso along ``push_world`` (a world force, any length) when given."""
        self._pose(self.data, qpos)
        xy = qpos[:2] if lookat_xy is None else lookat_xy
        self.cam.lookat[:] = [xy[0], xy[1], self.lookat_z]
        r = self.renderer
        r.update_scene(self.data, self.cam, scene_option=self.opt)
        scn = r.scene
        if ghost_qpos is not None:
            self._pose(self.ghost, ghost_qpos)
            n0 = scn.ngeom
            mujoco.mjv_addGeoms(self.model, self.ghost, self.opt, self._pert,
                                int(mujoco.mjtCatBit.mjCAT_DYNAMIC), scn)
            for i in range(n0, scn.ngeom):
                geom = scn.geoms[i]
                geom.rgba[:] = self.ghost_rgba
                geom.reflectance = 0.0
        if push_world is not None and np.linalg.norm(push_world) > 0 and scn.ngeom < scn.maxgeom:
            to = self.data.xpos[self.torso].astype(np.float64)
            u = np.asarray(push_world, np.float64) / np.linalg.norm(push_world)
            geom = scn.geoms[scn.ngeom]
            mujoco.mjv_initGeom(geom, int(mujoco.mjtGeom.mjGEOM_ARROW), np.zeros(3), np.zeros(3),
                                np.eye(3).reshape(-1), np.asarray(PUSH_RGBA, np.float32))
            mujoco.mjv_connector(geom, int(mujoco.mjtGeom.mjGEOM_ARROW), 0.04, to - 0.9 * u, to - 0.1 * u)
            scn.ngeom += 1
        return r.render().copy()


# ====================================================================== overlay / output
def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: fixed-size bitmap font
        return ImageFont.load_default()


def annotate(img: np.ndarray, lines: Sequence[str | tuple[str, tuple[int, int, int]]],
             corner: str = "tl", size: int | None = None, bars: Sequence[tuple[str, float, tuple]] = ()) -> np.ndarray:
    """Text lines (optionally ``(text, rgb)``) on a translucent dark box in a corner (``tl``,
    ``tr``, ``bl``, ``br``); ``bars``: ``(label, value in [0, 1], rgb)`` drawn as horizontal bars
    under the text."""
    from PIL import Image, ImageDraw

    h, w = img.shape[:2]
    size = size or max(10, h // 30)
    font = _font(size)
    base = Image.fromarray(img).convert("RGBA")
    layer = Image.new("RGBA", base.size, (0, 0, 0, 0))
    dr = ImageDraw.Draw(layer)
    items = [(ln, (255, 255, 255)) if isinstance(ln, str) else ln for ln in lines]
    pad, gap = size // 2, size // 4
    widths = [dr.textlength(t, font=font) for t, _ in items]
    bar_w = int(6 * size)
    label_w = max([dr.textlength(lb, font=font) for lb, _, _ in bars] or [0])
    box_w = int(max(widths + [label_w + gap + bar_w + dr.textlength(" 1.00", font=font)] if bars else widths)) + 2 * pad
    box_h = len(items) * (size + gap) + len(bars) * (size + gap) + 2 * pad
    x0 = pad if corner[1] == "l" else w - box_w - pad
    y0 = pad if corner[0] == "t" else h - box_h - pad
    dr.rectangle([x0, y0, x0 + box_w, y0 + box_h], fill=(0, 0, 0, 140))
    y = y0 + pad
    for t, c in items:
        dr.text((x0 + pad, y), t, font=font, fill=tuple(c) + (255,))
        y += size + gap
    for lb, v, c in bars:
        dr.text((x0 + pad, y), lb, font=font, fill=(255, 255, 255, 255))
        bx = x0 + pad + label_w + gap
        dr.rectangle([bx, y + 2, bx + bar_w, y + size - 2], outline=(200, 200, 200, 255))
        if np.isfinite(v):
            dr.rectangle([bx, y + 2, bx + int(bar_w * float(np.clip(v, 0, 1))), y + size - 2], fill=tuple(c) + (255,))
            dr.text((bx + bar_w + gap, y), f"{v:.2f}", font=font, fill=(255, 255, 255, 255))
        y += size + gap
    return np.asarray(Image.alpha_composite(base, layer).convert("RGB"))


def strip(images: Sequence[np.ndarray], n: int | None = None) -> np.ndarray:
    """``n`` images evenly spaced over ``images`` (all of them if ``n`` is None), side by side."""
    idx = np.arange(len(images)) if n is None else np.linspace(0, len(images) - 1, min(n, len(images))).round().astype(int)
    return np.concatenate([images[i] for i in idx], axis=1)


def save_png(path: str | os.PathLike, img: np.ndarray) -> Path:
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.asarray(img, np.uint8)).save(path)
    return path


def have_ffmpeg() -> bool:
    try:
        import imageio.v2  # noqa: F401
        import imageio_ffmpeg

        return Path(imageio_ffmpeg.get_ffmpeg_exe()).exists()
    except Exception:  # noqa: BLE001
        return False


def write_video(frames: Sequence[np.ndarray], path: str | os.PathLike, fps: float = 25.0) -> Path:
    """Write frames; returns the path actually written (see the module docstring for formats)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = [np.asarray(f, np.uint8) for f in frames]
    suffix = path.suffix.lower()
    if suffix == "":
        path.mkdir(parents=True, exist_ok=True)
        for i, f in enumerate(frames):
            save_png(path / f"frame_{i:05d}.png", f)
        return path
    if suffix in (".mp4", ".mov", ".mkv", ".webm"):
        if have_ffmpeg():
            import imageio.v2 as iio

            h, w = frames[0].shape[:2]
            pad = lambda f: np.pad(f, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")  # noqa: E731 (yuv420p: even sizes)
            with warnings.catch_warnings():
                # ffmpeg runs as a fork+exec subprocess; jax's "os.fork() ... multithreaded" warning
                # does not apply to an immediate exec.
                warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
                with iio.get_writer(path, fps=fps, codec="libx264", quality=8, macro_block_size=1,
                                    pixelformat="yuv420p", ffmpeg_log_level="error") as wr:
                    for f in frames:
                        wr.append_data(pad(f))
            return path
        gif = path.with_suffix(".gif")
        print(f"imageio-ffmpeg is not installed (pip install imageio imageio-ffmpeg): writing an animated "
              f"GIF {gif} instead of {path}", file=sys.stderr)
        path = gif
        suffix = ".gif"
    if suffix == ".gif":
        from PIL import Image

        ims = [Image.fromarray(f) for f in frames]
        ims[0].save(path, save_all=True, append_images=ims[1:], duration=int(round(1000 / fps)), loop=0)
        return path
    raise ValueError(f"{path}: unsupported video suffix {suffix!r} (use .mp4, .gif, or no suffix for PNG frames)")


# ====================================================================== poses
def qpos_from_motion(m: Mapping[str, Any], robot: RobotSpec = ROBOT) -> np.ndarray:
    """(T, nq) qpos of a motion dict (``motion_convert.convert`` / ``load_motions``): root pose + joints."""
    names = [str(b) for b in m["body_names"]]
    root = names.index(robot.root_body)
    return np.concatenate([m["body_pos_w"][:, root], m["body_quat_w"][:, root], m["joint_pos"]], axis=1).astype(np.float64)


def qpos_from_csv(frames: np.ndarray) -> np.ndarray:
    """(T, 36) qpos of LAFAN1-G1 CSV rows (xyz, quat xyzw, the G1's joints): quaternion to wxyz."""
    f = np.asarray(frames, np.float64)
    return np.concatenate([f[:, :3], f[:, 6:7], f[:, 3:6], f[:, 7:]], axis=1)


def qpos_from_reference(ref, frames: np.ndarray) -> np.ndarray:
    """(len(frames), nq) qpos of an ``evaluation.Reference`` at the given frames."""
    from stablemimic_jax.evaluation.protocol import ROOT

    q = ref.key_quat[frames, ROOT].astype(np.float64)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.concatenate([ref.key_pos[frames, ROOT], q, ref.joint_pos[frames]], axis=1).astype(np.float64)


def qpos_strip(path: str | os.PathLike | None, clips: Sequence[np.ndarray], n: int = 8, width: int = 240,
               height: int = 320, model: mujoco.MjModel | None = None, labels: Sequence[str] | None = None,
               **camera) -> np.ndarray:
    """One row of ``n`` evenly spaced frames per clip (``(T, nq)`` qpos arrays), rows stacked; the
    camera looks at each frame's root xy. Saved to ``path`` when given; returns the image."""
    rows = []
    with SceneRenderer(model, width, height, **camera) as sr:
        for ci, qs in enumerate(clips):
            idx = np.linspace(0, len(qs) - 1, n).round().astype(int)
            tiles = [sr.render(qs[i]) for i in idx]
            if labels is not None:
                tiles[0] = annotate(tiles[0], [labels[ci]])
            rows.append(np.concatenate(tiles, axis=1))
    img = np.concatenate(rows, axis=0)
    if path is not None:
        save_png(path, img)
        print(f"wrote {path}")
    return img


# ====================================================================== motion replay
def load_motion(path: str | os.PathLike, clip: str | int | None = None) -> dict:
    """One 50 fps motion dict from a CSV / npz / directory (``clip``: name or index, default 0)."""
    from stablemimic_jax.motion import library as motion

    ms = motion.load_motions(path)
    if clip is None:
        return ms[0]
    if isinstance(clip, int) or str(clip).isdigit():
        return ms[int(clip)]
    for m in ms:
        if str(m["clip_name"]) == str(clip):
            return m
    raise KeyError(f"{path}: no clip {clip!r}; clips: {[str(m['clip_name']) for m in ms]}")


def render_motion(path: str | os.PathLike, out: str | os.PathLike | None = None, seconds: float | None = None,
                  start_s: float = 0.0, width: int = 640, height: int = 480, fps: float = 25.0,
                  strip_path: str | os.PathLike | None = None, strip_frames: int = 8, clip: str | int | None = None,
                  max_frames: int | None = None, **camera) -> dict:
    """Kinematic replay of a motion clip (no physics). Returns ``{"frames", "video", "strip"}``."""
    m = load_motion(path, clip)
    q = qpos_from_motion(m)
    fps_m = float(np.asarray(m["fps"]).reshape(-1)[0])
    a = int(round(start_s * fps_m))
    b = len(q) if seconds is None else min(len(q), a + int(round(seconds * fps_m)) + 1)
    idx = np.arange(a, b, max(1, int(round(fps_m / fps))))
    if max_frames is not None:
        idx = idx[:max_frames]
    if len(idx) == 0:
        raise ValueError(f"{path}: no frames in [{start_s}, {start_s} + {seconds}] s")
    name = str(m["clip_name"])
    frames = []
    with SceneRenderer(None, width, height, **camera) as sr:
        for i in idx:
            img = sr.render(q[i])
            frames.append(annotate(img, [f"t = {i / fps_m:6.2f} s", f"{name} (kinematic replay)"]))
    return _finish(frames, out, fps_m / max(1, int(round(fps_m / fps))), strip_path, strip_frames)


def _finish(frames, out, fps, strip_path, strip_frames) -> dict:
    res: dict[str, Any] = {"frames": frames, "video": None, "strip": None}
    if out is not None:
        res["video"] = write_video(frames, out, fps)
        print(f"wrote {res['video']} ({len(frames)} frames, {fps:g} fps)")
    if strip_path is not None:
        res["strip"] = save_png(strip_path, strip(frames, strip_frames))
        print(f"wrote {res['strip']}")
    return res
