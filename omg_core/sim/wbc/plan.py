"""The reference as the whole-body controller needs it, tabulated once per clip on the control grid.

For every control step ``k`` (time ``k·dt``): the reference pose, smoothed
velocity and acceleration (Savitzky–Golay before differencing, as the
feasibility score does), the centre of mass, its velocity and acceleration,
the angular momentum about the centre of mass, the sole corners, and which
feet the reference has on the ground.

**Contact schedule.** A foot is on the ground when its lowest sole corner is
within ``height_on`` of the reference's floor and its sole moves slower than
``speed_on`` (horizontally and vertically); it leaves when it rises above
``height_off`` or moves faster than ``speed_off`` (hysteresis, so mocap
jitter does not toggle it). A foot that slides fast along the floor (mocap
skating, a fencing advance) thus becomes a swing foot and the robot steps. The floor is the reference's own: the lower of
the two feet in the same frame, when it is slow, counts as being on the
floor; so a reference that floats as a whole still has its feet "down"
and the controller keeps the robot on the ground instead of jumping after it.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.signal import savgol_filter

from omg_core.sim.feasibility import FeasibilityConfig, smoothed_derivatives
from omg_core.sim.reference import Reference, sample_qpos_at
from omg_core.sim.wbc.robot import RobotIndex

__all__ = ["ContactScheduleConfig", "ReferencePlan", "contact_schedule", "build_plan"]


class ContactScheduleConfig(BaseModel):
    """Thresholds of the reference's contact schedule (see the module docstring)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    height_on_m: float = Field(0.03, gt=0.0, description="a foot lands when its lowest corner is this close to the floor")
    height_off_m: float = Field(0.06, gt=0.0, description="... and lifts off above this height")
    speed_on_m_s: float = Field(0.5, gt=0.0, description="a foot lands only when its sole moves slower than this")
    speed_off_m_s: float = Field(1.0, gt=0.0, description="... and lifts off when it moves faster than this")
    sliding_feet_carry: bool = Field(
        False, description="a foot sliding fast along the floor stays in contact (else it lifts off, and the robot steps)"
    )
    relative_floor: bool = Field(
        True, description="measure heights from the reference's lowest slow foot (a floating clip keeps its feet down)"
    )


@dataclass
class ReferencePlan:
    """Control-grid tables of one reference (K steps of ``dt`` seconds).

    qpos (K, 36), qvel (K, 35), qacc (K, 35): MuJoCo-convention velocities/accelerations.
    com, com_vel, com_acc, angmom: (K, 3) world frame; angular momentum about the CoM (kg·m²/s).
    soles: (K, 2, 4, 3) world sole corners; contact: (K, 2) bool, the reference's feet on the ground.
    foot_pos, foot_vel, foot_acc: (K, 2, 3) foot body origins (world); foot_rot: (K, 2, 3, 3) their orientations.
    """

    dt: float
    qpos: np.ndarray
    qvel: np.ndarray
    qacc: np.ndarray
    com: np.ndarray
    com_vel: np.ndarray
    com_acc: np.ndarray
    angmom: np.ndarray
    soles: np.ndarray
    contact: np.ndarray
    foot_pos: np.ndarray
    foot_vel: np.ndarray
    foot_acc: np.ndarray
    foot_rot: np.ndarray

    @property
    def steps(self) -> int:
        return int(self.qpos.shape[0])

    def index(self, time: float) -> int:
        return int(min(max(round(time / self.dt), 0), self.steps - 1))


def contact_schedule(soles: np.ndarray, dt: float, config: ContactScheduleConfig) -> np.ndarray:
    """(K, 2) bool feet on the ground from sole corners (K, 2, 4, 3) sampled every ``dt`` s."""
    lowest = soles[..., 2].min(axis=2)  # (K, 2) lowest corner of each foot
    centre = soles.mean(axis=2)  # (K, 2, 3)
    speed = np.linalg.norm(np.gradient(centre, dt, axis=0), axis=2) if soles.shape[0] > 1 else np.zeros(lowest.shape)
    if config.relative_floor:
        # The reference's floor in each frame: its lowest foot, when that foot is slow (else the true floor).
        lower = lowest.min(axis=1)
        slow = speed[np.arange(lowest.shape[0]), lowest.argmin(axis=1)] < config.speed_on_m_s
        floor = np.where(slow, np.maximum(lower, 0.0), 0.0)
        height = lowest - floor[:, None]
    else:
        height = lowest
    contact = np.zeros(lowest.shape, dtype=bool)
    state = height[0] < config.height_on_m
    for k in range(lowest.shape[0]):
        landing = (height[k] < config.height_on_m) & (speed[k] < config.speed_on_m_s)
        fast = speed[k] > config.speed_off_m_s
        if config.sliding_feet_carry:
            fast &= height[k] > config.height_on_m  # a foot sliding along the floor keeps carrying weight
        lifting = (height[k] > config.height_off_m) | fast
        state = np.where(state, ~lifting, landing)
        contact[k] = state
    return contact


def build_plan(
    model: mujoco.MjModel,
    robot: RobotIndex,
    reference: Reference,
    dt: float,
    contacts: ContactScheduleConfig,
    smoothing_window_s: float = 0.2,
) -> ReferencePlan:
    """Tabulate ``reference`` every ``dt`` seconds over its duration (one step of margin)."""
    steps = int(np.ceil(reference.duration / dt + 1e-9)) + 2
    times = np.arange(steps) * dt
    qpos = sample_qpos_at(reference.qpos, reference.fps, times)
    smoothing = FeasibilityConfig(smoothing_window_s=smoothing_window_s)
    qvel_frames, qacc_frames = smoothed_derivatives(reference.qpos, reference.fps, smoothing)
    frame_times = reference.frame_times()
    qvel = np.stack([np.interp(times, frame_times, qvel_frames[:, i]) for i in range(35)], axis=1)
    qacc = np.stack([np.interp(times, frame_times, qacc_frames[:, i]) for i in range(35)], axis=1)

    scratch = mujoco.MjData(model)
    com = np.empty((steps, 3))
    com_vel = np.empty((steps, 3))
    angmom = np.empty((steps, 3))
    soles = np.empty((steps, 2, 4, 3))
    foot_pos = np.empty((steps, 2, 3))
    foot_rot = np.empty((steps, 2, 3, 3))
    root = robot.root_body
    for k in range(steps):
        robot.write_qpos36(scratch, qpos[k], qvel[k])
        mujoco.mj_kinematics(model, scratch)
        mujoco.mj_comPos(model, scratch)
        mujoco.mj_comVel(model, scratch)
        mujoco.mj_subtreeVel(model, scratch)
        com[k] = scratch.subtree_com[root]
        com_vel[k] = scratch.subtree_linvel[root]
        angmom[k] = scratch.subtree_angmom[root]
        soles[k] = robot.sole_points(scratch)
        foot_pos[k] = scratch.xpos[robot.foot_bodies]
        foot_rot[k] = scratch.xmat[robot.foot_bodies].reshape(2, 3, 3)  # (2, 9) -> (2, 3, 3)
    window = int(round(smoothing_window_s / dt)) | 1
    if steps > window > 3:
        com_vel_smooth = savgol_filter(com_vel, window, 2, axis=0, mode="interp")
        angmom = savgol_filter(angmom, window, 2, axis=0, mode="interp")
    else:
        com_vel_smooth = com_vel
    com_acc = np.gradient(com_vel_smooth, dt, axis=0) if steps > 1 else np.zeros_like(com_vel)
    if steps > window > 3:
        smooth_feet = savgol_filter(foot_pos, window, 3, axis=0, mode="interp")
    else:
        smooth_feet = foot_pos
    foot_vel = np.gradient(smooth_feet, dt, axis=0) if steps > 1 else np.zeros_like(foot_pos)
    foot_acc = np.gradient(foot_vel, dt, axis=0) if steps > 1 else np.zeros_like(foot_pos)
    return ReferencePlan(
        dt=dt,
        qpos=qpos,
        qvel=qvel,
        qacc=qacc,
        com=com,
        com_vel=com_vel,
        com_acc=com_acc,
        angmom=angmom,
        soles=soles,
        contact=contact_schedule(soles, dt, contacts),
        foot_pos=foot_pos,
        foot_vel=foot_vel,
        foot_acc=foot_acc,
        foot_rot=foot_rot,
    )
