"""The ``human_ref`` modality's typed config (the paper's settings are the defaults)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from omg_core.plugins.spec import ModalityConfig

__all__ = ["HumanRefConfig"]


class HumanRefConfig(ModalityConfig):
    """22 canonicalized human joints per future frame (66-D) through an MLP and a zero-init per-layer FiLM adapter.

    The paper drops the modality with p = 0.5 in training and guides human-reference generation with
    ω_human = 2.0, alone (the global scale of a human_ref-only plan) and composed alike.
    """

    kind: Literal["human_ref"] = "human_ref"
    # Paper (app. "Omni-Modal Condition Encoders"): human-reference conditioning dropped with p = 0.5.
    dropout: float = 0.5
    guidance_scale: float = 2.0
    solo_guidance_scale: float | None = 2.0
    encoder_dim: int | None = Field(
        None, ge=1, le=8192, description="Width of the per-frame MLP encoder; None = the backbone width."
    )
    encoder_layers: int = Field(2, ge=1, le=8, description="Linear layers of the per-frame MLP encoder (GELU between).")
    adapter: Literal["film", "adaln"] = Field(
        "film", description="Zero-init per-layer modulation: FiLM (the paper's) or AdaLN (shift, scale, gate)."
    )
    architecture: Literal["omg", "official"] = Field(
        "omg",
        description="'omg': the MLP encoder and adapter above. 'official': the release's embedder (LayerNorm, "
        "Linear to 2D, SiLU, dropout 0.1, Linear to D) and one LayerNorm + Linear FiLM per block (encoder_dim, "
        "encoder_layers and adapter do not apply).",
    )
