"""The contract every conditioning modality implements: :class:`ModalitySpec`.

A plugin registers one :class:`ModalitySpec` instance per modality through the
``omg_register_modalities`` hook. The trainer, the pipeline and the CLI see
modalities only through this class, so it is the complete list of what a
modality has to provide:

* what it is: :attr:`~ModalitySpec.name`, :attr:`~ModalitySpec.interface`
  (``"context"`` tokens or ``"frame"``-aligned modulation) and a typed pydantic
  config (:attr:`~ModalitySpec.config_class`, a :class:`ModalityConfig`);
* how raw input becomes a batched :class:`~omg_core.conditioning.Condition`
  (:meth:`~ModalitySpec.preprocess`, :meth:`~ModalitySpec.collate`) and what an
  absent modality feeds (:meth:`~ModalitySpec.null_condition`);
* which trainable modules turn a Condition into what the backbone consumes
  (:meth:`~ModalitySpec.build_encoder`, :meth:`~ModalitySpec.build_adapter`,
  combined by :class:`ModalityModule`);
* optionally, the recorded per-frame signals it stores in datasets
  (:attr:`~ModalitySpec.signals`, :class:`~omg_core.plugins.signals.SignalSpec`) and
  how a batch of them becomes its Condition (:meth:`~ModalitySpec.from_signals`);
* optionally, how the modality is derived from the motion itself when a
  dataset lacks it (:meth:`~ModalitySpec.from_motion` on a :class:`MotionWindow`:
  a proxy such as VR keypoints or waypoints, so ``omg finetune --modality NAME``
  trains on real targets from plain G1 motion), and how a command-line value
  becomes a raw input (:meth:`~ModalitySpec.from_cli`).

``omg_core.testing.check_modality`` runs the whole contract against a spec.
"""

from __future__ import annotations

import keyword
import math
import re
import typing
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
from pydantic import BaseModel, ConfigDict, Field, field_validator
from torch import nn

from omg_core.conditioning import Condition, ContextTokens, FrameModulation
from omg_core.errors import OMGError, PluginError
from omg_core.plugins.signals import SignalSpec, validate_signal_spec

__all__ = [
    "INTERFACES",
    "OfficialKeys",
    "RESERVED_MODALITY_NAMES",
    "ConditionError",
    "Interface",
    "ModalityConfig",
    "ModalityModule",
    "ModalitySpec",
    "MotionWindow",
    "derives_from_motion",
    "validate_derived_condition",
    "validate_modality_name",
    "validate_modality_spec",
]

Interface = Literal["context", "frame"]
INTERFACES: tuple[str, ...] = typing.get_args(Interface)

# "history" names the core's own history tokens (always kept by guidance), so no modality may take it.
RESERVED_MODALITY_NAMES: frozenset[str] = frozenset({"history"})

_NAME_PATTERN = re.compile(r"[a-z][a-z0-9_]*")
_MAX_NAME_LENGTH = 64


class ConditionError(OMGError, ValueError):
    """A modality's raw input or Condition has the wrong shape, dtype or batch layout."""


class ModalityConfig(BaseModel):
    """Base of every modality's typed config (one pydantic model per modality).

    A subclass narrows ``kind`` to ``Literal["<modality name>"]`` with that name
    as its default, and adds the modality's own dims and options. Configs are
    stored in checkpoints with ``model_dump_json()`` and read back through the
    plugin registry by their ``kind`` (``omg_core.plugins.parse_modality_config``),
    never by evaluating code.
    """

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    kind: str = Field(description="The modality name; subclasses narrow it to Literal['<name>'].")
    dropout: float = Field(
        0.1,
        ge=0.0,
        le=1.0,
        description="Training-time probability of dropping this modality per sample (CFG null branch).",
    )
    guidance_scale: float = Field(
        1.0,
        ge=0.0,
        description="Default classifier-free guidance scale of this modality's branch at inference.",
    )
    solo_guidance_scale: float | None = Field(
        None,
        ge=0.0,
        description="The single global guidance scale used when this modality is a plan's only condition "
        "(None: the paper's single-modality default 2.5).",
    )

    # Field validators are inherited by name, so the ranges hold even when a subclass redefines
    # the field with only a new default (``dropout: float = 0.3``), which drops Field(ge=, le=).
    @field_validator("dropout")
    @classmethod
    def _dropout_is_probability(cls, value: float) -> float:
        if not (0.0 <= value <= 1.0):
            raise ValueError(f"dropout must be a probability in [0, 1], got {value}")
        return value

    @field_validator("guidance_scale", "solo_guidance_scale")
    @classmethod
    def _guidance_scale_is_non_negative(cls, value: float | None) -> float | None:
        if value is not None and not (math.isfinite(value) and value >= 0.0):
            raise ValueError(f"guidance scales must be finite and >= 0, got {value}")
        return value


@dataclass(frozen=True)
class OfficialKeys:
    """Where a modality's weights live in an official OMG release checkpoint (``omg import official``).

    keys: pairs ``(official key, key in this modality's ModalityModule state_dict)``; ``{layer}`` in
        both stands for every block index. Import copies each tensor; export writes it back.
    detect: an official key (no ``{layer}``) whose presence means the checkpoint has this modality.
    absent_keys: official keys (``{layer}`` allowed) that the release's denoiser holds even when it was
        built without this modality (never trained, zero); import ignores them then, export writes zeros.
    options: extra ``omg import official`` options this modality reads, ``(option, description)`` pairs
        (e.g. ``("text-encoder", "local T5 directory")``); passed to :meth:`ModalitySpec.official_config`.
    frozen: official key prefixes of a frozen pretrained encoder the plugin loads itself (e.g. the
        release's T5); import drops them, export does not write them.
    """

    keys: tuple[tuple[str, str], ...]
    detect: str
    absent_keys: tuple[str, ...] = ()
    options: tuple[tuple[str, str], ...] = ()
    frozen: tuple[str, ...] = ()
    onnx_inputs: tuple[str, str] | None = None
    onnx_stage: Literal["module", "adapter"] = "module"

    def expand(self, num_layers: int) -> list[tuple[str, str]]:
        """``keys`` with ``{layer}`` expanded over the blocks, in order."""
        out: list[tuple[str, str]] = []
        for official, ours in self.keys:
            layers = range(num_layers) if "{layer}" in official else (None,)
            out.extend((official.format(layer=i), ours.format(layer=i)) for i in layers)
        return out

    def expand_absent(self, num_layers: int) -> list[str]:
        out: list[str] = []
        for official in self.absent_keys:
            layers = range(num_layers) if "{layer}" in official else (None,)
            out.extend(official.format(layer=i) for i in layers)
        return out


@dataclass(frozen=True)
class MotionWindow:
    """The motion of a batch of training windows, handed to :meth:`ModalitySpec.from_motion`.

    qpos:        [B,L+H,36] float32 world-frame G1 qpos (wxyz), the L history frames then the H future frames.
    anchor_qpos: [B,36] the anchor, i.e. the last history frame (``qpos[:, L-1]``): the canonical frame
                 the model's features (and frame-aligned conditions) are expressed in.
    history_len: L (10 by default); ``horizon`` H is the rest.
    fps:         motion frame rate (30).
    """

    qpos: torch.Tensor
    anchor_qpos: torch.Tensor
    history_len: int
    fps: float

    def __post_init__(self) -> None:
        qpos, anchor = self.qpos, self.anchor_qpos
        if not isinstance(qpos, torch.Tensor) or qpos.dim() != 3 or qpos.shape[-1] != 36:
            got = list(qpos.shape) if isinstance(qpos, torch.Tensor) else type(qpos).__name__
            raise ConditionError(f"MotionWindow.qpos: expected [B,L+H,36] world-frame qpos, got {got}")
        if not (0 < self.history_len < qpos.shape[1]):
            raise ConditionError(
                f"MotionWindow.history_len: expected 0 < L < {qpos.shape[1]} (qpos frames), got {self.history_len}"
            )
        if not isinstance(anchor, torch.Tensor) or tuple(anchor.shape) != (qpos.shape[0], 36):
            got = list(anchor.shape) if isinstance(anchor, torch.Tensor) else type(anchor).__name__
            raise ConditionError(f"MotionWindow.anchor_qpos: expected [{qpos.shape[0]},36], got {got}")
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise ConditionError(f"MotionWindow.fps: expected a finite rate > 0, got {self.fps!r}")

    @property
    def batch_size(self) -> int:
        return int(self.qpos.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.qpos.shape[1]) - self.history_len

    @property
    def history_qpos(self) -> torch.Tensor:
        """[B,L,36] the history frames."""
        return self.qpos[:, : self.history_len]

    @property
    def future_qpos(self) -> torch.Tensor:
        """[B,H,36] the future frames the model learns to generate (what a derived condition describes)."""
        return self.qpos[:, self.history_len :]


class ModalitySpec(ABC):
    """What a conditioning modality provides to the core.

    Subclasses set the three class attributes and implement the abstract
    methods; one instance is registered per modality. Methods receive the
    modality's config explicitly, so a spec holds no per-run state.

    Attributes:
        name: the modality name: a lowercase identifier (``[a-z][a-z0-9_]*``),
            unique across installed plugins, used on the CLI (``--modalities``,
            ``--guidance name=3``) and as the key of its Condition everywhere.
        interface: ``"frame"``: per-frame features aligned with the H future
            frames, turned by the adapter into per-layer FiLM / AdaLN
            modulation; ``"context"``: tokens appended to the cross-attention
            context.
        config_class: the :class:`ModalityConfig` subclass for this modality;
            its ``kind`` field is ``Literal[name]`` with default ``name`` and
            every field has a default.
    """

    name: str
    interface: Interface
    config_class: type[ModalityConfig]
    # recorded per-frame signals this modality stores in datasets (see omg_core.plugins.signals)
    signals: tuple[SignalSpec, ...] = ()
    # one line for ``omg generate --help`` (``--NAME VALUE``): what VALUE is
    cli_help: str = ""
    # extra ``omg generate`` options of this modality, ``(option, help)``: given as ``--NAME-OPTION VALUE``
    cli_options: tuple[tuple[str, str], ...] = ()

    def default_config(self) -> ModalityConfig:
        """The config used when the user gives none (the paper's settings for built-ins)."""
        return self.config_class()

    @abstractmethod
    def input_dim(self, config: ModalityConfig) -> int:
        """Raw per-frame (frame) or per-token (context) feature size, e.g. 35 for audio, 18 for Pico keypoints."""

    @abstractmethod
    def preprocess(self, raw: Any, config: ModalityConfig, *, horizon: int, fps: float) -> Condition:
        """Turn one unbatched raw input into a batch-of-1 Condition.

        ``raw`` is whatever the modality accepts from users (a WAV path, a
        string, an array). ``horizon`` is the number of future frames H and
        ``fps`` the motion frame rate. Frame modalities return ``value``
        ``[1,H,input_dim]`` and a bool ``mask`` ``[1,H]`` (False for frames the
        input does not cover); context modalities return ``value`` with batch
        first and a bool ``mask`` ``[1]`` or ``[1,N]``. Malformed input raises
        :class:`ConditionError` (or another ``OMGError``) naming the input.
        """

    def collate(self, conditions: Sequence[Condition]) -> Condition:
        """Batch Conditions (each batch-first) into one; the default concatenates along the batch dimension.

        Override it when inputs of one batch differ in size (e.g. pad variable
        token counts and extend the mask).
        """
        if len(conditions) == 0:
            raise ConditionError(f"modality {self.name!r}: collate() needs at least one Condition")
        first = conditions[0]
        for index, condition in enumerate(conditions[1:], start=1):
            if condition.value.shape[1:] != first.value.shape[1:] or condition.mask.shape[1:] != first.mask.shape[1:]:
                raise ConditionError(
                    f"modality {self.name!r}: cannot collate condition {index} with condition 0: "
                    f"value {list(condition.value.shape)} vs {list(first.value.shape)}, "
                    f"mask {list(condition.mask.shape)} vs {list(first.mask.shape)} must agree beyond the batch "
                    "dimension (override collate() to pad)"
                )
            extra_keys = set(condition.extra or {})
            if extra_keys != set(first.extra or {}):
                raise ConditionError(
                    f"modality {self.name!r}: cannot collate condition {index} with condition 0: "
                    f"extra keys {sorted(extra_keys)} vs {sorted(first.extra or {})}"
                )
        value = torch.cat([condition.value for condition in conditions], dim=0)
        mask = torch.cat([condition.mask for condition in conditions], dim=0)
        extra = None
        if first.extra is not None:
            extra = {key: torch.cat([condition.extra[key] for condition in conditions], dim=0) for key in first.extra}  # type: ignore[index]
        return Condition(value=value, mask=mask, extra=extra)

    @abstractmethod
    def build_encoder(self, config: ModalityConfig, hidden_dim: int) -> nn.Module:
        """The module that encodes a batched Condition.

        Frame modalities: ``encoder(condition) -> Tensor [B,H,Dm]`` (the mask
        passes through unchanged to the adapter). Context modalities:
        ``encoder(condition) -> ContextTokens`` with tokens ``[B,N,De]`` and a
        bool mask ``[B,N]``. ``hidden_dim`` is the backbone width D, which the
        encoder may use as its output size. A frozen pretrained encoder (e.g.
        T5) sets ``requires_grad_(False)`` on its own parameters.
        """

    @abstractmethod
    def build_adapter(self, config: ModalityConfig, hidden_dim: int, num_layers: int) -> nn.Module:
        """The module between the encoder and the backbone, called as ``adapter(features, mask)``.

        Frame modalities: a zero-initialized FiLM or AdaLN adapter (e.g.
        ``omg_core.model.adapters.FiLMAdapter``) mapping features ``[B,H,Dm]``
        and mask ``[B,H]`` to a :class:`FrameModulation` with params
        ``[B,num_layers,H,k*hidden_dim]`` that are exactly zero when freshly
        built, so a new modality leaves the backbone's output unchanged.
        Context modalities: a projector (e.g. ``ContextProjector``) mapping
        tokens ``[B,N,De]`` and mask ``[B,N]`` to :class:`ContextTokens` of
        width ``hidden_dim``, with an optional learnable gate (the tokens then get their own gated cross-attention).
        """

    @abstractmethod
    def null_condition(self, config: ModalityConfig, batch_size: int, horizon: int) -> Condition:
        """What an absent modality feeds: a Condition of ``batch_size`` whose mask is all False.

        Its tensors must collate with real Conditions of the same horizon, so
        that conditioned and null samples can share one batched forward.
        """

    @abstractmethod
    def example_input(self, config: ModalityConfig, horizon: int, fps: float) -> Any:
        """A small raw input in the real user-facing format, accepted by :meth:`preprocess`.

        Used by the contract tests (``omg_core.testing.check_modality``); it
        may create a file (e.g. a short WAV) in a temporary directory.
        """

    def from_motion(self, window: MotionWindow, config: ModalityConfig) -> Condition | None:
        """Optional: the batched Condition this modality would have for the motion of ``window``, or None.

        Training calls it for a modality the batch lacks (a dataset of plain
        G1 motion has no VR keypoints or waypoints), so that fine-tuning gets
        targets derived from the motion itself (a *proxy*) instead of the null
        condition. Return what :meth:`preprocess` + :meth:`collate` would give
        for ``window.batch_size`` samples: frame modalities ``value``
        ``[B,H,input_dim]`` in the anchor's canonical frame and a bool mask
        ``[B,H]`` or ``[B]``; context modalities batch-first with a mask ``[B]``
        or ``[B,N]``. It must be deterministic. The default returns None: the
        modality cannot be derived, and absent samples get
        :meth:`null_condition`.
        """
        return None

    def from_signals(
        self, signals: Mapping[str, Condition], window: MotionWindow | None, config: ModalityConfig
    ) -> Condition | None:
        """Optional: the batched Condition of this modality from its stored :attr:`signals`, or None.

        ``signals`` maps each declared signal name to ``Condition(value [B,H,channels] float32, mask [B,H] bool)``
        over the window's H future frames as the dataset stores them (resampled to the dataset's rate, zeros where
        the mask is False); ``window`` is the batch's motion (None when the batch has no ``qpos``), for signals that
        need the anchor frame (e.g. world-frame positions made canonical). Return what :meth:`preprocess` +
        :meth:`collate` would give. The default handles the common case: a frame modality with one signal of
        ``input_dim`` channels is fed as it is stored.
        """
        if self.interface != "frame" or len(self.signals) != 1:
            raise ConditionError(
                f"modality {self.name!r}: declares signals {[s.name for s in self.signals]}; override from_signals() "
                "to turn them into its Condition (the default takes one signal of a frame modality)"
            )
        signal = self.signals[0]
        stored = signals[signal.name]
        if stored.value.shape[-1] != self.input_dim(config):
            raise ConditionError(
                f"modality {self.name!r}: signal {signal.name!r} has {stored.value.shape[-1]} channels, input_dim is "
                f"{self.input_dim(config)}; override from_signals() to map one to the other"
            )
        return Condition(value=stored.value.to(torch.float32), mask=stored.mask)

    def from_cli(self, value: str) -> Any:
        """The raw input for a command-line value (``omg generate --NAME VALUE`` / ``--input NAME=VALUE``).

        The default passes the string through (a prompt, a path that
        :meth:`preprocess` opens). Override it to load a file into an object
        the runtime can re-anchor at every plan (one with ``with_anchor()``, or
        a mapping), with errors naming the file.
        """
        return value

    def from_cli_options(self, value: str, options: Mapping[str, str]) -> Any:
        """The raw input for ``--NAME VALUE`` given with some of this modality's :attr:`cli_options`.

        ``options`` maps option names to the strings given (``--human-ref-fps 60`` -> ``{"fps": "60"}``). Override it
        when the modality declares ``cli_options``; the default refuses options.
        """
        if options:
            raise ConditionError(f"modality {self.name!r} takes no command-line options, got {sorted(options)}")
        return self.from_cli(value)
    def tasks(self) -> Mapping[str, Any]:
        """Optional: tasks this modality provides, by name (``omg eval --task NAME``, ``omg data`` generators).

        Each value is an object with ``evaluate(model, request, progress) -> dict`` (a JSON-able report)
        and, when the task makes its own training data, ``generate_data(out, options, progress) -> dict``;
        see :mod:`omg_core.eval.experiment_tasks`. The default provides none.
        """
        return {}

    def official_keys(self) -> OfficialKeys | None:
        """Optional: this modality's place in official OMG release checkpoints (None: it has none)."""
        return None

    def official_config(self, shapes: dict[str, tuple[int, ...]], options: dict[str, str]) -> ModalityConfig:
        """The config of this modality in an imported official checkpoint.

        ``shapes`` maps every official state-dict key to its shape; ``options`` holds the values of the
        options named in :attr:`OfficialKeys.options` that the user gave.
        """
        raise PluginError(f"modality {self.name!r} has no official counterpart")

    def official_onnx_metadata(self, config: ModalityConfig | None) -> dict[str, Any]:
        """This modality's fields of the release's ONNX metadata (``omg_export_metadata``); ``config`` None: the
        model has no such modality. Default: none."""
        return {}

    def build_module(self, config: ModalityConfig, hidden_dim: int, num_layers: int) -> ModalityModule:
        """Encoder and adapter in one module, applied the way the backbone expects (see :class:`ModalityModule`)."""
        return ModalityModule(
            self.interface,
            self.build_encoder(config, hidden_dim),
            self.build_adapter(config, hidden_dim, num_layers),
        )

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={getattr(self, 'name', None)!r}, interface={getattr(self, 'interface', None)!r})"


class ModalityModule(nn.Module):
    """A modality's trainable part: ``encoder`` then ``adapter``, with the one calling convention.

    ``forward(condition)`` returns a :class:`FrameModulation` for frame
    modalities and :class:`ContextTokens` (hidden width) for context ones. Its
    ``state_dict`` (keys ``encoder.*`` and ``adapter.*``) is what a checkpoint
    stores per plugin.
    """

    def __init__(self, interface: Interface, encoder: nn.Module, adapter: nn.Module) -> None:
        super().__init__()
        if interface not in INTERFACES:
            raise PluginError(f"interface must be one of {list(INTERFACES)}, got {interface!r}")
        self.interface = interface
        self.encoder = encoder
        self.adapter = adapter

    def forward(self, condition: Condition) -> FrameModulation | ContextTokens:
        if self.interface == "frame":
            features = self.encoder(condition)  # [B,H,Dm]
            return self.adapter(features, condition.mask)
        encoded: ContextTokens = self.encoder(condition)  # tokens [B,N,De], mask [B,N]
        return self.adapter(encoded.tokens, encoded.mask)


def derives_from_motion(spec: ModalitySpec) -> bool:
    """Whether ``spec`` implements :meth:`ModalitySpec.from_motion` (overrides the default)."""
    return getattr(type(spec), "from_motion", None) is not ModalitySpec.from_motion


def validate_derived_condition(
    spec: ModalitySpec, config: ModalityConfig, condition: object, *, batch_size: int, horizon: int, where: str = ""
) -> Condition:
    """Check what ``spec.from_motion`` returned; raise PluginError naming the modality (and ``where``, its plugin).

    Frame modalities: value ``[B,H,input_dim]`` (floating, finite) and a bool mask
    ``[B,H]`` or ``[B]``; context modalities: value batch-first ``[B,...]`` and a
    mask ``[B]`` or ``[B,N]``.
    """
    label = f"modality {spec.name!r}{f' ({where})' if where else ''}: from_motion()"
    if not isinstance(condition, Condition):
        raise PluginError(f"{label} must return a Condition or None, got {type(condition).__name__}")
    value, mask = condition.value, condition.mask
    if value.shape[0] != batch_size:
        raise PluginError(f"{label}: expected batch {batch_size}, got value {list(value.shape)}")
    if spec.interface == "frame":
        dim = spec.input_dim(config)
        if value.dim() != 3 or tuple(value.shape[1:]) != (horizon, dim):
            raise PluginError(
                f"{label}: a frame modality's value must be [B,H,input_dim] = [{batch_size},{horizon},{dim}], "
                f"got {list(value.shape)}"
            )
        if tuple(mask.shape) not in ((batch_size, horizon), (batch_size,)):
            raise PluginError(f"{label}: mask must be [{batch_size},{horizon}] or [{batch_size}], got {list(mask.shape)}")
    elif mask.dim() == 2 and (value.dim() < 2 or mask.shape[1] != value.shape[1]):
        raise PluginError(f"{label}: a [B,N] mask must match value [B,N,...], got {list(mask.shape)} vs {list(value.shape)}")
    if value.is_floating_point() and not bool(torch.isfinite(value).all()):
        raise PluginError(f"{label}: value has non-finite entries")
    return condition


def validate_modality_name(name: object) -> str:
    """Return ``name`` if it is a valid modality name, else raise PluginError saying why."""
    if not isinstance(name, str):
        raise PluginError(f"modality name must be a str, got {type(name).__name__} {name!r}")
    if not _NAME_PATTERN.fullmatch(name) or keyword.iskeyword(name) or len(name) > _MAX_NAME_LENGTH:
        raise PluginError(
            f"invalid modality name {name!r}: expected a lowercase identifier matching [a-z][a-z0-9_]* "
            f"of at most {_MAX_NAME_LENGTH} characters and not a Python keyword"
        )
    if name in RESERVED_MODALITY_NAMES:
        raise PluginError(
            f"modality name {name!r} is reserved by the core (reserved: {sorted(RESERVED_MODALITY_NAMES)})"
        )
    return name


def validate_modality_spec(spec: object) -> ModalitySpec:
    """Check the static part of the contract (cheap; run for every registered spec).

    Raises PluginError naming the spec and the offending member. The runtime
    part (preprocess, modules, shapes, zero-init) is checked by
    ``omg_core.testing.check_modality``.
    """
    if isinstance(spec, type) and issubclass(spec, ModalitySpec):
        raise PluginError(
            f"register() got the class {spec.__name__}; register an instance: register({spec.__name__}())"
        )
    if not isinstance(spec, ModalitySpec):
        raise PluginError(f"register() expects a ModalitySpec instance, got {type(spec).__name__} {spec!r}")
    label = type(spec).__name__
    for attribute in ("name", "interface", "config_class"):
        if not hasattr(spec, attribute):
            raise PluginError(f"{label}: missing required attribute {attribute!r}")
    name = spec.name
    try:
        validate_modality_name(name)
    except PluginError as exc:
        raise PluginError(f"{label}.name: {exc}") from None
    label = f"modality {name!r} ({type(spec).__name__})"
    if spec.interface not in INTERFACES:
        raise PluginError(f"{label}: interface must be one of {list(INTERFACES)}, got {spec.interface!r}")

    config_class = spec.config_class
    if not (isinstance(config_class, type) and issubclass(config_class, ModalityConfig)):
        raise PluginError(f"{label}: config_class must be a ModalityConfig subclass, got {config_class!r}")
    if config_class is ModalityConfig:
        raise PluginError(f"{label}: config_class must be a subclass of ModalityConfig with kind: Literal[{name!r}]")
    if config_class.model_config.get("extra") != "forbid":
        raise PluginError(f"{label}: {config_class.__name__}.model_config must keep extra='forbid'")
    kind_field = config_class.model_fields.get("kind")
    kind_annotation = None if kind_field is None else kind_field.annotation
    if typing.get_origin(kind_annotation) is not Literal or typing.get_args(kind_annotation) != (name,):
        raise PluginError(
            f"{label}: {config_class.__name__}.kind must be declared as kind: Literal[{name!r}] = {name!r}, "
            f"got {kind_annotation!r}"
        )

    try:
        config = spec.default_config()
    except Exception as exc:
        raise PluginError(f"{label}: default_config() raised {type(exc).__name__}: {exc}") from exc
    if not isinstance(config, config_class):
        raise PluginError(
            f"{label}: default_config() must return a {config_class.__name__}, got {type(config).__name__}"
        )
    if config.kind != name:
        raise PluginError(f"{label}: default_config().kind is {config.kind!r}, expected {name!r}")

    try:
        dim = spec.input_dim(config)
    except Exception as exc:
        raise PluginError(f"{label}: input_dim(default_config()) raised {type(exc).__name__}: {exc}") from exc
    if isinstance(dim, bool) or not isinstance(dim, int) or dim <= 0:
        raise PluginError(f"{label}: input_dim() must return a positive int, got {dim!r}")
    signals = spec.signals
    if not isinstance(signals, tuple):
        raise PluginError(f"{label}: signals must be a tuple of SignalSpec, got {type(signals).__name__}")
    seen: set[str] = set()
    for signal in signals:
        validate_signal_spec(signal, label)
        if signal.name in seen:
            raise PluginError(f"{label}: signal {signal.name!r} is declared twice")
        seen.add(signal.name)
    if not isinstance(spec.cli_help, str):
        raise PluginError(f"{label}: cli_help must be a string, got {type(spec.cli_help).__name__}")
    options = spec.cli_options
    if not isinstance(options, tuple) or not all(
        isinstance(entry, tuple)
        and len(entry) == 2
        and isinstance(entry[0], str)
        and _NAME_PATTERN.fullmatch(entry[0]) is not None
        and isinstance(entry[1], str)
        for entry in options
    ):
        raise PluginError(f"{label}: cli_options must be a tuple of (option name [a-z][a-z0-9_]*, help) pairs")
    return spec
