"""The conditional denoiser x0_θ(x_t, τ, history, C_s): backbone + one plugin module per modality.

:class:`OMGDenoiser` is what trainers train, guiders call and checkpoints
store. It owns a modality-agnostic :class:`~omg_core.model.dit.MotionDiT` and,
for every modality it was built with, the plugin's
:class:`~omg_core.plugins.spec.ModalityModule` (encoder + adapter). It never
looks at a modality's name to decide what to do: the interface declared by the
spec picks the path (context tokens or frame modulation).

Conditions arrive as ``{name: Condition}``; the motion history travels under
:data:`~omg_core.conditioning.HISTORY_KEY` (``"history"``) with value
``[B,L,125]`` so that batched guidance can repeat it like any other input.

The denoiser is given its modalities' specs; it never asks the global plugin
registry. Resolve names or config dicts with
:func:`omg_core.plugins.resolve_modalities` where the model is built::

    OMGDenoiser("tiny", resolve_modalities(["text", {"kind": "audio", "dropout": 0.2}]))
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Union

import torch
from torch import Tensor, nn

from omg_core.conditioning import HISTORY_KEY, Condition, ContextTokens, FrameModulation, ModelInputError, drop
from omg_core.errors import ConfigError
from omg_core.model.config import MotionDiTConfig
from omg_core.model.dit import ContextCache, MotionDiT
from omg_core.model.layers import weight_decay_groups
from omg_core.plugins.spec import ModalityConfig, ModalityModule, ModalitySpec

__all__ = ["OMGDenoiser", "EncodedConditions", "ModalityBinding"]

ModalityBinding = Union[ModalitySpec, tuple[ModalitySpec, ModalityConfig]]
"""A modality as the denoiser takes it: its spec (default config) or ``(spec, config)``."""


class EncodedConditions:
    """Everything a denoising step needs that does not change across steps of one chunk.

    cache:       the backbone's :class:`ContextCache` (history + context tokens, per-layer K/V).
    modulations: the frame modalities' :class:`FrameModulation` objects.
    Computing this once per chunk instead of once per step is the runtime's "context caching".
    """

    __slots__ = ("cache", "modulations")

    def __init__(self, cache: ContextCache, modulations: tuple[FrameModulation, ...]) -> None:
        self.cache = cache
        self.modulations = modulations


class OMGDenoiser(nn.Module):
    """MotionDiT plus the plugins' encoders and adapters.

    Args:
        backbone: the backbone config (or a preset name such as ``"tiny"``).
        modalities: the modalities' specs, each alone (its default config) or as
            ``(spec, config)``; each is built with its spec's ``build_module``.
            :func:`omg_core.plugins.resolve_modalities` turns names and config
            dicts into these through the plugin registry.
    """

    def __init__(self, backbone: MotionDiTConfig | str, modalities: Iterable[ModalityBinding] = ()) -> None:
        super().__init__()
        config = MotionDiTConfig.from_preset(backbone) if isinstance(backbone, str) else backbone
        self.backbone = MotionDiT(config)
        self.modality_modules = nn.ModuleDict()
        self.modality_configs: dict[str, ModalityConfig] = {}
        self.modality_specs: dict[str, ModalitySpec] = {}
        for modality in modalities:
            spec, modality_config = modality if isinstance(modality, tuple) else (modality, None)
            self.add_modality(spec, modality_config)

    # ----------------------------------------------------------------- structure

    @property
    def config(self) -> MotionDiTConfig:
        return self.backbone.config

    @property
    def modality_names(self) -> list[str]:
        return list(self.modality_configs)

    def spec(self, name: str) -> ModalitySpec:
        """The spec this model was built with for modality ``name``."""
        self._check_known(name)
        return self.modality_specs[name]

    def add_modality(self, spec: ModalitySpec, config: ModalityConfig | None = None) -> ModalityModule:
        """Attach a modality: its encoder and (zero-initialized) adapter join this model.

        ``config`` defaults to the spec's default config. Attaching to a trained backbone
        leaves the model's output unchanged until the adapter trains, because every
        adapter's last layer starts at zero.
        """
        if not isinstance(spec, ModalitySpec):
            raise ConfigError(
                f"OMGDenoiser: expected a ModalitySpec or (spec, config), got {type(spec).__name__} {spec!r}; "
                "resolve modality names and config dicts with omg_core.plugins.resolve_modalities"
            )
        config = spec.default_config() if config is None else config
        if not isinstance(config, spec.config_class):
            raise ConfigError(
                f"modality {spec.name!r}: expected a {spec.config_class.__name__}, got {type(config).__name__}"
            )
        name = config.kind
        if name in self.modality_configs:
            raise ConfigError(f"modality {name!r} is already part of this model")
        module = spec.build_module(config, self.config.hidden_dim, self.config.num_layers)
        param = next(self.backbone.parameters())
        self.modality_modules[name] = module.to(device=param.device, dtype=param.dtype)
        self.modality_configs[name] = config
        self.modality_specs[name] = spec
        return module

    def freeze_backbone(self) -> int:
        """Freeze the MotionDiT only (plugins stay trainable); returns the number of frozen scalars."""
        return self.backbone.freeze_backbone()

    def num_parameters(self, trainable_only: bool = False) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)

    def optimizer_groups(self, weight_decay: float) -> list[dict]:
        """AdamW parameter groups over all trainable parameters (backbone and plugins)."""
        return weight_decay_groups([self.backbone, *self.modality_modules.values()], weight_decay)

    # ------------------------------------------------------------------- dropout

    def dropout_keep(self, name: str, batch_size: int, generator: torch.Generator | None = None) -> Tensor:
        """[B] bool: which samples keep modality ``name`` this training step (p = its config's dropout)."""
        p = self.modality_configs[name].dropout
        device = next(self.backbone.parameters()).device
        draws = torch.rand(batch_size, generator=generator)  # CPU generator: same draws on any device
        return (draws >= p).to(device)

    def apply_modality_dropout(
        self, conditions: Mapping[str, Condition], generator: torch.Generator | None = None
    ) -> dict[str, Condition]:
        """Training-time modality dropout through the same ``drop`` path as the CFG null branch."""
        dropped: dict[str, Condition] = {}
        for name, condition in conditions.items():
            if name == HISTORY_KEY:
                dropped[name] = condition
                continue
            self._check_known(name)
            dropped[name] = drop(condition, self.dropout_keep(name, condition.batch_size, generator))
        return dropped

    # ------------------------------------------------------------------- forward

    def encode_conditions(self, conditions: Mapping[str, Condition]) -> EncodedConditions:
        """History and modality conditions -> cross-attention cache + frame modulations."""
        if HISTORY_KEY not in conditions:
            raise ModelInputError(
                f"conditions: missing {HISTORY_KEY!r} (the motion history, value [B,{self.config.history_len},"
                f"{self.config.feature_dim}] normalized features)"
            )
        history = conditions[HISTORY_KEY].value
        context: list[ContextTokens] = []
        modulations: list[FrameModulation] = []
        for name, condition in conditions.items():
            if name == HISTORY_KEY:
                continue
            self._check_known(name)
            if condition.batch_size != history.shape[0]:
                raise ModelInputError(
                    f"conditions[{name!r}]: batch {condition.batch_size} does not match the history's "
                    f"batch {history.shape[0]}"
                )
            out = self.modality_modules[name](condition)
            if isinstance(out, ContextTokens):
                context.append(out)
            elif isinstance(out, FrameModulation):
                modulations.append(out)
            else:
                raise ModelInputError(
                    f"modality {name!r}: its module returned {type(out).__name__}, expected ContextTokens "
                    "or FrameModulation"
                )
        cache = self.backbone.encode_context(history, context)
        return EncodedConditions(cache, tuple(modulations))

    def denoise(
        self, x_t: Tensor, t: Tensor, encoded: EncodedConditions, *, frame_valid: Tensor | None = None
    ) -> Tensor:
        """x_t [B,H,F], t [B] or [B,H] -> x0_hat [B,H,F] from precomputed conditions.

        frame_valid: [B,H] bool, False on padded frames (None: every frame is real).
        """
        return self.backbone.denoise(x_t, t, encoded.cache, encoded.modulations, frame_valid=frame_valid)

    def forward(
        self, x_t: Tensor, t: Tensor, conditions: Mapping[str, Condition], *, frame_valid: Tensor | None = None
    ) -> Tensor:
        """x0_hat [B,H,F]: the ``model_fn`` signature guidance and samplers call."""
        return self.denoise(x_t, t, self.encode_conditions(conditions), frame_valid=frame_valid)

    # ------------------------------------------------------------------- helpers

    def null_conditions(self, batch_size: int, names: Sequence[str] | None = None) -> dict[str, Condition]:
        """Null Conditions (all masks False) for ``names`` (default: every modality of the model)."""
        device = next(self.backbone.parameters()).device
        out = {}
        for name in names if names is not None else self.modality_names:
            self._check_known(name)
            spec = self.modality_specs[name]
            out[name] = spec.null_condition(self.modality_configs[name], batch_size, self.config.horizon)
            out[name] = out[name].to(device)
        return out

    def _check_known(self, name: str) -> None:
        if name not in self.modality_configs:
            have = ", ".join(self.modality_names) or "none"
            raise ModelInputError(f"condition {name!r} is not a modality of this model (it has: {have})")

