"""Loading what :meth:`OMG.from_pretrained <omg_core.runtime.pipeline.OMG.from_pretrained>` builds a pipeline from.

A checkpoint directory, a hub id or an official ``.ckpt`` (converted once into the user cache) gives the
model, its normalizer and config; ``dtype`` and ``robot`` are resolved here too.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import torch

from omg_core.errors import CheckpointError, ConfigError
from omg_core.model.denoiser import OMGDenoiser
from omg_core.model.pretrained import CheckpointConfig
from omg_core.motion.g1 import G1
from omg_core.motion.normalizer import Normalizer
from omg_core.runtime.acceleration import AccelerationConfig
from omg_core.runtime.options import _parse_dtype

__all__ = ["load_checkpoint"]


def load_checkpoint(
    path_or_hub_id: str | os.PathLike,
    *,
    device: torch.device | str,
    dtype: torch.dtype | str | None,
    acceleration: AccelerationConfig | None,
    robot: G1 | str | os.PathLike | None,
    import_options: Mapping[str, Any] | None,
) -> tuple[OMGDenoiser, Normalizer, CheckpointConfig, str | os.PathLike, AccelerationConfig, G1 | None]:
    """(model, normalizer, config, resolved path, acceleration, robot) for ``OMG.from_pretrained`` (its arguments)."""
    from omg_core.devices import parse_device
    from omg_core.model.pretrained import load_pretrained

    device = parse_device(device)  # a bad --device is a one-line error before any loading
    if str(path_or_hub_id).endswith(".ckpt"):
        from omg_core.official.cache import imported_checkpoint_dir

        path_or_hub_id = imported_checkpoint_dir(path_or_hub_id, **dict(import_options or {}))
    elif import_options:
        raise ConfigError("import_options apply to an official .ckpt file only")
    model, normalizer, config = load_pretrained(path_or_hub_id, device=device)
    if normalizer is None:
        raise CheckpointError(
            f"{path_or_hub_id}: the checkpoint has no normalizer.safetensors; generation needs the feature "
            "statistics the model was trained with (save_pretrained(..., normalizer=...))"
        )
    acceleration = acceleration if acceleration is not None else AccelerationConfig.auto()
    if dtype is not None:
        # An explicit dtype is a choice of the PyTorch backend's precision: auto does not override it.
        update: dict[str, Any] = {"precision": _parse_dtype(dtype)}
        if acceleration.backend == "auto":
            update["backend"] = "torch"
        acceleration = acceleration.model_copy(update=update)
    g1 = robot if isinstance(robot, G1) or robot is None else G1.load(robot)
    return model, normalizer, config, path_or_hub_id, acceleration, g1
