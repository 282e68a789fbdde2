"""Checkpoint directories: ``save_pretrained`` / ``load_pretrained`` for :class:`OMGDenoiser`.

Layout (no pickle anywhere)::

    config.json                   CheckpointConfig (omg version, preset, backbone config, modality configs)
    model.safetensors             the MotionDiT backbone
    normalizer.safetensors        feature mean/std (optional but written by every trainer)
    modalities/<name>.safetensors one file per plugin: its encoder + adapter (ModalityModule state)

    SHA256SUMS                    content hash of every weights file (``sha256sum -c`` format)

Writes are atomic: everything goes to a temporary sibling directory that
replaces the target in one rename, so an interrupted save never leaves a
half-written checkpoint under the target name; the same model gives the same
bytes. Loading checks ``SHA256SUMS`` (when present: directories from before
it load as they did), so a flipped bit in any weight is an error; it validates the config strictly against the registry and
every tensor's name and shape against the model the config describes, and
reports all mismatches at once. A hub id is resolved offline unless downloads
are allowed (:mod:`omg_core.hub`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated, Any, Literal

import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from safetensors import SafetensorError
from safetensors.torch import load_file
from torch import nn

from omg_core._version import __version__
from omg_core.devices import parse_device
from omg_core.errors import CheckpointError, CheckpointOverwriteError, ConfigError, OMGError
from omg_core.fileio import save_safetensors, staged_directory, write_text_atomic
from omg_core.hub import hub_kwargs, offline_hint
from omg_core.integrity import verify_checksums, write_checksums
from omg_core.limits import read_json
from omg_core.model.config import PRESETS, MotionDiTConfig
from omg_core.model.denoiser import OMGDenoiser
from omg_core.motion.features import FEATURE_CODEC
from omg_core.motion.normalizer import Normalizer
from omg_core.plugins.manager import AnyModalityConfig, resolve_modalities

__all__ = [
    "CONFIG_NAME",
    "MODEL_WEIGHTS_NAME",
    "NORMALIZER_NAME",
    "MODALITY_DIR",
    "CheckpointConfig",
    "save_pretrained",
    "load_pretrained",
    "resolve_checkpoint_dir",
    "seal_checkpoint",
]

CONFIG_NAME = "config.json"
MODEL_WEIGHTS_NAME = "model.safetensors"
NORMALIZER_NAME = "normalizer.safetensors"
MODALITY_DIR = "modalities"
FORMAT_VERSION = 1


class CheckpointConfig(BaseModel):
    """The ``config.json`` of a checkpoint directory."""

    model_config = ConfigDict(extra="forbid")

    format: Literal["omg-checkpoint"] = "omg-checkpoint"
    format_version: int = Field(FORMAT_VERSION, ge=1, description="Layout version of the checkpoint directory.")
    omg_version: str = Field(__version__, description="omg version that wrote the checkpoint.")
    preset: str | None = Field(None, description="Backbone preset the config was derived from, if any.")
    feature_codec: Literal[FEATURE_CODEC] = Field(  # type: ignore[valid-type]
        FEATURE_CODEC, description="Convention of the 125-D features the model reads and writes (the official codec's)."
    )
    backbone: MotionDiTConfig
    modalities: list[AnyModalityConfig] = Field(default_factory=list)
    fps: float = Field(30.0, gt=0, description="Motion frame rate the model was trained at.")
    has_normalizer: bool = False
    sampling_profile: Literal["omg", "official"] = Field(
        "omg",
        description=(
            "How generation samples by default. 'omg': our DDIM spacing, data-range clipping, seam blending, plan "
            "ensembling and recommended guidance. 'official' (imported official checkpoints): the release's DDIM "
            "timesteps round(k·999/49) and alphas, its guidance defaults, none of our extras unless asked for."
        ),
    )
    recommended_guidance: dict[str, Annotated[float, Field(ge=0.0, allow_inf_nan=False)]] = Field(
        default_factory=dict,
        description=(
            "Guidance scales this model was tuned for, per modality. When a call gives no guidance they replace "
            "the paper's defaults for the modalities named: the lone-modality scale (2.5) and, with several, "
            "each modality's configured guidance_scale. Empty: the paper's defaults."
        ),
    )
    metadata: dict[str, Any] = Field(default_factory=dict, description="Free-form: training run, data, metrics.")

    @model_validator(mode="after")
    def _guidance_names_are_modalities(self) -> CheckpointConfig:
        names = [config.kind for config in self.modalities]
        unknown = [name for name in self.recommended_guidance if name not in names]
        if unknown:
            raise ValueError(
                f"recommended_guidance names {', '.join(map(repr, unknown))}, not a modality of this checkpoint "
                f"(it has: {', '.join(names) or 'none'})"
            )
        return self


def _preset_of(config: MotionDiTConfig) -> str | None:
    for name, preset in PRESETS.items():
        if MotionDiTConfig.from_preset(name) == config:
            return name
    return None


WEIGHTS_DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}


def _state_for_saving(module: nn.Module, dtype: torch.dtype | None = None) -> dict[str, torch.Tensor]:
    # safetensors refuses shared / non-contiguous storage; clone keeps each tensor standalone.
    state = {key: value.detach().to("cpu").contiguous().clone() for key, value in module.state_dict().items()}
    if dtype is not None:
        state = {key: value.to(dtype) if value.dtype == torch.float32 else value for key, value in state.items()}
    return state


def save_pretrained(
    model: OMGDenoiser,
    directory: str | os.PathLike,
    *,
    normalizer: Normalizer | None = None,
    fps: float = 30.0,
    metadata: dict[str, Any] | None = None,
    recommended_guidance: dict[str, float] | None = None,
    sampling_profile: str = "omg",
    preset: str | None = None,
    weights_dtype: str = "float32",
) -> Path:
    """Write ``model`` (and its normalizer) as a checkpoint directory, atomically; returns its path.

    recommended_guidance: per-modality guidance scales the model was tuned for
        (:attr:`CheckpointConfig.recommended_guidance`); generation uses them when a call gives none.
    sampling_profile: how generation samples by default (:attr:`CheckpointConfig.sampling_profile`).
    preset: the backbone preset to record (default: the preset the backbone config equals, if any).
    weights_dtype: storage dtype of the floating-point weights (float32, float16, bfloat16); loading casts
        them to the model's dtype (fp32), so a half-precision file halves the size at a rounding error of
        the weights (2^-11 relative for float16). The normalizer is always stored in float64/float32.
    """
    if weights_dtype not in WEIGHTS_DTYPES:
        raise ValueError(f"weights_dtype: expected one of {', '.join(WEIGHTS_DTYPES)}, got {weights_dtype!r}")
    dtype = None if weights_dtype == "float32" else WEIGHTS_DTYPES[weights_dtype]
    target = Path(directory)
    config = CheckpointConfig(
        preset=preset if preset is not None else _preset_of(model.config),
        sampling_profile=sampling_profile,
        backbone=model.config,
        modalities=list(model.modality_configs.values()),
        fps=fps,
        has_normalizer=normalizer is not None,
        metadata=metadata or {},
        recommended_guidance=recommended_guidance or {},
    )
    with staged_directory(target, is_ours=is_checkpoint_dir, error=CheckpointOverwriteError) as staging:
        write_text_atomic(staging / CONFIG_NAME, config.model_dump_json(indent=2) + "\n")
        save_safetensors(_state_for_saving(model.backbone, dtype), staging / MODEL_WEIGHTS_NAME,
                         {"omg_version": __version__, "weights_dtype": weights_dtype})
        if normalizer is not None:
            normalizer.save(staging / NORMALIZER_NAME)
        (staging / MODALITY_DIR).mkdir()
        for name, module in model.modality_modules.items():
            save_safetensors(_state_for_saving(module, dtype), staging / MODALITY_DIR / f"{name}.safetensors")
        seal_checkpoint(staging)
    return target


def seal_checkpoint(directory: str | os.PathLike) -> Path:
    """(Re)write ``directory/SHA256SUMS`` over every ``*.safetensors`` file, e.g. after replacing one by hand.

    Weights only: ``config.json`` is validated strictly on load and may be edited
    (e.g. ``recommended_guidance``) without re-sealing.
    """
    root = Path(directory)
    return write_checksums(root, sorted(p.relative_to(root).as_posix() for p in root.rglob("*.safetensors")))


def is_checkpoint_dir(path: Path) -> bool:
    """Does ``path`` carry a checkpoint's marker (``config.json``)? Only such a directory is replaced by a save."""
    return (path / CONFIG_NAME).is_file()


def resolve_checkpoint_dir(path_or_id: str | os.PathLike) -> Path:
    """A local checkpoint directory, or a Hugging Face hub repo id resolved through the local cache.

    With ``HF_HUB_OFFLINE=1`` only already-cached snapshots are used; nothing is downloaded.
    """
    path = Path(path_or_id)
    if path.exists():
        if not path.is_dir():
            raise CheckpointError(f"{path}: a checkpoint is a directory (with {CONFIG_NAME}), got a file")
        return path
    text = str(path_or_id)
    looks_like_repo_id = text.count("/") == 1 and not text.startswith((".", "/", "~"))
    if not looks_like_repo_id:
        raise CheckpointError(f"{text}: no such checkpoint directory")
    try:
        from huggingface_hub import snapshot_download  # heavy: only for a hub id

        return Path(snapshot_download(repo_id=text, **hub_kwargs()))
    except Exception as exc:  # network, auth, unknown repo, offline cache miss
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else "no details"
        raise CheckpointError(
            f"{text}: not a local directory, and as a Hugging Face hub repo it cannot be loaded {offline_hint()} "
            f"[{type(exc).__name__}: {reason}]"
        ) from exc


def read_checkpoint_config(directory: Path) -> CheckpointConfig:
    """``directory/config.json``, validated strictly (bounded read; any damage is a :class:`CheckpointError`)."""
    config_path = directory / CONFIG_NAME
    if not config_path.is_file():
        raise CheckpointError(f"{directory}: missing {CONFIG_NAME} (not an omg checkpoint, or a partial save)")
    try:
        raw = read_json(config_path, "an omg checkpoint config")
    except ConfigError as exc:
        raise CheckpointError(str(exc)) from None
    except OMGError as exc:  # too large, not a regular file
        raise CheckpointError(f"{config_path}: {exc}") from None
    if not isinstance(raw, dict):
        raise CheckpointError(f"{config_path}: expected a JSON object, got {type(raw).__name__}")
    version = raw.get("format_version", FORMAT_VERSION)
    if isinstance(version, int) and not isinstance(version, bool) and version > FORMAT_VERSION:
        raise CheckpointError(
            f"{config_path}: format_version {raw['format_version']} is newer than this omg ({__version__}) "
            f"supports ({FORMAT_VERSION}); upgrade omg"
        )
    if isinstance(raw, dict) and raw.get("feature_codec") != FEATURE_CODEC:
        raise CheckpointError(_codec_message(config_path, raw.get("feature_codec")))
    try:
        # strict: JSON types must match the fields ("30" is not a frame rate); JSON arrays still fill tuples
        return CheckpointConfig.model_validate_json(json.dumps(raw), strict=True)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in err['loc']) or '(root)'}: {err['msg']}" for err in exc.errors()
        )
        raise CheckpointError(f"{config_path}: invalid checkpoint config: {problems}") from None
    except OMGError as exc:  # e.g. a modality whose plugin is not installed
        raise CheckpointError(f"{config_path}: {exc}") from exc


def _codec_message(config_path: Path, found: object) -> str:
    if found is None:
        return (
            f"{config_path}: no 'feature_codec': this checkpoint was trained on omg's earlier feature convention "
            "(root 6D = the first two columns of the rotation), which this omg no longer reads — its root would "
            f"decode wrongly. This omg uses the official OMG codec ({FEATURE_CODEC!r}: rows). Retrain it on a "
            "dataset rebuilt with `omg data build` (an older run resumes with `omg train --data NEW --out NEW_RUN`), "
            "or use an official checkpoint (`omg import official`)"
        )
    return f"{config_path}: feature_codec {found!r} is not one this omg reads ({FEATURE_CODEC!r})"


def _load_tensors(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise CheckpointError(f"{path}: missing weights file")
    try:
        return load_file(path)
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: unreadable or truncated safetensors file ({exc})") from exc


def _load_into(module: nn.Module, path: Path) -> None:
    tensors = _load_tensors(path)
    expected = module.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    mismatched = [
        f"{key}: file {list(tensors[key].shape)} vs model {list(expected[key].shape)}"
        for key in sorted(set(expected) & set(tensors))
        if tensors[key].shape != expected[key].shape
    ]
    if missing or unexpected or mismatched:
        parts = []
        for label, items in (("missing", missing), ("unexpected", unexpected), ("shape mismatch", mismatched)):
            if items:
                shown = ", ".join(items[:8]) + (f", … ({len(items)} in all)" if len(items) > 8 else "")
                parts.append(f"{label}: {shown}")
        raise CheckpointError(f"{path}: weights do not match the config ({'; '.join(parts)})")
    non_finite = [key for key, value in tensors.items() if value.is_floating_point() and not torch.isfinite(value).all()]
    if non_finite:
        raise CheckpointError(f"{path}: non-finite values in {', '.join(non_finite[:8])}")
    module.load_state_dict(tensors, strict=True)


def load_pretrained(
    path_or_id: str | os.PathLike, *, device: torch.device | str = "cpu"
) -> tuple[OMGDenoiser, Normalizer | None, CheckpointConfig]:
    """Load a checkpoint directory (or hub id): the model in eval mode, its normalizer, its config."""
    device = parse_device(device)
    directory = resolve_checkpoint_dir(path_or_id)
    verify_checksums(directory, what="checkpoint")
    config = read_checkpoint_config(directory)
    model = OMGDenoiser(config.backbone, resolve_modalities(config.modalities))
    _load_into(model.backbone, directory / MODEL_WEIGHTS_NAME)
    for name, module in model.modality_modules.items():
        _load_into(module, directory / MODALITY_DIR / f"{name}.safetensors")
    normalizer = None
    if config.has_normalizer:
        try:
            normalizer = Normalizer.load(directory / NORMALIZER_NAME, num_channels=config.backbone.feature_dim)
        except CheckpointError:
            raise
        except OMGError as exc:
            raise CheckpointError(f"{directory / NORMALIZER_NAME}: {exc}") from exc
    model.to(device).eval()
    if normalizer is not None:
        normalizer.to(device)
    return model, normalizer, config
