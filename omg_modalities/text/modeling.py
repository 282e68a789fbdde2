"""The text modality's encoder module: token ids -> frozen-encoder embeddings as ContextTokens."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from omg_core.conditioning import Condition, ContextTokens
from omg_core.plugins import ConditionError
from omg_modalities.text.frozen import FrozenTextEncoder, TextEncoderError, load_frozen_encoder

__all__ = ["ATTENTION_MASK_KEY", "TextEncoder", "validate_text_condition"]

# Condition.extra key of the tokenizer's attention mask [B,N] (1 = real token, 0 = padding).
ATTENTION_MASK_KEY = "attention_mask"


def _shape(tensor: Tensor) -> str:
    return "[" + ",".join(str(size) for size in tensor.shape) + "]"


def _is_integer(tensor: Tensor) -> bool:
    return not (tensor.is_floating_point() or tensor.is_complex() or tensor.dtype == torch.bool)


def validate_text_condition(condition: Condition) -> tuple[Tensor, Tensor, Tensor]:
    """(token ids [B,N], real tokens [B,N] bool, valid tokens [B,N] bool) of a batched text Condition.

    "real" is the tokenizer's attention mask; "valid" also honours the
    Condition's mask, which dropout and the guidance null branch set to False.
    """
    if not isinstance(condition, Condition):
        raise ConditionError(f"text condition: expected a Condition, got {type(condition).__name__}")
    ids = condition.value
    if ids.dim() != 2 or not _is_integer(ids):
        raise ConditionError(
            f"text condition: value must be integer token ids [B,N], got {ids.dtype} {_shape(ids)} "
            "(make it with TextSpec.preprocess)"
        )
    attention = (condition.extra or {}).get(ATTENTION_MASK_KEY)
    if attention is None:
        raise ConditionError(
            f"text condition: extra[{ATTENTION_MASK_KEY!r}] (the tokenizer's attention mask [B,N]) is missing; "
            f"got extra keys {sorted(condition.extra or {})}"
        )
    if tuple(attention.shape) != tuple(ids.shape):
        raise ConditionError(
            f"text condition: extra[{ATTENTION_MASK_KEY!r}] must match the token ids {_shape(ids)}, "
            f"got {_shape(attention)}"
        )
    binary = attention.dtype == torch.bool or (
        _is_integer(attention) and bool(((attention == 0) | (attention == 1)).all())
    )
    if not binary:
        raise ConditionError(f"text condition: extra[{ATTENTION_MASK_KEY!r}] must hold 0/1 or bool values")
    real = attention.bool()
    mask = condition.mask
    if mask.dim() == 1:
        mask = mask[:, None].expand_as(real)  # [B] -> [B,N]
    elif tuple(mask.shape) != tuple(ids.shape):
        raise ConditionError(f"text condition: mask must be [B] or [B,N] = {_shape(ids)}, got {_shape(mask)}")
    return ids, real, mask & real


class TextEncoder(nn.Module):
    """Batched text Condition -> ContextTokens(tokens [B,N,embed_dim], mask [B,N]) from a frozen encoder.

    The frozen Hugging Face encoder lives outside this module (see
    :mod:`omg_modalities.text.frozen`), so this module has no parameters and no
    persistent state: a checkpoint stores only the projection after it. A
    zero-size non-persistent buffer follows ``.to()`` and tells the encoder
    which device to run on and which dtype to hand on. The encoder is loaded
    on the first forward. Samples without a valid token (dropped, null) are
    not encoded at all; their tokens are zeros and fully masked.
    """

    def __init__(self, encoder: str, embed_dim: int, *, null_prompt: str | None = None) -> None:
        super().__init__()
        self.encoder_name = encoder
        self.embed_dim = embed_dim
        self.null_prompt = null_prompt
        self.register_buffer("_placement", torch.empty(0), persistent=False)

    def extra_repr(self) -> str:
        return f"encoder={self.encoder_name!r}, embed_dim={self.embed_dim}"

    def frozen(self) -> FrozenTextEncoder:
        """The shared frozen encoder on this module's device (loaded on first use)."""
        handle = load_frozen_encoder(self.encoder_name, self._placement.device)
        if handle.width != self.embed_dim:
            raise TextEncoderError(
                f"text encoder {self.encoder_name!r} outputs {handle.width}-D token embeddings but the text config "
                f"says embed_dim={self.embed_dim}; set embed_dim={handle.width} "
                "(TextConfig.from_encoder reads it from the encoder)"
            )
        return handle

    def _null_tokens(self) -> tuple[int, ...]:
        from omg_modalities.text.frozen import load_tokenizer

        return tuple(load_tokenizer(self.encoder_name)(self.null_prompt)["input_ids"])

    def forward(self, condition: Condition) -> ContextTokens:
        ids, real, valid = validate_text_condition(condition)
        batch, length = ids.shape
        placement = self._placement
        tokens = torch.zeros(batch, length, self.embed_dim, device=placement.device, dtype=placement.dtype)
        real_cpu, valid_cpu = real.cpu(), valid.cpu()
        rows = valid_cpu.any(dim=1).nonzero().flatten().tolist()
        sequences = [tuple(ids.cpu()[row][real_cpu[row]].tolist()) for row in rows]
        positions = [real_cpu[row].nonzero().flatten() for row in rows]  # [n] real-token positions per row
        if self.null_prompt is not None:
            # A text that is there but dropped reads the empty prompt's tokens (the official null branch).
            dropped = (real_cpu.any(dim=1) & ~valid_cpu.any(dim=1)).nonzero().flatten().tolist()
            if dropped:
                null = self._null_tokens()
                if len(null) > length:
                    raise ConditionError(f"text: the null prompt has {len(null)} tokens, more than max_length {length}")
                rows += dropped
                sequences += [null] * len(dropped)
                positions += [torch.arange(len(null))] * len(dropped)
                valid_cpu = valid_cpu.clone()
                for row in dropped:
                    valid_cpu[row, : len(null)] = True
        if rows:
            embeddings = self.frozen().encode(sequences)
            for row, embedding, where in zip(rows, embeddings, positions, strict=True):
                tokens[row, where.to(placement.device)] = embedding.to(device=placement.device, dtype=placement.dtype)
        return ContextTokens(tokens=tokens, mask=valid_cpu.to(placement.device))
