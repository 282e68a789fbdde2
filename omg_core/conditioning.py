"""The shared conditioning vocabulary: the ground floor that model, diffusion and plugins all import.

It depends on nothing in ``omg_core`` but :mod:`omg_core.errors`, so the backbone
(:mod:`omg_core.model`), the samplers and guidance (:mod:`omg_core.diffusion`) and
the plugin contract (:mod:`omg_core.plugins.spec`) can share it without importing
one another (``tests/test_import_contracts.py`` checks that they do not).

The two conditioning interfaces are the only way a modality reaches the backbone.

A modality is either

- **context**: it yields :class:`ContextTokens` that every block attends to:
  appended to the history tokens in the block's cross-attention, or — with a
  ``gate`` — in a separate *gated cross-attention* of their own whose output
  is scaled by the gate (the paper's visual cross-attention); or
- **frame**: it yields per-frame features that its adapter turns into a
  :class:`FrameModulation` (per-layer FiLM or AdaLN parameters) aligned with
  the H future frames.

Masks are boolean with ``True`` = valid. A masked-out token, frame or sample
has exactly no effect on the output; training dropout and the classifier-free
guidance null branch both work by setting masks to ``False`` (see
:func:`drop`). The motion history travels with the modalities' conditions
under :data:`HISTORY_KEY`; it is never dropped.

The dataclasses check shapes and dtypes when they are built (cheap integer
comparisons, no device sync), so a malformed plugin output fails where it is
made, with the offending field and the expected shape in the message.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import torch
from torch import Tensor

from omg_core.errors import OMGError

__all__ = [
    "ADALN_CHUNKS",
    "FILM_CHUNKS",
    "HISTORY_KEY",
    "Condition",
    "ContextTokens",
    "FrameModulation",
    "ModelInputError",
    "drop",
]

# Chunks of size D in FrameModulation.params[..., k*D], in this order:
#   film:  (scale, shift)
#   adaln: (shift_attn, scale_attn, gate_attn, shift_mlp, scale_mlp, gate_mlp)
FILM_CHUNKS = 2
ADALN_CHUNKS = 6
_CHUNKS: dict[str, int] = {"film": FILM_CHUNKS, "adaln": ADALN_CHUNKS}

HISTORY_KEY = "history"
"""The conditions key of the motion history (value ``[B,L,125]`` normalized features).

It travels with the modalities' conditions so that batched guidance repeats it
like any other input; it is never a modality, never dropped, never guided.
"""


class ModelInputError(OMGError, ValueError):
    """A tensor given to the model or an adapter has the wrong shape, dtype or values.

    The message names the argument/field, the shape received and the shape expected.
    """


def _shape(tensor: Tensor) -> str:
    return "[" + ",".join(str(size) for size in tensor.shape) + "]"


def _require_bool_mask(name: str, mask: Tensor) -> None:
    if mask.dtype != torch.bool:
        raise ModelInputError(f"{name}: expected a bool mask (True = valid), got dtype {mask.dtype}")


@dataclass
class Condition:
    """A preprocessed, batched modality input.

    value: modality-specific tensor with batch first, e.g. token ids [B,N],
        audio features [B,H,35], keypoints [B,H,18], images [B,3,64,64].
    mask:  bool, [B] (per sample) or [B,T] (per token / per frame); True = valid.
    extra: optional further tensors (batch first), e.g. an attention mask of a
        tokenizer or a categorical command id.
    """

    value: Tensor
    mask: Tensor
    extra: dict[str, Tensor] | None = None

    def __post_init__(self) -> None:
        _require_bool_mask("Condition.mask", self.mask)
        if self.value.dim() == 0:
            raise ModelInputError("Condition.value: expected a batch-first tensor [B,...], got a scalar")
        if self.mask.dim() not in (1, 2) or self.mask.shape[0] != self.value.shape[0]:
            raise ModelInputError(
                f"Condition.mask: expected [B] or [B,T] with B={self.value.shape[0]} "
                f"(value {_shape(self.value)}), got {_shape(self.mask)}"
            )
        for key, tensor in (self.extra or {}).items():
            if tensor.dim() == 0 or tensor.shape[0] != self.value.shape[0]:
                raise ModelInputError(
                    f"Condition.extra[{key!r}]: expected batch-first with B={self.value.shape[0]}, "
                    f"got {_shape(tensor)}"
                )

    @property
    def batch_size(self) -> int:
        return self.value.shape[0]

    def to(self, device: torch.device | str) -> Condition:
        extra = None if self.extra is None else {k: v.to(device) for k, v in self.extra.items()}
        return Condition(self.value.to(device), self.mask.to(device), extra)


@dataclass
class ContextTokens:
    """Tokens for cross-attention.

    tokens: [B,N,D] in the backbone's hidden size D.
    mask:   [B,N] bool, True = attend to this token.
    gate:   None: the tokens join the history (and every other ungated modality's)
        tokens in each block's cross-attention, one softmax over all of them.
        A scalar tensor g: they get a *separate* cross-attention in every block
        (their own softmax, the block's query / key / value / output
        projections), whose output is scaled by g and added to the block's
        cross-attention output. The rest of the context is untouched, so g = 0
        is exactly the model without these tokens and a small learnable g
        (0.05 for vision, the paper's) eases the modality in. Several gated
        modalities share that attention, each token's value scaled by its gate.
    """

    tokens: Tensor
    mask: Tensor
    gate: Tensor | None = None

    def __post_init__(self) -> None:
        if self.tokens.dim() != 3:
            raise ModelInputError(f"ContextTokens.tokens: expected [B,N,D], got {_shape(self.tokens)}")
        _require_bool_mask("ContextTokens.mask", self.mask)
        if tuple(self.mask.shape) != tuple(self.tokens.shape[:2]):
            raise ModelInputError(
                f"ContextTokens.mask: expected [B,N] = [{self.tokens.shape[0]},{self.tokens.shape[1]}] "
                f"to match tokens {_shape(self.tokens)}, got {_shape(self.mask)}"
            )
        if self.gate is not None:
            if self.gate.numel() != 1:
                raise ModelInputError(f"ContextTokens.gate: expected a scalar tensor, got {_shape(self.gate)}")
            if not self.gate.is_floating_point():
                raise ModelInputError(f"ContextTokens.gate: expected a float tensor, got {self.gate.dtype}")
            self.gate = self.gate.reshape(())  # [1] or [] -> []

    @property
    def batch_size(self) -> int:
        return self.tokens.shape[0]


@dataclass
class FrameModulation:
    """Per-layer, per-frame modulation produced by a frame-aligned adapter.

    kind:   "film"  -> params [B,layers,H,2*D] = (scale, shift) applied to the
                       block's hidden state:  h <- h * (1 + scale) + shift
            "adaln" -> params [B,layers,H,6*D] = (shift, scale, gate) for the
                       self-attention, then the same three for the MLP
                       sublayer, residual around the backbone's own norms:
                       norm(h)*(1+scale)+shift, sublayer_out*(1+gate)
    mask:   [B,H] bool; frames with False get no modulation at all.
    All-zero params are the identity, which is what zero-init adapters emit.
    Several modulations add up (their masked params are summed per kind).
    """

    kind: Literal["film", "adaln"]
    params: Tensor
    mask: Tensor

    def __post_init__(self) -> None:
        if self.kind not in _CHUNKS:
            raise ModelInputError(f"FrameModulation.kind: expected 'film' or 'adaln', got {self.kind!r}")
        chunks = _CHUNKS[self.kind]
        if self.params.dim() != 4 or self.params.shape[-1] % chunks != 0:
            raise ModelInputError(
                f"FrameModulation.params ({self.kind}): expected [B,layers,H,{chunks}*D], "
                f"got {_shape(self.params)}"
            )
        _require_bool_mask("FrameModulation.mask", self.mask)
        expected = (self.params.shape[0], self.params.shape[2])
        if tuple(self.mask.shape) != expected:
            raise ModelInputError(
                f"FrameModulation.mask: expected [B,H] = [{expected[0]},{expected[1]}] to match "
                f"params {_shape(self.params)}, got {_shape(self.mask)}"
            )

    @property
    def num_chunks(self) -> int:
        """Number of D-sized chunks in the last dim of ``params`` (2 for FiLM, 6 for AdaLN)."""
        return _CHUNKS[self.kind]

    @property
    def batch_size(self) -> int:
        return self.params.shape[0]


def drop(condition: Condition, keep: Tensor) -> Condition:
    """The single dropout / null-condition path.

    keep: [B] bool; samples with False lose this modality entirely (mask set to
    False), which is used for training-time modality dropout and for the
    classifier-free-guidance null branch alike.
    """
    if keep.dim() != 1 or keep.shape[0] != condition.batch_size:
        raise ModelInputError(f"drop: expected keep [B] with B={condition.batch_size}, got {_shape(keep)}")
    keep = keep.to(device=condition.mask.device, dtype=torch.bool)
    mask = condition.mask & keep.view((-1,) + (1,) * (condition.mask.dim() - 1))  # [B] -> [B,1...]
    return replace(condition, mask=mask)
