"""Canonical features of many windows at once, from per-clip world-frame data stored at build time.

:func:`omg_core.motion.features.encode` runs forward kinematics for every
window. But the 125-D features are a rigid transform of world-frame
quantities that do not depend on the window: with the anchor's root position
``p_a`` and heading rotation ``H_a`` (yaw only, about +z),

    p̃ = H_aᵀ (p − p_a)      r̃ = H_aᵀ [R e1, R e2]      θ = θ      j̃ = H_aᵀ (j − p_a)

So a build stores, per frame, the *world features* ``[p, rot6d(R), θ, j]`` (same
channel layout as the canonical ones; FK done once per clip), and a window is
canonicalized by subtracting ``p_a`` and rotating every 3-vector by ``H_aᵀ`` —
a 2-D rotation of its (x, y) pair. :class:`YawCanonicalizer` does that and the
per-channel normalization in three fused, contiguous passes over a batch::

    out[k] = C[k] · w[k] + Sx[k] · w[k+1] + Sy[k] · w[k−1] + bias[k]

with per-window coefficients (cos ψ, ± sin ψ on the x/y channels of rotated
triplets, folded with 1/σ) and ``bias = −(shift + μ) / σ``. The result equals
``normalize(encode(qpos, anchor))`` to float32 rounding (tests check 1e-5).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from omg_core.motion.features import BODY_POS, FEATURE_DIM, ROOT_POS, ROOT_ROT6D, anchor_frame
from omg_core.motion.g1 import G1, QPOS_DIM
from omg_core.motion.rotations import quat_normalize, quat_to_rot6d

__all__ = [
    "MOTION_ROTATED_X",
    "MOTION_TRANSLATED_X",
    "YawCanonicalizer",
    "human_canonicalizer",
    "motion_canonicalizer",
    "world_features",
]

# x channel of every 3-vector in the 125-D layout: root position, the two 6D columns, 29 link positions.
MOTION_ROTATED_X: tuple[int, ...] = (
    ROOT_POS.start,
    ROOT_ROT6D.start,
    ROOT_ROT6D.start + 3,
    *range(BODY_POS.start, BODY_POS.stop, 3),
)
# Of those, the points (translated by the anchor before rotating); the 6D columns are directions.
MOTION_TRANSLATED_X: tuple[int, ...] = (ROOT_POS.start, *range(BODY_POS.start, BODY_POS.stop, 3))


def world_features(qpos: Tensor, g1: G1) -> Tensor:
    """qpos ``(..., T, 36)`` -> world features ``(..., T, 125)``: ``[p, rot6d(R), θ, FK links]`` in the world frame."""
    if qpos.shape[-1] != QPOS_DIM:
        raise ValueError(f"qpos must have shape (..., {QPOS_DIM}), got {tuple(qpos.shape)}")
    rot6d = quat_to_rot6d(quat_normalize(qpos[..., 3:7]))  # (..., 6)
    links = g1.fk(qpos)[..., 1:, :]  # (..., 29, 3): non-root bodies, world frame
    links = links.reshape(links.shape[:-2] + (links.shape[-2] * 3,))  # (..., 29, 3) -> (..., 87)
    return torch.cat([qpos[..., 0:3], rot6d, qpos[..., 7:], links], dim=-1)


class YawCanonicalizer:
    """Canonicalize (and normalize) world-frame channels of a batch of windows by per-window anchors.

    Args:
        num_channels: C.
        rotated_x: the x channel of every 3-vector to rotate (its y, z follow it).
        translated_x: of those, the points to translate by the anchor root position first.
        mean, std: per-channel normalization (None: none). ``std`` should already be floored.
    """

    def __init__(
        self,
        num_channels: int,
        rotated_x: Sequence[int],
        translated_x: Sequence[int],
        mean: Tensor | None = None,
        std: Tensor | None = None,
    ) -> None:
        if not set(translated_x) <= set(rotated_x):
            raise ValueError("translated_x must be a subset of rotated_x")
        if rotated_x and (min(rotated_x) < 0 or max(rotated_x) + 2 >= num_channels):
            raise ValueError(f"rotated triplets must lie inside {num_channels} channels")
        self.num_channels = num_channels
        x = torch.zeros(num_channels)
        x[list(rotated_x)] = 1.0
        self._x_mask = x
        self._y_mask = torch.roll(x, 1)  # channel k+1 of every rotated x
        self._rot_mask = self._x_mask + self._y_mask
        translated = torch.zeros(num_channels)
        translated[list(translated_x)] = 1.0
        self._px, self._py, self._pz = translated, torch.roll(translated, 1), torch.roll(translated, 2)
        if (mean is None) != (std is None):
            raise ValueError("give both mean and std, or neither")
        self.mean = torch.zeros(num_channels) if mean is None else mean.detach().to(torch.float32).cpu()
        self.inv_std = torch.ones(num_channels) if std is None else 1.0 / std.detach().to(torch.float32).cpu()
        if self.mean.shape != (num_channels,) or self.inv_std.shape != (num_channels,):
            raise ValueError(f"mean and std must have shape ({num_channels},)")

    def __call__(self, world: Tensor, anchor_qpos: Tensor, out: Tensor | None = None) -> Tensor:
        """``world`` ``(B, W, C)`` and ``anchor_qpos`` ``(B, 36)`` -> canonical, normalized ``(B, W, C)``.

        Written into ``out`` when given (it must not alias ``world``), else into a new tensor.
        """
        if world.dim() != 3 or world.shape[-1] != self.num_channels:
            raise ValueError(f"world must have shape (B, W, {self.num_channels}), got {tuple(world.shape)}")
        if anchor_qpos.shape != (world.shape[0], QPOS_DIM):
            raise ValueError(
                f"anchor_qpos must have shape ({world.shape[0]}, {QPOS_DIM}), got {tuple(anchor_qpos.shape)}"
            )
        dtype = world.dtype
        p_a, h_a = anchor_frame(anchor_qpos.to(dtype))  # (B, 3), (B, 4) = (cos ψ/2, 0, 0, sin ψ/2)
        cos = (1.0 - 2.0 * h_a[:, 3] * h_a[:, 3])[:, None]  # (B, 1)
        sin = (2.0 * h_a[:, 0] * h_a[:, 3])[:, None]
        inv, mean = self.inv_std.to(dtype), self.mean.to(dtype)
        scale = inv * (1.0 + (cos - 1.0) * self._rot_mask.to(dtype))  # (B, C): cos on rotated x/y, 1 elsewhere
        from_next = sin * (inv * self._x_mask.to(dtype))  # (B, C): x' gets +sin·y
        from_prev = -sin * (inv * self._y_mask.to(dtype))  # (B, C): y' gets −sin·x
        shift_x = cos * p_a[:, 0:1] + sin * p_a[:, 1:2]  # H_aᵀ p_a, x
        shift_y = -sin * p_a[:, 0:1] + cos * p_a[:, 1:2]
        shift = shift_x * self._px.to(dtype) + shift_y * self._py.to(dtype) + p_a[:, 2:3] * self._pz.to(dtype)
        bias = -(shift + mean) * inv  # (B, C)
        if out is None:
            out = torch.empty_like(world)
        torch.addcmul(bias[:, None, :], world, scale[:, None, :], out=out)
        out[..., :-1].addcmul_(world[..., 1:], from_next[:, None, :-1])
        out[..., 1:].addcmul_(world[..., :-1], from_prev[:, None, 1:])
        return out


def motion_canonicalizer(mean: Tensor | None = None, std: Tensor | None = None) -> YawCanonicalizer:
    """For 125-D world features (see :func:`world_features`)."""
    return YawCanonicalizer(FEATURE_DIM, MOTION_ROTATED_X, MOTION_TRANSLATED_X, mean, std)


def human_canonicalizer(num_joints: int = 22) -> YawCanonicalizer:
    """For world-frame joint positions flattened to ``3 · num_joints`` channels (all points)."""
    joints = tuple(range(0, 3 * num_joints, 3))
    return YawCanonicalizer(3 * num_joints, joints, joints)
