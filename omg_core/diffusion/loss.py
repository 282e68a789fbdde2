"""The x0-prediction objective: mean squared error over valid elements."""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

from omg_core.conditioning import ModelInputError
from omg_core.errors import ConfigError

__all__ = ["x0_mse"]


def x0_mse(
    pred: Tensor,
    target: Tensor,
    mask: Tensor | None = None,
    *,
    reduction: Literal["mean", "per_sample"] = "mean",
) -> Tensor:
    """Squared error between predicted and clean motion, averaged over valid elements.

    pred, target: [B, H, C] (any [B, ...] works).
    mask: optional bool, True = valid, of a leading part of pred's shape:
        [B] (per sample), [B, H] (per frame) or [B, H, C] (per channel); it is
        broadcast over the remaining dims.
    reduction: "mean" -> scalar, the mean over all valid elements of the
        batch; "per_sample" -> [B], each sample's mean over its own valid
        elements (for loss-vs-timestep logging).

    A sample (or batch) with no valid element contributes 0 with zero gradient
    rather than NaN, so a fully padded window cannot poison an optimizer step.
    """
    if pred.shape != target.shape:
        raise ModelInputError(f"x0_mse: pred has shape {list(pred.shape)}, target has {list(target.shape)}")
    if pred.dim() == 0:
        raise ModelInputError("x0_mse: pred must have a batch dimension, got a 0-dim tensor")
    if reduction not in ("mean", "per_sample"):
        raise ConfigError(f"x0_mse: reduction must be 'mean' or 'per_sample', got {reduction!r}")
    batch = pred.shape[0]
    if mask is None:
        squared = (pred - target).square()
        if reduction == "mean":
            return squared.mean()
        return squared.reshape(batch, -1).mean(dim=1)  # [B,...] -> [B,rest] -> [B]
    if mask.dtype != torch.bool:
        raise ModelInputError(f"x0_mse: mask must be bool (True = valid), got {mask.dtype}")
    if mask.dim() > pred.dim() or tuple(mask.shape) != tuple(pred.shape[: mask.dim()]):
        raise ModelInputError(
            f"x0_mse: mask has shape {list(mask.shape)}, expected a leading part of pred's shape {list(pred.shape)}"
        )
    valid = mask.reshape(tuple(mask.shape) + (1,) * (pred.dim() - mask.dim())).expand_as(pred)  # [B,..] -> [B,..,C]
    # Select before squaring: padded frames may hold anything (even NaN) and
    # must get exactly zero loss and zero gradient.
    difference = torch.where(valid, pred - target, torch.zeros((), dtype=pred.dtype, device=pred.device))
    squared = difference.square()
    count = valid.to(squared.dtype)
    if reduction == "mean":
        return squared.sum() / count.sum().clamp_min(1.0)
    per_sample_sum = squared.reshape(batch, -1).sum(dim=1)  # [B,...] -> [B,rest] -> [B]
    per_sample_count = count.reshape(batch, -1).sum(dim=1)  # [B,...] -> [B,rest] -> [B]
    return per_sample_sum / per_sample_count.clamp_min(1.0)
