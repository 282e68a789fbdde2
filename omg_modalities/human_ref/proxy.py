"""A G1 -> 22-joint *proxy* of a human skeleton, for making paired training data from G1 motion.

There is no paired human/G1 data here, so :func:`g1_proxy_human_joints` puts
22 SMPL-named points on the robot itself: where a link sits where the human
joint would, it is that link's origin; the rest are fixed offsets in the
frame of the link they ride on. The result has the G1's proportions (a human's
bones are 1.1-1.7x as long), not a human's: it is a stand-in that lets a model learn to
follow 22 keypoints, and it is named a proxy everywhere.

=================  ==============================================================
SMPL joint          G1 proxy (offsets in metres, in the named link's frame)
=================  ==============================================================
pelvis              ``pelvis`` origin (the floating base)
left/right_hip      ``*_hip_pitch_link`` origin
spine1              ``torso_link`` + (0, 0, 0.02)  (just above the waist joints)
left/right_knee     ``*_knee_link`` origin
spine2              ``torso_link`` + (0, 0, 0.10)
left/right_ankle    ``*_ankle_roll_link`` origin
spine3              ``torso_link`` + (0, 0, 0.16)
left/right_foot     mid-point of the sole's toe edge (``G1.feet``), in ``*_ankle_roll_link``
neck                ``torso_link`` + (0, 0, 0.28)  (top of the torso shell)
left/right_collar   ``torso_link`` + (0, ±0.065, 0.22)  (half-way out to the shoulders)
head                ``torso_link`` + (0.008, 0, 0.375)  (centre of the head shell)
left/right_shoulder ``*_shoulder_roll_link`` origin (the shoulder joints' centre)
left/right_elbow    ``*_elbow_link`` origin
left/right_wrist    ``*_wrist_yaw_link`` origin (end of the arm, where the hand starts)
=================  ==============================================================

The torso offsets put spine1-3 between the waist and the chest of the G1's
short torso (pelvis to shoulders 0.29 m) and the neck at its top.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from omg_modalities.human_ref.skeleton import SMPL_JOINT_NAMES

if TYPE_CHECKING:
    from omg_core.motion.g1 import G1  # imports MuJoCo: only when a proxy is made

__all__ = ["G1_PROXY_LINKS", "G1_PROXY_TORSO_OFFSETS", "g1_proxy_human_joints"]

# SMPL joints placed at a G1 link's origin.
G1_PROXY_LINKS: dict[str, str] = {
    "pelvis": "pelvis",
    "left_hip": "left_hip_pitch_link",
    "right_hip": "right_hip_pitch_link",
    "left_knee": "left_knee_link",
    "right_knee": "right_knee_link",
    "left_ankle": "left_ankle_roll_link",
    "right_ankle": "right_ankle_roll_link",
    "left_shoulder": "left_shoulder_roll_link",
    "right_shoulder": "right_shoulder_roll_link",
    "left_elbow": "left_elbow_link",
    "right_elbow": "right_elbow_link",
    "left_wrist": "left_wrist_yaw_link",
    "right_wrist": "right_wrist_yaw_link",
}

# SMPL joints at a fixed offset in the torso_link frame (m).
G1_PROXY_TORSO_OFFSETS: dict[str, tuple[float, float, float]] = {
    "spine1": (0.0, 0.0, 0.02),
    "spine2": (0.0, 0.0, 0.10),
    "spine3": (0.0, 0.0, 0.16),
    "neck": (0.0, 0.0, 0.28),
    "left_collar": (0.0, 0.065, 0.22),
    "right_collar": (0.0, -0.065, 0.22),
    "head": (0.008, 0.0, 0.375),
}

_FEET = ("left_foot", "right_foot")


def g1_proxy_human_joints(qpos: Tensor | np.ndarray, g1: G1 | None = None) -> Tensor | np.ndarray:
    """The 22-joint human *proxy* of G1 poses: qpos ``(..., 36)`` -> world positions ``(..., 22, 3)``.

    Joint order is ``SMPL_JOINT_NAMES``; see the module docstring for where each
    point sits. ``g1`` is the robot model whose FK to use (default: ``G1.load()``).
    Torch in, torch out (batched, differentiable); numpy in gives float64 numpy.
    """
    from omg_core.motion.g1 import G1  # imports MuJoCo: only when a proxy is made
    from omg_core.motion.rotations import quat_rotate

    if isinstance(qpos, np.ndarray):
        return g1_proxy_human_joints(torch.as_tensor(qpos, dtype=torch.float64), g1).numpy()
    robot = g1 if g1 is not None else G1.load()
    positions, quaternions = robot.fk_full(qpos)  # (..., 30, 3), (..., 30, 4)
    points: dict[str, Tensor] = {}

    for joint, link in G1_PROXY_LINKS.items():
        points[joint] = positions[..., robot.body_index(link), :]

    torso = robot.body_index("torso_link")
    names = list(G1_PROXY_TORSO_OFFSETS)
    offsets = torch.tensor([G1_PROXY_TORSO_OFFSETS[n] for n in names], dtype=positions.dtype, device=positions.device)
    torso_quat = quaternions[..., torso, None, :].expand(
        quaternions.shape[:-2] + offsets.shape[:1] + (4,)
    )  # (..., 7, 4)
    offsets = offsets.expand(positions.shape[:-2] + offsets.shape)  # (7, 3) -> (..., 7, 3)
    torso_points = positions[..., torso, None, :] + quat_rotate(torso_quat, offsets)  # (..., 7, 3)
    for index, name in enumerate(names):
        points[name] = torso_points[..., index, :]

    for name, foot in zip(_FEET, robot.feet):
        toe_mid = torch.as_tensor(foot.corners[:2].mean(axis=0), dtype=positions.dtype, device=positions.device)
        toe_mid = toe_mid.expand(positions.shape[:-2] + (3,))  # (3,) -> (..., 3)
        body = foot.body_index
        points[name] = positions[..., body, :] + quat_rotate(quaternions[..., body, :], toe_mid)

    return torch.stack([points[name] for name in SMPL_JOINT_NAMES], dim=-2)  # 22 x (..., 3) -> (..., 22, 3)
