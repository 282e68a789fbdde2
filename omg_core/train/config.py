"""The typed training configuration: :class:`TrainConfig`, loadable from YAML / JSON / TOML with overrides.

Every number of a run lives here; the defaults are the paper's pretraining
settings (app. "Training Hyperparameters": AdamW, lr 6e-5, weight decay
0.01, 2000 linear warm-up steps then cosine decay to 1e-6, global grad-norm
clip 1.0, bf16 mixed precision, 100k steps). ``batch_size`` is per process
(the paper: 128 per GPU, 1024 global on 8 GPUs); the global batch is
``batch_size x world_size x grad_accum``.

A config file holds any subset of the fields (nested sections as tables)::

    preset: S
    steps: 20000
    batch_size: 64
    modalities:
      text: {encoder: /models/t5-base}     # overrides of the text modality's own config
    optimizer: {lr: 1.0e-4}
    checkpoint: {every: 500, keep_last: 3}

and ``--set key.sub=value`` overrides apply on top (values are parsed as JSON
when they parse, e.g. ``1e-4``, ``true``, ``[0.9, 0.95]``, ``{"a": 1}``, else kept as
strings), before validation.
"""

from __future__ import annotations

import copy
import json
import math
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from omg_core.errors import ConfigError
from omg_core.model.config import PRESETS, MotionDiTConfig

__all__ = [
    "CheckpointingConfig",
    "DataConfig",
    "EMAConfig",
    "FinetuneConfig",
    "LRScheduleConfig",
    "LoggingConfig",
    "OptimizerConfig",
    "TrainConfig",
    "ValidationConfig",
    "apply_overrides",
    "load_config_file",
    "parse_override",
]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class OptimizerConfig(_Section):
    """AdamW (decoupled weight decay on Linear weights only; see ``OMGDenoiser.optimizer_groups``)."""

    lr: float = Field(6e-5, gt=0, description="Peak learning rate (paper: 6e-5).")
    weight_decay: float = Field(0.01, ge=0, description="Decoupled weight decay on matrices (paper: 0.01).")
    betas: tuple[float, float] = Field((0.9, 0.999), description="AdamW (beta1, beta2).")
    eps: float = Field(1e-8, gt=0, description="AdamW epsilon.")
    grad_clip: float | None = Field(
        1.0, gt=0, description="Clip the global gradient norm to this (paper: 1.0); None disables clipping."
    )

    @field_validator("betas")
    @classmethod
    def _betas_in_range(cls, value: tuple[float, float]) -> tuple[float, float]:
        if not all(0.0 <= beta < 1.0 for beta in value):
            raise ValueError(f"betas must lie in [0, 1), got {list(value)}")
        return value


class LRScheduleConfig(_Section):
    """Linear warm-up from lr/warmup_steps to lr, then cosine (or constant) decay to min_lr at the last step."""

    warmup_steps: int = Field(2000, ge=0, description="Linear warm-up steps (paper: 2000).")
    min_lr: float = Field(1e-6, ge=0, description="Learning rate reached at the last step (paper: 1e-6).")
    decay: Literal["cosine", "constant"] = Field("cosine", description="Shape after warm-up.")


class EMAConfig(_Section):
    """Exponential moving average of the trainable weights; when enabled, exports and validation use it."""

    enabled: bool = False
    decay: float = Field(0.9999, gt=0, lt=1, description="Target decay per optimizer step.")
    warmup: bool = Field(
        True, description="Use min(decay, (1 + n) / (10 + n)) after n updates, so early averages are not stale."
    )


class CheckpointingConfig(_Section):
    """Training-state checkpoints under RUN/checkpoints/step-NNNNNNNN/ (atomic; the last K are kept)."""

    every: int = Field(1000, ge=1, description="Save every N optimizer steps (and always at the end).")
    keep_last: int = Field(3, ge=1, description="Keep this many most recent checkpoints.")


class LoggingConfig(_Section):
    """Where metrics go: RUN/metrics.jsonl always, TensorBoard when installed, a rich progress bar."""

    every: int = Field(10, ge=1, description="Write a train record every N optimizer steps.")
    tensorboard: bool | None = Field(None, description="None: when `tensorboard` is installed.")
    progress: bool | None = Field(None, description="Progress bar; None: only on an interactive terminal.")


class ValidationConfig(_Section):
    """Periodic validation loss on the dataset's val split (fixed noise, so values are comparable over time)."""

    every: int = Field(500, ge=1, description="Validate every N optimizer steps (and at the end).")
    max_batches: int | None = Field(16, ge=1, description="At most this many val batches (None: the whole split).")
    batch_size: int | None = Field(None, ge=1, description="Per-process val batch (default: the train batch_size).")
    null_branch: bool = Field(
        True, description="Also report the loss with every modality dropped (the unconditional baseline)."
    )


class DataConfig(_Section):
    """The training data: a dataset directory built by ``omg data build``."""

    path: str | None = Field(None, description="Dataset directory (required unless datasets are passed in code).")
    train_split: Literal["train", "val", "all"] = "train"
    val_split: Literal["train", "val", "all"] | None = Field("val", description="None: no validation.")
    fraction: float = Field(
        1.0, gt=0, le=1, description="Keep this fraction of the training slices (paper's slicing, fixed seed)."
    )
    fraction_seed: int = Field(0, ge=0, lt=2**64, description="Seed of the fraction shuffle.")
    num_workers: int = Field(0, ge=0, description="DataLoader worker processes.")
    caption_seed: int = Field(0, ge=0, lt=2**64, description="Seed of the per-(epoch, window) caption choice.")


class FinetuneConfig(_Section):
    """Start from a pretrained checkpoint and add (or continue) one modality."""

    base: str = Field(description="Checkpoint directory, run directory or hub id to start from.")
    modality: str = Field(description="Modality to add (or to continue, if the base already has it).")
    freeze_backbone: bool = Field(
        False, description="Train only this modality's encoder and adapter (backbone and other modalities frozen)."
    )


class TrainConfig(_Section):
    """Everything that defines a training or fine-tuning run."""

    preset: str = Field("S", description=f"MotionDiT preset: one of {sorted(PRESETS)}.")
    backbone_overrides: dict[str, Any] = Field(
        default_factory=dict, description="MotionDiTConfig fields overriding the preset (e.g. qk_norm: true)."
    )
    modalities: dict[str, dict[str, Any]] = Field(
        default_factory=dict,
        description="Modalities to train with, each mapped to overrides of its plugin config (e.g. text: {dropout: 0.3}).",
    )
    steps: int = Field(100_000, ge=1, description="Optimizer steps (paper: 100k).")
    batch_size: int = Field(128, ge=1, description="Per-process micro-batch (paper: 128 per GPU).")
    grad_accum: int = Field(1, ge=1, description="Micro-batches per optimizer step.")
    precision: Literal["auto", "bf16", "fp32"] = Field(
        "auto",
        description="bf16 autocast (paper), plain fp32, or auto: bf16 on CUDA and on CPUs with native bf16 matmuls "
        "(AMX / AVX-512 BF16), fp32 elsewhere (bf16 is several times slower there).",
    )
    attention_fp32: Literal["auto", "always", "never"] = Field(
        "auto",
        description="Run the attention core in fp32 under bf16 autocast; auto: on CPU only, where bf16 attention "
        "backward is slow (see docs/training.md).",
    )
    history_noise: float = Field(
        0.0,
        ge=0.0,
        description="Noise augmentation of the history: each training sample's normalized history features get "
        "Gaussian noise of a std drawn uniformly from [0, history_noise] (0: off, the paper). Makes the model "
        "robust to its own slightly-off history when it replans; validation always sees clean history.",
    )
    seed: int = Field(0, ge=0, lt=2**64, description="Seed of initialization, data order, noise, timesteps and dropout.")
    device: str = Field("auto", description="auto (cuda:LOCAL_RANK if available, else cpu), cpu, cuda, cuda:N.")
    num_threads: int | None = Field(
        None, ge=1, description="torch intra-op threads per process (None: torch's default, or OMP_NUM_THREADS)."
    )
    find_unused_parameters: bool | Literal["auto"] = Field(
        "auto", description="DDP: auto probes the first batch for parameters that get no gradient."
    )
    optimizer: OptimizerConfig = Field(default_factory=OptimizerConfig)
    lr_schedule: LRScheduleConfig = Field(default_factory=LRScheduleConfig)
    ema: EMAConfig = Field(default_factory=EMAConfig)
    checkpoint: CheckpointingConfig = Field(default_factory=CheckpointingConfig)
    logging: LoggingConfig = Field(default_factory=LoggingConfig)
    validation: ValidationConfig = Field(default_factory=ValidationConfig)
    data: DataConfig = Field(default_factory=DataConfig)
    finetune: FinetuneConfig | None = None

    @field_validator("preset")
    @classmethod
    def _known_preset(cls, value: str) -> str:
        if value not in PRESETS:
            raise ValueError(f"unknown preset {value!r}; expected one of {sorted(PRESETS)}")
        return value

    @field_validator("modalities", mode="before")
    @classmethod
    def _modality_list(cls, value: Any) -> Any:
        # Accept a list of names (or "text,audio") as shorthand for {name: {}}.
        if isinstance(value, str):
            value = [part.strip() for part in value.split(",") if part.strip()]
        if isinstance(value, (list, tuple)):
            return {str(name): {} for name in value}
        return value

    @field_validator("device")
    @classmethod
    def _device_name(cls, value: str) -> str:
        head = value.split(":", 1)[0]
        if head not in ("auto", "cpu", "cuda", "mps") or (head in ("auto", "cpu") and ":" in value):
            raise ValueError(f"device must be auto, cpu, cuda, cuda:N or mps, got {value!r}")
        return value

    @model_validator(mode="after")
    def _consistent(self) -> TrainConfig:
        for name, overrides in self.modalities.items():
            if "kind" in overrides and overrides["kind"] != name:
                raise ValueError(f"modalities.{name}.kind is {overrides['kind']!r}; it must be {name!r} or absent")
        if self.finetune is not None:
            others = sorted(set(self.modalities) - {self.finetune.modality})
            if others:
                raise ValueError(
                    f"fine-tuning takes the modalities of the base model; modalities may only configure "
                    f"{self.finetune.modality!r}, got {others}"
                )
        else:
            try:
                MotionDiTConfig.from_preset(self.preset, **self.backbone_overrides)
            except ConfigError as exc:
                raise ValueError(str(exc)) from exc
        return self

    # ------------------------------------------------------------------ derived

    def backbone_config(self) -> MotionDiTConfig:
        return MotionDiTConfig.from_preset(self.preset, **self.backbone_overrides)

    def modality_config_dicts(self) -> list[dict[str, Any]]:
        """``[{"kind": name, **overrides}]`` for the registry (validated when the model is built)."""
        return [{**overrides, "kind": name} for name, overrides in self.modalities.items()]

    def global_batch_size(self, world_size: int) -> int:
        return self.batch_size * world_size * self.grad_accum

    # ------------------------------------------------------------------ loading

    @classmethod
    def load(
        cls,
        path: str | Path | None = None,
        overrides: Mapping[str, Any] | None = None,
        sets: Iterable[str] = (),
    ) -> TrainConfig:
        """A config from a file (optional), then ``overrides`` (dotted keys -> values), then ``--set`` strings."""
        data: dict[str, Any] = load_config_file(path) if path is not None else {}
        if overrides:
            data = apply_overrides(data, overrides)
        parsed = dict(parse_override(text) for text in sets)
        if parsed:
            data = apply_overrides(data, parsed)
        return cls.from_dict(data, source=str(path) if path is not None else None)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, source: str | None = None) -> TrainConfig:
        try:
            return cls.model_validate(dict(data))
        except ValidationError as exc:
            where = f"{source}: " if source else ""
            problems = "; ".join(
                f"{'.'.join(str(part) for part in error['loc']) or '(root)'}: {error['msg']}"
                + (f" (got {error['input']!r})" if "input" in error and not isinstance(error["input"], dict) else "")
                for error in exc.errors()
            )
            raise ConfigError(f"{where}invalid training config: {problems}") from exc

    def to_json(self) -> str:
        return self.model_dump_json(indent=2)


def load_config_file(path: str | Path) -> dict[str, Any]:
    """Read a YAML (.yaml/.yml), JSON (.json) or TOML (.toml) mapping; errors name the file."""
    from omg_core.errors import InputFileError
    from omg_core.limits import read_bytes

    path = Path(path)
    try:  # bounded, regular files only (not /dev/zero)
        text = read_bytes(path, "config file", bound="json_bytes").decode("utf-8")
    except InputFileError as exc:
        raise ConfigError(f"{path}: cannot read config file: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a UTF-8 text file (undecodable byte at offset {exc.start})") from None
    suffix = path.suffix.lower()
    try:
        if suffix in (".yaml", ".yml"):
            data = yaml.safe_load(text)
        elif suffix == ".json":
            data = json.loads(text)
        elif suffix == ".toml":
            data = _toml_loads(text)
        else:
            raise ConfigError(f"{path}: unknown config format {suffix!r}; use .yaml, .yml, .json or .toml")
    except ConfigError:
        raise
    except Exception as exc:  # yaml.YAMLError, json.JSONDecodeError, tomllib.TOMLDecodeError
        raise ConfigError(f"{path}: not valid {suffix.lstrip('.').upper()}: {exc}") from exc
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a training config must be a mapping of fields, got {type(data).__name__}")
    return data


def _toml_loads(text: str) -> dict[str, Any]:
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover - Python 3.10
        try:
            import tomli as tomllib
        except ModuleNotFoundError as exc:
            raise ConfigError("reading TOML configs on Python 3.10 needs the `tomli` package") from exc
    return tomllib.loads(text)


def parse_override(text: str) -> tuple[str, Any]:
    """``"optimizer.lr=1e-4"`` -> ``("optimizer.lr", 0.0001)``; the value is JSON if it parses, else a string."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set expects KEY=VALUE with a dotted key (e.g. optimizer.lr=1e-4), got {text!r}")
    raw = raw.strip()
    try:
        value: Any = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"--set {key}: value must be finite, got {raw!r}")
    return key, value


def apply_overrides(data: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """A deep copy of ``data`` with each dotted key set (intermediate tables are created)."""
    result = copy.deepcopy(dict(data))
    for dotted, value in overrides.items():
        parts = dotted.split(".")
        node = result
        for depth, part in enumerate(parts[:-1]):
            child = node.get(part)
            if child is None:
                child = node[part] = {}
            if not isinstance(child, dict):
                prefix = ".".join(parts[: depth + 1])
                raise ConfigError(f"cannot set {dotted!r}: {prefix!r} is {child!r}, not a table")
            node = child
        node[parts[-1]] = value
    return result
