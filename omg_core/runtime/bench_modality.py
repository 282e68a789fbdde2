"""The benchmark's text-like modality: cached sentence-encoder tokens (T5-Base width) through a real projector.

Registered only while a benchmark runs (:func:`bench_modality`); ``omg bench`` and ``benchmarks/`` use it so
that the measured work is exactly the sampler's, with no text encoder in the loop.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator
from typing import Any, Literal

import numpy as np
import torch
from pydantic import Field
from torch import nn

from omg_core.conditioning import Condition, ContextTokens
from omg_core.diffusion.guidance import DEFAULT_GUIDANCE_SCALE
from omg_core.model.adapters import ContextProjector
from omg_core.plugins.spec import ConditionError, ModalityConfig, ModalitySpec

__all__ = ["BENCH_MODALITY", "BenchTextConfig", "BenchTextSpec", "bench_modality"]

BENCH_MODALITY = "bench_text"
_T5_BASE_WIDTH = 768


class BenchTextConfig(ModalityConfig):
    """Cached sentence-encoder tokens (T5-Base width) as a context modality; used only by the benchmark."""

    kind: Literal["bench_text"] = "bench_text"
    dropout: float = 0.3
    guidance_scale: float = DEFAULT_GUIDANCE_SCALE
    embed_dim: int = Field(_T5_BASE_WIDTH, ge=1, description="Width of the cached token embeddings.")


class _PassThroughTokens(nn.Module):
    def forward(self, condition: Condition) -> ContextTokens:
        return ContextTokens(tokens=condition.value, mask=condition.mask)  # [B,N,E], [B,N]


class BenchTextSpec(ModalitySpec):
    """Raw input: a float array [N, embed_dim] of token embeddings (what a frozen T5 would have produced)."""

    name = BENCH_MODALITY
    interface = "context"
    config_class = BenchTextConfig

    def input_dim(self, config: BenchTextConfig) -> int:
        return config.embed_dim

    def preprocess(self, raw: Any, config: BenchTextConfig, *, horizon: int, fps: float) -> Condition:
        tokens = torch.as_tensor(np.asarray(raw, dtype=np.float32))
        if tokens.dim() != 2 or tokens.shape[1] != config.embed_dim:
            raise ConditionError(
                f"{BENCH_MODALITY}: expected token embeddings (N, {config.embed_dim}), got {tuple(tokens.shape)}"
            )
        return Condition(value=tokens[None], mask=torch.ones(1, tokens.shape[0], dtype=torch.bool))  # [N,E] -> [1,N,E]

    def build_encoder(self, config: BenchTextConfig, hidden_dim: int) -> nn.Module:
        return _PassThroughTokens()

    def build_adapter(self, config: BenchTextConfig, hidden_dim: int, num_layers: int) -> nn.Module:
        return ContextProjector(config.embed_dim, hidden_dim)

    def null_condition(self, config: BenchTextConfig, batch_size: int, horizon: int) -> Condition:
        return Condition(
            value=torch.zeros(batch_size, 1, config.embed_dim), mask=torch.zeros(batch_size, 1, dtype=torch.bool)
        )

    def example_input(self, config: BenchTextConfig, horizon: int, fps: float) -> np.ndarray:
        return np.random.default_rng(0).standard_normal((12, config.embed_dim)).astype(np.float32)


@contextlib.contextmanager
def bench_modality() -> Iterator[None]:
    """Register the benchmark's modality for the duration of a run (and only then)."""
    from omg_core.plugins import (
        hookimpl,
        list_modalities,
        register_plugin,
        unregister_plugin,
    )

    if BENCH_MODALITY in list_modalities():
        yield
        return

    class _BenchPlugin:
        @hookimpl
        def omg_register_modalities(self, register: Callable[[ModalitySpec], None]) -> None:
            register(BenchTextSpec())

    name = f"omg-bench-{os.getpid()}"
    register_plugin(_BenchPlugin(), name=name)
    try:
        yield
    finally:
        unregister_plugin(name)


