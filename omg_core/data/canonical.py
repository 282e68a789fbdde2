"""Canonical features of many windows at once, from per-clip world-frame data stored at build time.

:func:`omg_core.motion.features.encode` runs forward kinematics for every
window. But the 125-D features are a rigid transform of world-frame
quantities that do not depend on the window: with the anchor's root position
``p_a`` and heading rotation ``H_a`` (yaw only, about +z),

    p̃ = H_aᵀ (p − p_a)      r̃ = H_aᵀ [R e1, R e2]      θ = θ      j̃ = H_aᵀ (j − p_a)

So a build stores, per frame, the *world features* ``[p, rot6d(R), θ, j]`` (same
channel layout as the canonical ones; FK done once per clip), and a window is
canonicalized by subtracting ``p_a`` and applying ``H_aᵀ`` — a 2-D rotation of
(x, y) pairs: the (x, y) of every 3-vector, and, because the 6D holds the first
two *rows* of ``R`` (``H_aᵀ R`` mixes rows 0 and 1), the pairs ``(R0j, R1j)``.
:class:`YawCanonicalizer` does that and the per-channel normalization in a few
fused, contiguous passes over a batch::

    out[k] = C[k] · w[k] + Sx[k] · w[k+d] + Sy[k] · w[k−d] + bias[k]

with per-window coefficients (cos ψ, ± sin ψ on the paired channels at offset d,
folded with 1/σ) and ``bias = −(shift + μ) / σ``. The result equals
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
    "MOTION_ROTATED_PAIRS",
    "MOTION_TRANSLATED_X",
    "YawCanonicalizer",
    "human_canonicalizer",
    "motion_canonicalizer",
    "world_features",
]

# (x, y) channel pairs the heading rotates in the 125-D layout: root position and the 29 link positions
# (x, y adjacent), and the 6D's rows 0 and 1 column by column (R0j, R1j: three channels apart).
MOTION_ROTATED_PAIRS: tuple[tuple[int, int], ...] = (
    (ROOT_POS.start, ROOT_POS.start + 1),
    *((ROOT_ROT6D.start + col, ROOT_ROT6D.start + 3 + col) for col in range(3)),
    *((x, x + 1) for x in range(BODY_POS.start, BODY_POS.stop, 3)),
)
# The x channel of every point (translated by the anchor before rotating; its y, z follow it).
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
        rotated_pairs: ``(x, y)`` channel pairs rotated by ``H_aᵀ`` (``x' = c·x + s·y``, ``y' = −s·x + c·y``).
        translated_x: the x channel of every point translated by the anchor root position first (its y, z
            follow it; x and y must be a rotated pair).
        mean, std: per-channel normalization (None: none). ``std`` should already be floored.
    """

    def __init__(
        self,
        num_channels: int,
        rotated_pairs: Sequence[tuple[int, int]],
        translated_x: Sequence[int],
        mean: Tensor | None = None,
        std: Tensor | None = None,
    ) -> None:
        pairs = [(int(x), int(y)) for x, y in rotated_pairs]
        if not {(x, x + 1) for x in translated_x} <= set(pairs):
            raise ValueError("every translated point's (x, x+1) must be a rotated pair")
        channels = [c for pair in pairs for c in pair]
        if len(set(channels)) != len(channels):
            raise ValueError("rotated pairs must not share channels")
        if channels and (min(channels) < 0 or max(channels) >= num_channels or any(y <= x for x, y in pairs)):
            raise ValueError(f"rotated pairs must be (x, y) with x < y inside {num_channels} channels")
        if translated_x and max(translated_x) + 2 >= num_channels:
            raise ValueError(f"translated points must lie inside {num_channels} channels")
        self.num_channels = num_channels
        rotated = torch.zeros(num_channels)
        rotated[channels] = 1.0
        self._rot_mask = rotated
        # One (x mask, y mask) per pair offset d: out[x] += s·w[x+d], out[y] −= s·w[y−d].
        self._offsets: list[tuple[int, Tensor, Tensor]] = []
        for offset in sorted({y - x for x, y in pairs}):
            x_mask, y_mask = torch.zeros(num_channels), torch.zeros(num_channels)
            x_mask[[x for x, y in pairs if y - x == offset]] = 1.0
            y_mask[[y for x, y in pairs if y - x == offset]] = 1.0
            self._offsets.append((offset, x_mask, y_mask))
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
        scale = inv * (1.0 + (cos - 1.0) * self._rot_mask.to(dtype))  # (B, C): cos on rotated pairs, 1 elsewhere
        shift_x = cos * p_a[:, 0:1] + sin * p_a[:, 1:2]  # H_aᵀ p_a, x
        shift_y = -sin * p_a[:, 0:1] + cos * p_a[:, 1:2]
        shift = shift_x * self._px.to(dtype) + shift_y * self._py.to(dtype) + p_a[:, 2:3] * self._pz.to(dtype)
        bias = -(shift + mean) * inv  # (B, C)
        if out is None:
            out = torch.empty_like(world)
        torch.addcmul(bias[:, None, :], world, scale[:, None, :], out=out)
        for offset, x_mask, y_mask in self._offsets:
            from_next = sin * (inv * x_mask.to(dtype))  # (B, C): x' gets +sin·y
            from_prev = -sin * (inv * y_mask.to(dtype))  # (B, C): y' gets −sin·x
            out[..., :-offset].addcmul_(world[..., offset:], from_next[:, None, :-offset])
            out[..., offset:].addcmul_(world[..., :-offset], from_prev[:, None, offset:])
        return out


def motion_canonicalizer(mean: Tensor | None = None, std: Tensor | None = None) -> YawCanonicalizer:
    """For 125-D world features (see :func:`world_features`)."""
    return YawCanonicalizer(FEATURE_DIM, MOTION_ROTATED_PAIRS, MOTION_TRANSLATED_X, mean, std)


def human_canonicalizer(num_joints: int = 22) -> YawCanonicalizer:
    """For world-frame joint positions flattened to ``3 · num_joints`` channels (all points)."""
    joints = tuple(range(0, 3 * num_joints, 3))
    return YawCanonicalizer(3 * num_joints, tuple((x, x + 1) for x in joints), joints)
