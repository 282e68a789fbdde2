"""Fall, joint-limit and non-finite detection: pure functions on qpos arrays.

These implement the paper's sim-in-the-loop rejection rule (sections/data
"Simulation-In-The-Loop Filtering", app/data_details). A frame is a *fall
frame* when

    h < 0.20 m   or   θ > 85°   or   (h < 0.35 m and θ > 60°)

with h the root (pelvis) height above the ground and θ the root tilt (angle
between the pelvis' up axis and world +z). A trajectory is rejected when a
fall persists for at least 10 consecutive frames or any state is non-finite;
optionally also when an executed joint angle leaves the joint range by more
than ε = 1e-4 rad (the J-Limit metric of app/exp_details).

Everything here works on plain ``(T, 36)`` qpos arrays (root xyz, root quat
wxyz, 29 joint angles), so the same checks run on executed trajectories and
on kinematic references.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator

from omg_core.errors import MotionFormatError
from omg_core.motion.rotations import quat_normalize, quat_tilt_angle

__all__ = [
    "FallCriteria",
    "ScreenResult",
    "root_height",
    "root_tilt_deg",
    "fall_frames",
    "first_persistent_run",
    "nonfinite_frames",
    "joint_limit_excess",
    "screen",
]

QPOS_DIM = 36
NUM_JOINTS = 29


class FallCriteria(BaseModel):
    """Thresholds of the fall / limit rule; defaults are the paper's numbers."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    height_min_m: float = Field(0.20, gt=0.0, description="fall if root height is below this")
    tilt_max_deg: float = Field(85.0, gt=0.0, le=180.0, description="fall if root tilt exceeds this")
    low_height_m: float = Field(
        0.35, gt=0.0, description="fall if below this height *and* tilted more than low_tilt_deg"
    )
    low_tilt_deg: float = Field(60.0, gt=0.0, le=180.0)
    persist_frames: int = Field(10, ge=1, description="reject when a fall lasts at least this many consecutive frames")
    joint_limit_eps_rad: float = Field(1e-4, ge=0.0, description="tolerance of the J-Limit check")
    reject_joint_limits: bool = Field(
        False, description="also reject trajectories whose joints leave their range (strict-feasibility datasets)"
    )
    ground_height_m: float = Field(0.0, description="floor height; root height is measured from it")

    @model_validator(mode="after")
    def _ordered(self) -> FallCriteria:
        if self.low_height_m < self.height_min_m:
            raise ValueError(f"low_height_m ({self.low_height_m}) must be >= height_min_m ({self.height_min_m})")
        return self


RejectReason = Literal["fall", "non_finite", "joint_limit"]


@dataclass(frozen=True)
class ScreenResult:
    """Outcome of :func:`screen` on one trajectory (all frame indices 0-based).

    fall: per-frame fall flags (T,).
    height_m, tilt_deg: per-frame root height above ground and root tilt (T,).
    fall_start: first frame of the first fall run lasting >= persist_frames, else None.
    reject_frame: frame at which the rejection became certain (fall_start +
        persist_frames - 1, or the first non-finite / violating frame), else None.
    nonfinite_frame: first frame with a non-finite value, else None.
    joint_limit_excess: (T, 29) rad outside the joint range (0 inside).
    joint_limit_frame: first frame with an excess > eps, else None.
    """

    kept: bool
    reason: RejectReason | None
    fall: np.ndarray
    height_m: np.ndarray
    tilt_deg: np.ndarray
    fall_start: int | None
    reject_frame: int | None
    nonfinite_frame: int | None
    joint_limit_excess: np.ndarray | None
    joint_limit_frame: int | None

    @property
    def num_fall_frames(self) -> int:
        return int(self.fall.sum())

    @property
    def max_joint_limit_excess(self) -> float:
        if self.joint_limit_excess is None or self.joint_limit_excess.size == 0:
            return 0.0
        finite = self.joint_limit_excess[np.isfinite(self.joint_limit_excess)]
        return float(finite.max()) if finite.size else 0.0


def _check_qpos(qpos: np.ndarray, name: str) -> np.ndarray:
    qpos = np.asarray(qpos)
    if qpos.ndim != 2 or qpos.shape[1] != QPOS_DIM:
        raise MotionFormatError(f"{name}: expected qpos of shape (T, {QPOS_DIM}), got {tuple(qpos.shape)}")
    return qpos


def root_height(qpos: np.ndarray, ground_height_m: float = 0.0) -> np.ndarray:
    """Root (pelvis origin) height above the ground, (T,) in metres."""
    qpos = _check_qpos(qpos, "root_height")
    return qpos[:, 2].astype(np.float64) - ground_height_m


def root_tilt_deg(qpos: np.ndarray) -> np.ndarray:
    """Angle between the pelvis' up axis and world +z, (T,) in degrees.

    Quaternions are normalized first so small drift in stored data does not
    read as tilt; non-finite quaternions give NaN.
    """
    qpos = _check_qpos(qpos, "root_tilt_deg")
    quat = torch.from_numpy(np.ascontiguousarray(qpos[:, 3:7], dtype=np.float64))
    tilt = quat_tilt_angle(quat_normalize(quat)).numpy()
    return np.degrees(tilt)


def fall_frames(qpos: np.ndarray, criteria: FallCriteria | None = None) -> np.ndarray:
    """Per-frame fall flags (T,) bool under the paper's rule.

    Frames whose root height or tilt is not finite are not counted as falls
    here; :func:`nonfinite_frames` reports them (they reject on their own).
    """
    criteria = criteria or FallCriteria()
    height = root_height(qpos, criteria.ground_height_m)
    tilt = root_tilt_deg(qpos)
    return _fall_from(height, tilt, criteria)


def _fall_from(height: np.ndarray, tilt: np.ndarray, criteria: FallCriteria) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        fall = (
            (height < criteria.height_min_m)
            | (tilt > criteria.tilt_max_deg)
            | ((height < criteria.low_height_m) & (tilt > criteria.low_tilt_deg))
        )
    return fall & np.isfinite(height) & np.isfinite(tilt)


def first_persistent_run(flags: np.ndarray, min_length: int) -> int | None:
    """Start index of the first run of ``True`` at least ``min_length`` long, else None."""
    flags = np.asarray(flags, dtype=bool)
    if flags.ndim != 1:
        raise ValueError(f"flags must be 1-D, got shape {flags.shape}")
    if min_length < 1:
        raise ValueError(f"min_length must be >= 1, got {min_length}")
    if flags.size < min_length:
        return None
    # Run boundaries from the sign changes of the padded 0/1 sequence.
    padded = np.concatenate([[0], flags.astype(np.int8), [0]])
    edges = np.diff(padded)
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1)  # exclusive
    long_runs = starts[(ends - starts) >= min_length]
    return int(long_runs[0]) if long_runs.size else None


def nonfinite_frames(qpos: np.ndarray) -> np.ndarray:
    """Per-frame flags (T,) that any of the 36 values is NaN or infinite."""
    qpos = _check_qpos(qpos, "nonfinite_frames")
    return ~np.isfinite(qpos).all(axis=1)


def joint_limit_excess(qpos: np.ndarray, joint_limits: np.ndarray) -> np.ndarray:
    """How far each joint is outside its range, (T, 29) rad (0 inside the range).

    joint_limits: (29, 2) lower/upper bounds in qpos joint order.
    """
    qpos = _check_qpos(qpos, "joint_limit_excess")
    limits = np.asarray(joint_limits, dtype=np.float64)
    if limits.shape != (NUM_JOINTS, 2):
        raise ValueError(f"joint_limits must have shape ({NUM_JOINTS}, 2), got {limits.shape}")
    if not np.all(limits[:, 0] <= limits[:, 1]):
        bad = int(np.flatnonzero(limits[:, 0] > limits[:, 1])[0])
        raise ValueError(f"joint_limits row {bad}: lower {limits[bad, 0]} > upper {limits[bad, 1]}")
    joints = qpos[:, 7:].astype(np.float64)
    below = limits[None, :, 0] - joints
    above = joints - limits[None, :, 1]
    return np.maximum(np.maximum(below, above), 0.0)


def _first(flags: np.ndarray) -> int | None:
    hits = np.flatnonzero(flags)
    return int(hits[0]) if hits.size else None


def screen(
    qpos: np.ndarray,
    joint_limits: np.ndarray | None = None,
    criteria: FallCriteria | None = None,
) -> ScreenResult:
    """Apply the full rejection rule to one trajectory (T, 36).

    The trajectory is rejected for the earliest of: a non-finite state, a
    fall lasting >= ``persist_frames`` frames, or (only when
    ``criteria.reject_joint_limits``) a joint outside its range by more than
    ``joint_limit_eps_rad``. Joint-limit excess is computed whenever
    ``joint_limits`` is given, so callers can report J-Limit without
    rejecting on it.
    """
    criteria = criteria or FallCriteria()
    qpos = _check_qpos(qpos, "screen")
    height = root_height(qpos, criteria.ground_height_m)
    tilt = root_tilt_deg(qpos)
    fall = _fall_from(height, tilt, criteria)
    fall_start = first_persistent_run(fall, criteria.persist_frames)
    nonfinite_frame = _first(nonfinite_frames(qpos))

    excess = None
    limit_frame = None
    if joint_limits is not None:
        excess = joint_limit_excess(qpos, joint_limits)
        with np.errstate(invalid="ignore"):
            limit_frame = _first((excess > criteria.joint_limit_eps_rad).any(axis=1))

    candidates: list[tuple[int, RejectReason]] = []
    if nonfinite_frame is not None:
        candidates.append((nonfinite_frame, "non_finite"))
    if fall_start is not None:
        candidates.append((fall_start + criteria.persist_frames - 1, "fall"))
    if criteria.reject_joint_limits and limit_frame is not None:
        candidates.append((limit_frame, "joint_limit"))
    reject_frame, reason = min(candidates) if candidates else (None, None)

    return ScreenResult(
        kept=reason is None,
        reason=reason,
        fall=fall,
        height_m=height,
        tilt_deg=tilt,
        fall_start=fall_start,
        reject_frame=reject_frame,
        nonfinite_frame=nonfinite_frame,
        joint_limit_excess=excess,
        joint_limit_frame=limit_frame,
    )
