"""MotionDiT: the modality-agnostic denoising backbone (x0-prediction over 125-D G1 features).

Data flow for one call (B samples, H future frames, L history frames, D hidden)::

    x_t [B,H,F] ++ time_embedding(t) [B,H,E]  --input_proj-->  h [B,H,D]          (embed_input)
    history [B,L,F] --history encoder--> history tokens [B,L,D]                      (encode_context)
    context = history tokens ++ every ungated ContextTokens (cross-attention keys/values)
    gated   = every gated ContextTokens (their own cross-attention, values scaled by their gate)
    per block (block_order "self_cross"; "cross_self" swaps the two attentions):     (run_blocks)
        [FiLM(h)]  ->  h += SelfAttn_RoPE(AdaLN(norm(h)))·(1+gate)
                   ->  h += CrossAttn(norm(h), context) [+ gate·CrossAttn(norm(h), gated), one out_proj]
                   ->  h += MLP([FiLM_tanh] AdaLN(norm(h)))·(1+gate)
    x0_hat = output_proj(final_norm(h))            [+ last history frame if x0_residual]   (output_head)

The options of :class:`~omg_core.model.config.MotionDiTConfig` select between our
original backbone and the official OMG release's denoiser (``official-*`` presets);
there is one forward path for both and for every runtime backend: the eager call
(:meth:`MotionDiT.denoise`), the accelerated sampler, the compiled block stack and
the ONNX export all run :meth:`embed_input`, :meth:`run_blocks` and
:meth:`output_head` on a :class:`StepContext`.

The context side depends only on the history and the conditions, not on x_t or t,
so it is computed once by :meth:`MotionDiT.encode_context` (and
:meth:`MotionDiT.step_context`) and reused by every denoising step.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import torch
from torch import Tensor, nn

from omg_core.conditioning import ContextTokens, FrameModulation, ModelInputError
from omg_core.model.config import MotionDiTConfig
from omg_core.model.layers import (
    MLP,
    CrossAttention,
    RotaryEmbedding,
    SelfAttention,
    official_timestep_embedding,
    sinusoidal_timestep_embedding,
    weight_decay_groups,
)

__all__ = ["BlockCache", "BlocksFn", "ContextCache", "MotionDiT", "MotionDiTBlock", "StepContext", "combine_modulations"]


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

    tokens: [B,N,D] history tokens first (N starts with L), then each ungated ContextTokens' tokens.
    mask:   [B,N] bool, True = attended (a row without any valid token attends to its first one).
    bias:   [B,1,1,N] float attention bias: 0 for valid tokens, -inf for masked ones.
    kv:     per layer, the cross-attention (key, value), each [B,heads,N,head_dim].
    last_history_frame: [B,1,F], the anchor frame used by ``x0_residual="last_history"``.
    gated_kv: per layer, (key, gate-scaled value) [B,heads,Ng,head_dim] of the gated tokens, or None.
    gated_bias: [B,1,1,Ng] their attention bias (a row without a valid gated token attends to one
            zero-valued token: exactly no contribution), or None.
    """

    tokens: Tensor
    mask: Tensor
    bias: Tensor
    kv: tuple[tuple[Tensor, Tensor], ...]
    last_history_frame: Tensor
    gated_kv: tuple[tuple[Tensor, Tensor], ...] | None = None
    gated_bias: Tensor | None = None

    @property
    def batch_size(self) -> int:
        return self.tokens.shape[0]

    @property
    def num_tokens(self) -> int:
        return self.tokens.shape[1]


@dataclass
class StepContext:
    """Everything the denoising steps of one chunk share (built by :meth:`MotionDiT.step_context`).

    keys / values: per layer [B,heads,N,head_dim] cross-attention keys and values.
    bias:          [B,1,1,N] additive cross-attention bias (-inf on masked tokens).
    film:          [B,layers,H,2D] summed FiLM params of the frame modalities, or None.
    adaln:         [B,layers,H,6D] summed AdaLN params, or None.
    rope_cos/sin:  [H,head_dim] rotary tables of the H future frames.
    last_history_frame: [B,1,F] the anchor frame (used by ``x0_residual="last_history"``).
    frame_valid:   [B,H] bool, False on padded frames (they are neither attended nor kept), or None.
    gated_keys / gated_values: per layer [B,heads,Ng,head_dim] of the gated context (values scaled
                   by their gates), or None without gated modalities.
    gated_bias:    [B,1,1,Ng] their attention bias, or None.
    """

    keys: tuple[Tensor, ...]
    values: tuple[Tensor, ...]
    bias: Tensor
    film: Tensor | None
    adaln: Tensor | None
    rope_cos: Tensor
    rope_sin: Tensor
    last_history_frame: Tensor
    frame_valid: Tensor | None = None
    gated_keys: tuple[Tensor, ...] | None = None
    gated_values: tuple[Tensor, ...] | None = None
    gated_bias: Tensor | None = None

    @property
    def batch_size(self) -> int:
        return int(self.bias.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.rope_cos.shape[0])

    @property
    def dtype(self) -> torch.dtype:
        return self.keys[0].dtype

    def to(self, dtype: torch.dtype) -> StepContext:
        """A copy with every floating tensor cast to ``dtype`` (no copy when it already has it)."""

        def cast(tensor: Tensor | None) -> Tensor | None:
            return None if tensor is None else tensor.to(dtype)

        return StepContext(
            keys=tuple(key.to(dtype) for key in self.keys),
            values=tuple(value.to(dtype) for value in self.values),
            bias=self.bias.to(dtype),
            film=cast(self.film),
            adaln=cast(self.adaln),
            rope_cos=self.rope_cos.to(dtype),
            rope_sin=self.rope_sin.to(dtype),
            last_history_frame=self.last_history_frame.to(dtype),
            frame_valid=self.frame_valid,
            gated_keys=None if self.gated_keys is None else tuple(key.to(dtype) for key in self.gated_keys),
            gated_values=None if self.gated_values is None else tuple(value.to(dtype) for value in self.gated_values),
            gated_bias=cast(self.gated_bias),
        )

    def frame_tensors(self, dtype: torch.dtype) -> tuple[Tensor | None, Tensor | None]:
        """(self-attention bias [B,1,1,H]: -inf on padded key frames, keep [B,H,1]: 0 on padded frames) or Nones."""
        if self.frame_valid is None:
            return None, None
        valid = self.frame_valid
        self_bias = torch.zeros(valid.shape, dtype=dtype, device=valid.device).masked_fill(~valid, float("-inf"))
        return self_bias[:, None, None, :], valid[..., None].to(dtype)  # [B,H] -> [B,1,1,H], [B,H,1]


def combine_modulations(
    modulations: Sequence[FrameModulation], batch: int, frames: int, num_layers: int, hidden_dim: int
) -> tuple[Tensor | None, Tensor | None]:
    """Masked sum per kind: film [B,layers,H,2D] and adaln [B,layers,H,6D] (None where no modality has that kind).

    Masked frames become exact zeros (``where``, not a multiply: even inf/NaN params vanish), and the
    params of several modalities add up.
    """
    summed: dict[str, Tensor] = {}
    for index, modulation in enumerate(modulations):
        if not isinstance(modulation, FrameModulation):
            raise ModelInputError(f"modulations[{index}]: expected FrameModulation, got {type(modulation).__name__}")
        expected = (batch, num_layers, frames, modulation.num_chunks * hidden_dim)
        if tuple(modulation.params.shape) != expected:
            raise ModelInputError(
                f"modulations[{index}].params ({modulation.kind}): expected "
                f"[{','.join(map(str, expected))}] = [B,layers,H,{modulation.num_chunks}*D], "
                f"got {_shape(modulation.params)}"
            )
        frame_mask = modulation.mask.to(modulation.params.device)[:, None, :, None]  # [B,H] -> [B,1,H,1]
        params = torch.where(frame_mask, modulation.params, 0.0)
        previous = summed.get(modulation.kind)
        summed[modulation.kind] = params if previous is None else previous + params
    return summed.get("film"), summed.get("adaln")


class MotionDiTBlock(nn.Module):
    """Pre-norm block: RoPE self-attention and cross-attention (in ``block_order``), then a GELU MLP, each residual."""

    def __init__(self, config: MotionDiTConfig) -> None:
        super().__init__()
        dim = config.hidden_dim
        self.cross_first = config.block_order == "cross_self"
        self.film_before_mlp = config.film_injection == "pre_mlp_tanh"
        self.norm_self = nn.LayerNorm(dim)
        self.self_attn = SelfAttention(dim, config.num_heads, qk_norm=config.qk_norm, dropout=config.dropout)
        self.norm_cross = nn.LayerNorm(dim)
        self.cross_attn = CrossAttention(
            dim, config.num_heads, qk_norm=config.cross_attention_qk_norm, dropout=config.dropout
        )
        self.norm_mlp = nn.LayerNorm(dim)
        self.mlp = MLP(dim, config.mlp_hidden_dim, dropout=config.dropout)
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
        self_bias: Tensor | None = None,
        frame_keep: Tensor | None = None,
        gated_key: Tensor | None = None,
        gated_value: Tensor | None = None,
        gated_bias: Tensor | None = None,
    ) -> Tensor:
        """h [B,H,D]; film [B,H,2D] (scale, shift) and adaln [B,H,6D], already masked and summed.

        self_bias [B,1,1,H] masks padded key frames of the self-attention; frame_keep [B,H,1] zeroes
        padded frames at the block's end (both None without padding). gated_key / gated_value
        [B,heads,Ng,hd] and gated_bias [B,1,1,Ng]: the gated context's own cross-attention (or None).
        """
        gated = (gated_key, gated_value, gated_bias)
        if film is not None and not self.film_before_mlp:
            film_scale, film_shift = film.chunk(2, dim=-1)
            h = h * (1 + film_scale) + film_shift
        if adaln is not None:
            shift_attn, scale_attn, gate_attn, shift_mlp, scale_mlp, gate_mlp = adaln.chunk(6, dim=-1)

        if self.cross_first:
            h = h + self.residual_dropout(self.cross_attn(self.norm_cross(h), key, value, bias, *gated))
        x = self.norm_self(h)
        if adaln is not None:
            x = x * (1 + scale_attn) + shift_attn
        attn_out = self.self_attn(x, rope_cos, rope_sin, self_bias)
        if adaln is not None:
            attn_out = attn_out * (1 + gate_attn)
        h = h + self.residual_dropout(attn_out)
        if not self.cross_first:
            h = h + self.residual_dropout(self.cross_attn(self.norm_cross(h), key, value, bias, *gated))

        x = self.norm_mlp(h)
        if adaln is not None:
            x = x * (1 + scale_mlp) + shift_mlp
        if film is not None and self.film_before_mlp:
            film_scale, film_shift = film.chunk(2, dim=-1)
            x = x * (1 + torch.tanh(film_scale)) + film_shift
        mlp_out = self.mlp(x)
        if adaln is not None:
            mlp_out = mlp_out * (1 + gate_mlp)
        h = h + self.residual_dropout(mlp_out)
        if frame_keep is not None:
            h = h * frame_keep
        return h


# blocks(h, rope_cos, rope_sin, keys, values, bias, film, adaln, self_bias, frame_keep,
#        gated_keys, gated_values, gated_bias) -> h after every block
BlocksFn = Callable[..., Tensor]


class BlockCache(Protocol):
    """What :meth:`MotionDiT.denoise_step` asks a step cache (e.g. the runtime's DiT timestep cache)."""

    def should_compute(self, signal: Tensor) -> bool:
        """Run the block stack at this step, given its input ``signal`` [B,H,D]?"""

    def reuse(self, block_input: Tensor) -> Tensor:
        """The block stack's output at a skipped step."""

    def store(self, block_input: Tensor, block_output: Tensor) -> None:
        """Remember a computed step."""


class MotionDiT(nn.Module):
    """Diffusion transformer mapping (x_t, t, history, conditions) to x0_hat [B,H,F].

    Conditions arrive only through the two interfaces of :mod:`omg_core.conditioning`:
    :class:`ContextTokens` (cross-attention) and :class:`FrameModulation` (per-layer FiLM /
    AdaLN). The backbone knows nothing about any particular modality.
    """

    def __init__(self, config: MotionDiTConfig) -> None:
        super().__init__()
        if not isinstance(config, MotionDiTConfig):
            raise TypeError(f"MotionDiT expects a MotionDiTConfig, got {type(config).__name__}")
        self.config = config
        dim, features, time_dim = config.hidden_dim, config.feature_dim, config.timestep_embed_dim
        self.time_mlp = (
            nn.Sequential(nn.Linear(time_dim, time_dim), nn.SiLU(), nn.Linear(time_dim, time_dim))
            if config.timestep_embedding == "sinusoidal_mlp"
            else None
        )
        self.input_proj = nn.Linear(features + time_dim, dim)
        self.history_pos: nn.Parameter | None
        if config.history_encoder == "projector":
            self.history_mlp: nn.Module = nn.Sequential(
                nn.LayerNorm(features),
                nn.Linear(features, dim),
                nn.SiLU(),
                nn.Linear(dim, dim),
                nn.LayerNorm(dim),
                nn.Linear(dim, dim),
            )
            self.history_pos = None
        else:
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
        """A freshly initialized model of preset ``name`` (tiny, S, B, L, XL, official-*) with config overrides."""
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
        if self.history_pos is not None:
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

    # ------------------------------------------------------------------ context (once per chunk)

    def encode_context(
        self, history: Tensor | None, context: Sequence[ContextTokens] = (), *, batch_size: int | None = None
    ) -> ContextCache:
        """History [B,L,F] (normalized features) and context conditions -> :class:`ContextCache`.

        The history is normally always there (it is the anchor every window is canonicalized to), so
        each query row has at least L attended tokens. Without history (``None``, as the official
        denoiser allows) a row whose tokens are all masked attends to its first token, and no token at
        all becomes one zero token (``batch_size`` then gives B): the softmax is always defined.
        """
        cfg = self.config
        token_parts: list[Tensor] = []
        mask_parts: list[Tensor] = []
        bias_parts: list[Tensor] = []
        if history is not None:
            if history.dim() != 3 or tuple(history.shape[1:]) != (cfg.history_len, cfg.feature_dim):
                raise ModelInputError(
                    f"history: expected [B,{cfg.history_len},{cfg.feature_dim}] (normalized feature frames), "
                    f"got {_shape(history)}"
                )
            history_tokens = self.history_mlp(history)  # [B,L,D]
            if self.history_pos is not None:
                history_tokens = history_tokens + self.history_pos.to(history.dtype)
            token_parts.append(history_tokens)
            mask_parts.append(torch.ones(history.shape[0], cfg.history_len, dtype=torch.bool, device=history.device))
            bias_parts.append(torch.zeros(history.shape[0], cfg.history_len, dtype=history_tokens.dtype, device=history.device))
        param = self.output_proj.weight
        if history is not None:
            batch = history.shape[0]
        elif context:
            batch = context[0].tokens.shape[0]
        elif batch_size is not None:
            batch = int(batch_size)
        else:
            raise ModelInputError("encode_context: without history or context tokens, give batch_size")
        dtype = token_parts[0].dtype if token_parts else param.dtype
        device = token_parts[0].device if token_parts else param.device
        gated: list[tuple[int, ContextTokens]] = []
        for index, item in enumerate(context):
            if not isinstance(item, ContextTokens):
                raise ModelInputError(f"context[{index}]: expected ContextTokens, got {type(item).__name__}")
            if item.tokens.shape[0] != batch or item.tokens.shape[2] != cfg.hidden_dim:
                raise ModelInputError(
                    f"context[{index}].tokens: expected [{batch},N,{cfg.hidden_dim}] (batch of the history, "
                    f"hidden_dim of the model), got {_shape(item.tokens)}"
                )
            if item.gate is not None:
                gated.append((index, item))
                continue
            mask = item.mask.to(device)
            token_parts.append(item.tokens.to(dtype=dtype, device=device))
            mask_parts.append(mask)
            bias_parts.append(torch.where(mask, 0.0, float("-inf")).to(dtype))  # [B,N_i]
        context = [item for item in context if item.gate is None]
        if history is None and not context:
            tokens = torch.zeros(batch, 1, cfg.hidden_dim, dtype=dtype, device=device)
            mask = torch.ones(batch, 1, dtype=torch.bool, device=device)
            bias = torch.zeros(batch, 1, dtype=dtype, device=device)
        else:
            tokens = torch.cat(token_parts, dim=1)  # [B,N,D]
            mask = torch.cat(mask_parts, dim=1)  # [B,N]
            bias = torch.cat(bias_parts, dim=1)  # [B,N]
            if history is None:
                # A row with no valid token attends to its first token (the official rule).
                lonely = ~mask.any(dim=1)  # [B]
                first = torch.zeros_like(mask)
                first[:, 0] = True
                force = lonely[:, None] & first
                mask = mask | force
                bias = torch.where(force, torch.zeros((), dtype=dtype, device=device), bias)
        kv = tuple(block.cross_attn.project_kv(tokens) for block in self.blocks)
        if history is not None:
            last = history[:, -1:, :]
        else:
            last = torch.zeros(batch, 1, cfg.feature_dim, dtype=dtype, device=device)
        gated_kv, gated_bias = self._gated_context(gated, batch, dtype, device)
        return ContextCache(
            tokens=tokens,
            mask=mask,
            bias=bias[:, None, None, :],
            kv=kv,
            last_history_frame=last,
            gated_kv=gated_kv,
            gated_bias=gated_bias,
        )

    def _gated_context(
        self, gated: Sequence[tuple[int, ContextTokens]], batch: int, dtype: torch.dtype, device: torch.device
    ) -> tuple[tuple[tuple[Tensor, Tensor], ...] | None, Tensor | None]:
        """Per layer (key, gate-scaled value) [B,h,Ng,hd] and the bias [B,1,1,Ng] of the gated tokens, or Nones.

        Masked tokens get bias -inf and value 0; a row without a valid gated token attends to its first
        token only, whose value is 0, so it receives exactly nothing from the gated attention.
        """
        if not gated:
            return None, None
        tokens, masks, scales = [], [], []
        for index, item in gated:
            gate = item.gate.to(dtype=dtype, device=device)
            if not _is_tracing() and not bool(torch.isfinite(gate)):
                raise ModelInputError(f"context[{index}].gate: expected a finite value, got {gate.item()}")
            mask = item.mask.to(device)
            tokens.append(torch.where(mask[..., None], item.tokens.to(dtype=dtype, device=device), 0.0))
            masks.append(mask)
            scales.append(torch.where(mask, gate, torch.zeros((), dtype=dtype, device=device)))  # [B,N_i]
        joined = torch.cat(tokens, dim=1)  # [B,Ng,D]
        mask = torch.cat(masks, dim=1)  # [B,Ng]
        scale = torch.cat(scales, dim=1)[:, None, :, None]  # [B,Ng] -> [B,1,Ng,1]
        lonely = ~mask.any(dim=1)  # [B]
        first = torch.zeros_like(mask)
        first[:, 0] = True
        attended = mask | (lonely[:, None] & first)
        bias = torch.where(attended, 0.0, float("-inf")).to(dtype)[:, None, None, :]  # [B,Ng] -> [B,1,1,Ng]
        kv = []
        for block in self.blocks:
            key, value = block.cross_attn.project_kv(joined)  # 2 x [B,h,Ng,hd]
            kv.append((key, value * scale))
        return tuple(kv), bias

    def step_context(
        self,
        cache: ContextCache,
        modulations: Sequence[FrameModulation] = (),
        *,
        frames: int | None = None,
        frame_valid: Tensor | None = None,
    ) -> StepContext:
        """The per-chunk :class:`StepContext` of ``frames`` future frames (default: the horizon).

        frame_valid: [B,frames] bool, False on padded frames (None: every frame is valid).
        """
        cfg = self.config
        frames = cfg.horizon if frames is None else int(frames)
        batch = cache.batch_size
        dtype = cache.tokens.dtype
        film, adaln = combine_modulations(modulations, batch, frames, cfg.num_layers, cfg.hidden_dim)
        if film is not None:
            film = film.to(dtype)
        if adaln is not None:
            adaln = adaln.to(dtype)
        if frame_valid is not None:
            if frame_valid.dtype != torch.bool or tuple(frame_valid.shape) != (batch, frames):
                raise ModelInputError(
                    f"frame_valid: expected a bool mask [{batch},{frames}] = [B,H], got {frame_valid.dtype} "
                    f"{_shape(frame_valid)}"
                )
            frame_valid = frame_valid.to(cache.tokens.device)
        rope_cos, rope_sin = self.rope.cos_sin(frames, device=cache.tokens.device, dtype=dtype)  # [H,hd] each
        return StepContext(
            keys=tuple(key for key, _ in cache.kv),
            values=tuple(value for _, value in cache.kv),
            bias=cache.bias,
            film=film,
            adaln=adaln,
            rope_cos=rope_cos,
            rope_sin=rope_sin,
            last_history_frame=cache.last_history_frame,
            frame_valid=frame_valid,
            gated_keys=None if cache.gated_kv is None else tuple(key for key, _ in cache.gated_kv),
            gated_values=None if cache.gated_kv is None else tuple(value for _, value in cache.gated_kv),
            gated_bias=cache.gated_bias,
        )

    # ------------------------------------------------------------------ the stages of one step

    def embed_input(self, x_t: Tensor, t: Tensor) -> Tensor:
        """The blocks' input h [B,H,D] = input_proj([x_t, time_embedding(t)]) for t [B], [B,H] or a scalar."""
        cfg = self.config
        batch, frames, _ = x_t.shape
        if t.dim() == 0:
            t = t.expand(batch)  # [] -> [B]
        if t.dim() == 1:
            t = t[:, None].expand(batch, frames)  # [B] -> [B,H]
        # Embed t in at least fp32: in bf16, steps 512..999 would collapse onto multiples of 4.
        t_dtype = torch.float64 if x_t.dtype == torch.float64 else torch.float32
        if self.time_mlp is None:
            t_embed = sinusoidal_timestep_embedding(t.to(x_t.device, t_dtype), cfg.timestep_embed_dim)  # [B,H,E]
        else:
            t_embed = official_timestep_embedding(t.to(x_t.device, t_dtype), cfg.timestep_embed_dim)  # [B,H,E]
            t_embed = self.time_mlp(t_embed.to(self.time_mlp[0].weight.dtype))
        return self.input_proj(torch.cat((x_t, t_embed.to(x_t.dtype)), dim=-1))  # [B,H,F+E] -> [B,H,D]

    def run_blocks(
        self,
        h: Tensor,
        rope_cos: Tensor,
        rope_sin: Tensor,
        keys: Sequence[Tensor],
        values: Sequence[Tensor],
        bias: Tensor,
        film: Tensor | None = None,
        adaln: Tensor | None = None,
        self_bias: Tensor | None = None,
        frame_keep: Tensor | None = None,
        gated_keys: Sequence[Tensor] | None = None,
        gated_values: Sequence[Tensor] | None = None,
        gated_bias: Tensor | None = None,
    ) -> Tensor:
        """The block stack on h [B,H,D] (what the DiT cache skips, ``compile`` compiles and ONNX exports)."""
        gated = gated_keys is not None and gated_values is not None and gated_bias is not None
        for layer, block in enumerate(self.blocks):
            h = block(
                h,
                rope_cos,
                rope_sin,
                keys[layer],
                values[layer],
                bias,
                None if film is None else film[:, layer],
                None if adaln is None else adaln[:, layer],
                self_bias,
                frame_keep,
                gated_keys[layer] if gated else None,
                gated_values[layer] if gated else None,
                gated_bias if gated else None,
            )
        return h

    def output_head(self, h: Tensor, last_history_frame: Tensor, frame_keep: Tensor | None = None) -> Tensor:
        """x0_hat [B,H,F] from the blocks' output h [B,H,D] (padded frames give the projection's bias)."""
        h = self.final_norm(h)
        if frame_keep is not None:
            h = h * frame_keep
        x0_hat = self.output_proj(h)  # [B,H,F]
        if self.config.x0_residual == "last_history":
            x0_hat = x0_hat + last_history_frame.to(x0_hat.dtype)  # [B,1,F] broadcast over H
        return x0_hat

    def cache_signal(self, h: Tensor, film: Tensor | None) -> Tensor:
        """The DiT cache's signal: the blocks' input after the first block's input FiLM (what its attention sees)."""
        if film is None or self.config.film_injection != "block_input":
            return h
        scale, shift = film[:, 0].chunk(2, dim=-1)  # [B,layers,H,2D] -> 2 x [B,H,D]
        return h * (1 + scale) + shift

    def denoise_step(
        self,
        x_t: Tensor,
        t: Tensor,
        context: StepContext,
        *,
        blocks: BlocksFn | None = None,
        block_cache: BlockCache | None = None,
    ) -> Tensor:
        """One denoiser evaluation on a :class:`StepContext`: x_t [B,H,F], t [B] or [B,H] -> x0_hat [B,H,F].

        ``blocks`` replaces :meth:`run_blocks` (same signature), e.g. by a compiled one. ``block_cache``
        may skip the block stack at this step (see :class:`BlockCache`; the runtime's DiT cache).
        """
        self_bias, frame_keep = context.frame_tensors(x_t.dtype)
        h = self.embed_input(x_t, t)
        if block_cache is not None and not block_cache.should_compute(self.cache_signal(h, context.film)):
            return self.output_head(block_cache.reuse(h), context.last_history_frame, frame_keep)
        run = self.run_blocks if blocks is None else blocks
        h_out = run(
            h,
            context.rope_cos,
            context.rope_sin,
            context.keys,
            context.values,
            context.bias,
            context.film,
            context.adaln,
            self_bias,
            frame_keep,
            context.gated_keys,
            context.gated_values,
            context.gated_bias,
        )
        if block_cache is not None:
            block_cache.store(h, h_out)
        return self.output_head(h_out, context.last_history_frame, frame_keep)

    # ------------------------------------------------------------------ forward

    def denoise(
        self,
        x_t: Tensor,
        t: Tensor,
        cache: ContextCache,
        modulations: Sequence[FrameModulation] = (),
        *,
        frame_valid: Tensor | None = None,
    ) -> Tensor:
        """One denoiser evaluation: x_t [B,H,F], t [B], [B,H] or a scalar -> x0_hat [B,H,F].

        frame_valid: [B,H] bool, False on padded frames (None: all valid).
        """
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
        if not (t.dim() == 1 and t.shape[0] == batch) and not (t.dim() == 2 and tuple(t.shape) == (batch, frames)):
            raise ModelInputError(f"t: expected [B] = [{batch}], [B,H] = [{batch},{frames}] or a scalar, got {_shape(t)}")
        context = self.step_context(cache, modulations, frames=frames, frame_valid=frame_valid)
        return self.denoise_step(x_t, t, context)

    def forward(
        self,
        x_t: Tensor,
        t: Tensor,
        history: Tensor | None,
        context: Sequence[ContextTokens] = (),
        modulations: Sequence[FrameModulation] = (),
        *,
        frame_valid: Tensor | None = None,
    ) -> Tensor:
        """x0_hat [B,H,F] = denoise(x_t, t, encode_context(history, context), modulations)."""
        return self.denoise(x_t, t, self.encode_context(history, context), modulations, frame_valid=frame_valid)
