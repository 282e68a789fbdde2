"""The two conditioning interfaces: the only way a modality reaches the backbone.

A modality is either

- **context**: it yields :class:`ContextTokens` that are appended to the
  history tokens for cross-attention in every block; or
- **frame**: it yields per-frame features that its adapter turns into a
  :class:`FrameModulation` (per-layer FiLM or AdaLN parameters) aligned with
  the H future frames.

Masks are boolean with ``True`` = valid. A masked-out token, frame or sample
has exactly no effect on the output; training dropout and the classifier-free
guidance null branch both work by setting masks to ``False`` (see
:func:`drop`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import torch
from torch import Tensor

__all__ = ["Condition", "ContextTokens", "FrameModulation", "drop"]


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

    @property
    def batch_size(self) -> int:
        return self.value.shape[0]

    def to(self, device: torch.device | str) -> "Condition":
        extra = None if self.extra is None else {k: v.to(device) for k, v in self.extra.items()}
        return Condition(self.value.to(device), self.mask.to(device), extra)


@dataclass
class ContextTokens:
    """Tokens for cross-attention.

    tokens: [B,N,D] in the backbone's hidden size D.
    mask:   [B,N] bool, True = attend to this token.
    gate:   optional scalar tensor >= 0 that scales these tokens' unnormalized
        attention weights (implemented as a log(gate) bias on their logits),
        so gate = 0 removes them exactly and a small gate (e.g. 0.05 for
        vision) eases a new modality in.
    """

    tokens: Tensor
    mask: Tensor
    gate: Tensor | None = None


@dataclass
class FrameModulation:
    """Per-layer, per-frame modulation produced by a frame-aligned adapter.

    kind:   "film"  -> params [B,layers,H,2*D] = (scale, shift) applied to the
                       block's hidden state:  h <- h * (1 + scale) + shift
            "adaln" -> params [B,layers,H,6*D] = (shift, scale, gate) for the
                       self-attention and MLP sublayers, residual around the
                       backbone's own norms: x*(1+scale)+shift, out*(1+gate)
    mask:   [B,H] bool; frames with False get no modulation at all.
    All-zero params are the identity, which is what zero-init adapters emit.
    """

    kind: Literal["film", "adaln"]
    params: Tensor
    mask: Tensor


def drop(condition: Condition, keep: Tensor) -> Condition:
    """The single dropout / null-condition path.

    keep: [B] bool; samples with False lose this modality entirely (mask set to
    False), which is used for training-time modality dropout and for the
    classifier-free-guidance null branch alike.
    """
    keep = keep.to(device=condition.mask.device, dtype=torch.bool)
    mask = condition.mask & keep.view((-1,) + (1,) * (condition.mask.dim() - 1))
    return replace(condition, mask=mask)
