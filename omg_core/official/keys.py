"""The official release's denoiser keys <-> our MotionDiT's, both ways.

Three things are more than a rename:

* **RoPE layout.** The release rotates interleaved channel pairs ``(2i, 2i+1)`` of each head; our
  :class:`~omg_core.model.layers.RotaryEmbedding` rotates ``(i, i + head_dim/2)`` with the same
  frequencies. Permuting the query and key rows of ``qkv`` within each head (even channels first,
  then odd) maps one onto the other exactly: ``q·k`` sums the same products, and the l2 QK norm is
  permutation-invariant. Values are not permuted.
* **Packed cross-attention.** ``nn.MultiheadAttention.in_proj_weight`` ``[3H,H]`` is our ``q_proj``
  (rows ``0:H``) and ``kv_proj`` (rows ``H:3H``, keys then values).
* **The history projector** lives outside the release's denoiser (``history_projector``, then the
  denoiser's ``extra_proj``); ours is one ``history_mlp`` Sequential of both.

Everything a modality owns (``text_proj``, ``audio_embedder``, ``audio_film``, ...) is mapped by its
plugin (:meth:`~omg_core.plugins.spec.ModalitySpec.official_keys`), not here.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from omg_core.model.config import MotionDiTConfig

__all__ = ["backbone_from_official", "backbone_to_official", "rope_permutation"]

_TOP_LEVEL: tuple[tuple[str, str], ...] = (
    ("denoiser.time_embed.proj.0", "time_mlp.0"),
    ("denoiser.time_embed.proj.2", "time_mlp.2"),
    ("denoiser.input_proj", "input_proj"),
    ("history_projector.0", "history_mlp.0"),
    ("history_projector.1", "history_mlp.1"),
    ("history_projector.3", "history_mlp.3"),
    ("denoiser.extra_proj.0", "history_mlp.4"),
    ("denoiser.extra_proj.1", "history_mlp.5"),
    ("denoiser.norm", "final_norm"),
    ("denoiser.output", "output_proj"),
)
_PER_LAYER: tuple[tuple[str, str], ...] = (
    ("norm_cross", "norm_cross"),
    ("cross_attn.out_proj", "cross_attn.out_proj"),
    ("norm_self", "norm_self"),
    ("self_attn.out_proj", "self_attn.out_proj"),
    ("norm_ff", "norm_mlp"),
    ("ff.0", "mlp.fc1"),
    ("ff.3", "mlp.fc2"),
)
_PARAMS = ("weight", "bias")


def rope_permutation(head_dim: int) -> Tensor:
    """Our channel ``c`` of a head is the release's channel ``perm[c]``: even channels, then odd."""
    return torch.cat([torch.arange(0, head_dim, 2), torch.arange(1, head_dim, 2)])


def _qkv_rows(config: MotionDiTConfig) -> Tensor:
    """Row order taking the release's ``qkv`` to ours (q and k permuted per head, v unchanged)."""
    dim, heads, head_dim = config.hidden_dim, config.num_heads, config.head_dim
    perm = rope_permutation(head_dim)
    per_head = (torch.arange(heads)[:, None] * head_dim + perm[None, :]).reshape(-1)  # [H]
    return torch.cat([per_head, dim + per_head, 2 * dim + torch.arange(dim)])  # [3H]


def _checked_names(config: MotionDiTConfig) -> None:
    if config.history_encoder != "projector" or config.timestep_embedding != "sinusoidal_mlp":
        raise ValueError("the official key map needs history_encoder='projector' and timestep_embedding='sinusoidal_mlp'")


def backbone_from_official(official: Mapping[str, Tensor], config: MotionDiTConfig) -> tuple[dict[str, Tensor], set[str]]:
    """Our MotionDiT state dict from the release's keys, and the release keys used.

    Missing keys raise ``KeyError`` with the release's name (the importer checks names and shapes first).
    """
    _checked_names(config)
    ours: dict[str, Tensor] = {}
    used: set[str] = set()

    def take(key: str) -> Tensor:
        used.add(key)
        return official[key]

    for theirs, mine in _TOP_LEVEL:
        for param in _PARAMS:
            ours[f"{mine}.{param}"] = take(f"{theirs}.{param}")
    rows = _qkv_rows(config)
    dim = config.hidden_dim
    for layer in range(config.num_layers):
        src, dst = f"denoiser.layers.{layer}", f"blocks.{layer}"
        for theirs, mine in _PER_LAYER:
            for param in _PARAMS:
                ours[f"{dst}.{mine}.{param}"] = take(f"{src}.{theirs}.{param}")
        for param in _PARAMS:
            ours[f"{dst}.self_attn.qkv.{param}"] = take(f"{src}.self_attn.qkv.{param}")[rows]
        packed_w, packed_b = take(f"{src}.cross_attn.in_proj_weight"), take(f"{src}.cross_attn.in_proj_bias")
        ours[f"{dst}.cross_attn.q_proj.weight"], ours[f"{dst}.cross_attn.kv_proj.weight"] = packed_w[:dim], packed_w[dim:]
        ours[f"{dst}.cross_attn.q_proj.bias"], ours[f"{dst}.cross_attn.kv_proj.bias"] = packed_b[:dim], packed_b[dim:]
    return {key: value.contiguous() for key, value in ours.items()}, used


def backbone_to_official(ours: Mapping[str, Tensor], config: MotionDiTConfig) -> dict[str, Tensor]:
    """The release's keys (``denoiser.*`` and ``history_projector.*``) from our MotionDiT state dict."""
    _checked_names(config)
    official: dict[str, Tensor] = {}
    for theirs, mine in _TOP_LEVEL:
        for param in _PARAMS:
            official[f"{theirs}.{param}"] = ours[f"{mine}.{param}"]
    inverse = torch.argsort(_qkv_rows(config))
    renamed = dict(_PER_LAYER)
    for layer in range(config.num_layers):
        src, dst = f"blocks.{layer}", f"denoiser.layers.{layer}"
        # In the release's module order (its state dicts list keys so).
        for theirs in ("norm_cross", "cross_attn.in_proj", "cross_attn.out_proj", "norm_self", "self_attn.qkv",
                       "self_attn.out_proj", "norm_ff", "ff.0", "ff.3"):
            if theirs == "cross_attn.in_proj":
                official[f"{dst}.cross_attn.in_proj_weight"] = torch.cat(
                    [ours[f"{src}.cross_attn.q_proj.weight"], ours[f"{src}.cross_attn.kv_proj.weight"]]
                )
                official[f"{dst}.cross_attn.in_proj_bias"] = torch.cat(
                    [ours[f"{src}.cross_attn.q_proj.bias"], ours[f"{src}.cross_attn.kv_proj.bias"]]
                )
                continue
            for param in _PARAMS:
                if theirs == "self_attn.qkv":
                    official[f"{dst}.self_attn.qkv.{param}"] = ours[f"{src}.self_attn.qkv.{param}"][inverse]
                else:
                    official[f"{dst}.{theirs}.{param}"] = ours[f"{src}.{renamed[theirs]}.{param}"]
    return {key: value.detach().to("cpu").contiguous() for key, value in official.items()}
