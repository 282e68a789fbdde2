"""Built-in ``text`` modality: language prompts as cross-attention context tokens.

A frozen Hugging Face encoder (default ``google-t5/t5-base``, the paper's
frozen T5-Base; any hub id or local directory, T5 or BERT-style) embeds the
prompt's tokens (at most 50); a trainable ``ContextProjector`` maps them to
the DiT width. The frozen encoder is shared per process and never stored in
checkpoints; its outputs are cached per prompt. Registered through the
``omg`` entry point like any third-party plugin. See ``docs/modalities/text.md``.

Importing this package does not import ``transformers``.
"""

from __future__ import annotations

from collections.abc import Callable

from omg_core.plugins import ModalitySpec, hookimpl
from omg_modalities.text.config import DEFAULT_TEXT_ENCODER, TextConfig
from omg_modalities.text.frozen import (
    DEFAULT_CACHE_ENTRIES,
    EmbeddingCache,
    FrozenTextEncoder,
    TextEncoderError,
    embedding_cache,
    load_frozen_encoder,
    load_tokenizer,
    read_encoder_width,
    release_text_encoders,
    resolve_encoder_source,
)
from omg_modalities.text.modeling import ATTENTION_MASK_KEY, TextEncoder, validate_text_condition
from omg_modalities.text.spec import TextSpec

__all__ = [
    "ATTENTION_MASK_KEY",
    "DEFAULT_CACHE_ENTRIES",
    "DEFAULT_TEXT_ENCODER",
    "EmbeddingCache",
    "FrozenTextEncoder",
    "TextConfig",
    "TextEncoder",
    "TextEncoderError",
    "TextSpec",
    "embedding_cache",
    "load_frozen_encoder",
    "load_tokenizer",
    "omg_register_eval_tasks",
    "omg_register_modalities",
    "read_encoder_width",
    "release_text_encoders",
    "resolve_encoder_source",
    "validate_text_condition",
]


@hookimpl
def omg_register_modalities(register: Callable[[ModalitySpec], None]) -> None:
    register(TextSpec())


@hookimpl
def omg_register_eval_tasks(register):
    """Register ``omg eval --task text``."""
    from omg_modalities.text.eval_task import TextTask

    register(TextTask())
