"""World-frame human joints -> the modality's 66-D features, canonicalized by the motion's anchor.

The canonical frame is the motion features' own (``omg_core.motion.features``):
origin at the anchor's root position, x along its heading, z up. Using the
same transform for the condition and the motion keeps "the human's left wrist
is 30 cm ahead of the robot" meaningful to the model wherever the robot
stands and whichever way it faces.
"""

from __future__ import annotations

import torch
from torch import Tensor

from omg_core.plugins.spec import ConditionError
from omg_modalities.human_ref.skeleton import NUM_JOINTS, SMPL_JOINT_NAMES

__all__ = ["FEATURE_DIM", "human_anchor_qpos", "human_heading", "human_ref_features", "human_ref_joints"]

FEATURE_DIM = 3 * NUM_JOINTS  # 66

_PELVIS = SMPL_JOINT_NAMES.index("pelvis")
_LEFT = [SMPL_JOINT_NAMES.index(name) for name in ("left_hip", "left_shoulder")]
_RIGHT = [SMPL_JOINT_NAMES.index(name) for name in ("right_hip", "right_shoulder")]


def _check(joints: Tensor, anchor_qpos: Tensor) -> None:
    if joints.dim() < 2 or tuple(joints.shape[-2:]) != (NUM_JOINTS, 3):
        raise ConditionError(f"human_ref: joints: expected (..., {NUM_JOINTS}, 3), got {list(joints.shape)}")
    if anchor_qpos.shape[-1:] != (36,):
        raise ConditionError(f"human_ref: anchor_qpos: expected (..., 36), got {list(anchor_qpos.shape)}")


def human_heading(joints: Tensor) -> Tensor:
    """Yaw (rad, about +z) the human faces, from hips and shoulders: joints ``(..., 22, 3)`` -> ``(...)``.

    Left is the mean of the left-minus-right hip and shoulder vectors; forward
    is left × up (x forward, y left, z up), so yaw = atan2(-left_x, left_y).
    """
    left = (joints[..., _LEFT, :] - joints[..., _RIGHT, :]).sum(dim=-2)  # (..., 2, 3) -> (..., 3)
    return torch.atan2(-left[..., 0], left[..., 1])


def human_anchor_qpos(joints: Tensor, anchor_qpos: Tensor) -> Tensor:
    """An anchor ``(..., 36)`` that puts a human pose ``(..., 22, 3)`` where the robot's anchor is.

    Root x, y = the human's pelvis, root z = the anchor's, root quaternion = the
    human's heading (yaw only); the joint angles are the anchor's (canonicalization
    uses only the root). Canonicalizing a human motion by it aligns the human's
    pelvis and facing with the robot's, keeping heights.
    """
    from omg_core.motion.rotations import quat_from_yaw

    _check(joints, anchor_qpos)
    pelvis = joints[..., _PELVIS, :]  # (..., 3)
    root = torch.stack([pelvis[..., 0], pelvis[..., 1], anchor_qpos[..., 2]], dim=-1)
    quat = quat_from_yaw(human_heading(joints)).to(anchor_qpos.dtype)
    return torch.cat([root.to(anchor_qpos.dtype), quat, anchor_qpos[..., 7:]], dim=-1)


def human_ref_features(joints: Tensor, anchor_qpos: Tensor) -> Tensor:
    """World-frame joints ``(..., T, 22, 3)`` and anchor qpos ``(..., 36)`` -> canonical features ``(..., T, 66)``.

    Batched and differentiable; the layout of the 66 values is joint-major
    (``SMPL_JOINT_NAMES`` order, x y z each).
    """
    from omg_core.motion.features import canonicalize_points

    _check(joints, anchor_qpos)
    if joints.dim() < 3:
        raise ConditionError(f"human_ref: joints: expected (..., T, {NUM_JOINTS}, 3), got {list(joints.shape)}")
    canonical = canonicalize_points(joints, anchor_qpos)  # (..., T, 22, 3)
    return canonical.reshape(canonical.shape[:-2] + (FEATURE_DIM,))  # (..., T, 22, 3) -> (..., T, 66)


def human_ref_joints(features: Tensor, anchor_qpos: Tensor) -> Tensor:
    """Inverse of :func:`human_ref_features`: ``(..., T, 66)`` -> world-frame joints ``(..., T, 22, 3)``."""
    from omg_core.motion.features import uncanonicalize_points

    if features.shape[-1:] != (FEATURE_DIM,):
        raise ConditionError(f"human_ref: features: expected (..., T, {FEATURE_DIM}), got {list(features.shape)}")
    joints = features.reshape(features.shape[:-1] + (NUM_JOINTS, 3))  # (..., T, 66) -> (..., T, 22, 3)
    return uncanonicalize_points(joints, anchor_qpos)
