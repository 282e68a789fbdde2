"""Typed configuration of the MotionDiT backbone and its size presets."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from omg_core.errors import ConfigError
from omg_core.model.layers import QKNorm

__all__ = ["PRESETS", "MotionDiTConfig", "official_backbone"]


class MotionDiTConfig(BaseModel):
    """Architecture of :class:`~omg_core.model.dit.MotionDiT`.

    Everything the weights' shapes depend on is here, so a checkpoint's
    ``config.json`` fully determines the module it loads into.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    hidden_dim: int = Field(gt=0, description="Transformer width D.")
    num_layers: int = Field(gt=0, description="Number of DiT blocks.")
    num_heads: int = Field(gt=0, description="Attention heads; hidden_dim / num_heads must be even (RoPE).")
    mlp_ratio: float = Field(4.0, gt=0, description="MLP hidden width as a multiple of hidden_dim.")
    feature_dim: int = Field(125, gt=0, description="Per-frame motion feature size (125-D G1 features).")
    horizon: int = Field(60, gt=0, description="Future frames H the model is trained to generate.")
    history_len: int = Field(10, gt=0, description="History frames L encoded as context tokens.")
    timestep_embed_dim: int = Field(
        256, gt=0, description="Width of the sinusoidal timestep embedding concatenated to x_t (even)."
    )
    qk_norm: QKNorm = Field(
        "none",
        description=(
            "Per-head query/key norm in both attentions: 'none', 'rms' (learned RMSNorm before RoPE) or 'l2' "
            "(the official release's q/|q|·sqrt(head_dim) after RoPE). Older configs' true/false mean rms/none."
        ),
    )
    cross_qk_norm: QKNorm | None = Field(
        None, description="The cross-attention's QK norm when it differs from qk_norm (None: the same)."
    )
    dropout: float = Field(0.0, ge=0.0, lt=1.0, description="Attention-probability and residual dropout.")
    rope_base: float = Field(10000.0, gt=1.0, description="RoPE frequency base.")
    timestep_embedding: Literal["sinusoidal", "sinusoidal_mlp"] = Field(
        "sinusoidal",
        description=(
            "'sinusoidal': [cos, sin] of t concatenated to x_t. 'sinusoidal_mlp' (official): the release's "
            "[sin, cos] of t through Linear-SiLU-Linear (width timestep_embed_dim), then concatenated."
        ),
    )
    history_encoder: Literal["mlp", "projector"] = Field(
        "mlp",
        description=(
            "History frames -> context tokens. 'mlp': Linear-GELU-Linear plus learned positions. 'projector' "
            "(official): LayerNorm-Linear-SiLU-Linear, then LayerNorm-Linear, no positions."
        ),
    )
    block_order: Literal["self_cross", "cross_self"] = Field(
        "self_cross",
        description="Sublayer order in a block: self-attention then cross-attention, or (official) the reverse.",
    )
    film_injection: Literal["block_input", "pre_mlp_tanh"] = Field(
        "block_input",
        description=(
            "Where the summed FiLM of the frame modalities acts: 'block_input': h·(1+scale)+shift at each "
            "block's start. 'pre_mlp_tanh' (official): on the MLP's normalized input, as x·(1+tanh(scale))+shift."
        ),
    )
    x0_residual: Literal["none", "last_history"] = Field(
        "none",
        description=(
            "'none' (paper): the output projection is x0_hat. 'last_history': x0_hat = last history "
            "frame + output, i.e. the network predicts the change from the anchor frame."
        ),
    )

    @field_validator("qk_norm", mode="before")
    @classmethod
    def _legacy_qk_norm(cls, value: Any) -> Any:
        # Configs written before the official architecture stored a bool (True = RMSNorm).
        if isinstance(value, bool):
            return "rms" if value else "none"
        return value

    @model_validator(mode="after")
    def _check_dims(self) -> MotionDiTConfig:
        if self.hidden_dim % self.num_heads != 0:
            raise ValueError(
                f"hidden_dim ({self.hidden_dim}) must be divisible by num_heads ({self.num_heads})"
            )
        head_dim = self.hidden_dim // self.num_heads
        if head_dim % 2 != 0:
            raise ValueError(f"head dim hidden_dim/num_heads = {head_dim} must be even for RoPE")
        if self.timestep_embed_dim % 2 != 0:
            raise ValueError(f"timestep_embed_dim ({self.timestep_embed_dim}) must be even (cos/sin halves)")
        return self

    @property
    def cross_attention_qk_norm(self) -> QKNorm:
        return self.qk_norm if self.cross_qk_norm is None else self.cross_qk_norm

    @property
    def head_dim(self) -> int:
        return self.hidden_dim // self.num_heads

    @property
    def mlp_hidden_dim(self) -> int:
        return round(self.hidden_dim * self.mlp_ratio)

    @classmethod
    def from_preset(cls, name: str, **overrides: Any) -> MotionDiTConfig:
        """The preset ``name`` (see :data:`PRESETS`) with ``overrides`` applied.

        Raises :class:`~omg_core.errors.ConfigError` for an unknown preset or an
        invalid override.
        """
        if name not in PRESETS:
            raise ConfigError(f"unknown MotionDiT preset {name!r}; expected one of {sorted(PRESETS)}")
        fields = {**PRESETS[name], **overrides}
        try:
            return cls(**fields)
        except ValidationError as error:
            raise ConfigError(f"invalid MotionDiT config for preset {name!r}: {error}") from error


def official_backbone(hidden_dim: int, num_layers: int, num_heads: int, **overrides: Any) -> dict[str, Any]:
    """The fields of the official release's ``MotionTransformerDenoiser`` at this size (our names).

    Time embedding width = hidden_dim through an MLP, cross-attention before self-attention, the
    parameter-free QK norm in both, per-layer FiLM before the MLP with tanh on its scale, the history
    projector, dropout 0.1 (training only), RoPE base 1e4, plain x0 output.
    """
    return {
        "hidden_dim": hidden_dim,
        "num_layers": num_layers,
        "num_heads": num_heads,
        "mlp_ratio": 4.0,
        "timestep_embed_dim": hidden_dim,
        "timestep_embedding": "sinusoidal_mlp",
        "history_encoder": "projector",
        "block_order": "cross_self",
        "qk_norm": "l2",
        "film_injection": "pre_mlp_tanh",
        "dropout": 0.1,
        "rope_base": 10000.0,
        "x0_residual": "none",
        **overrides,
    }


# Size presets. B / L / XL are the paper's table (width / depth / heads); tiny and
# S are ours: tiny for tests, S (≈6.5M parameters) for real time on a laptop CPU.
# Every preset keeps a head dim of 64 except tiny (16), which only has to be fast.
# official-* are the released checkpoints' denoisers (configs/generation/denoiser/transformer_*.yaml).
PRESETS: dict[str, dict[str, Any]] = {
    "tiny": {"hidden_dim": 64, "num_layers": 2, "num_heads": 4, "timestep_embed_dim": 32},
    "S": {"hidden_dim": 256, "num_layers": 6, "num_heads": 4, "timestep_embed_dim": 128},
    "B": {"hidden_dim": 512, "num_layers": 10, "num_heads": 8, "timestep_embed_dim": 256},
    "L": {"hidden_dim": 1152, "num_layers": 14, "num_heads": 18, "timestep_embed_dim": 256},
    "XL": {"hidden_dim": 1536, "num_layers": 13, "num_heads": 24, "timestep_embed_dim": 256},
    "official-50m": official_backbone(512, 10, 8),
    "official-100m": official_backbone(768, 10, 12),
    "official-300m": official_backbone(1152, 14, 18),
    "official-500m": official_backbone(1536, 13, 24),
    "official-1b": official_backbone(1792, 19, 28),
}
