"""World-frame Pico poses -> the modality's 18-D features, canonicalized by the motion's anchor.

Per device (head, left hand, right hand) six numbers: the position in the
anchor's canonical frame, ``h_a⁻¹ ⊗ (p − p_a)`` (``omg_core.motion.features``'
own transform), and the orientation relative to the anchor's heading,
``q̃ = h_a⁻¹ ⊗ q``, as **yaw + tilt**: ``q̃ = R_z(yaw) ⊗ S`` where S turns about
a horizontal axis; yaw (rad) is where the device points, tilt = S's rotation
vector (x, y; its z part is zero) how it is pitched and rolled. Layout:
``[head pos, head yaw, head tilt, left ..., right ...]``, 3 × (3 + 1 + 2) = 18.

Why this 3-D form (every 3-D chart of rotations is discontinuous somewhere;
the question is where):

- a plain rotation vector flips its axis at 180° and yaw-pitch-roll locks at
  ±90° pitch; both happen in real motion. On 2 s windows (every 10 frames) of
  the 52 g1-moves clips, 0.8-1.3 % of the proxy devices' frames are more than
  150° from the anchor's heading (turns, spins), and the rotation vector jumps
  by up to 2π between frames where the devices themselves turn by at most
  1.06 rad per frame;
- yaw + tilt puts the discontinuities elsewhere: yaw is a plain angle,
  **unwrapped along the window** (principal value in (-π, π] at the first
  frame, then the shortest way round each step), so it never jumps; tilt is
  singular only for a device turned exactly upside down (180° tilt). On the
  same windows tilt stays below 146°, and a device's (yaw, tilt) changes by at
  most 2.0 rad between frames (the chart stretches near large tilts): no jumps;
- it reads naturally for VR: the headset's yaw is where the operator looks.

``omg_core.motion`` imports MuJoCo, so it is imported inside the functions.
"""

from __future__ import annotations

import torch
from torch import Tensor

from omg_core.plugins.spec import ConditionError
from omg_modalities.pico.keypoints import NUM_DEVICES

__all__ = ["FEATURE_DIM", "pico_features", "pico_poses", "yaw_tilt", "yaw_tilt_to_quat"]

FEATURE_DIM = NUM_DEVICES * 6  # 18


def _wrap(angle: Tensor) -> Tensor:
    """Angles into (-π, π]."""
    return torch.atan2(torch.sin(angle), torch.cos(angle))


def yaw_tilt(quaternions: Tensor) -> Tensor:
    """Unit quaternions ``(..., T, D, 4)`` -> ``(..., T, D, 3)`` = [yaw (unwrapped along T), tilt_x, tilt_y].

    Splits each rotation as ``q = R_z(yaw) ⊗ S`` with S about a horizontal axis
    (yaw = 2·atan2(q_z, q_w)); tilt is S's rotation vector (its z part is 0).
    Yaw takes its principal value in (-π, π] at frame 0 and is unwrapped after it
    (each step the shortest way round), so it is continuous through ±π.
    """
    from omg_core.motion.rotations import quat_from_yaw, quat_mul, quat_to_axis_angle

    if quaternions.dim() < 3 or quaternions.shape[-1] != 4:
        raise ConditionError(f"pico: quaternions: expected (..., T, D, 4), got {list(quaternions.shape)}")
    yaw = _wrap(2.0 * torch.atan2(quaternions[..., 3], quaternions[..., 0]))  # (..., T, D)
    swing = quat_mul(quat_from_yaw(-yaw), quaternions)  # (..., T, D, 4): rotation about a horizontal axis
    tilt = quat_to_axis_angle(swing)[..., :2]  # (..., T, D, 2); the z part is 0 by construction
    steps = _wrap(yaw[..., 1:, :] - yaw[..., :-1, :])  # (..., T-1, D) shortest turns
    unwrapped = torch.cat([yaw[..., :1, :], yaw[..., :1, :] + torch.cumsum(steps, dim=-2)], dim=-2)
    return torch.cat([unwrapped[..., None], tilt], dim=-1)


def yaw_tilt_to_quat(yaw_tilt_values: Tensor) -> Tensor:
    """Inverse of :func:`yaw_tilt`: ``(..., 3)`` [yaw, tilt_x, tilt_y] -> unit quaternions wxyz ``(..., 4)``, w >= 0."""
    from omg_core.motion.rotations import quat_from_axis_angle, quat_from_yaw, quat_mul, quat_standardize

    tilt = torch.cat([yaw_tilt_values[..., 1:], torch.zeros_like(yaw_tilt_values[..., :1])], dim=-1)  # (..., 3)
    swing = quat_from_axis_angle(tilt, tilt.norm(dim=-1))  # a zero tilt gives the identity
    return quat_standardize(quat_mul(quat_from_yaw(yaw_tilt_values[..., 0]), swing))


def pico_features(positions: Tensor, quaternions: Tensor, anchor_qpos: Tensor) -> Tensor:
    """Device poses ``(..., T, 3, 3)`` + wxyz ``(..., T, 3, 4)`` and anchor ``(..., 36)`` -> ``(..., T, 18)``.

    Batched and differentiable; yaw is unwrapped along T (see the module docstring).
    """
    from omg_core.motion.features import anchor_frame, canonicalize_points
    from omg_core.motion.rotations import quat_conjugate, quat_mul, quat_normalize

    if positions.dim() < 3 or tuple(positions.shape[-2:]) != (NUM_DEVICES, 3):
        raise ConditionError(f"pico: positions: expected (..., T, {NUM_DEVICES}, 3), got {list(positions.shape)}")
    if tuple(quaternions.shape) != tuple(positions.shape[:-1]) + (4,):
        raise ConditionError(
            f"pico: quaternions: expected {list(positions.shape[:-1]) + [4]} (wxyz) to match positions, "
            f"got {list(quaternions.shape)}"
        )
    if anchor_qpos.shape[-1:] != (36,):
        raise ConditionError(f"pico: anchor_qpos: expected (..., 36), got {list(anchor_qpos.shape)}")
    canonical_positions = canonicalize_points(positions, anchor_qpos)  # (..., T, 3, 3)
    _, heading = anchor_frame(anchor_qpos)  # (..., 4)
    heading_inverse = quat_conjugate(heading)[..., None, None, :].to(quaternions.dtype)  # (..., 1, 1, 4)
    relative = quat_mul(heading_inverse.expand_as(quaternions), quat_normalize(quaternions))  # (..., T, 3, 4)
    orientation = yaw_tilt(relative).to(canonical_positions.dtype)  # (..., T, 3, 3)
    per_device = torch.cat([canonical_positions, orientation], dim=-1)  # (..., T, 3, 6)
    return per_device.reshape(per_device.shape[:-2] + (FEATURE_DIM,))  # (..., T, 3, 6) -> (..., T, 18)


def pico_poses(features: Tensor, anchor_qpos: Tensor) -> tuple[Tensor, Tensor]:
    """Inverse of :func:`pico_features`: ``(..., T, 18)`` -> world positions ``(..., T, 3, 3)``, wxyz ``(..., T, 3, 4)``.

    Quaternions come back with w >= 0.
    """
    from omg_core.motion.features import anchor_frame, uncanonicalize_points
    from omg_core.motion.rotations import quat_mul, quat_standardize

    if features.shape[-1:] != (FEATURE_DIM,):
        raise ConditionError(f"pico: features: expected (..., T, {FEATURE_DIM}), got {list(features.shape)}")
    per_device = features.reshape(features.shape[:-1] + (NUM_DEVICES, 6))  # (..., T, 18) -> (..., T, 3, 6)
    positions = uncanonicalize_points(per_device[..., :3], anchor_qpos)
    relative = yaw_tilt_to_quat(per_device[..., 3:])  # (..., T, 3, 4)
    _, heading = anchor_frame(anchor_qpos)
    heading = heading[..., None, None, :].to(relative.dtype).expand_as(relative)  # (..., 4) -> (..., T, 3, 4)
    return positions, quat_standardize(quat_mul(heading, relative))
