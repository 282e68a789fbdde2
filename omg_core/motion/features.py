"""The 125-D G1 motion features and the anchor canonicalization (paper, app. "Motion Representation").

A frame of G1 motion, ``qpos36 = [p (3), q wxyz (4), θ (29)]``, becomes::

    x = [ p̃ (3) | r̃ (6) | θ (29) | j̃ (29 x 3) ]            (125 channels)

    p̃ = h_a⁻¹ ⊗ (p − p_a)          root position in the anchor's canonical frame
    r̃ = rot6d(h_a⁻¹ ⊗ q)           root orientation, first two rows of its matrix
    j̃ = h_a⁻¹ ⊗ (j − p_a)          the 29 non-root FK bodies (``BODY_NAMES[1:]``)

where ``(p_a, q_a)`` is the anchor frame's root state and ``h_a`` the yaw-only
heading of ``q_a``. The paper's anchor is the last history frame; callers pick
it (``encode(qpos, anchor=9)`` for 10 history frames). Channel order follows the
official statistics' layout string :data:`FEATURE_LAYOUT`.

Other modalities that carry positions (human reference joints, VR keypoints)
use :func:`canonicalize_points` / :func:`uncanonicalize_points` with the same
anchor so all conditions live in one frame.
"""

from __future__ import annotations

import torch
from torch import Tensor

from omg_core.errors import MotionFormatError
from omg_core.motion.g1 import BODY_NAMES, G1, JOINT_NAMES, NUM_JOINTS, QPOS_DIM
from omg_core.motion.rotations import (
    matrix_to_rot6d,
    quat_conjugate,
    quat_heading,
    quat_mul,
    quat_normalize,
    quat_rotate,
    quat_standardize,
    quat_to_matrix,
    quat_to_rot6d,
    rot6d_to_matrix,
    rot6d_to_quat,
)

__all__ = [
    "BODY_POS",
    "FEATURE_CODEC",
    "CHANNEL_NAMES",
    "FEATURE_DIM",
    "FEATURE_LAYOUT",
    "JOINT_POS",
    "LINK_NAMES",
    "ROOT_POS",
    "ROOT_ROT6D",
    "anchor_frame",
    "canonicalize_points",
    "decode",
    "decode_body_positions",
    "encode",
    "orthonormalize_root_rotation",
    "uncanonicalize_points",
]

LINK_NAMES: tuple[str, ...] = BODY_NAMES[1:]
"""The 29 non-root bodies whose canonical positions fill :data:`BODY_POS`."""
NUM_LINKS = len(LINK_NAMES)

ROOT_POS = slice(0, 3)
"""p̃: root position in the anchor frame (m)."""
ROOT_ROT6D = slice(3, 9)
"""r̃: root orientation in the anchor frame, 6D (rows 0 and 1 of the rotation matrix: R00 R01 R02 R10 R11 R12)."""
JOINT_POS = slice(9, 9 + NUM_JOINTS)
"""θ: the 29 joint angles (rad), in ``JOINT_NAMES`` order."""
BODY_POS = slice(9 + NUM_JOINTS, 9 + NUM_JOINTS + 3 * NUM_LINKS)
"""j̃: the 29 non-root body positions in the anchor frame (m), body-major (x, y, z per body)."""
FEATURE_DIM = BODY_POS.stop
assert FEATURE_DIM == 125

FEATURE_LAYOUT = "root_pos_local+root_rot_local_rot6d_6+joint_dof_29+body_link_pos_local_29x3"

FEATURE_CODEC = "official-rot6d-rows"
"""The feature convention, recorded in every checkpoint, dataset and export: the official OMG codec's.

Root 6D = the first two *rows* of the anchor-local root rotation (Gram–Schmidt over rows on decode), and
training windows whose history is clamped at the start of their clip. Checkpoints without it were trained
on omg's earlier convention (the first two columns), which decodes to a different root orientation.
"""
"""Layout string of the official OMG feature statistics (``g1_125d_stats.json: feature``)."""

CHANNEL_NAMES: tuple[str, ...] = (
    tuple(f"root_pos_local.{a}" for a in "xyz")
    + tuple(f"root_rot_local_rot6d.R{row}{col}" for row in range(2) for col in range(3))
    + tuple(f"joint_dof.{name}" for name in JOINT_NAMES)
    + tuple(f"body_link_pos_local.{body}.{a}" for body in LINK_NAMES for a in "xyz")
)
"""One name per channel, e.g. ``joint_dof.left_knee_joint``, ``body_link_pos_local.torso_link.z``."""


def _check_qpos(qpos: Tensor, name: str, min_dims: int) -> None:
    if not isinstance(qpos, Tensor):
        raise MotionFormatError(f"{name} must be a torch.Tensor, got {type(qpos).__name__}")
    if qpos.dim() < min_dims or qpos.shape[-1] != QPOS_DIM:
        expected = "(..., T, 36)" if min_dims > 1 else "(..., 36)"
        raise MotionFormatError(f"{name} must have shape {expected} (qpos36), got {tuple(qpos.shape)}")
    if not qpos.is_floating_point():
        raise MotionFormatError(f"{name} must be a floating-point tensor, got {qpos.dtype}")


def anchor_frame(anchor_qpos: Tensor) -> tuple[Tensor, Tensor]:
    """The canonical frame of an anchor state: ``(p_a (..., 3), h_a (..., 4))``.

    ``p_a`` is the anchor's root position, ``h_a`` the yaw-only heading quaternion
    (wxyz) of its root orientation.
    """
    _check_qpos(anchor_qpos, "anchor_qpos", 1)
    return anchor_qpos[..., :3], quat_heading(quat_normalize(anchor_qpos[..., 3:7]))


def _rotate_points(rotation: Tensor, points: Tensor) -> Tensor:
    """Rotate points ``(..., T, K, 3)`` by one matrix ``(..., 3, 3)`` per batch element.

    Row vectors times Rᵀ: one small matmul, much cheaper than a quaternion rotation per point.
    """
    return points @ rotation.transpose(-1, -2)[..., None, :, :]  # (..., T, K, 3) @ (..., 1, 3, 3)


def canonicalize_points(points: Tensor, anchor_qpos: Tensor) -> Tensor:
    """World points ``(..., T, K, 3)`` -> the anchor's canonical frame: ``h_a⁻¹ ⊗ (x − p_a)``.

    ``anchor_qpos`` ``(..., 36)`` has the points' batch shape (or broadcasts to it).
    """
    p_a, h_a = anchor_frame(anchor_qpos)
    _check_points(points)
    points = points.to(p_a.dtype)
    return _rotate_points(quat_to_matrix(quat_conjugate(h_a)), points - p_a[..., None, None, :])


def uncanonicalize_points(points: Tensor, anchor_qpos: Tensor) -> Tensor:
    """Inverse of :func:`canonicalize_points`: canonical ``(..., T, K, 3)`` -> world, ``h_a ⊗ x + p_a``."""
    p_a, h_a = anchor_frame(anchor_qpos)
    _check_points(points)
    points = points.to(p_a.dtype)
    return _rotate_points(quat_to_matrix(h_a), points) + p_a[..., None, None, :]


def _check_points(points: Tensor) -> None:
    if not isinstance(points, Tensor) or points.dim() < 3 or points.shape[-1] != 3:
        shape = tuple(points.shape) if isinstance(points, Tensor) else type(points).__name__
        raise MotionFormatError(f"points must have shape (..., T, K, 3), got {shape}")


def _anchor_qpos(qpos: Tensor, anchor: int | Tensor) -> Tensor:
    if isinstance(anchor, Tensor):
        _check_qpos(anchor, "anchor", 1)
        return anchor.to(dtype=qpos.dtype, device=qpos.device)
    if isinstance(anchor, bool) or not isinstance(anchor, int):
        raise MotionFormatError(f"anchor must be a frame index (int) or an anchor qpos tensor, got {anchor!r}")
    num_frames = qpos.shape[-2]
    if not -num_frames <= anchor < num_frames:
        raise MotionFormatError(f"anchor frame {anchor} is out of range for a motion of {num_frames} frames")
    return qpos[..., anchor, :]


def encode(qpos: Tensor, anchor: int | Tensor, g1: G1 | None = None) -> Tensor:
    """G1 motion ``(..., T, 36)`` -> canonical 125-D features ``(..., T, 125)``.

    ``anchor`` is a frame index into ``T`` (negative counts from the end) or an
    anchor state ``(..., 36)``. Body positions use ``g1``'s forward kinematics
    (default: ``G1.load()``). Keeps the input's dtype and device; differentiable.
    """
    _check_qpos(qpos, "qpos", 2)
    anchor_qpos = _anchor_qpos(qpos, anchor)
    if g1 is None:
        g1 = G1.load()
    p_a, h_a = anchor_frame(anchor_qpos)
    h_inv = quat_conjugate(h_a)[..., None, :]  # (..., 1, 4): broadcasts over frames
    root_pos = quat_rotate(h_inv, qpos[..., :3] - p_a[..., None, :])  # (..., T, 3)
    root_rot = quat_to_rot6d(quat_mul(h_inv, quat_normalize(qpos[..., 3:7])))  # (..., T, 6)
    links = g1.fk(qpos)[..., 1:, :]  # (..., T, 29, 3): non-root bodies
    links = _rotate_points(quat_to_matrix(quat_conjugate(h_a)), links - p_a[..., None, None, :])
    links = links.reshape(links.shape[:-2] + (3 * NUM_LINKS,))  # (..., T, 29, 3) -> (..., T, 87)
    return torch.cat([root_pos, root_rot, qpos[..., 7:], links], dim=-1)


def _check_features(x: Tensor) -> None:
    if not isinstance(x, Tensor) or x.dim() < 2 or x.shape[-1] != FEATURE_DIM:
        shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
        raise MotionFormatError(f"features must have shape (..., T, {FEATURE_DIM}), got {shape}")


def decode(x: Tensor, anchor_qpos: Tensor) -> Tensor:
    """Canonical features ``(..., T, 125)`` -> world-frame G1 motion ``(..., T, 36)``.

    The root comes from p̃ and r̃ composed with the anchor frame (the 6D rotation is
    orthonormalized first, so any network output decodes to a valid rotation),
    the joints from θ; the quaternion is unit and has w >= 0. The body channels
    are redundant with the joints and are not used (see :func:`decode_body_positions`).
    """
    _check_features(x)
    p_a, h_a = anchor_frame(anchor_qpos.to(dtype=x.dtype, device=x.device))
    h = h_a[..., None, :]  # (..., 1, 4): broadcasts over frames
    root_pos = quat_rotate(h, x[..., ROOT_POS]) + p_a[..., None, :]
    root_quat = quat_standardize(quat_normalize(quat_mul(h, rot6d_to_quat(x[..., ROOT_ROT6D]))))
    return torch.cat([root_pos, root_quat, x[..., JOINT_POS]], dim=-1)


def orthonormalize_root_rotation(x: Tensor) -> Tensor:
    """Raw features ``(..., 125)`` with r̃ replaced by the rotation :func:`decode` reads from it (Gram-Schmidt).

    A network's 6D output is rarely two orthonormal rows; decoding normalizes them, which can turn
    in-range entries (e.g. a short first row) into a much larger tilt than the entries suggest.
    """
    if not isinstance(x, Tensor) or x.dim() < 1 or x.shape[-1] != FEATURE_DIM:
        shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
        raise MotionFormatError(f"features must have shape (..., {FEATURE_DIM}), got {shape}")
    rot6d = matrix_to_rot6d(rot6d_to_matrix(x[..., ROOT_ROT6D]))  # (..., 6): rows 0 and 1 of the rotation
    return torch.cat([x[..., : ROOT_ROT6D.start], rot6d, x[..., ROOT_ROT6D.stop :]], dim=-1)


def decode_body_positions(x: Tensor, anchor_qpos: Tensor) -> Tensor:
    """World positions ``(..., T, 29, 3)`` of the non-root bodies stored in the features' j̃ channels."""
    _check_features(x)
    links = x[..., BODY_POS].reshape(x.shape[:-1] + (NUM_LINKS, 3))  # (..., T, 87) -> (..., T, 29, 3)
    return uncanonicalize_points(links, anchor_qpos.to(dtype=x.dtype, device=x.device))
