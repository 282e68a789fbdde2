"""Headless rendering of G1 motions to GIF / MP4 / PNG with MuJoCo's OpenGL renderer.

The renderer owns its OpenGL context (EGL first, OSMesa as fallback, or the
one ``MUJOCO_GL`` names), so it works on machines without a display and does
not depend on which backend ``import mujoco`` picked. Each frame uses a
tracking camera that follows the (smoothed) pelvis over a grid floor.

Layouts:
- ``single``: one motion;
- ``side_by_side``: reference (left) and executed (right), each panel with
  its own tracking camera;
- ``overlay``: the executed robot, with the reference drawn on top as a
  translucent blue ghost.

MP4 needs the ``imageio-ffmpeg`` package (``pip install imageio-ffmpeg``);
GIF and PNG only need pillow.
"""

from __future__ import annotations

import contextlib
import ctypes.util
import importlib
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import mujoco
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from omg_core.errors import ConfigError, OMGError
from omg_core.sim.reference import sample_qpos_at
from omg_core.sim.scene import SimScene, build_scene

if TYPE_CHECKING:
    from omg_core.motion.g1 import G1

__all__ = [
    "RenderError",
    "RenderConfig",
    "Layout",
    "MotionRenderer",
    "available_backend",
    "render_frames",
    "write_frames",
    "render_motion",
]

Layout = Literal["single", "side_by_side", "overlay"]
OUTPUT_SUFFIXES = (".gif", ".mp4", ".png")
GHOST_RGBA = np.array([0.25, 0.55, 1.0, 0.25], dtype=np.float32)
_BACKEND_LIBRARIES = {"egl": "EGL", "osmesa": "OSMesa"}
MIN_LABEL_WIDTH = 240  # px


class RenderError(OMGError):
    """Rendering is impossible here (no OpenGL backend, no video encoder) or failed."""


class RenderConfig(BaseModel):
    """Image size, frame rate, camera and visual quality of a rendering."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    width: int = Field(640, ge=16, le=4096, description="width of one panel (px)")
    height: int = Field(480, ge=16, le=4096, description="height of one panel (px)")
    fps: float | None = Field(None, gt=0.0, description="output frame rate; default 30 (MP4), 25 (GIF)")
    camera_distance_m: float = Field(2.7, gt=0.0)
    camera_azimuth_deg: float = Field(135.0)
    camera_elevation_deg: float = Field(-15.0, ge=-89.0, le=89.0)
    camera_smoothing_s: float = Field(0.5, ge=0.0, description="moving-average window of the followed pelvis path")
    camera_height_m: float = Field(0.8, description="height of the point the camera looks at")
    shadows: bool = False
    reflections: bool = False
    multisamples: int = Field(0, ge=0, le=16, description="MSAA samples (0 is fastest)")
    labels: bool = Field(True, description="draw layout labels and the time stamp (panels >= 240 px wide)")
    backend: Literal["egl", "osmesa"] | None = Field(
        None, description="OpenGL backend; default $MUJOCO_GL, else EGL then OSMesa"
    )


def _backend_candidates(requested: str | None) -> list[str]:
    if requested is not None:
        if requested not in _BACKEND_LIBRARIES:
            raise RenderError(f"unknown OpenGL backend {requested!r}; expected one of {sorted(_BACKEND_LIBRARIES)}")
        return [requested]
    from_env = os.environ.get("MUJOCO_GL", "").strip().lower()
    if from_env in _BACKEND_LIBRARIES:
        return [from_env]
    # Unset, or a windowed backend (glfw/glx) that a headless renderer cannot use.
    return ["egl", "osmesa"]


def load_context_class(backend: str) -> Any:
    """MuJoCo's GLContext class for ``backend`` ("egl" | "osmesa"), else RenderError saying why."""
    platform = os.environ.get("PYOPENGL_PLATFORM", "").strip().lower()
    if platform and platform != backend:
        raise RenderError(
            f"OpenGL backend {backend!r} unavailable: PyOpenGL is already set up for {platform!r} in this process "
            f"(PYOPENGL_PLATFORM={platform}); set MUJOCO_GL={platform} or run in a fresh process"
        )
    if ctypes.util.find_library(_BACKEND_LIBRARIES[backend]) is None:
        raise RenderError(f"OpenGL backend {backend!r} unavailable: lib{_BACKEND_LIBRARIES[backend]} not found")
    try:
        module = importlib.import_module(f"mujoco.{backend}")
    except (ImportError, OSError, AttributeError) as exc:
        raise RenderError(f"OpenGL backend {backend!r} unavailable: {exc}") from exc
    return module.GLContext


def available_backend(requested: str | None = None) -> str:
    """Name of the first OpenGL backend that loads, else raise :class:`RenderError` listing why."""
    errors = []
    for backend in _backend_candidates(requested):
        try:
            load_context_class(backend)
        except RenderError as exc:
            errors.append(str(exc))
            continue
        return backend
    raise RenderError(
        "no headless OpenGL backend available (" + "; ".join(errors) + "). Install Mesa's EGL or OSMesa "
        "(Debian/Ubuntu: apt-get install libegl1 libosmesa6) and set MUJOCO_GL=egl or MUJOCO_GL=osmesa"
    )


def _tracking_path(qpos: np.ndarray, fps: float, window_s: float) -> np.ndarray:
    """(T, 2) pelvis xy smoothed by a centred moving average (no camera shake on steps)."""
    xy = np.asarray(qpos[:, :2], dtype=np.float64)
    finite = np.isfinite(xy).all(axis=1)
    if not finite.any():
        return np.zeros_like(xy)
    # Hold the last finite position through non-finite frames (a diverged rollout).
    indices = np.where(finite, np.arange(len(xy)), 0)
    np.maximum.accumulate(indices, out=indices)
    xy = xy[indices]
    half = int(round(window_s * fps / 2))
    if half < 1:
        return xy
    padded = np.pad(xy, ((half, half), (0, 0)), mode="edge")
    kernel = np.ones(2 * half + 1) / (2 * half + 1)
    return np.stack([np.convolve(padded[:, i], kernel, mode="valid") for i in range(2)], axis=1)


def _hide_duplicate_collision_geoms(model: mujoco.MjModel) -> None:
    """Make collision-only robot geoms invisible on bodies that also carry visual-only geoms.

    Mesh models (e.g. the published G1 MJCF) draw each link twice, once per
    role; on a software renderer that doubles the frame time for no visible
    gain. Alpha 0 makes MuJoCo skip a geom when drawing; physics is untouched.
    """
    robot = model.geom_bodyid != 0
    visual_only = robot & (model.geom_contype == 0) & (model.geom_conaffinity == 0)
    bodies_with_visuals = np.unique(model.geom_bodyid[visual_only])
    collision = robot & ~visual_only & np.isin(model.geom_bodyid, bodies_with_visuals)
    model.geom_rgba[collision, 3] = 0.0


class MotionRenderer:
    """Renders qpos36 frames of one robot scene into RGB arrays. Close it (or use ``with``)."""

    def __init__(self, scene: SimScene, config: RenderConfig | None = None) -> None:
        self.config = config or RenderConfig()
        self.scene = scene
        model = scene.model
        self.model = model
        self.data = mujoco.MjData(model)
        self.ghost_data = mujoco.MjData(model)
        width, height = self.config.width, self.config.height
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
        model.vis.quality.offsamples = self.config.multisamples
        _hide_duplicate_collision_geoms(model)
        self.backend = available_backend(self.config.backend)
        context_class = load_context_class(self.backend)
        try:
            self._gl = context_class(width, height)
            self._gl.make_current()
        except Exception as exc:  # the backends raise RuntimeError / GLError / OSError
            raise RenderError(f"cannot create an OpenGL context with backend {self.backend!r}: {exc}") from exc
        font_scale = mujoco.mjtFontScale.mjFONTSCALE_100 if width < 480 else mujoco.mjtFontScale.mjFONTSCALE_150
        self._context = mujoco.MjrContext(model, font_scale.value)
        # Text would cover most of a thumbnail: label only panels wide enough to read.
        self._labels = self.config.labels and width >= MIN_LABEL_WIDTH
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._context)
        self._scene = mujoco.MjvScene(model, maxgeom=4 * model.ngeom + 100)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = self.config.shadows
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = self.config.reflections
        self._option = mujoco.MjvOption()
        self._perturb = mujoco.MjvPerturb()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self._camera.distance = self.config.camera_distance_m
        self._camera.azimuth = self.config.camera_azimuth_deg
        self._camera.elevation = self.config.camera_elevation_deg
        self._viewport = mujoco.MjrRect(0, 0, width, height)
        self._pixels = np.empty((height, width, 3), dtype=np.uint8)

    def close(self) -> None:
        if getattr(self, "_context", None) is not None:
            with contextlib.suppress(Exception):
                self._gl.make_current()
                self._context.free()
            self._context = None
        if getattr(self, "_gl", None) is not None:
            with contextlib.suppress(Exception):
                self._gl.free()
            self._gl = None

    def __enter__(self) -> MotionRenderer:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _pose(self, data: mujoco.MjData, qpos36: np.ndarray) -> None:
        self.scene.write_state(data, qpos36)
        mujoco.mj_kinematics(self.model, data)
        mujoco.mj_camlight(self.model, data)

    def render(
        self,
        qpos36: np.ndarray,
        look_at_xy: np.ndarray,
        ghost_qpos36: np.ndarray | None = None,
        label: str = "",
        label_right: str = "",
    ) -> np.ndarray:
        """(H, W, 3) uint8 image of one pose (plus an optional translucent ghost pose)."""
        if self._context is None:
            raise RenderError("renderer is closed")
        self._gl.make_current()
        self._pose(self.data, qpos36)
        self._camera.lookat[:] = [look_at_xy[0], look_at_xy[1], self.config.camera_height_m]
        mujoco.mjv_updateScene(
            self.model,
            self.data,
            self._option,
            self._perturb,
            self._camera,
            mujoco.mjtCatBit.mjCAT_ALL.value,
            self._scene,
        )
        if ghost_qpos36 is not None and np.isfinite(ghost_qpos36).all():
            self._pose(self.ghost_data, ghost_qpos36)
            first = self._scene.ngeom
            mujoco.mjv_addGeoms(
                self.model,
                self.ghost_data,
                self._option,
                self._perturb,
                mujoco.mjtCatBit.mjCAT_DYNAMIC.value,
                self._scene,
            )
            for index in range(first, self._scene.ngeom):
                geom = self._scene.geoms[index]
                geom.rgba[:] = GHOST_RGBA
                geom.transparent = 1
                geom.castshadow = 0
        mujoco.mjr_render(self._viewport, self._scene, self._context)
        if self._labels and (label or label_right):
            font = mujoco.mjtFont.mjFONT_NORMAL.value
            if label:
                mujoco.mjr_overlay(
                    font, mujoco.mjtGridPos.mjGRID_TOPLEFT.value, self._viewport, label, "", self._context
                )
            if label_right:
                mujoco.mjr_overlay(
                    font, mujoco.mjtGridPos.mjGRID_TOPRIGHT.value, self._viewport, label_right, "", self._context
                )
        mujoco.mjr_readPixels(self._pixels, None, self._viewport, self._context)
        return np.flipud(self._pixels).copy()  # OpenGL rows start at the bottom


def _output_times(num_frames: int, fps: float, out_fps: float) -> np.ndarray:
    duration = (num_frames - 1) / fps
    count = int(np.floor(duration * out_fps + 1e-9)) + 1
    return np.arange(count, dtype=np.float64) / out_fps


def render_frames(
    qpos: np.ndarray,
    fps: float,
    robot: G1 | None = None,
    *,
    reference_qpos: np.ndarray | None = None,
    layout: Layout = "single",
    config: RenderConfig | None = None,
    out_fps: float | None = None,
    frames: np.ndarray | None = None,
    labels: tuple[str, str] = ("reference", "executed"),
    renderer: MotionRenderer | None = None,
) -> np.ndarray:
    """Render a motion (T, 36) at ``fps`` into ``(N, H, W', 3)`` uint8 frames.

    reference_qpos: (T, 36) on the same time base; needed by the
        ``side_by_side`` (W' = 2W) and ``overlay`` layouts.
    out_fps: frames are sampled at this rate (default ``config.fps`` or 30).
    frames: explicit frame indices to render instead (e.g. one for a PNG).
    renderer: an open renderer to reuse (its scene and config apply; it is
        left open). Creating an OpenGL context costs about a second, so
        callers rendering many clips should pass one.
    """
    if renderer is not None and config is not None:
        raise ConfigError("render: pass either config or renderer (which carries its config), not both")
    config = renderer.config if renderer is not None else (config or RenderConfig())
    qpos = np.asarray(qpos, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != 36 or qpos.shape[0] < 1:
        raise ConfigError(f"render: qpos must have shape (T, 36), got {tuple(qpos.shape)}")
    if layout not in ("single", "side_by_side", "overlay"):
        raise ConfigError(f"render: unknown layout {layout!r}")
    if layout != "single":
        if reference_qpos is None:
            raise ConfigError(f"render: layout {layout!r} needs reference_qpos")
        reference_qpos = np.asarray(reference_qpos, dtype=np.float64)
        if reference_qpos.shape != qpos.shape:
            raise ConfigError(
                f"render: reference_qpos shape {tuple(reference_qpos.shape)} != qpos shape {tuple(qpos.shape)}"
            )
    if frames is not None:
        indices = np.asarray(frames, dtype=np.int64).reshape(-1)
        if indices.size == 0 or indices.min() < 0 or indices.max() >= qpos.shape[0]:
            raise ConfigError(f"render: frame indices must lie in [0, {qpos.shape[0] - 1}], got {indices.tolist()}")
        times = indices / fps
    else:
        times = _output_times(qpos.shape[0], fps, out_fps or config.fps or 30.0)
    # Non-finite executed frames (a diverged rollout) are drawn as the last finite pose.
    finite = np.isfinite(qpos).all(axis=1)
    if not finite.any():
        raise ConfigError("render: no finite frame to draw")
    held = qpos.copy()
    last = np.where(finite, np.arange(len(qpos)), 0)
    np.maximum.accumulate(last, out=last)
    held = held[last]
    poses = sample_qpos_at(held, fps, times)
    path_xy = sample_qpos_at(
        np.concatenate([_tracking_path(held, fps, config.camera_smoothing_s), held[:, 2:]], axis=1), fps, times
    )[:, :2]
    reference_poses = reference_xy = None
    if reference_qpos is not None:
        reference_poses = sample_qpos_at(reference_qpos, fps, times)
        reference_xy = sample_qpos_at(
            np.concatenate(
                [_tracking_path(reference_qpos, fps, config.camera_smoothing_s), reference_qpos[:, 2:]], axis=1
            ),
            fps,
            times,
        )[:, :2]

    width = config.width * (2 if layout == "side_by_side" else 1)
    images = np.empty((len(times), config.height, width, 3), dtype=np.uint8)
    if renderer is None:
        if robot is None:
            from omg_core.motion.g1 import G1

            robot = G1.load()
        context: contextlib.AbstractContextManager[MotionRenderer] = MotionRenderer(
            build_scene(robot, timestep=0.002), config
        )
    else:
        context = contextlib.nullcontext(renderer)
    with context as renderer:
        for index, time in enumerate(times):
            stamp = f"{time:5.2f} s"
            if layout == "single":
                images[index] = renderer.render(poses[index], path_xy[index], label_right=stamp)
            elif layout == "overlay":
                assert reference_poses is not None
                images[index] = renderer.render(
                    poses[index],
                    path_xy[index],
                    ghost_qpos36=reference_poses[index],
                    label=f"{labels[1]} + {labels[0]} (ghost)",
                    label_right=stamp,
                )
            else:
                assert reference_poses is not None and reference_xy is not None
                images[index, :, : config.width] = renderer.render(
                    reference_poses[index], reference_xy[index], label=labels[0]
                )
                images[index, :, config.width :] = renderer.render(
                    poses[index], path_xy[index], label=labels[1], label_right=stamp
                )
    return images


def _encoder_for(suffix: str) -> None:
    if suffix == ".mp4":
        try:
            importlib.import_module("imageio_ffmpeg")
        except ImportError as exc:
            raise RenderError(
                "writing .mp4 needs the imageio-ffmpeg package (pip install imageio-ffmpeg); or write a .gif instead"
            ) from exc


def write_frames(path: str | Path, frames: np.ndarray, fps: float) -> Path:
    """Write ``(N, H, W, 3)`` uint8 frames to ``path`` (.gif, .mp4, or .png = first frame), atomically."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in OUTPUT_SUFFIXES:
        raise ConfigError(f"{path}: output must end in one of {', '.join(OUTPUT_SUFFIXES)}")
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or frames.shape[0] < 1:
        raise ConfigError(f"frames must be (N, H, W, 3) uint8 with N >= 1, got {frames.shape} {frames.dtype}")
    _encoder_for(suffix)
    import imageio.v2 as imageio_v2
    import imageio.v3 as iio

    from omg_core.fileio import atomic_path

    with atomic_path(path) as staging:  # the encoders write by name: a temporary one, then moved over ``path``
        tmp_name = str(staging)
        if suffix == ".png":
            iio.imwrite(tmp_name, frames[0], extension=".png")
        elif suffix == ".gif":
            # GIF delays are in 1/100 s: 25 or 20 FPS play back exactly.
            iio.imwrite(tmp_name, frames, extension=".gif", duration=1000.0 / fps, loop=0)
        else:
            # yuv420p (what players accept) needs even sizes; pad by one pixel if necessary.
            pad_h, pad_w = frames.shape[1] % 2, frames.shape[2] % 2
            if pad_h or pad_w:
                frames = np.pad(frames, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), mode="edge")
            writer = imageio_v2.get_writer(
                tmp_name,
                format="FFMPEG",
                mode="I",
                fps=fps,
                codec="libx264",
                pixelformat="yuv420p",
                macro_block_size=1,
                ffmpeg_log_level="error",
            )
            try:
                for frame in frames:
                    writer.append_data(frame)
            finally:
                writer.close()
    return path


def render_motion(
    path: str | Path,
    qpos: np.ndarray,
    fps: float,
    robot: G1 | None = None,
    *,
    reference_qpos: np.ndarray | None = None,
    layout: Layout = "single",
    config: RenderConfig | None = None,
    frame: int | None = None,
) -> Path:
    """Render a motion to ``path`` (.gif / .mp4 / .png); see :func:`render_frames` for the layouts.

    frame: for .png, the frame to draw (default: the middle frame).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in OUTPUT_SUFFIXES:
        raise ConfigError(f"{path}: output must end in one of {', '.join(OUTPUT_SUFFIXES)}")
    _encoder_for(suffix)  # fail before rendering, not after
    config = config or RenderConfig()
    out_fps = config.fps or (25.0 if suffix == ".gif" else 30.0)
    frames = None
    if suffix == ".png":
        num_frames = np.asarray(qpos).shape[0]
        frames = np.array([num_frames // 2 if frame is None else frame])
    elif frame is not None:
        raise ConfigError("frame= only applies to .png output")
    images = render_frames(
        qpos, fps, robot, reference_qpos=reference_qpos, layout=layout, config=config, out_fps=out_fps, frames=frames
    )
    return write_frames(path, images, out_fps)
