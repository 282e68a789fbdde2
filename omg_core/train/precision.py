"""Mixed precision for training: bf16 autocast, with the attention core optionally kept in fp32.

Under CPU autocast ``scaled_dot_product_attention`` runs in bf16, and its
backward on CPU is several times slower than fp32 (measured in
docs/training.md), which cancels bf16's matmul speed-up. :class:`Float32Attention`
is a ``TorchFunctionMode`` that intercepts exactly that call while active and
runs it in fp32 (inputs up-cast, autocast off, output cast back), leaving the
projections, MLPs and everything else to autocast. It is scoped to the
training forward; nothing is patched globally.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch.overrides import TorchFunctionMode

__all__ = ["Float32Attention", "autocast", "use_fp32_attention"]

_LOW_PRECISION = (torch.bfloat16, torch.float16)


class Float32Attention(TorchFunctionMode):
    """Run ``F.scaled_dot_product_attention`` in fp32 when its inputs are bf16/fp16."""

    def __torch_function__(self, func: Any, types: Any, args: tuple = (), kwargs: dict | None = None) -> Any:
        kwargs = kwargs or {}
        if func is F.scaled_dot_product_attention and args and args[0].dtype in _LOW_PRECISION:
            query, key, value, *rest = args
            mask = kwargs.get("attn_mask")
            if mask is not None and mask.is_floating_point():
                kwargs = {**kwargs, "attn_mask": mask.float()}
            with torch.autocast(device_type=query.device.type, enabled=False):
                out = func(query.float(), key.float(), value.float(), *rest, **kwargs)
            return out.to(query.dtype)
        return func(*args, **kwargs)


def resolve_precision(setting: Literal["auto", "bf16", "fp32"], device: torch.device) -> Literal["bf16", "fp32"]:
    """The training precision for ``setting``: ``auto`` is bf16 on CUDA and on CPUs with native bf16 matmuls
    (AMX, AVX-512 BF16, ARM BF16), fp32 elsewhere, where bf16 autocast is several times slower."""
    if setting != "auto":
        return setting
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    if device.type == "cpu":
        from omg_core.devices import cpu_has_fast_bf16

        return "bf16" if cpu_has_fast_bf16() else "fp32"
    return "fp32"


def use_fp32_attention(setting: Literal["auto", "always", "never"], device: torch.device, precision: str) -> bool:
    """Whether :class:`Float32Attention` applies: only under bf16, and for ``auto`` only on CPU."""
    if precision != "bf16" or setting == "never":
        return False
    return setting == "always" or device.type == "cpu"


@contextlib.contextmanager
def autocast(device: torch.device, precision: str, fp32_attention: bool) -> Iterator[None]:
    """The forward-pass precision context of a training or validation step."""
    if precision != "bf16":
        yield
        return
    with torch.autocast(device_type=device.type, dtype=torch.bfloat16):
        if fp32_attention:
            with Float32Attention():
                yield
        else:
            yield
