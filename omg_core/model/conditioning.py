"""Deprecated alias of :mod:`omg_core.conditioning` (kept so existing plugins keep importing).

The conditioning vocabulary moved to the ground floor, :mod:`omg_core.conditioning`,
which model, diffusion and plugins import without importing one another. Write
``from omg_core.conditioning import Condition, ContextTokens`` in new code; this
module re-exports the same objects (``Condition is omg_core.conditioning.Condition``)
and will be removed in a later release.
"""

from __future__ import annotations

from omg_core.conditioning import (
    ADALN_CHUNKS,
    FILM_CHUNKS,
    Condition,
    ContextTokens,
    FrameModulation,
    ModelInputError,
    drop,
)

__all__ = [
    "ADALN_CHUNKS",
    "FILM_CHUNKS",
    "Condition",
    "ContextTokens",
    "FrameModulation",
    "ModelInputError",
    "drop",
]
