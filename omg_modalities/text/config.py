"""The text modality's typed config: which frozen encoder, how many tokens, the paper's defaults."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, field_validator

from omg_core.plugins import ModalityConfig

__all__ = ["DEFAULT_TEXT_ENCODER", "TextConfig"]

# The paper's language encoder: frozen T5-Base (768-D token embeddings), prompts cut at 50 tokens.
DEFAULT_TEXT_ENCODER = "google-t5/t5-base"
_T5_BASE_WIDTH = 768


class TextConfig(ModalityConfig):
    """Config of the ``text`` modality (context tokens from a frozen Hugging Face encoder).

    ``guidance_scale`` is the weight of the text branch in per-modality guidance
    (the paper's composed audio-language setting uses ω_text = 3.0); a single
    global scale for text-only generation (the paper's 2.5) is the guider's own
    default and does not read this field.
    """

    kind: Literal["text"] = "text"
    dropout: float = 0.3
    guidance_scale: float = 3.0
    encoder: str = Field(
        DEFAULT_TEXT_ENCODER,
        min_length=1,
        description=(
            "Hugging Face hub id, local directory or pkg://PACKAGE/DIR of the frozen encoder; its tokenizer is "
            "loaded from the same place. Hub ids come from the local Hugging Face cache only, unless downloads are "
            "allowed (omg --allow-download, OMG_ALLOW_DOWNLOAD=1); weights are read from safetensors files only."
        ),
    )
    max_length: int = Field(
        50, ge=1, description="Prompts are truncated to this many tokens (special tokens included)."
    )
    embed_dim: int = Field(
        _T5_BASE_WIDTH,
        ge=1,
        description="Width of the encoder's token embeddings (T5-Base: 768); checked against the encoder on load.",
    )

    null_prompt: str | None = Field(
        None,
        description=(
            "What a dropped text (training dropout, the guidance null branch) feeds. None: no token at all "
            "(omg). '': the encoding of the empty prompt, one end-of-sequence token (the official release's "
            "null branch; imported official checkpoints use it)."
        ),
    )

    @field_validator("encoder")
    @classmethod
    def _encoder_is_not_blank(cls, value: str) -> str:
        if not value.strip():
            raise ValueError("encoder must name a Hugging Face hub id or a local directory, got a blank string")
        return value

    @classmethod
    def from_encoder(cls, encoder: str, **fields: Any) -> TextConfig:
        """A config for ``encoder`` whose ``embed_dim`` is read from the encoder's own config.json.

        Only the small config file is read (from the local directory or the hub
        cache; downloaded only when online), not the weights.
        """
        from omg_modalities.text.frozen import read_encoder_width

        return cls(encoder=encoder, embed_dim=read_encoder_width(encoder), **fields)
