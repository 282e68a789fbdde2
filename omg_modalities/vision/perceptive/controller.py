"""Demonstrations in physics: a go-to-target controller steering the holosoma walking policy in the vision scene.

:func:`run_demo_episode` starts the G1 standing at the origin with the
layout's heading, and on every 50 Hz control step turns the pelvis position
and heading into a velocity command toward the commanded square's centre
(:class:`GoToTarget`: a heading P-controller with forward speed falling with
the heading error and the remaining distance), executed by
:class:`omg_trackers.holosoma_loco.HolosomaLocomotion` in MuJoCo. Once the
pelvis is within ``stop_radius_m`` of the centre the command is zero, so the
policy stands: the episode's tail is the paper's "appended target-hold".
The executed 50 Hz trajectory is resampled to 30 Hz (slerp for the root
orientation) and the torso camera renders each 30 Hz frame *from the
executed state*.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from omg_core.errors import ConfigError
from omg_modalities.vision.perceptive.layout import Layout

__all__ = ["DemoEpisode", "EpisodeConfig", "GoToTarget", "pelvis_reached", "run_demo_episode", "yaw_of"]

FPS = 30.0
POLICY_HZ = 50.0


class EpisodeConfig(BaseModel):
    """How one demonstration runs."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    frames: int = Field(210, ge=2, le=3000, description="Recorded frames at 30 Hz (210: the paper's 7 s).")
    policy: str = Field("ppo", description="holosoma locomotion policy: ppo | fastsac | a path to an .onnx file.")
    max_speed_mps: float = Field(0.8, gt=0.0, le=1.0, description="Largest forward speed command (m/s).")
    max_turn_radps: float = Field(0.8, gt=0.0, le=1.0, description="Largest yaw-rate command (rad/s).")
    heading_gain: float = Field(1.5, gt=0.0, le=10.0, description="Yaw rate per rad of heading error.")
    stop_radius_m: float = Field(0.10, gt=0.0, le=0.25, description="Stop walking this close to the centre (m).")
    start_delay_s: float = Field(0.2, ge=0.0, le=2.0, description="Standing still before walking starts (s).")
    fall_height_m: float = Field(0.5, gt=0.0, description="Pelvis below this height: the robot fell.")


@dataclass
class GoToTarget:
    """Velocity command (v_x, v_y, ω_z) in the heading frame toward a goal (x, y) on the floor."""

    goal: np.ndarray
    config: EpisodeConfig = field(default_factory=EpisodeConfig)
    arrived: bool = False

    def command(self, position_xy: np.ndarray, yaw: float) -> np.ndarray:
        error = np.asarray(self.goal, dtype=np.float64) - np.asarray(position_xy, dtype=np.float64)
        distance = float(np.linalg.norm(error))
        if self.arrived or distance < self.config.stop_radius_m:
            self.arrived = True  # once there, hold: the policy stands on a zero command
            return np.zeros(3)
        heading_error = (math.atan2(error[1], error[0]) - yaw + math.pi) % (2.0 * math.pi) - math.pi
        turn = float(np.clip(self.config.heading_gain * heading_error, -self.config.max_turn_radps, self.config.max_turn_radps))
        # slow down when misaligned (turn first) and near the goal (stop without overshooting)
        speed = self.config.max_speed_mps * max(0.0, math.cos(heading_error)) ** 2 * min(1.0, distance / 0.6)
        speed = max(speed, 0.15) if abs(heading_error) < math.radians(45) else speed
        return np.array([speed, 0.0, turn])


def yaw_of(quat_wxyz: np.ndarray) -> float:
    w, x, y, z = quat_wxyz
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def pelvis_reached(pelvis_xy: np.ndarray, square: Any) -> bool:
    """The paper's success rule: the pelvis's horizontal position lies inside ``square`` at some frame.

    ``pelvis_xy`` is (T, 2) (or (T, 36) qpos, of which columns 0:2 are used); on-edge counts as inside.
    """
    points = np.asarray(pelvis_xy, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] not in (2, 36):
        raise ConfigError(f"pelvis_reached: expected (T, 2) positions or (T, 36) qpos, got {points.shape}")
    inside = square.contains(points[:, :2])
    return bool(np.any(inside))


@dataclass
class DemoEpisode:
    """One executed demonstration: 30 Hz qpos (T, 36), egocentric frames (T, S, S, 3) uint8 and its outcome."""

    layout: Layout
    command: str
    qpos: np.ndarray
    images: np.ndarray
    fell: bool
    ends_inside: bool
    reached: bool
    seconds: float

    @property
    def kept(self) -> bool:
        """Kept for the data set: did not fall, and the pelvis *ends* inside the commanded square."""
        return self.ends_inside and not self.fell

    def summary(self) -> dict[str, Any]:
        final = self.qpos[-1, :2]
        return {
            "layout": self.layout.to_dict(),
            "command": self.command,
            "frames": int(self.qpos.shape[0]),
            "kept": self.kept,
            "fell": self.fell,
            "ends_inside": self.ends_inside,
            "reached": self.reached,
            "final_pelvis_xy": [float(final[0]), float(final[1])],
            "seconds": round(self.seconds, 3),
        }


def run_demo_episode(layout: Layout, command: str, config: EpisodeConfig | None = None, *, robot: Any = None) -> DemoEpisode:
    """Execute one go-to-target demonstration in MuJoCo and render its egocentric frames (see the module docstring)."""
    import mujoco

    from omg_core.sim.reference import sample_qpos_at
    from omg_modalities.vision.camera import EgocentricRenderer
    from omg_modalities.vision.scene import build_vision_scene
    from omg_trackers.holosoma_loco import HolosomaLocomotion, standing_qpos

    config = config or EpisodeConfig()
    started = time.perf_counter()
    square = layout.target(command)
    scene = build_vision_scene(robot, targets=layout.targets)
    try:
        model = scene.model
        data = mujoco.MjData(model)
        scene.write_qpos(data, standing_qpos(heading=layout.start_heading))
        mujoco.mj_forward(model, data)
        walker = HolosomaLocomotion(model, policy=config.policy)
        controller = GoToTarget(goal=np.asarray(square.center), config=config)
        duration = (config.frames - 1) / FPS
        steps = int(math.ceil(duration * POLICY_HZ)) + 1
        trajectory = np.empty((steps + 1, 36))
        root, joints = scene.root_qpos_adr, scene.joint_qpos_adr

        def record(k: int) -> None:
            trajectory[k, :7] = data.qpos[root : root + 7]
            trajectory[k, 7:] = data.qpos[joints]

        record(0)
        fell = False
        for k in range(steps):
            quat = data.qpos[root + 3 : root + 7]
            if k / POLICY_HZ < config.start_delay_s:
                velocity = np.zeros(3)
            else:
                velocity = controller.command(data.qpos[root : root + 2], yaw_of(quat))
            walker.step(data, velocity)
            record(k + 1)
            if not np.isfinite(data.qpos).all() or data.qpos[root + 2] < config.fall_height_m:
                fell = True
                trajectory[k + 2 :] = trajectory[k + 1]  # the rest of the episode: where it fell
                break
        times = np.arange(config.frames) / FPS
        qpos = sample_qpos_at(trajectory, POLICY_HZ, times)  # (T, 36) at 30 Hz
        with EgocentricRenderer(scene) as renderer:
            images = renderer.render(qpos)  # (T, S, S, 3) uint8 from the executed states
    finally:
        scene.close()
    ends_inside = bool(square.contains(qpos[-1, :2]))
    return DemoEpisode(
        layout=layout,
        command=command,
        qpos=qpos.astype(np.float32),
        images=images,
        fell=fell,
        ends_inside=ends_inside,
        reached=pelvis_reached(qpos, square),
        seconds=time.perf_counter() - started,
    )
