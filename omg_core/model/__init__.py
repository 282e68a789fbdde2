"""The modality-agnostic backbone (MotionDiT), its conditioning interfaces and adapters."""

from __future__ import annotations

# The conditioning vocabulary is defined in omg_core.conditioning; re-exported for ``from omg_core.model import ...``.
from omg_core.conditioning import (
    ADALN_CHUNKS,
    FILM_CHUNKS,
    Condition,
    ContextTokens,
    FrameModulation,
    ModelInputError,
    drop,
)
from omg_core.model.adapters import AdaLNAdapter, ContextProjector, FiLMAdapter, FrameAdapter, zero_module
from omg_core.model.config import PRESETS, MotionDiTConfig
from omg_core.model.dit import ContextCache, MotionDiT, MotionDiTBlock
from omg_core.model.layers import weight_decay_groups

__all__ = [
    "ADALN_CHUNKS",
    "FILM_CHUNKS",
    "PRESETS",
    "AdaLNAdapter",
    "Condition",
    "ContextCache",
    "ContextProjector",
    "ContextTokens",
    "FiLMAdapter",
    "FrameAdapter",
    "FrameModulation",
    "ModelInputError",
    "MotionDiT",
    "MotionDiTBlock",
    "MotionDiTConfig",
    "drop",
    "weight_decay_groups",
    "zero_module",
]
