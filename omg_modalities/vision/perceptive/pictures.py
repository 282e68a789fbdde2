"""Pictures of perceptive-locomotion rollouts: a third-person view of the scene with the egocentric frame inset."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from omg_modalities.vision.perceptive.layout import Layout

__all__ = ["rollout_frames", "write_gif"]


def rollout_frames(
    layout: Layout,
    qpos: np.ndarray,
    egocentric: np.ndarray,
    *,
    command: str,
    width: int = 320,
    height: int = 240,
    every: int = 2,
    inset_scale: int = 2,
) -> np.ndarray:
    """(N, height, width, 3) uint8: a fixed camera behind-above the start looking at the squares, the robot as
    executed, the torso camera's frame (``egocentric`` (T, S, S, 3)) inset bottom-left, a bar in the commanded colour.
    Every ``every``-th frame is drawn."""
    import mujoco

    from omg_modalities.vision.scene import TARGET_COLORS, build_vision_scene

    scene = build_vision_scene(targets=layout.targets)
    model = scene.model
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
    data = mujoco.MjData(model)
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    centre = np.mean([square.center for square in layout.targets], axis=0)
    camera.lookat[:] = (centre[0] * 0.55, centre[1] * 0.5, 0.4)
    camera.distance, camera.azimuth, camera.elevation = 4.0, 20.0, -35.0
    rgb = np.array(TARGET_COLORS[command]) * 255
    frames = []
    renderer = mujoco.Renderer(model, height, width)
    try:
        for index in range(0, qpos.shape[0], every):
            scene.write_qpos(data, qpos[index])
            mujoco.mj_kinematics(model, data)
            renderer.update_scene(data, camera)
            frame = renderer.render().copy()
            ego = egocentric[min(index, egocentric.shape[0] - 1)]
            ego = np.repeat(np.repeat(ego, inset_scale, axis=0), inset_scale, axis=1)  # nearest-neighbour zoom
            h, w = ego.shape[:2]
            top = height - h - 18  # bottom-left: the floor near the camera, away from the robot
            frame[top - 2 : top + h + 2, 4 : 8 + w] = 255  # white frame around the inset
            frame[top : top + h, 6 : 6 + w] = ego
            frame[top + h + 4 : top + h + 12, 4 : 8 + w] = rgb  # the command
            frames.append(frame)
    finally:
        renderer.close()
        scene.close()
    return np.stack(frames)


def write_gif(path: str | Path, frames: np.ndarray, fps: float = 15.0) -> Path:
    """Write ``frames`` (N, H, W, 3) uint8 as a looping GIF (atomic)."""
    import imageio.v3 as iio

    from omg_core.fileio import atomic_path

    path = Path(path)
    with atomic_path(path) as temp:
        iio.imwrite(temp, list(frames), extension=".gif", duration=1000.0 / fps, loop=0)
    return path


def demo_gif(demos: str | Path, episode: str, path: str | Path, **kwargs: Any) -> Path:
    """The GIF of one recorded demonstration of a perceptive-demos folder."""
    from omg_modalities.vision.perceptive.demos import load_demo_index
    from omg_modalities.vision.scene import TARGET_COLORS, TargetSquare

    entry = load_demo_index(demos)[episode]
    squares = tuple(
        TargetSquare(s["color"], TARGET_COLORS[s["color"]], tuple(s["center"]), s["size"]) for s in entry["layout"]["squares"]
    )
    layout = Layout(entry["layout"]["seed"], squares, entry["layout"]["start_heading_rad"])
    qpos = np.load(Path(demos) / "motions" / f"{episode}.qpos.npy")
    images = np.load(Path(demos) / "vision" / f"{episode}.npy")
    return write_gif(path, rollout_frames(layout, qpos, images, command=entry["command"], **kwargs))
