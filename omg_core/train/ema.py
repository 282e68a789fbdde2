"""Exponential moving average of a model's trainable weights.

``shadow ← d · shadow + (1 − d) · θ`` after every optimizer step, in fp32,
with the usual warm-up ``d_n = min(decay, (1 + n) / (10 + n))`` after ``n``
updates so the average is not dominated by the random initialization.
Frozen parameters never change, so they are not tracked; buffers are not
averaged (the model has none that train).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch import Tensor, nn

from omg_core.errors import CheckpointError

__all__ = ["EMA"]


class EMA:
    """Shadow copies of ``model``'s trainable parameters, keyed by their ``named_parameters`` names."""

    def __init__(self, model: nn.Module, decay: float = 0.9999, *, warmup: bool = True) -> None:
        if not 0.0 < decay < 1.0:
            raise ValueError(f"EMA decay must be in (0, 1), got {decay}")
        self.decay = float(decay)
        self.warmup = warmup
        self.num_updates = 0
        self._params = {name: param for name, param in model.named_parameters() if param.requires_grad}
        self.shadow: dict[str, Tensor] = {
            name: param.detach().to(torch.float32).clone() for name, param in self._params.items()
        }

    def current_decay(self) -> float:
        if not self.warmup:
            return self.decay
        return min(self.decay, (1.0 + self.num_updates) / (10.0 + self.num_updates))

    @torch.no_grad()
    def update(self) -> None:
        decay = self.current_decay()
        shadows = list(self.shadow.values())
        params = [self._params[name].detach().to(torch.float32) for name in self.shadow]
        torch._foreach_lerp_(shadows, params, 1.0 - decay)  # shadow += (1 - d) (θ - shadow)
        self.num_updates += 1

    @torch.no_grad()
    def copy_to(self, model: nn.Module) -> None:
        """Write the averaged weights into ``model``'s parameters of the same names."""
        params = dict(model.named_parameters())
        for name, value in self.shadow.items():
            params[name].copy_(value.to(params[name].dtype))

    @contextlib.contextmanager
    def applied(self, model: nn.Module) -> Iterator[nn.Module]:
        """Temporarily swap the averaged weights into ``model`` (restored on exit, also on error)."""
        params = dict(model.named_parameters())
        saved = {name: params[name].detach().clone() for name in self.shadow}
        self.copy_to(model)
        try:
            yield model
        finally:
            with torch.no_grad():
                for name, value in saved.items():
                    params[name].copy_(value)

    # ----------------------------------------------------------------- state

    def state_tensors(self) -> dict[str, Tensor]:
        return {name: value.detach().cpu().contiguous() for name, value in self.shadow.items()}

    def load_state(self, tensors: dict[str, Tensor], num_updates: int) -> None:
        missing = sorted(set(self.shadow) - set(tensors))
        unexpected = sorted(set(tensors) - set(self.shadow))
        if missing or unexpected:
            raise CheckpointError(
                f"EMA state does not match the model's trainable parameters (missing {missing[:5]}, "
                f"unexpected {unexpected[:5]})"
            )
        for name, value in tensors.items():
            if value.shape != self.shadow[name].shape:
                raise CheckpointError(
                    f"EMA state {name!r}: shape {list(value.shape)}, the model has {list(self.shadow[name].shape)}"
                )
            self.shadow[name].copy_(value)
        self.num_updates = int(num_updates)
