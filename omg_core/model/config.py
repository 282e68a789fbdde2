"""Typed configuration of the MotionDiT backbone and its size presets."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from omg_core.errors import ConfigError

__all__ = ["PRESETS", "MotionDiTConfig"]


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
    qk_norm: bool = Field(False, description="RMSNorm on queries and keys per head, in both attentions.")
    dropout: float = Field(0.0, ge=0.0, lt=1.0, description="Attention-probability and residual dropout.")
    rope_base: float = Field(10000.0, gt=1.0, description="RoPE frequency base.")
    x0_residual: Literal["none", "last_history"] = Field(
        "none",
        description=(
            "'none' (paper): the output projection is x0_hat. 'last_history': x0_hat = last history "
            "frame + output, i.e. the network predicts the change from the anchor frame."
        ),
    )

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


# Size presets. B / L / XL are the paper's table (width / depth / heads); tiny and
# S are ours: tiny for tests, S (≈6.5M parameters) for real time on a laptop CPU.
# Every preset keeps a head dim of 64 except tiny (16), which only has to be fast.
PRESETS: dict[str, dict[str, Any]] = {
    "tiny": {"hidden_dim": 64, "num_layers": 2, "num_heads": 4, "timestep_embed_dim": 32},
    "S": {"hidden_dim": 256, "num_layers": 6, "num_heads": 4, "timestep_embed_dim": 128},
    "B": {"hidden_dim": 512, "num_layers": 10, "num_heads": 8, "timestep_embed_dim": 256},
    "L": {"hidden_dim": 1152, "num_layers": 14, "num_heads": 18, "timestep_embed_dim": 256},
    "XL": {"hidden_dim": 1536, "num_layers": 13, "num_heads": 24, "timestep_embed_dim": 256},
}
