"""Fine-tuning a pretrained model for a new (or an existing) modality.

The paper's recipe (app. "Adapting to New Modalities"): reuse the pretrained
backbone and its modalities, attach the new plugin's encoder and its adapter
whose last layer is zero, so the model computes exactly what it did before
until the adapter trains; then train everything (the paper's default) or
only the new modality's modules (``freeze_backbone``). A modality the base
already has is simply trained further.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omg_core.errors import CheckpointError, ConfigError
from omg_core.model.denoiser import OMGDenoiser
from omg_core.model.pretrained import CheckpointConfig, load_pretrained
from omg_core.motion.normalizer import Normalizer
from omg_core.plugins.manager import get_modality, parse_modality_config

__all__ = ["FinetuneSetup", "freeze_all_but", "prepare_finetune", "resolve_base"]

_FINAL_DIR = "final"


@dataclass
class FinetuneSetup:
    """The model to fine-tune and where it came from."""

    model: OMGDenoiser
    normalizer: Normalizer | None
    base_config: CheckpointConfig
    base_path: str
    modality: str
    added: bool  # False: the base already had the modality (training continues it)
    frozen_scalars: int


def resolve_base(path_or_id: str | Path) -> str:
    """A run directory's exported model (``RUN/final`` when ``RUN`` itself has no config.json), else as given."""
    path = Path(path_or_id)
    if path.is_dir() and not (path / "config.json").exists() and (path / _FINAL_DIR / "config.json").is_file():
        return str(path / _FINAL_DIR)
    return str(path_or_id)


def freeze_all_but(model: OMGDenoiser, name: str) -> int:
    """Freeze the backbone and every modality module except ``name``'s; returns the frozen scalar count."""
    frozen = model.freeze_backbone()
    for other, module in model.modality_modules.items():
        if other == name:
            continue
        for param in module.parameters():
            if param.requires_grad:
                param.requires_grad_(False)
                frozen += param.numel()
    return frozen


def prepare_finetune(
    base: str | Path,
    modality: str,
    *,
    modality_overrides: Mapping[str, Any] | None = None,
    freeze_backbone: bool = False,
) -> FinetuneSetup:
    """Load ``base`` and attach (or keep) ``modality``.

    Args:
        base: checkpoint directory, run directory or hub id.
        modality: the modality name (resolved through the plugin registry).
        modality_overrides: fields of the new modality's config (ignored, with an
            error if they differ, when the base already has the modality: its
            weights fix the config).
        freeze_backbone: train only this modality's encoder and adapter.
    """
    spec = get_modality(modality)  # fails early, with the registry's message, for an unknown name
    base_path = resolve_base(base)
    try:
        model, normalizer, base_config = load_pretrained(base_path)
    except CheckpointError as exc:
        raise CheckpointError(f"--from {base}: {exc}") from exc
    overrides = dict(modality_overrides or {})
    added = modality not in model.modality_names
    if added:
        config = spec.config_class.model_validate({**overrides, "kind": modality}) if overrides else None
        try:
            model.add_modality(spec, config)
        except ValueError as exc:
            raise ConfigError(f"modality {modality!r}: invalid config overrides {overrides}: {exc}") from exc
    elif overrides:
        _reconfigure(model, modality, overrides)
    model.train()
    frozen = freeze_all_but(model, modality) if freeze_backbone else 0
    return FinetuneSetup(
        model=model,
        normalizer=normalizer,
        base_config=base_config,
        base_path=base_path,
        modality=modality,
        added=added,
        frozen_scalars=frozen,
    )


def _reconfigure(model: OMGDenoiser, name: str, overrides: Mapping[str, Any]) -> None:
    """Apply config overrides to a modality the model already has, if its trained weights still fit.

    Options that do not shape the weights (dropout, guidance scale) may change; the
    rebuilt module must accept the trained state dict exactly, else the overrides are refused.
    """
    existing = model.modality_configs[name]
    config = parse_modality_config({**existing.model_dump(), **overrides, "kind": name})
    module = model.spec(name).build_module(config, model.config.hidden_dim, model.config.num_layers)
    try:
        module.load_state_dict(model.modality_modules[name].state_dict(), strict=True)
    except RuntimeError as exc:
        raise ConfigError(
            f"the base model already has modality {name!r}; the overrides {dict(overrides)} change the shape of "
            f"its trained weights, so they cannot apply ({str(exc).splitlines()[0]})"
        ) from exc
    param = next(model.backbone.parameters())
    model.modality_modules[name] = module.to(device=param.device, dtype=param.dtype)
    model.modality_configs[name] = config
