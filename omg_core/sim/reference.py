"""Kinematic reference trajectories for the simulator: interpolation and finite differences.

qpos rows are G1 ``qpos36`` (root xyz, root quaternion wxyz, 29 joints); qvel
rows follow MuJoCo's free-joint convention, ``(35,)`` = root linear velocity
in the world frame, root angular velocity in the *pelvis* frame, 29 joint
velocities, so they can be written to ``MjData.qvel`` directly.
"""

from __future__ import annotations

import numpy as np
import torch

from omg_core.errors import MotionFormatError
from omg_core.motion.qpos import unit_root_qpos
from omg_core.motion.rotations import (
    quat_conjugate,
    quat_mul,
    quat_normalize,
    quat_slerp,
    quat_standardize,
    quat_to_axis_angle,
)

__all__ = ["Reference", "sample_qpos_at", "finite_difference_qvel", "finite_difference_qacc"]

QPOS_DIM = 36
QVEL_DIM = 35


def _as_qpos(qpos: np.ndarray, name: str = "qpos") -> np.ndarray:
    qpos = np.asarray(qpos, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != QPOS_DIM:
        raise MotionFormatError(f"{name}: expected shape (T, {QPOS_DIM}), got {tuple(qpos.shape)}")
    return qpos


def sample_qpos_at(qpos: np.ndarray, fps: float, times: np.ndarray) -> np.ndarray:
    """Sample a trajectory recorded at ``fps`` at arbitrary ``times`` (s), clamped to its span.

    Positions and joint angles are interpolated linearly, root orientations by
    slerp (shorter arc). Returns ``(len(times), 36)`` float64 with unit quaternions.
    """
    qpos = _as_qpos(qpos)
    if fps <= 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    times = np.atleast_1d(np.asarray(times, dtype=np.float64))
    num_frames = qpos.shape[0]
    if num_frames == 1:
        return np.repeat(qpos, times.shape[0], axis=0)
    position = np.clip(times * fps, 0.0, num_frames - 1.0)
    lower = np.minimum(np.floor(position).astype(np.int64), num_frames - 2)
    weight = position - lower  # in [0, 1]
    q0, q1 = qpos[lower], qpos[lower + 1]
    out = q0 + weight[:, None] * (q1 - q0)
    quat = quat_slerp(torch.from_numpy(q0[:, 3:7]), torch.from_numpy(q1[:, 3:7]), torch.from_numpy(weight))
    out[:, 3:7] = quat.numpy()
    return out


def finite_difference_qvel(qpos: np.ndarray, fps: float) -> np.ndarray:
    """MuJoCo-convention velocities ``(T, 35)`` by central differences (one-sided at the ends).

    Angular velocity is the rotation vector of ``q_a^{-1} ⊗ q_b`` over the
    time between a and b, i.e. expressed in the pelvis frame as MuJoCo's
    free joint expects.
    """
    qpos = _as_qpos(qpos)
    num_frames = qpos.shape[0]
    qvel = np.zeros((num_frames, QVEL_DIM), dtype=np.float64)
    if num_frames < 2:
        return qvel
    dt = 1.0 / fps
    # Index pairs (a, b) per frame: central inside, forward/backward at the ends.
    frame = np.arange(num_frames)
    a = np.clip(frame - 1, 0, num_frames - 1)
    b = np.clip(frame + 1, 0, num_frames - 1)
    span = (b - a) * dt  # (T,)
    qvel[:, 0:3] = (qpos[b, 0:3] - qpos[a, 0:3]) / span[:, None]
    qvel[:, 6:] = (qpos[b, 7:] - qpos[a, 7:]) / span[:, None]
    qa = quat_normalize(torch.from_numpy(qpos[a, 3:7]))
    qb = quat_normalize(torch.from_numpy(qpos[b, 3:7]))
    delta = quat_standardize(quat_mul(quat_conjugate(qa), qb))  # rotation from a to b, pelvis frame
    qvel[:, 3:6] = quat_to_axis_angle(delta).numpy() / span[:, None]
    return qvel


def finite_difference_qacc(qvel: np.ndarray, fps: float) -> np.ndarray:
    """Accelerations ``(T, 35)`` as central differences of ``qvel`` (one-sided at the ends).

    Differentiating the pelvis-frame angular velocity component-wise is exact:
    the rate of change of the body-frame components of ω equals the body-frame
    components of ω̇ because ω × ω = 0.
    """
    qvel = np.asarray(qvel, dtype=np.float64)
    if qvel.ndim != 2 or qvel.shape[1] != QVEL_DIM:
        raise MotionFormatError(f"qvel: expected shape (T, {QVEL_DIM}), got {tuple(qvel.shape)}")
    if qvel.shape[0] < 2:
        return np.zeros_like(qvel)
    return np.gradient(qvel, 1.0 / fps, axis=0)


class Reference:
    """A reference motion as the executor and trackers see it.

    qpos: (T, 36) at ``fps``; ``qvel`` (T, 35) are finite-difference velocities.
    ``qpos_at(t)`` / ``qvel_at(t)`` interpolate at any time (clamped to the
    clip); :meth:`precompute` tabulates them on the control grid so that
    per-step lookups in the control loop are a table read.
    """

    def __init__(self, qpos: np.ndarray, fps: float) -> None:
        qpos = _as_qpos(qpos, "reference qpos")
        if qpos.shape[0] < 2:
            raise MotionFormatError(f"reference qpos: need at least 2 frames, got {qpos.shape[0]}")
        if fps <= 0:
            raise MotionFormatError(f"reference fps must be > 0, got {fps}")
        qpos = unit_root_qpos(qpos, "reference qpos")
        self.qpos = qpos
        self.fps = float(fps)
        self.qvel = finite_difference_qvel(qpos, fps)
        self._grid_dt: float | None = None
        self._grid_qpos: np.ndarray | None = None
        self._grid_qvel: np.ndarray | None = None

    @property
    def num_frames(self) -> int:
        return self.qpos.shape[0]

    @property
    def duration(self) -> float:
        """Time of the last frame (s); frame k is at k / fps."""
        return (self.num_frames - 1) / self.fps

    @property
    def grid_dt(self) -> float | None:
        """The control period the executor tabulated this reference at (:meth:`precompute`), else None."""
        return self._grid_dt

    def frame_times(self) -> np.ndarray:
        return np.arange(self.num_frames, dtype=np.float64) / self.fps

    def precompute(self, dt: float, until: float) -> None:
        """Tabulate qpos/qvel at ``k·dt`` for ``k·dt <= until`` (+1 step of margin)."""
        steps = int(np.ceil(until / dt + 1e-9)) + 2
        times = np.arange(steps, dtype=np.float64) * dt
        self._grid_dt = dt
        self._grid_qpos = sample_qpos_at(self.qpos, self.fps, times)
        self._grid_qvel = self._interp_qvel(times)

    def _grid_index(self, time: float) -> int | None:
        if self._grid_dt is None or self._grid_qpos is None:
            return None
        position = time / self._grid_dt
        index = int(round(position))
        if abs(position - index) > 1e-6 or not 0 <= index < self._grid_qpos.shape[0]:
            return None
        return index

    def _interp_qvel(self, times: np.ndarray) -> np.ndarray:
        frame_times = self.frame_times()
        return np.stack([np.interp(times, frame_times, self.qvel[:, i]) for i in range(QVEL_DIM)], axis=1)

    def qpos_at(self, time: float) -> np.ndarray:
        """(36,) reference qpos at ``time`` (s)."""
        index = self._grid_index(time)
        if index is not None:
            return self._grid_qpos[index]  # type: ignore[index]
        return sample_qpos_at(self.qpos, self.fps, np.array([time]))[0]

    def qvel_at(self, time: float) -> np.ndarray:
        """(35,) reference velocity at ``time`` (s)."""
        index = self._grid_index(time)
        if index is not None:
            return self._grid_qvel[index]  # type: ignore[index]
        return self._interp_qvel(np.array([time]))[0]

    def window(self, time: float, num_frames: int, stride_s: float | None = None) -> np.ndarray:
        """(num_frames, 36) future reference from ``time``, spaced ``stride_s`` (default 1/fps).

        What a learned tracker's observation builder typically needs.
        """
        stride_s = 1.0 / self.fps if stride_s is None else stride_s
        times = time + np.arange(num_frames, dtype=np.float64) * stride_s
        return sample_qpos_at(self.qpos, self.fps, times)
