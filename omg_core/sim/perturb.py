"""Physically implausible edits of real motions, to validate feasibility scores and filters.

Each edit leaves the first and last second of the clip untouched and blends
in over ``ramp_s`` so that only the physics, not a discontinuity, gives the
edit away:

- :func:`floated` lifts the whole robot off the floor;
- :func:`leaned` tilts the whole robot sideways about a floor point under the
  pelvis, so the centre of mass leaves the support polygon while the feet stay
  near the floor.
"""

from __future__ import annotations

import numpy as np
import torch

from omg_core.errors import MotionFormatError
from omg_core.motion.rotations import quat_from_axis_angle, quat_mul, quat_rotate

__all__ = ["edit_envelope", "floated", "leaned"]


def _check(qpos: np.ndarray) -> np.ndarray:
    qpos = np.asarray(qpos, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != 36:
        raise MotionFormatError(f"expected qpos of shape (T, 36), got {tuple(qpos.shape)}")
    return qpos


def edit_envelope(num_frames: int, fps: float, margin_s: float = 1.0, ramp_s: float = 0.3) -> np.ndarray:
    """(T,) weight in [0, 1]: 0 within ``margin_s`` of either end, cosine ramps of ``ramp_s``, 1 between."""
    t = np.arange(num_frames) / fps
    end = (num_frames - 1) / fps
    linear = np.clip(np.minimum(t - margin_s, end - margin_s - t) / ramp_s, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * linear)


def floated(qpos: np.ndarray, fps: float, height_m: float = 0.15, **envelope: float) -> np.ndarray:
    """The clip with the whole robot raised by up to ``height_m``."""
    edited = _check(qpos).copy()
    edited[:, 2] += height_m * edit_envelope(len(edited), fps, **envelope)
    return edited


def leaned(qpos: np.ndarray, fps: float, degrees: float = 25.0, **envelope: float) -> np.ndarray:
    """The clip with the whole robot rotated by up to ``degrees`` about the world x axis through a floor point.

    The pivot is the floor point under the pelvis in frame 0.
    """
    source = _check(qpos)
    edited = source.copy()
    pivot = np.array([source[0, 0], source[0, 1], 0.0])
    angle = torch.from_numpy(np.radians(degrees) * edit_envelope(len(source), fps, **envelope))
    axis = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64).expand(len(source), 3)
    rotation = quat_from_axis_angle(axis, angle)  # (T, 4)
    edited[:, :3] = quat_rotate(rotation, torch.from_numpy(source[:, :3] - pivot)).numpy() + pivot
    edited[:, 3:7] = quat_mul(rotation, torch.from_numpy(source[:, 3:7])).numpy()
    return edited
