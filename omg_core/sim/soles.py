"""Sole proxy points of a trajectory, from the robot description's foot soles.

Contact sliding (c-slide), the feasibility score's support polygon and its
ground calibration use the four corners of each foot's sole rectangle
(:class:`omg_core.motion.FootSole`, in the foot link's frame), placed in the
world with the robot's FK link poses (:meth:`omg_core.motion.G1.fk_full`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from omg_core.motion.rotations import quat_rotate

if TYPE_CHECKING:
    from omg_core.motion.g1 import G1

__all__ = ["sole_points_for_qpos"]


def sole_points_for_qpos(robot: G1, qpos: np.ndarray) -> np.ndarray:
    """(T, 2, 4, 3) world sole corners (left, right foot) of a qpos36 trajectory.

    Frames with a non-finite value (a diverged rollout) give NaN points.
    """
    qpos = np.asarray(qpos, dtype=np.float64)
    finite = np.isfinite(qpos).all(axis=1)
    out = np.full((qpos.shape[0], 2, 4, 3), np.nan)
    if finite.any():
        positions, orientations = robot.fk_full(qpos[finite])  # (N, 30, 3), (N, 30, 4) wxyz
        bodies = [foot.body_index for foot in robot.feet]
        foot_pos = torch.from_numpy(positions[:, bodies])  # (N, 2, 3)
        foot_quat = torch.from_numpy(orientations[:, bodies])  # (N, 2, 4)
        corners = torch.from_numpy(np.stack([foot.corners for foot in robot.feet]))  # (2, 4, 3)
        corners = corners.expand(foot_quat.shape[0], -1, -1, -1)  # (N, 2, 4, 3)
        rotated = quat_rotate(foot_quat[:, :, None, :].expand(-1, -1, 4, -1), corners)  # (N, 2, 4, 3)
        out[finite] = (foot_pos[:, :, None, :] + rotated).numpy()
    return out
