"""Transformer building blocks of MotionDiT: RoPE, attention, timestep embedding, MLP.

Tensors are batch first. Attention tensors are ``[B, heads, T, head_dim]``.
"""

from __future__ import annotations

import math
import typing
from collections.abc import Iterable
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "MLP",
    "QK_NORMS",
    "CrossAttention",
    "QKNorm",
    "RMSNorm",
    "RotaryEmbedding",
    "SelfAttention",
    "apply_rotary",
    "official_timestep_embedding",
    "sinusoidal_timestep_embedding",
    "weight_decay_groups",
]

QKNorm = Literal["none", "rms", "l2"]
"""Per-head normalization of queries and keys: none; RMSNorm with a learned weight (before RoPE); or the
official OMG release's parameter-free unit-length ``q/|q|·sqrt(head_dim)`` (after RoPE, computed in fp32)."""
QK_NORMS: tuple[str, ...] = typing.get_args(QKNorm)


class RMSNorm(nn.Module):
    """Root-mean-square norm over the last dim with a learned per-channel weight."""

    def __init__(self, dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        # Normalize in at least fp32: bf16 mean-of-squares loses too many bits.
        compute_dtype = torch.promote_types(x.dtype, torch.float32)
        x_c = x.to(compute_dtype)
        normed = x_c * torch.rsqrt(x_c.pow(2).mean(dim=-1, keepdim=True) + self.eps)
        return normed.to(x.dtype) * self.weight.to(x.dtype)


def _rotate_half(x: Tensor) -> Tensor:
    first, second = x.chunk(2, dim=-1)
    return torch.cat((-second, first), dim=-1)


def apply_rotary(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotate ``x`` [..., T, head_dim] by the per-position angles in ``cos``/``sin`` [T, head_dim]."""
    return x * cos + _rotate_half(x) * sin


class RotaryEmbedding(nn.Module):
    """Rotary position embedding (Su et al., RoFormer), half-split ("rotate half") layout.

    Channel pair (i, i + head_dim/2) is rotated by angle ``position * base^(-2i/head_dim)``,
    so a query at position m and a key at position n interact only through m - n.
    The angles are recomputed per call (a handful of tiny ops, once per denoising
    step, shared by all layers) in float64 when the target is float64, else float32,
    so there is no buffer to lose precision in ``model.double()``.
    """

    def __init__(self, head_dim: int, base: float = 10000.0) -> None:
        super().__init__()
        if head_dim % 2 != 0:
            raise ValueError(f"RoPE needs an even head dim, got {head_dim}")
        self.head_dim = head_dim
        self.base = base

    def cos_sin(
        self, positions: Tensor | int, *, device: torch.device | None = None, dtype: torch.dtype = torch.float32
    ) -> tuple[Tensor, Tensor]:
        """``cos``, ``sin`` of shape [T, head_dim] for ``positions`` (a [T] tensor, or T for 0..T-1)."""
        angle_dtype = torch.float64 if dtype == torch.float64 else torch.float32
        if isinstance(positions, int):
            positions = torch.arange(positions, device=device, dtype=angle_dtype)
        positions = positions.to(dtype=angle_dtype)
        half = self.head_dim // 2
        exponent = torch.arange(half, device=positions.device, dtype=angle_dtype) / half
        inv_freq = self.base ** (-exponent)  # [head_dim/2]
        angles = positions[:, None] * inv_freq[None, :]  # [T, head_dim/2]
        angles = torch.cat((angles, angles), dim=-1)  # [T, head_dim]
        return angles.cos().to(dtype), angles.sin().to(dtype)


def sinusoidal_timestep_embedding(t: Tensor, dim: int, max_period: float = 10000.0) -> Tensor:
    """Sinusoidal embedding [..., dim] = [cos(t·f_i), sin(t·f_i)] of diffusion timesteps t [...] ([B] or [B,H]).

    Frequencies f_i are geometric from 1 to 1/max_period, as in DDPM / DiT; t is used
    on its native scale (integer steps 0..999), so neighbouring steps stay distinguishable.
    """
    half = dim // 2
    dtype = t.dtype if t.is_floating_point() else torch.float32
    exponent = torch.arange(half, device=t.device, dtype=dtype) / half
    freqs = torch.exp(-math.log(max_period) * exponent)  # [dim/2]
    args = t.to(dtype)[..., None] * freqs  # [..., dim/2]
    return torch.cat((args.cos(), args.sin()), dim=-1)


def official_timestep_embedding(t: Tensor, dim: int, max_period: float = 10000.0) -> Tensor:
    """The official OMG release's sinusoid [..., dim] = [sin(t·f_i), cos(t·f_i)], ``f_i = max_period^(-i/(dim/2 − 1))``.

    Its frequencies run from 1 down to exactly 1/max_period (the last of the dim/2), in float32 as there.
    """
    half = dim // 2
    dtype = torch.float64 if t.dtype == torch.float64 else torch.float32
    freqs = torch.exp(
        torch.arange(half, device=t.device, dtype=dtype) * (-math.log(max_period) / max(half - 1, 1))
    )  # [dim/2]
    args = t.to(dtype)[..., None] * freqs  # [..., dim/2]
    return torch.cat((args.sin(), args.cos()), dim=-1)


class MLP(nn.Module):
    """Linear -> GELU -> (dropout) -> Linear."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int | None = None, *, dropout: float = 0.0) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_dim, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, out_dim if out_dim is not None else in_dim)
        self.dropout = nn.Dropout(dropout) if dropout > 0 else None

    def forward(self, x: Tensor) -> Tensor:
        hidden = F.gelu(self.fc1(x))
        if self.dropout is not None:
            hidden = self.dropout(hidden)
        return self.fc2(hidden)


def _check_qk_norm(qk_norm: str) -> None:
    if qk_norm not in QK_NORMS:
        raise ValueError(f"qk_norm must be one of {list(QK_NORMS)}, got {qk_norm!r}")


def _unit_length(x: Tensor) -> Tensor:
    """``x / |x| · sqrt(head_dim)`` per head, normalized in fp32 (the ``l2`` QK norm)."""
    return F.normalize(x.float(), dim=-1).to(x.dtype) * math.sqrt(x.shape[-1])


class SelfAttention(nn.Module):
    """Bidirectional multi-head self-attention with RoPE and optional QK-norm (see :data:`QKNorm`)."""

    def __init__(self, dim: int, num_heads: int, *, qk_norm: QKNorm = "none", dropout: float = 0.0) -> None:
        super().__init__()
        _check_qk_norm(qk_norm)
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.dropout = dropout
        self.qk_norm = qk_norm
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out_proj = nn.Linear(dim, dim)
        self.q_norm = RMSNorm(self.head_dim) if qk_norm == "rms" else None
        self.k_norm = RMSNorm(self.head_dim) if qk_norm == "rms" else None

    def forward(self, x: Tensor, rope_cos: Tensor, rope_sin: Tensor, bias: Tensor | None = None) -> Tensor:
        """x [B,T,D]; ``bias`` [B,1,1,T] is added to the logits (-inf on padded key frames), or None."""
        batch, frames, dim = x.shape
        qkv = self.qkv(x).view(batch, frames, 3, self.num_heads, self.head_dim)  # [B,T,3D] -> [B,T,3,h,hd]
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # 3 x [B,h,T,hd]
        if self.q_norm is not None and self.k_norm is not None:
            q, k = self.q_norm(q), self.k_norm(k)
        q, k = apply_rotary(q, rope_cos, rope_sin), apply_rotary(k, rope_cos, rope_sin)
        if self.qk_norm == "l2":
            q, k = _unit_length(q), _unit_length(k)
        out = F.scaled_dot_product_attention(
            q,
            k,
            v,
            attn_mask=None if bias is None else bias.to(q.dtype),
            dropout_p=self.dropout if self.training else 0.0,
        )
        out = out.transpose(1, 2).reshape(batch, frames, dim)  # [B,h,T,hd] -> [B,T,D]
        return self.out_proj(out)


class CrossAttention(nn.Module):
    """Multi-head cross-attention from the frames to context tokens, with an additive float bias.

    Keys and values depend on the context only, so :meth:`project_kv` is split out
    and its result can be computed once per sample and reused for every denoising step.
    """

    def __init__(self, dim: int, num_heads: int, *, qk_norm: QKNorm = "none", dropout: float = 0.0) -> None:
        super().__init__()
        _check_qk_norm(qk_norm)
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.dropout = dropout
        self.qk_norm = qk_norm
        self.q_proj = nn.Linear(dim, dim)
        self.kv_proj = nn.Linear(dim, 2 * dim)
        self.out_proj = nn.Linear(dim, dim)
        self.q_norm = RMSNorm(self.head_dim) if qk_norm == "rms" else None
        self.k_norm = RMSNorm(self.head_dim) if qk_norm == "rms" else None

    def project_kv(self, context: Tensor) -> tuple[Tensor, Tensor]:
        """Keys and values [B,h,N,hd] of context tokens [B,N,D] (QK-norm already applied to keys)."""
        batch, tokens, _ = context.shape
        kv = self.kv_proj(context).view(batch, tokens, 2, self.num_heads, self.head_dim)  # [B,N,2D] -> [B,N,2,h,hd]
        k, v = kv.permute(2, 0, 3, 1, 4).unbind(0)  # 2 x [B,h,N,hd]
        if self.k_norm is not None:
            k = self.k_norm(k)
        elif self.qk_norm == "l2":
            k = _unit_length(k)
        return k, v

    def forward(
        self,
        x: Tensor,
        key: Tensor,
        value: Tensor,
        bias: Tensor,
        gated_key: Tensor | None = None,
        gated_value: Tensor | None = None,
        gated_bias: Tensor | None = None,
    ) -> Tensor:
        """x [B,T,D] attends to key/value [B,h,N,hd]; bias [B,1,1,N] is added to the logits.

        gated_key / gated_value [B,h,Ng,hd] (values already scaled by their gates) and gated_bias
        [B,1,1,Ng]: a second, separate attention of the same queries over gated tokens, added before
        the output projection (None: none).
        """
        batch, frames, dim = x.shape
        q = self.q_proj(x).view(batch, frames, self.num_heads, self.head_dim).transpose(1, 2)  # [B,T,D] -> [B,h,T,hd]
        if self.q_norm is not None:
            q = self.q_norm(q)
        elif self.qk_norm == "l2":
            q = _unit_length(q)
        dropout = self.dropout if self.training else 0.0
        out = F.scaled_dot_product_attention(q, key, value, attn_mask=bias.to(q.dtype), dropout_p=dropout)
        if gated_key is not None and gated_value is not None and gated_bias is not None:
            out = out + F.scaled_dot_product_attention(
                q, gated_key, gated_value, attn_mask=gated_bias.to(q.dtype), dropout_p=dropout
            )
        out = out.transpose(1, 2).reshape(batch, frames, dim)  # [B,h,T,hd] -> [B,T,D]
        return self.out_proj(out)


def weight_decay_groups(modules: Iterable[nn.Module], weight_decay: float) -> list[dict]:
    """AdamW parameter groups à la nanoGPT over the trainable parameters of ``modules``.

    Decayed: the ``weight`` of every ``nn.Linear`` (the matrices). Not decayed: everything
    else — biases, norm weights, embeddings / learned positions, gates. The split is by
    module type, never by parameter name. Parameters shared between modules appear once.
    """
    decay: dict[int, nn.Parameter] = {}
    no_decay: dict[int, nn.Parameter] = {}
    for module in modules:
        for submodule in module.modules():
            for name, param in submodule.named_parameters(recurse=False):
                if not param.requires_grad:
                    continue
                if isinstance(submodule, nn.Linear) and name == "weight":
                    decay[id(param)] = param
                else:
                    no_decay[id(param)] = param
    for key in decay:
        no_decay.pop(key, None)
    return [
        {"params": list(decay.values()), "weight_decay": weight_decay},
        {"params": list(no_decay.values()), "weight_decay": 0.0},
    ]
