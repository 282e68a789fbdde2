"""Adapters: what a modality plugin's ``build_adapter()`` returns.

- :class:`FiLMAdapter` / :class:`AdaLNAdapter` turn per-frame features [B,H,Din] into a
  :class:`~omg_core.conditioning.FrameModulation`. Their last linear layer is
  zero-initialized, so a freshly added adapter emits all-zero parameters, which the
  backbone applies as the exact identity: adding a modality leaves a trained model's
  output bit-identical until the adapter has trained.
- :class:`ContextProjector` maps a context modality's encoder output [B,N,Din] to
  :class:`~omg_core.conditioning.ContextTokens` of the backbone's width, optionally
  with a learnable gate: the tokens then get their own gated cross-attention.
"""

from __future__ import annotations

import math
from typing import ClassVar, TypeVar

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from omg_core.conditioning import (
    ADALN_CHUNKS,
    FILM_CHUNKS,
    Condition,
    ContextTokens,
    FrameModulation,
    ModelInputError,
)
from omg_core.errors import ConfigError

__all__ = [
    "AdaLNAdapter",
    "ContextProjector",
    "FiLMAdapter",
    "FrameAdapter",
    "FrameEmbedder",
    "FrameMLPEncoder",
    "PerLayerFiLMAdapter",
    "zero_module",
]

ModuleT = TypeVar("ModuleT", bound=nn.Module)


def zero_module(module: ModuleT) -> ModuleT:
    """Set every parameter of ``module`` to zero in place and return it (ControlNet-style zero-init)."""
    with torch.no_grad():
        for param in module.parameters():
            param.zero_()
    return module


def _shape(tensor: Tensor) -> str:
    return "[" + ",".join(str(size) for size in tensor.shape) + "]"


def _check_positive(name: str, value: int | None) -> None:
    if value is not None and (not isinstance(value, int) or value <= 0):
        raise ConfigError(f"{name}: expected a positive integer, got {value!r}")


def _expand_mask(owner: str, mask: Tensor, batch: int, length: int) -> Tensor:
    """A [B] (per sample) or [B,T] (per frame/token) bool mask as [B,T]."""
    if mask.dtype != torch.bool:
        raise ModelInputError(f"{owner} mask: expected bool (True = valid), got dtype {mask.dtype}")
    if mask.dim() == 1 and mask.shape[0] == batch:
        return mask[:, None].expand(batch, length)  # [B] -> [B,T]
    if mask.dim() == 2 and tuple(mask.shape) == (batch, length):
        return mask
    raise ModelInputError(f"{owner} mask: expected [{batch}] or [{batch},{length}], got {_shape(mask)}")


class FrameAdapter(nn.Module):
    """Per-frame MLP -> per-layer modulation params; base of :class:`FiLMAdapter` and :class:`AdaLNAdapter`.

    features [B,H,in_dim] -> [optional LayerNorm] -> Linear(in_dim, mlp_hidden) -> GELU
    -> Linear(mlp_hidden, num_layers * k * hidden_dim)  (zero-initialized)
    -> params [B, num_layers, H, k * hidden_dim],  k = 2 (FiLM) or 6 (AdaLN).

    Args:
        in_dim: per-frame feature size of the modality (e.g. 35 for audio, 18 for Pico).
        hidden_dim: the backbone's width D (``model.config.hidden_dim``).
        num_layers: the backbone's depth (``model.config.num_layers``); one set of params per block.
        mlp_hidden: width of the MLP's hidden layer (default: ``hidden_dim``).
        input_norm: LayerNorm over each frame's features first (the paper does so for audio).
    """

    kind: ClassVar[str]
    num_chunks: ClassVar[int]

    def __init__(
        self,
        in_dim: int,
        hidden_dim: int,
        num_layers: int,
        mlp_hidden: int | None = None,
        *,
        input_norm: bool = False,
    ) -> None:
        super().__init__()
        for name, value in (("in_dim", in_dim), ("hidden_dim", hidden_dim), ("num_layers", num_layers)):
            _check_positive(f"{type(self).__name__}.{name}", value)
        _check_positive(f"{type(self).__name__}.mlp_hidden", mlp_hidden)
        self.in_dim = in_dim
        self.hidden_dim = hidden_dim
        self.num_layers = num_layers
        mlp_hidden = hidden_dim if mlp_hidden is None else mlp_hidden
        self.input_norm = nn.LayerNorm(in_dim) if input_norm else None
        self.fc1 = nn.Linear(in_dim, mlp_hidden)
        self.fc2 = nn.Linear(mlp_hidden, num_layers * self.num_chunks * hidden_dim)
        nn.init.xavier_uniform_(self.fc1.weight)
        nn.init.zeros_(self.fc1.bias)
        zero_module(self.fc2)

    def forward(self, features: Tensor, mask: Tensor) -> FrameModulation:
        """features [B,H,in_dim], mask [B,H] or [B] bool -> FrameModulation with params [B,layers,H,k*D]."""
        name = type(self).__name__
        if features.dim() != 3 or features.shape[2] != self.in_dim:
            raise ModelInputError(f"{name}: expected features [B,H,{self.in_dim}], got {_shape(features)}")
        batch, frames, _ = features.shape
        mask = _expand_mask(name, mask, batch, frames)
        # Padded frames may hold anything (even NaN); zero them so neither the output nor the
        # weight gradient (x^T·g, where 0·NaN = NaN) sees them.
        x = torch.where(mask[..., None], features, 0.0)  # mask [B,H] -> [B,H,1]
        if self.input_norm is not None:
            x = self.input_norm(x)
        params = self.fc2(F.gelu(self.fc1(x)))  # [B,H,layers*k*D]
        params = params.view(batch, frames, self.num_layers, self.num_chunks * self.hidden_dim)  # [B,H,layers*k*D] -> [B,H,layers,k*D]
        params = params.transpose(1, 2)  # [B,H,layers,k*D] -> [B,layers,H,k*D]
        return FrameModulation(kind=self.kind, params=params, mask=mask)  # type: ignore[arg-type]


class FiLMAdapter(FrameAdapter):
    """Zero-init per-layer FiLM: params (scale, shift), applied as h <- h·(1+scale)+shift at each block's start."""

    kind: ClassVar[str] = "film"
    num_chunks: ClassVar[int] = FILM_CHUNKS


class AdaLNAdapter(FrameAdapter):
    """Zero-init per-layer AdaLN: (shift, scale, gate) for self-attention and for the MLP of every block."""

    kind: ClassVar[str] = "adaln"
    num_chunks: ClassVar[int] = ADALN_CHUNKS


class ContextProjector(nn.Module):
    """Encoder output [B,N,in_dim] -> ContextTokens [B,N,hidden_dim] for cross-attention.

    Linear to the backbone width, then optionally LayerNorm (so tokens of any encoder enter
    at a comparable scale). With ``gate_init`` set, the tokens carry a learnable scalar gate
    (an ``nn.Parameter`` starting at ``gate_init``): the backbone then attends to them in a
    separate cross-attention whose output the gate scales (see
    :class:`~omg_core.conditioning.ContextTokens`). The paper uses gate_init = 0.05 for
    vision, "so that visual conditioning is active from the start of finetuning"; ``None``
    means no gate (the tokens join the shared cross-attention).
    """

    def __init__(self, in_dim: int, hidden_dim: int, gate_init: float | None = None, *, norm: bool = False) -> None:
        super().__init__()
        _check_positive("ContextProjector.in_dim", in_dim)
        _check_positive("ContextProjector.hidden_dim", hidden_dim)
        if gate_init is not None and not math.isfinite(gate_init):
            raise ConfigError(f"ContextProjector.gate_init: expected a finite value (or None for no gate), got {gate_init!r}")
        self.in_dim = in_dim
        self.hidden_dim = hidden_dim
        self.proj = nn.Linear(in_dim, hidden_dim)
        nn.init.xavier_uniform_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)
        self.norm = nn.LayerNorm(hidden_dim) if norm else None
        self.gate = None if gate_init is None else nn.Parameter(torch.tensor(float(gate_init)))

    def forward(self, features: Tensor, mask: Tensor) -> ContextTokens:
        """features [B,N,in_dim], mask [B,N] or [B] bool -> ContextTokens(tokens [B,N,D], mask [B,N], gate)."""
        if features.dim() != 3 or features.shape[2] != self.in_dim:
            raise ModelInputError(f"ContextProjector: expected features [B,N,{self.in_dim}], got {_shape(features)}")
        batch, length, _ = features.shape
        mask = _expand_mask("ContextProjector", mask, batch, length)
        # mask [B,N] -> [B,N,1]; masked tokens may hold anything (padding, even NaN).
        x = torch.where(mask[..., None], features, 0.0)
        tokens = self.proj(x)  # [B,N,D]
        if self.norm is not None:
            tokens = self.norm(tokens)
        return ContextTokens(tokens=tokens, mask=mask, gate=self.gate)


class FrameMLPEncoder(nn.Module):
    """Condition value ``[B,H,in_dim]`` -> features ``[B,H,width]`` by ``layers`` Linear layers with GELU between.

    Frames are encoded independently (the FiLM adapter aligns them with the
    backbone's frames); masked frames are encoded too, and the adapter zeroes them.
    """

    def __init__(self, in_dim: int, width: int, layers: int, *, name: str) -> None:
        super().__init__()
        self.in_dim = in_dim
        self.width = width
        self.name = name
        blocks: list[nn.Module] = []
        for index in range(layers):
            blocks.append(nn.Linear(in_dim if index == 0 else width, width))
            if index < layers - 1:
                blocks.append(nn.GELU())
        self.mlp = nn.Sequential(*blocks)

    def forward(self, condition: Condition) -> Tensor:
        value = condition.value
        if value.dim() != 3 or value.shape[2] != self.in_dim:
            raise ModelInputError(
                f"{self.name} encoder: expected Condition.value [B,H,{self.in_dim}], got {list(value.shape)}"
            )
        return self.mlp(value)  # [B,H,in_dim] -> [B,H,width]


class FrameEmbedder(nn.Module):
    """Condition value ``[B,H,in_dim]`` -> ``[B,H,width]``: LayerNorm -> Linear(2·width) -> SiLU -> dropout -> Linear.

    The official OMG release's per-frame embedder of a frame modality (its ``audio_embedder`` and
    ``human_motion_embedder``); ``net`` keeps the release's layer indices (0, 1, 4 hold parameters).
    """

    def __init__(self, in_dim: int, width: int, *, dropout: float = 0.0, name: str) -> None:
        super().__init__()
        _check_positive(f"{name} embedder in_dim", in_dim)
        _check_positive(f"{name} embedder width", width)
        self.in_dim = in_dim
        self.width = width
        self.name = name
        self.net = nn.Sequential(
            nn.LayerNorm(in_dim),
            nn.Linear(in_dim, 2 * width),
            nn.SiLU(),
            nn.Dropout(dropout),
            nn.Linear(2 * width, width),
        )

    def forward(self, condition: Condition) -> Tensor:
        value = condition.value
        if value.dim() != 3 or value.shape[2] != self.in_dim:
            raise ModelInputError(
                f"{self.name} embedder: expected Condition.value [B,H,{self.in_dim}], got {list(value.shape)}"
            )
        return self.net(value)  # [B,H,in_dim] -> [B,H,width]


class PerLayerFiLMAdapter(nn.Module):
    """Per-frame features [B,H,D] -> FiLM params [B,layers,H,2D], one LayerNorm -> Linear(D, 2D) per block.

    The official OMG release's ``audio_film`` / ``human_motion_film`` (a backbone with
    ``film_injection="pre_mlp_tanh"`` applies them as ``x·(1+tanh(Σ scale))+Σ shift``). Every block's
    Linear is zero-initialized: a fresh adapter leaves the backbone's output unchanged.
    """

    kind: ClassVar[str] = "film"

    def __init__(self, hidden_dim: int, num_layers: int) -> None:
        super().__init__()
        _check_positive("PerLayerFiLMAdapter.hidden_dim", hidden_dim)
        _check_positive("PerLayerFiLMAdapter.num_layers", num_layers)
        self.hidden_dim = hidden_dim
        self.num_layers = num_layers
        self.layers = nn.ModuleList(
            nn.Sequential(nn.LayerNorm(hidden_dim), zero_module(nn.Linear(hidden_dim, FILM_CHUNKS * hidden_dim)))
            for _ in range(num_layers)
        )

    def forward(self, features: Tensor, mask: Tensor) -> FrameModulation:
        """features [B,H,D], mask [B,H] or [B] bool -> FrameModulation(film, params [B,layers,H,2D])."""
        if features.dim() != 3 or features.shape[2] != self.hidden_dim:
            raise ModelInputError(f"PerLayerFiLMAdapter: expected features [B,H,{self.hidden_dim}], got {_shape(features)}")
        batch, frames, _ = features.shape
        mask = _expand_mask("PerLayerFiLMAdapter", mask, batch, frames)
        x = torch.where(mask[..., None], features, 0.0)  # padded frames may hold anything: zero them first
        params = torch.stack([layer(x) for layer in self.layers], dim=1)  # layers x [B,H,2D] -> [B,layers,H,2D]
        return FrameModulation(kind="film", params=params, mask=mask)
