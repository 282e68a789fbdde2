"""Headless rendering: PNG / GIF of a real clip, layouts, backend and encoder errors."""

from __future__ import annotations

import numpy as np
import pytest

from omg_core.errors import ConfigError
from omg_core.motion.io import load_motion
from omg_core.sim import render as render_module
from omg_core.sim.render import (
    MotionRenderer,
    RenderConfig,
    RenderError,
    available_backend,
    render_frames,
    render_motion,
    write_frames,
)
from omg_core.sim.scene import build_scene

SMALL = RenderConfig(width=96, height=72)


def _backend_or_skip() -> str:
    try:
        return available_backend()
    except RenderError as exc:
        pytest.skip(f"no OpenGL backend: {exc}")


@pytest.fixture(scope="module")
def robot():
    from omg_core.motion.g1 import G1

    return G1.load()


@pytest.fixture(scope="module")
def renderer(robot):
    """One OpenGL context for the module (creating one costs about a second)."""
    _backend_or_skip()
    with MotionRenderer(build_scene(robot, timestep=0.002), SMALL) as shared:
        yield shared


@pytest.fixture(scope="module")
def clip(g1_moves_dir):
    motion = load_motion(g1_moves_dir / "B_HandsUp.csv")
    return motion.qpos[:16].astype(np.float64), motion.fps  # 0.5 s


@pytest.mark.render
def test_png_of_a_real_clip(robot, clip, tmp_path):
    _backend_or_skip()
    qpos, fps = clip
    out = render_motion(tmp_path / "frame.png", qpos, fps, robot, config=SMALL, frame=3)
    import imageio.v3 as iio

    image = iio.imread(out)
    assert image.shape == (72, 96, 3)
    # Something was drawn: the robot and the floor grid give a spread of colours.
    assert image.std() > 10 and len(np.unique(image.reshape(-1, 3), axis=0)) > 50


@pytest.mark.render
def test_layouts_and_tracking_camera(renderer, clip):
    qpos, fps = clip
    single = render_frames(qpos, fps, renderer=renderer, out_fps=10)
    assert single.shape == (6, 72, 96, 3) and single.dtype == np.uint8  # 0.5 s at 10 FPS: frames 0..5
    side = render_frames(qpos, fps, reference_qpos=qpos, layout="side_by_side", renderer=renderer, frames=[0])
    assert side.shape == (1, 72, 192, 3)
    # Same pose and camera in both panels; only the labels differ.
    panel_difference = np.abs(side[0, 36:, :96].astype(int) - side[0, 36:, 96:].astype(int)).mean()
    assert panel_difference < 2.0
    moved = qpos.copy()
    moved[:, 0] += 0.5
    ghost = render_frames(moved, fps, reference_qpos=qpos, layout="overlay", renderer=renderer, frames=[0])
    plain = render_frames(moved, fps, renderer=renderer, frames=[0])
    assert np.abs(ghost.astype(int) - plain.astype(int)).sum() > 0  # the translucent reference is visible


@pytest.mark.render
def test_gif_is_written_atomically(robot, clip, tmp_path):
    _backend_or_skip()
    qpos, fps = clip
    out = render_motion(tmp_path / "clip.gif", qpos, fps, robot, config=RenderConfig(width=64, height=48, fps=10))
    import imageio.v3 as iio

    frames = iio.imread(out, index=None)
    assert frames.shape[0] == 6 and frames.shape[1:3] == (48, 64)
    assert [p.name for p in tmp_path.iterdir()] == ["clip.gif"]  # no temporary file left behind


def test_tracking_camera_path():
    fps = 30.0
    qpos = np.zeros((90, 36))
    qpos[:, 0] = np.linspace(0.0, 3.0, 90)  # walks 3 m along x
    qpos[::2, 1] = 0.02  # 2 cm sway every other frame: the camera should not shake with it
    qpos[60:, 0] = np.nan  # a diverged tail holds the last finite position
    path = render_module._tracking_path(qpos, fps, window_s=0.5)
    assert path.shape == (90, 2) and np.isfinite(path).all()
    np.testing.assert_allclose(path[20:40, 0], qpos[20:40, 0], atol=1e-9)  # a linear walk is followed exactly
    assert np.abs(np.diff(path[10:50, 1])).max() < 0.003
    np.testing.assert_allclose(path[75:, 0], qpos[59, 0], atol=1e-9)


def test_output_format_errors(tmp_path, monkeypatch):
    frames = np.zeros((2, 8, 8, 3), dtype=np.uint8)
    with pytest.raises(ConfigError, match=r"\.gif, \.mp4, \.png"):
        write_frames(tmp_path / "clip.avi", frames, 10)
    with pytest.raises(ConfigError, match="uint8"):
        write_frames(tmp_path / "clip.gif", frames.astype(np.float32), 10)

    real_import = render_module.importlib.import_module

    def no_ffmpeg(name, *args):
        if name == "imageio_ffmpeg":
            raise ImportError("No module named 'imageio_ffmpeg'")
        return real_import(name, *args)

    monkeypatch.setattr(render_module.importlib, "import_module", no_ffmpeg)
    with pytest.raises(RenderError, match="imageio-ffmpeg"):
        write_frames(tmp_path / "clip.mp4", frames, 10)
    assert not list(tmp_path.iterdir())


def test_missing_gl_backend_is_a_clear_error(monkeypatch):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(render_module.ctypes.util, "find_library", lambda name: None)
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    with pytest.raises(RenderError, match="no headless OpenGL backend") as info:
        available_backend()
    message = str(info.value)
    assert "libEGL not found" in message and "libOSMesa not found" in message and "MUJOCO_GL" in message


def test_layout_needs_a_reference(robot, clip):
    qpos, fps = clip
    with pytest.raises(ConfigError, match="needs reference_qpos"):
        render_frames(qpos, fps, robot, layout="overlay", config=SMALL)
    with pytest.raises(ConfigError, match="frame indices"):
        render_frames(qpos, fps, robot, config=SMALL, frames=[99])
