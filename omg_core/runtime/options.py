"""Checks of the pipeline's user options (seed, dtype, seam blending, ensembling, x0 clipping, starting noise).

Each returns the option resolved or raises a :class:`~omg_core.errors.ConfigError` naming it and what it accepts.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from omg_core.errors import ConfigError
from omg_core.motion.normalizer import Normalizer

__all__ = ["check_seed"]


def _check_ensemble_decay(decay: Any) -> float:
    if isinstance(decay, bool) or not isinstance(decay, (int, float)) or not decay >= 0:
        raise ConfigError(f"ensemble_decay must be a number >= 0 (inf: the newest plan only), got {decay!r}")
    return float(decay)


def _check_clip_x0(clip: Any, normalizer: Normalizer) -> bool:
    """``clip_x0`` resolved: None is on exactly when the normalizer knows its data's range."""
    if clip is None:
        return normalizer.has_range
    if not isinstance(clip, bool):
        raise ConfigError(f"clip_x0 must be True, False or None (on when the normalizer has a data range), got {clip!r}")
    if clip and not normalizer.has_range:
        raise ConfigError(
            "clip_x0=True: this checkpoint's normalizer has no data range (low/high), so there is nothing to clip "
            "to; a normalizer computed by `omg data build` has one (docs/formats.md, normalizer.safetensors)"
        )
    return clip


def _check_initial_noise(noise: Any, horizon: int, feature_dim: int) -> np.ndarray | None:
    """(plans, H, F) float32 starting noise, or None."""
    if noise is None:
        return None
    if isinstance(noise, torch.Tensor):
        noise = noise.detach().cpu().numpy()
    array = np.asarray(noise, dtype=np.float32)
    if array.ndim != 3 or array.shape[1:] != (horizon, feature_dim) or not np.isfinite(array).all():
        raise ConfigError(
            f"initial_noise: expected finite (plans, {horizon}, {feature_dim}) starting noise, got {array.shape}"
        )
    return array


def _json_decay(decay: float) -> float | str:
    return decay if math.isfinite(decay) else "inf"


def _check_seam_blend(frames: Any) -> int:
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 0:
        raise ConfigError(f"seam_blend_frames must be an int >= 0 (0: no blending), got {frames!r}")
    return frames


def check_seed(seed: Any) -> int:
    """A sampling seed: an int in 0 .. 2**64-1 (what a torch generator accepts)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ConfigError(f"seed must be an integer, got {seed!r}")
    if not 0 <= int(seed) < 2**64:
        raise ConfigError(f"seed {seed} is out of range: it must be in 0 .. 2**64-1")
    return int(seed)

def _parse_dtype(dtype: torch.dtype | str | None) -> str:
    if dtype is None:
        return "fp32"
    aliases = {"fp32": "fp32", "float32": "fp32", "float": "fp32", "bf16": "bf16", "bfloat16": "bf16"}
    if isinstance(dtype, torch.dtype):
        if dtype == torch.float32:
            return "fp32"
        if dtype == torch.bfloat16:
            return "bf16"
    elif isinstance(dtype, str) and dtype.lower() in aliases:
        return aliases[dtype.lower()]
    raise ConfigError(f"dtype: expected torch.float32 or torch.bfloat16 ('fp32' / 'bf16'), got {dtype!r}")
