"""Batched rotation algebra in torch.

Conventions (used everywhere in OMG):
- quaternions are **wxyz**, Hamilton product, active rotation ``v' = q v q*``;
- rotation matrices act on column vectors (``v' = R @ v``);
- the 6D representation (Zhou et al., 2019) is the first two *rows* of the
  rotation matrix, stored row after row: ``[R[0,:], R[1,:]]`` =
  ``[R00 R01 R02 R10 R11 R12]`` (the official OMG codec's convention);
- z is up, so "heading" is the rotation about +z.

Every function accepts any leading batch shape, float32/float64, any device,
and is differentiable.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "quat_normalize",
    "quat_conjugate",
    "quat_inverse",
    "quat_mul",
    "quat_rotate",
    "quat_to_matrix",
    "matrix_to_quat",
    "quat_from_axis_angle",
    "quat_to_axis_angle",
    "quat_slerp",
    "quat_yaw",
    "quat_heading",
    "quat_from_yaw",
    "quat_tilt_angle",
    "matrix_to_rot6d",
    "rot6d_to_matrix",
    "quat_to_rot6d",
    "rot6d_to_quat",
    "quat_standardize",
]


def quat_normalize(q: Tensor, eps: float = 1e-12) -> Tensor:
    """Scale ``q`` (..., 4) to unit norm."""
    return q / q.norm(dim=-1, keepdim=True).clamp_min(eps)


def quat_conjugate(q: Tensor) -> Tensor:
    """(w, -x, -y, -z); the inverse of a unit quaternion."""
    return torch.cat([q[..., :1], -q[..., 1:]], dim=-1)


def quat_inverse(q: Tensor) -> Tensor:
    """Inverse of any non-zero quaternion."""
    return quat_conjugate(q) / (q * q).sum(dim=-1, keepdim=True)


def quat_mul(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product ``a ⊗ b`` (apply ``b`` first, then ``a``)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def quat_rotate(q: Tensor, v: Tensor) -> Tensor:
    """Rotate vectors ``v`` (..., 3) by unit quaternions ``q`` (..., 4)."""
    w = q[..., :1]
    u = q[..., 1:]
    # linalg.cross only broadcasts inputs of equal rank: expand both to the common batch shape (views).
    batch = torch.broadcast_shapes(u.shape[:-1], v.shape[:-1])
    u = u.expand(batch + (3,))
    # v' = v + 2w (u x v) + 2 u x (u x v): cheaper than two Hamilton products.
    uv = torch.linalg.cross(u, v.expand(batch + (3,)))
    uuv = torch.linalg.cross(u, uv)
    return v + 2.0 * (w * uv + uuv)


def quat_to_matrix(q: Tensor) -> Tensor:
    """Unit quaternion (..., 4) -> rotation matrix (..., 3, 3)."""
    w, x, y, z = q.unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    m = torch.stack(
        [
            1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
            2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
            2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
        ],
        dim=-1,
    )
    return m.reshape(q.shape[:-1] + (3, 3))  # (..., 9) -> (..., 3, 3)


def matrix_to_quat(m: Tensor) -> Tensor:
    """Rotation matrix (..., 3, 3) -> unit quaternion (..., 4) with w >= 0.

    Uses the numerically stable branch per element (largest of w, x, y, z),
    so it is accurate for every rotation, including 180° ones.
    """
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # 4·(component)² for w, x, y, z; clamp keeps sqrt's gradient finite.
    four_sq = torch.stack(
        [
            1 + m00 + m11 + m22,
            1 + m00 - m11 - m22,
            1 - m00 + m11 - m22,
            1 - m00 - m11 + m22,
        ],
        dim=-1,
    )
    root = four_sq.clamp_min(1e-12).sqrt()  # 2·|component|
    # Each row: the quaternion recovered from one choice of pivot component.
    candidates = torch.stack(
        [
            torch.stack([root[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], dim=-1),
            torch.stack([m21 - m12, root[..., 1] ** 2, m10 + m01, m02 + m20], dim=-1),
            torch.stack([m02 - m20, m10 + m01, root[..., 2] ** 2, m12 + m21], dim=-1),
            torch.stack([m10 - m01, m20 + m02, m21 + m12, root[..., 3] ** 2], dim=-1),
        ],
        dim=-2,
    )  # (..., 4 pivots, 4 components)
    candidates = candidates / (2.0 * root[..., :, None])
    best = four_sq.argmax(dim=-1)  # (...,)
    q = torch.gather(candidates, -2, best[..., None, None].expand(best.shape + (1, 4))).squeeze(-2)
    return quat_standardize(quat_normalize(q))


def quat_standardize(q: Tensor) -> Tensor:
    """Pick the representative with w >= 0 (q and -q are the same rotation)."""
    return torch.where(q[..., :1] < 0, -q, q)


def quat_from_axis_angle(axis: Tensor, angle: Tensor) -> Tensor:
    """Axis (..., 3) (need not be unit) and angle (...) in rad -> quaternion."""
    axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    half = 0.5 * angle[..., None]
    return torch.cat([torch.cos(half), torch.sin(half) * axis], dim=-1)


def quat_to_axis_angle(q: Tensor) -> Tensor:
    """Unit quaternion -> rotation vector (..., 3) = angle · axis, angle in [0, π]."""
    q = quat_standardize(q)
    sin_half = q[..., 1:].norm(dim=-1)
    angle = 2.0 * torch.atan2(sin_half, q[..., 0])
    # angle / sin(angle/2) -> 2 as angle -> 0 (series keeps it differentiable).
    small = sin_half < 1e-6
    scale = torch.where(small, 2.0 + angle * angle / 12.0, angle / sin_half.clamp_min(1e-12))
    return q[..., 1:] * scale[..., None]


def quat_slerp(q0: Tensor, q1: Tensor, t: Tensor | float) -> Tensor:
    """Spherical linear interpolation along the shorter arc.

    ``q0``, ``q1``: (..., 4); ``t``: a float or a tensor of the batch shape (...)
    (it broadcasts against the quaternions' batch shape).
    """
    t = torch.as_tensor(t, dtype=q0.dtype, device=q0.device)[..., None]  # (...) -> (..., 1)
    dot = (q0 * q1).sum(dim=-1, keepdim=True)
    q1 = torch.where(dot < 0, -q1, q1)
    dot = dot.abs().clamp(max=1.0)
    with torch.no_grad():
        near = torch.sin(torch.acos(dot)) < 1e-6  # nearly identical: linear interpolation is exact enough
    # acos has an infinite slope at 1; feed the unused branch a harmless value so gradients stay finite.
    theta = torch.acos(torch.where(near, torch.zeros_like(dot), dot))
    sin_theta = torch.sin(theta)
    w0 = torch.where(near, 1.0 - t, torch.sin((1.0 - t) * theta) / sin_theta)
    w1 = torch.where(near, t, torch.sin(t * theta) / sin_theta)
    return quat_normalize(w0 * q0 + w1 * q1)


def quat_yaw(q: Tensor) -> Tensor:
    """Heading angle (rad, about +z) of the body's x axis after rotation by ``q``."""
    w, x, y, z = q.unbind(-1)
    # atan2 of the rotated x axis' (y, x) components.
    return torch.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quat_from_yaw(yaw: Tensor) -> Tensor:
    """Rotation of ``yaw`` rad about +z as a quaternion (..., 4)."""
    half = 0.5 * yaw
    zero = torch.zeros_like(half)
    return torch.stack([torch.cos(half), zero, zero, torch.sin(half)], dim=-1)


def quat_heading(q: Tensor) -> Tensor:
    """Yaw-only heading quaternion: the rotation about +z that best matches ``q``'s heading."""
    return quat_from_yaw(quat_yaw(q))


def quat_tilt_angle(q: Tensor) -> Tensor:
    """Angle (rad) between the body's up axis after rotation and world +z."""
    up_z = 1.0 - 2.0 * (q[..., 1] ** 2 + q[..., 2] ** 2)  # R[2, 2]
    return torch.acos(up_z.clamp(-1.0, 1.0))


def matrix_to_rot6d(m: Tensor) -> Tensor:
    """(..., 3, 3) -> (..., 6): first row, then second row (``m[..., :2, :]`` flattened)."""
    return m[..., :2, :].reshape(m.shape[:-2] + (6,))  # (..., 2, 3) -> (..., 6)


def rot6d_to_matrix(d6: Tensor) -> Tensor:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt over the two rows; any non-degenerate input gives a rotation.

    ``b1 = row0/|row0|``, ``b2`` = the part of row1 orthogonal to ``b1``, normalized, ``b3 = b1 × b2``,
    stacked as the matrix's rows.
    """
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    a2 = a2 - (b1 * a2).sum(dim=-1, keepdim=True) * b1
    b2 = a2 / a2.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    b3 = torch.linalg.cross(b1, b2)
    return torch.stack([b1, b2, b3], dim=-2)  # rows


def quat_to_rot6d(q: Tensor) -> Tensor:
    return matrix_to_rot6d(quat_to_matrix(q))


def rot6d_to_quat(d6: Tensor) -> Tensor:
    return matrix_to_quat(rot6d_to_matrix(d6))
