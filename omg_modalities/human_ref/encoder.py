"""The ``human_ref`` encoder: a per-frame MLP over the 66-D canonical joint features (the core's FrameMLPEncoder)."""

from __future__ import annotations

from omg_core.model.adapters import FrameMLPEncoder

__all__ = ["FrameMLPEncoder"]
