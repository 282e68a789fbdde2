"""MotionDiT: the modality-agnostic denoising backbone (x0-prediction over 125-D G1 features).

Data flow for one call (B samples, H future frames, L history frames, D hidden)::

    x_t [B,H,F] ++ sinusoidal(t) [B,H,E]  --input_proj-->  h [B,H,D]
    history [B,L,F] --2-layer MLP--> + learned positions [L,D] --> history tokens
    context = history tokens ++ every ContextTokens (cross-attention keys/values)
    per block:  FiLM(h)  ->  h += SelfAttn_RoPE(AdaLN(norm(h)))·(1+gate)
                         ->  h += CrossAttn(norm(h), context)
                         ->  h += MLP(AdaLN(norm(h)))·(1+gate)
    x0_hat = output_proj(final_norm(h))            [+ last history frame if x0_residual]

The context side depends only on the history and the conditions, not on x_t or t,
so it is computed once by :meth:`MotionDiT.encode_context` and reused by every
denoising step through :meth:`MotionDiT.denoise`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from omg_core.model.conditioning import ContextTokens, FrameModulation, ModelInputError
from omg_core.model.config import MotionDiTConfig
from omg_core.model.layers import (
    MLP,
    CrossAttention,
    RotaryEmbedding,
    SelfAttention,
    sinusoidal_timestep_embedding,
    weight_decay_groups,
)

__all__ = ["ContextCache", "MotionDiT", "MotionDiTBlock"]


def _shape(tensor: Tensor) -> str:
    return "[" + ",".join(str(size) for size in tensor.shape) + "]"


def _is_tracing() -> bool:
    """True while being traced/compiled/exported, where data-dependent checks must not run."""
    compiling = getattr(getattr(torch, "compiler", None), "is_compiling", None)
    return bool(
        torch.jit.is_tracing()
        or (compiling is not None and compiling())
        or torch.onnx.is_in_onnx_export()
    )


@dataclass
class ContextCache:
    """Everything the denoising steps need from the history and the context conditions.

    tokens: [B,N,D] history tokens first (N starts with L), then each ContextTokens' tokens.
    mask:   [B,N] bool, True = attended.
    bias:   [B,1,1,N] float attention bias: 0 for valid tokens, -inf for masked ones,
            plus log(gate) for gated tokens (gate 0 -> -inf: excluded exactly).
    kv:     per layer, the cross-attention (key, value), each [B,heads,N,head_dim].
    last_history_frame: [B,1,F], the anchor frame used by ``x0_residual="last_history"``.
    """

    tokens: Tensor
    mask: Tensor
    bias: Tensor
    kv: tuple[tuple[Tensor, Tensor], ...]
    last_history_frame: Tensor

    @property
    def batch_size(self) -> int:
        return self.tokens.shape[0]

    @property
    def num_tokens(self) -> int:
        return self.tokens.shape[1]


class MotionDiTBlock(nn.Module):
    """Pre-norm block: RoPE self-attention -> cross-attention -> GELU MLP, each residual."""

    def __init__(self, config: MotionDiTConfig) -> None:
        super().__init__()
        dim = config.hidden_dim
        self.norm_self = nn.LayerNorm(dim)
        self.self_attn = SelfAttention(dim, config.num_heads, qk_norm=config.qk_norm, dropout=config.dropout)
        self.norm_cross = nn.LayerNorm(dim)
        self.cross_attn = CrossAttention(dim, config.num_heads, qk_norm=config.qk_norm, dropout=config.dropout)
        self.norm_mlp = nn.LayerNorm(dim)
        self.mlp = MLP(dim, config.mlp_hidden_dim)
        self.residual_dropout = nn.Dropout(config.dropout)

    def forward(
        self,
        h: Tensor,
        rope_cos: Tensor,
        rope_sin: Tensor,
        key: Tensor,
        value: Tensor,
        bias: Tensor,
        film: Tensor | None = None,
        adaln: Tensor | None = None,
    ) -> Tensor:
        """h [B,H,D]; film [B,H,2D] (scale, shift) and adaln [B,H,6D], already masked and summed."""
        if film is not None:
            film_scale, film_shift = film.chunk(2, dim=-1)
            h = h * (1 + film_scale) + film_shift

        x = self.norm_self(h)
        if adaln is not None:
            shift_attn, scale_attn, gate_attn, shift_mlp, scale_mlp, gate_mlp = adaln.chunk(6, dim=-1)
            x = x * (1 + scale_attn) + shift_attn
        attn_out = self.self_attn(x, rope_cos, rope_sin)
        if adaln is not None:
            attn_out = attn_out * (1 + gate_attn)
        h = h + self.residual_dropout(attn_out)

        h = h + self.residual_dropout(self.cross_attn(self.norm_cross(h), key, value, bias))

        x = self.norm_mlp(h)
        if adaln is not None:
            x = x * (1 + scale_mlp) + shift_mlp
        mlp_out = self.mlp(x)
        if adaln is not None:
            mlp_out = mlp_out * (1 + gate_mlp)
        return h + self.residual_dropout(mlp_out)


class MotionDiT(nn.Module):
    """Diffusion transformer mapping (x_t, t, history, conditions) to x0_hat [B,H,F].

    Conditions arrive only through the two interfaces of :mod:`omg_core.model.conditioning`:
    :class:`ContextTokens` (cross-attention) and :class:`FrameModulation` (per-layer FiLM /
    AdaLN). The backbone knows nothing about any particular modality.
    """

    def __init__(self, config: MotionDiTConfig) -> None:
        super().__init__()
        if not isinstance(config, MotionDiTConfig):
            raise TypeError(f"MotionDiT expects a MotionDiTConfig, got {type(config).__name__}")
        self.config = config
        dim, features = config.hidden_dim, config.feature_dim
        self.input_proj = nn.Linear(features + config.timestep_embed_dim, dim)
        self.history_mlp = MLP(features, dim, dim)
        # Cross-attention is permutation-invariant over tokens, so history order comes from here.
        self.history_pos = nn.Parameter(torch.zeros(config.history_len, dim))
        self.rope = RotaryEmbedding(config.head_dim, base=config.rope_base)
        self.blocks = nn.ModuleList(MotionDiTBlock(config) for _ in range(config.num_layers))
        self.final_norm = nn.LayerNorm(dim)
        self.output_proj = nn.Linear(dim, features)
        self.reset_parameters()

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_preset(cls, name: str, **overrides: Any) -> MotionDiT:
        """A freshly initialized model of preset ``name`` (tiny, S, B, L, XL) with config overrides."""
        return cls(MotionDiTConfig.from_preset(name, **overrides))

    def reset_parameters(self) -> None:
        """Xavier-uniform matrices, zero biases, unit norms, N(0, 0.02) learned positions.

        The output projection is small (N(0, 0.02): x0_hat starts with std ≈ 0.02·√D, e.g.
        0.3 for S, 0.45 for B, against unit-variance targets) but deliberately *not* zero.
        With x0 prediction in normalized feature space a small output already is a sensible
        first guess (near the data mean; with ``x0_residual``, near the last history frame),
        so zeroing buys nothing — while a zero output matrix would block the gradient to
        every other parameter on the first step. Zero-init is reserved for the adapters, whose job is
        to leave a trained backbone unchanged.
        """
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
            elif isinstance(module, nn.LayerNorm):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)
        for block in self.blocks:
            for attention in (block.self_attn, block.cross_attn):
                for norm in (attention.q_norm, attention.k_norm):
                    if norm is not None:
                        nn.init.ones_(norm.weight)
        nn.init.trunc_normal_(self.history_pos, std=0.02, a=-0.04, b=0.04)
        nn.init.trunc_normal_(self.output_proj.weight, std=0.02, a=-0.04, b=0.04)
        nn.init.zeros_(self.output_proj.bias)

    # ------------------------------------------------------------------ parameters

    def num_parameters(self, trainable_only: bool = False) -> int:
        """Number of scalar parameters (only those with requires_grad if ``trainable_only``)."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)

    def freeze_backbone(self) -> int:
        """Set requires_grad=False on every MotionDiT parameter; returns how many scalars that is.

        Adapters and context projectors are separate modules owned by the plugins, so they
        stay trainable. No parameter is selected by name.
        """
        frozen = 0
        for param in self.parameters():
            param.requires_grad_(False)
            frozen += param.numel()
        return frozen

    def optimizer_groups(self, weight_decay: float) -> list[dict]:
        """AdamW groups over trainable parameters: decay on Linear weights, none on norms/biases/positions."""
        return weight_decay_groups([self], weight_decay)

    # ------------------------------------------------------------------ forward

    def encode_context(self, history: Tensor, context: Sequence[ContextTokens] = ()) -> ContextCache:
        """History [B,L,F] (normalized features) and context conditions -> :class:`ContextCache`.

        The history is always valid (it is the anchor every window is canonicalized to), so
        each query row has at least L attended tokens and the softmax is always defined.
        """
        cfg = self.config
        if history.dim() != 3 or tuple(history.shape[1:]) != (cfg.history_len, cfg.feature_dim):
            raise ModelInputError(
                f"history: expected [B,{cfg.history_len},{cfg.feature_dim}] (normalized feature frames), "
                f"got {_shape(history)}"
            )
        batch = history.shape[0]
        history_tokens = self.history_mlp(history) + self.history_pos.to(history.dtype)  # [B,L,D]
        dtype, device = history_tokens.dtype, history_tokens.device

        token_parts = [history_tokens]
        mask_parts = [torch.ones(batch, cfg.history_len, dtype=torch.bool, device=device)]
        bias_parts = [torch.zeros(batch, cfg.history_len, dtype=dtype, device=device)]
        for index, item in enumerate(context):
            if not isinstance(item, ContextTokens):
                raise ModelInputError(f"context[{index}]: expected ContextTokens, got {type(item).__name__}")
            if item.tokens.shape[0] != batch or item.tokens.shape[2] != cfg.hidden_dim:
                raise ModelInputError(
                    f"context[{index}].tokens: expected [{batch},N,{cfg.hidden_dim}] (batch of the history, "
                    f"hidden_dim of the model), got {_shape(item.tokens)}"
                )
            if item.gate is None:
                token_bias = torch.zeros((), dtype=dtype, device=device)
            else:
                gate = item.gate.to(dtype=dtype, device=device)
                if not _is_tracing() and not bool(torch.isfinite(gate) & (gate >= 0)):
                    raise ModelInputError(f"context[{index}].gate: expected a finite value >= 0, got {gate.item()}")
                token_bias = torch.log(gate)  # gate 0 -> -inf: these tokens get exactly zero weight
            mask = item.mask.to(device)
            token_parts.append(item.tokens.to(dtype=dtype, device=device))
            mask_parts.append(mask)
            bias_parts.append(torch.where(mask, token_bias, float("-inf")))  # [B,N_i]

        tokens = torch.cat(token_parts, dim=1)  # [B,N,D]
        bias = torch.cat(bias_parts, dim=1)[:, None, None, :]  # [B,N] -> [B,1,1,N] (broadcast heads, queries)
        kv = tuple(block.cross_attn.project_kv(tokens) for block in self.blocks)
        return ContextCache(
            tokens=tokens,
            mask=torch.cat(mask_parts, dim=1),
            bias=bias,
            kv=kv,
            last_history_frame=history[:, -1:, :],
        )

    def denoise(
        self,
        x_t: Tensor,
        t: Tensor,
        cache: ContextCache,
        modulations: Sequence[FrameModulation] = (),
    ) -> Tensor:
        """One denoiser evaluation: x_t [B,H,F], t [B] (or a scalar) -> x0_hat [B,H,F]."""
        cfg = self.config
        if x_t.dim() != 3 or x_t.shape[2] != cfg.feature_dim or x_t.shape[1] < 1:
            raise ModelInputError(f"x_t: expected [B,H,{cfg.feature_dim}], got {_shape(x_t)}")
        batch, frames, _ = x_t.shape
        if batch != cache.batch_size:
            raise ModelInputError(
                f"x_t: batch {batch} does not match the context cache's batch {cache.batch_size}"
            )
        if len(cache.kv) != cfg.num_layers:
            raise ModelInputError(
                f"cache: has keys/values for {len(cache.kv)} layers, the model has {cfg.num_layers} "
                "(was it made by another model's encode_context?)"
            )
        if t.dim() == 0:
            t = t.expand(batch)  # [] -> [B]
        if t.dim() != 1 or t.shape[0] != batch:
            raise ModelInputError(f"t: expected [B] = [{batch}] or a scalar, got {_shape(t)}")

        # Embed t in at least fp32: in bf16, steps 512..999 would collapse onto multiples of 4.
        t_dtype = torch.float64 if x_t.dtype == torch.float64 else torch.float32
        t_embed = sinusoidal_timestep_embedding(t.to(x_t.device, t_dtype), cfg.timestep_embed_dim).to(x_t.dtype)  # [B,E]
        t_embed = t_embed[:, None, :].expand(batch, frames, cfg.timestep_embed_dim)  # [B,E] -> [B,H,E]
        h = self.input_proj(torch.cat((x_t, t_embed), dim=-1))  # [B,H,F+E] -> [B,H,D]

        film, adaln = self._combine_modulations(modulations, batch, frames, h.dtype)
        rope_cos, rope_sin = self.rope.cos_sin(frames, device=h.device, dtype=h.dtype)  # [H,hd] each
        for layer, block in enumerate(self.blocks):
            key, value = cache.kv[layer]
            h = block(
                h,
                rope_cos,
                rope_sin,
                key,
                value,
                cache.bias,
                film=None if film is None else film[:, layer],
                adaln=None if adaln is None else adaln[:, layer],
            )
        x0_hat = self.output_proj(self.final_norm(h))  # [B,H,F]
        if cfg.x0_residual == "last_history":
            x0_hat = x0_hat + cache.last_history_frame.to(x0_hat.dtype)  # [B,1,F] broadcast over H
        return x0_hat

    def forward(
        self,
        x_t: Tensor,
        t: Tensor,
        history: Tensor,
        context: Sequence[ContextTokens] = (),
        modulations: Sequence[FrameModulation] = (),
    ) -> Tensor:
        """x0_hat [B,H,F] = denoise(x_t, t, encode_context(history, context), modulations)."""
        return self.denoise(x_t, t, self.encode_context(history, context), modulations)

    def _combine_modulations(
        self, modulations: Sequence[FrameModulation], batch: int, frames: int, dtype: torch.dtype
    ) -> tuple[Tensor | None, Tensor | None]:
        """Sum the masked params per kind: film [B,layers,H,2D] and adaln [B,layers,H,6D] (or None)."""
        cfg = self.config
        summed: dict[str, Tensor] = {}
        for index, modulation in enumerate(modulations):
            if not isinstance(modulation, FrameModulation):
                raise ModelInputError(
                    f"modulations[{index}]: expected FrameModulation, got {type(modulation).__name__}"
                )
            expected = (batch, cfg.num_layers, frames, modulation.num_chunks * cfg.hidden_dim)
            if tuple(modulation.params.shape) != expected:
                raise ModelInputError(
                    f"modulations[{index}].params ({modulation.kind}): expected "
                    f"[{','.join(map(str, expected))}] = [B,layers,H,{modulation.num_chunks}*D], "
                    f"got {_shape(modulation.params)}"
                )
            frame_mask = modulation.mask.to(modulation.params.device)[:, None, :, None]  # [B,H] -> [B,1,H,1]
            # where(), not multiply: masked frames become exact zeros even if their params are inf/NaN.
            params = torch.where(frame_mask, modulation.params.to(dtype), 0.0)
            previous = summed.get(modulation.kind)
            summed[modulation.kind] = params if previous is None else previous + params
        return summed.get("film"), summed.get("adaln")
