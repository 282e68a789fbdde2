"""The ``pico`` modality's typed config."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from omg_core.plugins.spec import ModalityConfig

__all__ = ["PicoConfig"]


class PicoConfig(ModalityConfig):
    """Headset + two controllers per future frame (18-D), a per-frame MLP and a zero-init per-layer FiLM adapter.

    Pico is the paper's fine-tuning modality: the adapter's zero-initialized last
    layer leaves a pretrained backbone's output unchanged until it trains.
    """

    kind: Literal["pico"] = "pico"
    # The paper gives no Pico dropout. Teleoperation always has the devices, so the
    # conditional branch matters most; 0.1 (as for audio) still trains the null branch CFG needs.
    dropout: float = 0.1
    # Moderate, as for the other frame-aligned modality the paper guides (human reference).
    guidance_scale: float = 2.0
    encoder_dim: int | None = Field(
        None, ge=1, le=8192, description="Width of the per-frame MLP encoder; None = the backbone width."
    )
    encoder_layers: int = Field(2, ge=1, le=8, description="Linear layers of the per-frame MLP encoder (GELU between).")
    adapter: Literal["film", "adaln"] = Field(
        "film", description="Zero-init per-layer modulation: FiLM (the paper's) or AdaLN (shift, scale, gate)."
    )
