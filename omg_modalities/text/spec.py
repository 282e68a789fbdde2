"""The ``text`` modality: a prompt -> frozen-encoder tokens -> projected cross-attention context."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from omg_core.conditioning import Condition
from omg_core.model.adapters import ContextProjector
from omg_core.plugins import ConditionError, ModalitySpec, OfficialKeys
from omg_modalities.text.config import TextConfig
from omg_modalities.text.frozen import looks_like_path, load_tokenizer
from omg_modalities.text.modeling import ATTENTION_MASK_KEY, TextEncoder

__all__ = ["TextSpec"]

_EXAMPLE_PROMPT = "a person does a karate front kick, then steps back"
# The official release's text encoder (its configs name a local copy of it, ``t5-base-local``).
OFFICIAL_TEXT_ENCODER = "google-t5/t5-base"


class TextSpec(ModalitySpec):
    """Language conditioning (paper: frozen T5-Base, 50 tokens, projected to the DiT width, dropout 0.3).

    ``preprocess`` tokenizes one prompt into ids ``[1,max_length]`` (right
    padded) with the tokenizer's attention mask in ``extra`` and as the token
    mask; the encoder runs the shared frozen model (cached per prompt); the
    adapter is a ``ContextProjector`` to the backbone width, without a gate.
    """

    name = "text"
    interface = "context"
    config_class = TextConfig
    cli_help = "Text prompt"

    def input_dim(self, config: TextConfig) -> int:
        return config.embed_dim

    def preprocess(self, raw: Any, config: TextConfig, *, horizon: int, fps: float) -> Condition:
        if not isinstance(raw, str):
            batched = isinstance(raw, (list, tuple))
            hint = "; batch prompts by preprocessing each and calling collate()" if batched else ""
            raise ConditionError(f"text: expected one prompt as a str, got {type(raw).__name__} {raw!r:.80}{hint}")
        if not raw.strip():
            raise ConditionError(f"text: the prompt is empty ({raw!r}); describe the motion, e.g. 'a person waves'")
        tokenizer = load_tokenizer(config.encoder)
        token_ids = list(tokenizer(raw, truncation=True, max_length=config.max_length)["input_ids"])
        if not token_ids:
            raise ConditionError(f"text: the tokenizer of {config.encoder!r} produced no tokens for {raw!r}")
        pad_id = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else 0
        ids = torch.full((1, config.max_length), pad_id, dtype=torch.long)  # [1,N]
        attention = torch.zeros(1, config.max_length, dtype=torch.long)  # [1,N]
        ids[0, : len(token_ids)] = torch.tensor(token_ids, dtype=torch.long)
        attention[0, : len(token_ids)] = 1
        return Condition(value=ids, mask=attention.bool(), extra={ATTENTION_MASK_KEY: attention})

    def collate(self, conditions: Sequence[Condition]) -> Condition:
        """Concatenate along the batch, right-padding shorter token sequences (padding is masked)."""
        if len(conditions) == 0:
            raise ConditionError("text: collate() needs at least one Condition")
        for index, condition in enumerate(conditions):
            attention = (condition.extra or {}).get(ATTENTION_MASK_KEY)
            if condition.value.dim() != 2 or attention is None or attention.shape != condition.value.shape:
                raise ConditionError(
                    f"text: cannot collate condition {index}: expected token ids [B,N] with "
                    f"extra[{ATTENTION_MASK_KEY!r}] of the same shape, got value {list(condition.value.shape)} and "
                    f"extra keys {sorted(condition.extra or {})}"
                )
        length = max(condition.value.shape[1] for condition in conditions)
        values, masks, attentions = [], [], []
        for condition in conditions:
            pad = length - condition.value.shape[1]
            mask = condition.mask
            if mask.dim() == 1:
                mask = mask[:, None].expand_as(condition.value)  # [B] -> [B,N]
            values.append(nn.functional.pad(condition.value, (0, pad), value=0))  # [B,n] -> [B,N]
            masks.append(nn.functional.pad(mask, (0, pad), value=False))  # [B,n] -> [B,N]
            attention = condition.extra[ATTENTION_MASK_KEY]  # type: ignore[index]
            attentions.append(nn.functional.pad(attention, (0, pad), value=0))  # [B,n] -> [B,N]
        return Condition(
            value=torch.cat(values, dim=0),
            mask=torch.cat(masks, dim=0),
            extra={ATTENTION_MASK_KEY: torch.cat(attentions, dim=0)},
        )

    def build_encoder(self, config: TextConfig, hidden_dim: int) -> nn.Module:
        return TextEncoder(config.encoder, config.embed_dim, null_prompt=config.null_prompt)

    def build_adapter(self, config: TextConfig, hidden_dim: int, num_layers: int) -> nn.Module:
        return ContextProjector(config.embed_dim, hidden_dim)

    def null_condition(self, config: TextConfig, batch_size: int, horizon: int) -> Condition:
        return Condition(
            value=torch.zeros(batch_size, config.max_length, dtype=torch.long),
            mask=torch.zeros(batch_size, config.max_length, dtype=torch.bool),
            extra={ATTENTION_MASK_KEY: torch.zeros(batch_size, config.max_length, dtype=torch.long)},
        )

    def example_input(self, config: TextConfig, horizon: int, fps: float) -> str:
        return _EXAMPLE_PROMPT

    def official_keys(self) -> OfficialKeys:
        # The release's denoiser projects the frozen T5 tokens itself (text_proj); T5 is loaded by us.
        return OfficialKeys(
            keys=(("denoiser.text_proj.weight", "adapter.proj.weight"), ("denoiser.text_proj.bias", "adapter.proj.bias")),
            detect="denoiser.text_proj.weight",
            options=(("text-encoder", "local directory (or hub id) of the T5 encoder and its tokenizer; default t5-base"),),
            # The release stores its frozen T5 (never trained: requires_grad off) as text_encoder.*; the same
            # t5-base is loaded from --text-encoder instead, so those 100 tensors are not copied.
            frozen=("text_encoder.",),
            onnx_inputs=("text_context", "text_mask"),
            onnx_stage="adapter",
        )

    def official_onnx_metadata(self, config: TextConfig | None) -> dict[str, Any]:
        if config is None:
            return {}
        return {"text_dim": config.embed_dim, "text_max_length": config.max_length, "text_encoder_model": config.encoder}

    def official_config(self, shapes: dict[str, tuple[int, ...]], options: dict[str, str]) -> TextConfig:
        # The release: FrozenT5TextEncoder(t5-base, max_length 50), text_mask_prob 0.3, cfg_scale 2.5, and its
        # guidance null branch encodes the empty prompt (one EOS token) rather than masking every token.
        encoder = options.get("text-encoder", OFFICIAL_TEXT_ENCODER)
        if looks_like_path(encoder):
            local = Path(encoder).expanduser()
            if not (local / "config.json").is_file():
                raise ConditionError(
                    f"--text-encoder {encoder}: not a model directory (no config.json); give the local t5-base "
                    "(encoder weights + tokenizer) the release's configs call t5-base-local"
                )
            encoder = str(local.resolve())
        return TextConfig(
            encoder=encoder,
            embed_dim=int(shapes["denoiser.text_proj.weight"][1]),
            max_length=50,
            dropout=0.3,
            guidance_scale=2.5,
            null_prompt="",
        )
