"""Seeing it: offscreen renders of motions and closed-loop rollouts, frame strips, rollout plots.

What it draws (``experiments/render.py`` is the CLI):

* **kinematic replay** of a motion clip (:func:`render_motion`): the clip's root pose and joint
  angles written into ``qpos`` frame by frame (no physics), 50 fps after ``motion.load_motions``;
* **closed-loop rollout** (:func:`push_rollout` + :func:`render_rollout`): the evaluator's
  plain-MuJoCo :class:`~stablemimic_jax.evaluation.Runner` (deterministic policy, live command,
  optional ``xfrc_applied`` push on the torso), recorded, then rendered with the command
  reference as a translucent green **ghost** and a text overlay: time, the push, the robot's
  state and the two gate weights (MoE policies).

  The state label (``tracking`` / ``fallen`` / ``recovering`` / ``recovered``) is *not* a regime
  of the policy (a deployed policy has none; it sees no regime flag): it comes from the
  evaluator's fall detector (:func:`evaluation.fallen`: pelvis below 0.50 m or tilted more than
  60 deg) and its success window (:func:`evaluation.analyze_recovery`): ``tracking`` before the
  first fall, ``fallen`` while the detector fires, ``recovering`` after a fall until the success
  window, ``recovered`` from the window's first frame on.

* the ghost: a second :class:`mujoco.MjData` of the same model holds the reference pose; its
  geoms are appended to the robot's scene with ``mjv_addGeoms`` and recoloured (alpha 0.35), so
  it never collides and costs no second model;
* frame **strips** (N frames side by side, :func:`strip`, :func:`qpos_strip`, which
  ``motions/make_default_motions.py`` uses for ``docs/default_motions_strip.png``);
* **plots** of pelvis height, gate weights and the env's Gaussian-kernel reward terms along a
  rollout (:func:`kernel_terms`, :func:`plot_rollout`).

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

import dataclasses  # noqa: E402
import warnings  # noqa: E402
from collections.abc import Mapping, Sequence  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from stablemimic_jax import g1  # noqa: E402
from stablemimic_jax import physics as P  # noqa: E402
from stablemimic_jax.robot import RobotSpec  # noqa: E402

ROBOT = g1.SPEC  # the robot drawn by default (functions take another)
DT = ROBOT.control_dt
GHOST_RGBA = (0.30, 0.90, 0.45, 0.35)
PUSH_RGBA = (0.95, 0.20, 0.15, 1.0)
STATE_NAMES = ("tracking", "fallen", "recovering", "recovered")
STATE_COLORS = {"tracking": (120, 220, 120), "fallen": (255, 90, 80), "recovering": (255, 200, 60),
                "recovered": (120, 200, 255)}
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
    from stablemimic_jax.eval_protocol import ROOT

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
    from stablemimic_jax import motion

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


# ====================================================================== closed loop
def parse_push(spec: str | None) -> tuple[tuple[float, float], float, str] | None:
    """``"+x:550"`` -> ((1, 0), 550.0, "+x"); directions in the torso heading frame at the onset
    (``evaluation.DIRECTIONS``: +x forward, +y left)."""
    if spec is None or str(spec).lower() in ("", "none"):
        return None
    from stablemimic_jax.eval_protocol import DIRECTIONS

    d, sep, n = str(spec).partition(":")
    if not sep or d not in DIRECTIONS:
        raise ValueError(f"push {spec!r}: expected DIR:NEWTONS with DIR in {list(DIRECTIONS)}, e.g. +x:550")
    try:
        mag = float(n)
    except ValueError:
        raise ValueError(f"push {spec!r}: {n!r} is not a force in N") from None
    return DIRECTIONS[d], mag, d


@dataclasses.dataclass
class Rollout:
    """A recorded closed-loop rollout (frame ``k`` = state after ``k`` control steps)."""

    policy: str
    kind: str                 # "moe", "mlp", "zero"
    clip: str
    time: np.ndarray          # (T,) s from the start frame
    qpos: np.ndarray          # (T, nq)
    qvel: np.ndarray          # (T, nv)
    ref_qpos: np.ndarray      # (T, nq) command reference at the frame each observation showed
    cmd_frame: np.ndarray     # (T,)
    gate: np.ndarray          # (T, 2) gate weights of the action taken at frame k (last repeated); NaN if not MoE
    push_on: np.ndarray       # (T,) bool: the force acts during the step leaving frame k
    push_force: np.ndarray    # (T, 3) world force during that step
    push_label: str           # e.g. "+x 550 N" or ""
    fallen: np.ndarray        # (T,) bool evaluator fall criterion
    state: list[str]          # (T,) evaluator-derived label, see the module docstring
    summary: dict             # evaluation.analyze_recovery(...)
    rec: dict                 # the Runner's raw record
    motion: dict | None = None  # the command motion dict (for kernel_terms)
    divergence: dict | None = None  # the Runner's divergence record: the rollout stopped there

    @property
    def diverged(self) -> bool:
        return self.divergence is not None

    @property
    def label(self) -> str:
        """The policy, honestly named (a random-init actor is marked untrained)."""
        if self.policy.startswith("random-"):
            return f"untrained random-init {dict(moe='MoE', mlp='MLP').get(self.kind, self.kind)} ({self.policy})"
        if self.kind == "zero":
            return "zero action (PD to the default pose)"
        return f"{self.policy} ({self.kind})"

    @property
    def pelvis_height(self) -> np.ndarray:
        return self.qpos[:, 2]

    @property
    def ref_pelvis_height(self) -> np.ndarray:
        return self.ref_qpos[:, 2]


def push_rollout(policy: Any = "random-moe", command: str | os.PathLike | Mapping | None = None,
                 seconds: float = 6.0, push: str | None = "+x:550", onset_s: float = 2.0,
                 duration_s: float | None = None, start_s: float = 0.0, clip: str | int | None = None) -> Rollout:
    """Closed loop of ``policy`` (anything ``evaluation.load_policy`` accepts, or a policy object)
    on ``command`` (default: the embedded dance) with an optional push ``DIR:N`` at ``onset_s``.

    A diverged closed loop (``evaluation.Runner.rollout``) stops early: the Rollout then has
    fewer frames than asked and ``divergence`` says where and why."""
    from stablemimic_jax import evaluation as ev

    pol = ev.load_policy(policy) if isinstance(policy, (str, os.PathLike)) else policy
    if command is None:
        command = ev.DEFAULT_MOTIONS
    m = dict(command) if isinstance(command, Mapping) else load_motion(command, clip)
    ref = ev.Reference.from_motion(m)
    steps = int(round(seconds / DT))
    start = min(int(round(start_s / DT)), max(0, ref.length - 1))
    duration_s = ev.PUSH_DURATION_S if duration_s is None else duration_s
    p = parse_push(push)
    onset = int(round(onset_s / DT))
    pobj = ev.Push(onset, int(round(duration_s / DT)), p[0], p[1]) if p else None
    runner = ev.Runner(pol, [ref])
    rec = runner.rollout(ref, start, steps, pobj, record_state=True)
    T = len(rec["root_pos"])  # steps + 1 unless the rollout diverged
    gate = np.full((T, 2), np.nan, np.float32)
    gate[:T - 1] = rec["gate"]
    if T > 1:
        gate[-1] = rec["gate"][-1]
    push_on = np.zeros(T, bool)
    force = np.zeros((T, 3))
    if pobj is not None:
        push_on[pobj.step:min(T, pobj.step + pobj.steps)] = True
        if pobj.step < T:
            # the runner fixes the world direction from the torso yaw at the onset frame
            force[push_on] = pobj.world_force(_torso_quat(runner.model, rec["qpos"][pobj.step], runner.robot))
    fallen = ev.fallen(rec["root_pos"], rec["root_quat"])
    fallen[0] = False
    summary = ev.analyze_recovery(rec, ref, pobj or ev.Push(0, 0, (1.0, 0.0), 0.0))
    state = state_labels(fallen, summary.get("recovery_frame") if summary["fell"] else None)
    name = getattr(pol, "name", str(policy))
    kind = getattr(pol, "kind", "?")
    return Rollout(policy=name, kind=kind, clip=ref.name, time=np.arange(T) * DT, qpos=rec["qpos"],
                   qvel=rec["qvel"], ref_qpos=qpos_from_reference(ref, rec["cmd_frame"]), cmd_frame=rec["cmd_frame"],
                   gate=gate, push_on=push_on, push_force=force,
                   push_label=f"{p[2]} {p[1]:g} N" if p else "", fallen=fallen, state=state, summary=summary,
                   rec=rec, motion=m, divergence=rec["divergence"])


def _torso_quat(model: mujoco.MjModel, qpos: np.ndarray, robot: RobotSpec = ROBOT) -> np.ndarray:
    d = mujoco.MjData(model)
    d.qpos[:] = qpos
    P.mj_kinematics(model, d)
    return d.xquat[model.body(robot.anchor_body).id].copy()


def state_labels(fallen: np.ndarray, recovery_frame: int | None) -> list[str]:
    """Per-frame label from the evaluator's fall detector (see the module docstring)."""
    out, fell = [], False
    for k, f in enumerate(fallen):
        fell = fell or bool(f)
        if recovery_frame is not None and k >= recovery_frame:
            out.append("recovered")
        elif f:
            out.append("fallen")
        elif fell:
            out.append("recovering")
        else:
            out.append("tracking")
    return out


def overlay_lines(ro: Rollout, k: int, compact: bool = False):
    st = ro.state[k]
    push = (f"PUSH {ro.push_label}", (255, 110, 90)) if ro.push_on[k] else None
    lines: list = [f"t = {ro.time[k]:5.2f} s" + ("" if compact else f"   cmd frame {int(ro.cmd_frame[k])}")]
    if push:
        lines.append(push)
    lines.append((f"state: {st}" if compact else f"state (fall detector): {st}", STATE_COLORS[st]))
    if ro.diverged and k == len(ro.time) - 1:
        lines.append(("DIVERGED: rollout stopped" if compact else
                      f"DIVERGED, rollout stopped: {ro.divergence['reason']}", (255, 60, 60)))
    bars = []
    if np.all(np.isfinite(ro.gate[k])):
        bars = [("gate motion  ", float(ro.gate[k, 0]), (120, 200, 255)),
                ("gate recovery", float(ro.gate[k, 1]), (255, 170, 60))]
    return lines, bars


def render_rollout(ro: Rollout, out: str | os.PathLike | None = None, width: int = 640, height: int = 480,
                   fps: float = 25.0, strip_path: str | os.PathLike | None = None, strip_frames: int = 8,
                   strip_size: tuple[int, int] = (240, 320), ghost: bool = True, follow: float = 0.1,
                   title: str | None = None, **camera) -> dict:
    """Video (and/or strip) of a recorded rollout: robot, reference ghost, push arrow, overlay.
    ``follow``: per-frame smoothing of the camera's pelvis-following lookat (1 = rigid)."""
    stride = max(1, int(round(1.0 / (DT * fps))))
    idx = np.arange(0, len(ro.time), stride)
    title = title or f"{ro.label} | {ro.clip}"
    foot = "ghost = reference; state from the evaluator's fall detector (the policy has no regime)"

    def frames_at(indices, w, h, compact):
        look = ro.qpos[0, :2].copy()
        imgs = []
        size = max(9, h // (24 if compact else 32))
        with SceneRenderer(None, w, h, **camera) as sr:
            want = set(int(i) for i in indices)
            for k in range(len(ro.time)):  # smooth the camera over every frame, render the wanted ones
                look += (1.0 if k == 0 else follow) * (ro.qpos[k, :2] - look)
                if k not in want:
                    continue
                img = sr.render(ro.qpos[k], ro.ref_qpos[k] if ghost else None, look,
                                ro.push_force[k] if ro.push_on[k] else None)
                lines, bars = overlay_lines(ro, k, compact)
                img = annotate(img, lines, "tl", size=size, bars=bars)
                if not compact:
                    img = annotate(img, [title], "tr", size=max(9, h // 40))
                    img = annotate(img, [foot], "bl", size=max(9, h // 48))
                elif not imgs:  # first strip tile: say which policy it is
                    img = annotate(img, [ro.label, "ghost = reference"], "bl", size=max(8, h // 30))
                imgs.append(img)
        return imgs

    res: dict[str, Any] = {"frames": None, "video": None, "strip": None}
    if out is not None:
        frames = frames_at(idx, width, height, compact=False)
        res["frames"] = frames
        res["video"] = write_video(frames, out, 1.0 / (DT * stride))
        print(f"wrote {res['video']} ({len(frames)} frames, {1.0 / (DT * stride):g} fps)")
    if strip_path is not None:
        sidx = np.linspace(0, len(ro.time) - 1, strip_frames).round().astype(int)
        if ro.push_on.any() and strip_frames >= 3:  # show the push: move the nearest tile onto it
            kp = int(np.flatnonzero(ro.push_on)[0]) + min(3, int(ro.push_on.sum()) - 1)
            j = 1 + int(np.argmin(np.abs(sidx[1:] - kp)))
            if kp not in sidx:
                sidx[j] = kp
                sidx = np.unique(sidx)
        tiles = frames_at(sidx, strip_size[0], strip_size[1], compact=True)
        res["strip"] = save_png(strip_path, np.concatenate(tiles, axis=1))
        print(f"wrote {res['strip']}")
    return res


# ====================================================================== reward terms / plots
def kernel_terms(ro: Rollout, kernel=None, robot: RobotSpec = ROBOT) -> dict[str, np.ndarray]:
    """The env's tracking kernel (``env.tracking_kernel``, full root position) of every rollout
    frame against the command frame it was shown: ``K`` (normalized by the total weight, in
    [0, 1]), the six per-family terms ``exp(-e / sigma^2)``, and ``reward_tracking`` =
    ``lambda_cmd * K`` (the env's tracking-regime task reward). Also ``K_height_only``: the
    recovery kernel form (root height only) against the same command frame."""
    import jax
    import jax.numpy as jnp

    from stablemimic_jax import env as E
    from stablemimic_jax.config import EnvConfig
    from stablemimic_jax.eval_protocol import Reference

    if ro.motion is None:
        raise ValueError("kernel_terms needs the command motion dict (Rollout.motion)")
    cfg = EnvConfig().rewards
    kc = kernel or cfg.kernel
    model = load_model(robot)
    d = mujoco.MjData(model)
    kb = np.array([model.body(n).id for n in robot.key_bodies])
    root = model.body(robot.root_body).id
    arrays = {k: [] for k in ("qpos", "qvel", "xpos", "xquat", "cvel", "subtree_com")}
    for qp, qv in zip(ro.qpos, ro.qvel):
        d.qpos[:], d.qvel[:] = qp, qv
        P.mj_positions_and_velocities(model, d)
        for k in arrays:
            arrays[k].append(np.array(getattr(d, k), np.float32))
    st = {k: jnp.asarray(np.stack(v)) for k, v in arrays.items()}
    # the command frames the rollout showed, as the env's reference frames (key bodies)
    ref = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32),
                       Reference.from_motion(ro.motion, robot).frame(ro.cmd_frame))
    anchor = robot.anchor_key

    @jax.jit
    @jax.vmap
    def one(qpos, qvel, xpos, xquat, cvel, subtree_com, r):
        view = E.robot_view(qpos, qvel, xpos, xquat, cvel, subtree_com, kb, root)
        k, terms = E.tracking_kernel(view, r, kc, anchor, height_only=False)
        kh, _ = E.tracking_kernel(view, r, kc, anchor, height_only=True)
        return k, kh, terms

    k, kh, terms = one(st["qpos"], st["qvel"], st["xpos"], st["xquat"], st["cvel"], st["subtree_com"], ref)
    out = {"K": np.asarray(k) / kc.total_weight, "K_height_only": np.asarray(kh) / kc.total_weight,
           "reward_tracking": cfg.lambda_cmd * np.asarray(k)}
    out.update({n: np.asarray(v) for n, v in terms.items()})
    return out


def _shade(ax, ro: Rollout):
    t = ro.time
    for mask, color, label in ((ro.push_on, "tab:red", "push"), (ro.fallen, "0.6", "fallen (detector)")):
        if mask.any():
            ax.fill_between(t, 0, 1, where=mask, transform=ax.get_xaxis_transform(), color=color, alpha=0.18,
                            step="post", label=label, linewidth=0)


def plot_rollout(ro: Rollout, kernel: Mapping[str, np.ndarray] | None = None,
                 path: str | os.PathLike | None = None, title: str | None = None):
    """Pelvis height (with the fall threshold and the reference height), gate weights (MoE) and,
    with ``kernel`` (:func:`kernel_terms`), the kernel terms along the rollout. Returns the figure."""
    import matplotlib

    if path is not None and "matplotlib.pyplot" not in sys.modules:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stablemimic_jax.eval_protocol import FALL_HEIGHT

    has_gate = bool(np.any(np.isfinite(ro.gate)))
    n = 1 + has_gate + (kernel is not None)
    fig, axes = plt.subplots(n, 1, figsize=(9, 2.3 * n + 0.6), sharex=True, squeeze=False)
    axes = axes[:, 0]
    t = ro.time
    ax = axes[0]
    ax.plot(t, ro.pelvis_height, label="robot pelvis", color="k")
    ax.plot(t, ro.ref_pelvis_height, label="reference pelvis", color="tab:green", alpha=0.8, ls="--")
    ax.axhline(FALL_HEIGHT, color="tab:red", lw=0.8, ls=":", label=f"fall threshold {FALL_HEIGHT} m")
    _shade(ax, ro)
    ax.set_ylabel("height (m)")
    ax.set_ylim(0, max(1.0, float(np.nanmax(ro.pelvis_height)) + 0.05))
    ax.legend(loc="upper right", fontsize=7, ncol=3)
    i = 1
    if has_gate:
        ax = axes[i]
        i += 1
        ax.plot(t, ro.gate[:, 0], label="w_motion", color="tab:blue")
        ax.plot(t, ro.gate[:, 1], label="w_recovery", color="tab:orange")
        _shade(ax, ro)
        ax.set_ylim(-0.02, 1.02)
        ax.set_ylabel("gate weight")
        ax.legend(loc="upper right", fontsize=7, ncol=2)
    if kernel is not None:
        from stablemimic_jax.env import KERNEL_TERMS

        ax = axes[i]
        for name in KERNEL_TERMS:
            ax.plot(t, kernel[name], lw=1, label=name)
        ax.plot(t, kernel["K"], color="k", lw=2, label="K_cmd / sum w")
        _shade(ax, ro)
        ax.set_ylim(-0.02, 1.02)
        ax.set_ylabel("kernel term")
        ax.legend(loc="upper right", fontsize=6, ncol=4)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(title or f"{ro.label} on {ro.clip}" + (f", push {ro.push_label}" if ro.push_label else ""),
                 fontsize=10)
    fig.tight_layout()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=120)
        print(f"wrote {path}")
    return fig
