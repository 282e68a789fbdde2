"""The ``audio`` modality: 35-D frame-aligned acoustic features injected by per-layer FiLM.

Accepted raw inputs (:meth:`AudioSpec.preprocess`):

* a path to an audio file (WAV, FLAC, Ogg, ... at any sample rate): features
  of the whole file, from its start;
* a path to a ``.npy`` file holding precomputed ``(T, 35)`` features (how
  training data stores them), or such an array itself (numpy or torch), e.g.
  OMG-Data's ``omg.audio.feature`` column;
* a pair ``(path, offset_seconds)`` of either kind of file: the window that
  starts at motion frame ``round(offset_seconds * fps)``. Its features are
  rows of the whole file's features (same peak normalization, flux from the
  frame before the window), so consecutive windows of a long song tile it
  exactly. A file's features are computed once and cached (keyed by path,
  size and modification time).

The result covers ``horizon`` frames: features are trimmed, or zero-padded
with mask False where the audio ends.
"""

from __future__ import annotations

import functools
import math
import os
import tempfile
import threading
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import Field
from torch import Tensor, nn

from omg_core.conditioning import Condition
from omg_core.model.adapters import FiLMAdapter, FrameEmbedder, PerLayerFiLMAdapter
from omg_core.plugins.signals import SignalSpec
from omg_core.plugins.spec import ConditionError, ModalityConfig, ModalitySpec, OfficialKeys
from omg_modalities.audio.features import (
    FEATURE_DIM,
    FEATURE_NAMES,
    MIN_SAMPLE_RATE,
    _check_fps,
    extract_features,
    pad_to_horizon,
)
from omg_modalities.audio.io import read_audio

__all__ = ["AudioConfig", "AudioEncoder", "AudioSpec", "file_features", "validate_features"]

_FEATURE_CACHE_SIZE = 16
OFFICIAL_DROPOUT = 0.1  # the release's denoiser dropout, which its embedders share
_EXAMPLE_SAMPLE_RATE = 22050


class AudioConfig(ModalityConfig):
    """Config of the audio modality; the defaults are the paper's."""

    kind: Literal["audio"] = "audio"
    dropout: float = Field(0.1, description="Training-time probability of dropping audio per sample (paper: 0.1).")
    guidance_scale: float = Field(
        1.5,
        description="Default per-modality guidance scale (paper: 1.5 for composed text+audio; the global "
        "single-scale default 2.5 belongs to Guidance).",
    )
    sample_rate: int | None = Field(
        None,
        ge=MIN_SAMPLE_RATE,
        description="Resample decoded audio files to this rate (Hz) before feature extraction, so that the "
        "spectral channels mean the same frequencies whatever the input's rate. None: extract at each file's "
        "own rate, as the paper writes it. A model must be used with the value it was trained with.",
    )
    encoder_dim: int | None = Field(
        None,
        ge=1,
        description="Output width of the LayerNorm + MLP encoder (input of the FiLM adapter); None: the "
        "backbone's hidden width, as in the paper.",
    )
    architecture: Literal["omg", "official"] = Field(
        "omg",
        description="'omg': LayerNorm + GELU MLP encoder and an MLP emitting every block's FiLM. 'official': the "
        "release's embedder (LayerNorm, Linear to 2D, SiLU, dropout 0.1, Linear to D) and one LayerNorm + Linear "
        "FiLM per block (encoder_dim does not apply).",
    )


def validate_features(features: Any, *, name: str) -> np.ndarray:
    """Precomputed features as a finite float32 ``(T, 35)`` array; ConditionError naming ``name`` otherwise."""
    if isinstance(features, Tensor):
        features = features.detach().to("cpu").numpy()
    array = np.asarray(features)
    if array.dtype == object or not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise ConditionError(f"audio: {name}: expected real-valued features, got dtype {array.dtype}")
    if array.ndim != 2 or array.shape[1] != FEATURE_DIM or array.shape[0] == 0:
        raise ConditionError(
            f"audio: {name}: expected precomputed features of shape (T, {FEATURE_DIM}) with T >= 1 "
            f"(32 log band energies, rms, zcr, flux + centroid), got shape {array.shape}"
        )
    array = array.astype(np.float32, copy=False)
    finite = np.isfinite(array)
    if not finite.all():
        frame, column = np.unravel_index(int(np.argmin(finite)), array.shape)
        raise ConditionError(
            f"audio: {name}: non-finite value {array[frame, column]} at frame {frame}, column {column} "
            f"({FEATURE_NAMES[column]}); features must be finite"
        )
    return array


@functools.lru_cache(maxsize=_FEATURE_CACHE_SIZE)
def _cached_file_features(
    path: str, mtime_ns: int, size: int, sample_rate: int | None, fps: float
) -> np.ndarray:
    del mtime_ns, size  # part of the cache key only: a rewritten file is decoded again
    signal, rate = read_audio(path, sample_rate=sample_rate)
    features = extract_features(signal, rate, fps=fps, name=path)
    features.setflags(write=False)  # shared by every caller of the cache
    return features


def file_features(path: str | os.PathLike, *, sample_rate: int | None = None, fps: float = 30.0) -> np.ndarray:
    """[T,35] features of a whole audio file (read-only, cached), optionally resampled to ``sample_rate`` first."""
    resolved = Path(path).expanduser()
    try:
        stat = resolved.stat()
    except OSError as exc:
        raise ConditionError(f"audio: {resolved}: no such file ({exc.strerror})") from exc
    return _cached_file_features(str(resolved.resolve()), stat.st_mtime_ns, stat.st_size, sample_rate, float(fps))


def _load_npy_features(path: Path) -> np.ndarray:
    from omg_core.errors import InputFileError, UntrustedFileError
    from omg_core.limits import load_npy

    try:
        array = load_npy(path, "audio features .npy")
    except (InputFileError, UntrustedFileError) as exc:
        raise ConditionError(f"audio: {path}: cannot read as a .npy features array ({exc})") from exc
    return validate_features(array, name=str(path))


def _check_offset(offset: Any, source: Any) -> float:
    if isinstance(offset, bool) or not isinstance(offset, (int, float, np.integer, np.floating)):
        raise ConditionError(
            f"audio: ({source!s}, offset): offset must be a number of seconds, got {type(offset).__name__} {offset!r}"
        )
    offset = float(offset)
    if not (math.isfinite(offset) and offset >= 0):
        raise ConditionError(f"audio: ({source!s}, offset): offset must be finite and >= 0 seconds, got {offset}")
    return offset


class AudioEncoder(nn.Module):
    """Per-frame LayerNorm + MLP: features [B,H,35] -> [B,H,output_dim] (the paper's audio encoder).

    Frames with mask False are zeroed before the LayerNorm, so padding (of any
    value) reaches neither the output nor the gradients.
    """

    def __init__(self, output_dim: int, feature_dim: int = FEATURE_DIM) -> None:
        super().__init__()
        self.feature_dim = feature_dim
        self.norm = nn.LayerNorm(feature_dim)
        self.fc1 = nn.Linear(feature_dim, output_dim)
        self.fc2 = nn.Linear(output_dim, output_dim)

    def forward(self, condition: Condition) -> Tensor:
        value, mask = condition.value, condition.mask
        if value.dim() != 3 or value.shape[2] != self.feature_dim:
            raise ConditionError(
                f"audio encoder: expected Condition.value [B,H,{self.feature_dim}], got {list(value.shape)}"
            )
        batch, frames, _ = value.shape
        if mask.dim() == 1:
            mask = mask[:, None].expand(batch, frames)  # [B] -> [B,H]
        if tuple(mask.shape) != (batch, frames):
            raise ConditionError(
                f"audio encoder: expected Condition.mask [{batch},{frames}] or [{batch}], got {list(mask.shape)}"
            )
        value = value.to(self.norm.weight.dtype)
        x = torch.where(mask[..., None], value, torch.zeros((), dtype=value.dtype, device=value.device))  # mask [B,H] -> [B,H,1]
        return self.fc2(F.gelu(self.fc1(self.norm(x))))  # [B,H,35] -> [B,H,output_dim]


_example_lock = threading.Lock()
_example_dir: tempfile.TemporaryDirectory[str] | None = None


def _example_directory() -> Path:
    """One temporary directory per process for example inputs; removed when the interpreter exits."""
    global _example_dir
    with _example_lock:
        if _example_dir is None:
            _example_dir = tempfile.TemporaryDirectory(prefix="omg-audio-example-")
        return Path(_example_dir.name)


def _example_signal(seconds: float, sample_rate: int) -> np.ndarray:
    """A 220 Hz tone under a 1 kHz click every 0.5 s (120 BPM): changing features in every channel."""
    t = np.arange(round(seconds * sample_rate)) / sample_rate
    signal = 0.3 * np.sin(2 * np.pi * 220.0 * t)
    phase = np.mod(t, 0.5)
    click = np.sin(2 * np.pi * 1000.0 * t) * np.clip(1.0 - phase / 0.05, 0.0, 1.0)
    return (signal + 0.6 * click).astype(np.float32)


class AudioSpec(ModalitySpec):
    """Audio: WAV/OGG/FLAC or precomputed 35-D features -> per-frame FiLM modulation of every block."""

    name = "audio"
    interface = "frame"
    config_class = AudioConfig
    cli_help = "Music or speech file (WAV/OGG/FLAC...)"
    # Precomputed features of the dataset's own frames: a sidecar's audio.features, <clip>.audio.npy, or the
    # OMG-Data LeRobot column (never interpolated: a feature row describes a motion frame).
    signals = (
        SignalSpec(
            "audio",
            FEATURE_DIM,
            description="the paper's 35-D audio features per motion frame",
            lerobot_column="omg.audio.feature",
            lerobot_mask_column="omg.condition.has_audio",
            resample=False,
        ),
    )

    def input_dim(self, config: AudioConfig) -> int:
        return FEATURE_DIM

    def preprocess(self, raw: Any, config: AudioConfig, *, horizon: int, fps: float) -> Condition:
        """One raw input (see the module docstring) -> Condition value [1,H,35] float32, mask [1,H]."""
        fps = _check_fps(fps)
        offset = 0.0
        source: Any = raw
        if isinstance(raw, (tuple, list)):
            if len(raw) != 2 or not isinstance(raw[0], (str, os.PathLike)):
                raise ConditionError(
                    f"audio: a sequence input must be (path, offset_seconds), got {type(raw).__name__} of "
                    f"length {len(raw)}" + ("" if len(raw) != 2 else f" starting with {type(raw[0]).__name__}")
                )
            source, offset = raw[0], _check_offset(raw[1], raw[0])
        if isinstance(source, (str, os.PathLike)):
            path = Path(source).expanduser()
            if path.suffix.lower() == ".npy":
                if not path.is_file():
                    raise ConditionError(f"audio: {path}: no such file")
                features = _load_npy_features(path)
            else:
                features = file_features(path, sample_rate=config.sample_rate, fps=fps)
            name = str(path)
        elif isinstance(source, (np.ndarray, Tensor)):
            features = validate_features(source, name="features array")
            name = "features array"
        else:
            raise ConditionError(
                f"audio: unsupported input {type(raw).__name__}; expected an audio file path (WAV/OGG/FLAC/...), "
                f"a .npy path or array of (T, {FEATURE_DIM}) precomputed features, or a (path, offset_seconds) pair"
            )
        start = round(offset * fps)
        if start >= features.shape[0]:
            raise ConditionError(
                f"audio: {name}: offset {offset:g} s (frame {start}) is at or past the end of the audio "
                f"({features.shape[0]} frames = {features.shape[0] / fps:.3f} s at {fps:g} fps)"
            )
        values, mask = pad_to_horizon(features[start:], horizon)
        return Condition(
            value=torch.from_numpy(values)[None],  # [H,35] -> [1,H,35]
            mask=torch.from_numpy(mask)[None],  # [H] -> [1,H]
        )

    def build_encoder(self, config: AudioConfig, hidden_dim: int) -> nn.Module:
        if config.architecture == "official":
            return FrameEmbedder(FEATURE_DIM, hidden_dim, dropout=OFFICIAL_DROPOUT, name=self.name)
        return AudioEncoder(config.encoder_dim or hidden_dim)

    def build_adapter(self, config: AudioConfig, hidden_dim: int, num_layers: int) -> nn.Module:
        if config.architecture == "official":
            return PerLayerFiLMAdapter(hidden_dim, num_layers)
        return FiLMAdapter(config.encoder_dim or hidden_dim, hidden_dim, num_layers)

    def official_keys(self) -> OfficialKeys:
        return OfficialKeys(
            keys=(
                *((f"audio_embedder.{i}.{p}", f"encoder.net.{i}.{p}") for i in (0, 1, 4) for p in ("weight", "bias")),
                *(
                    (f"denoiser.layers.{{layer}}.audio_film.{i}.{p}", f"adapter.layers.{{layer}}.{i}.{p}")
                    for i in (0, 1)
                    for p in ("weight", "bias")
                ),
            ),
            detect="audio_embedder.1.weight",
            onnx_inputs=("audio_features", "audio_mask"),
            absent_keys=tuple(f"denoiser.layers.{{layer}}.audio_film.{i}.{p}" for i in (0, 1) for p in ("weight", "bias")),
        )

    def official_onnx_metadata(self, config: AudioConfig | None) -> dict[str, Any]:
        return {"use_audio": config is not None, "audio_dim": FEATURE_DIM if config is not None else 0}

    def official_config(self, shapes: dict[str, tuple[int, ...]], options: dict[str, str]) -> AudioConfig:
        # The release: audio_mask_prob 0.1, and a per-modality guidance default of 1.0.
        return AudioConfig(architecture="official", dropout=0.1, guidance_scale=1.0)

    def null_condition(self, config: AudioConfig, batch_size: int, horizon: int) -> Condition:
        return Condition(
            value=torch.zeros(batch_size, horizon, FEATURE_DIM),
            mask=torch.zeros(batch_size, horizon, dtype=torch.bool),
        )

    def example_input(self, config: AudioConfig, horizon: int, fps: float) -> str:
        """A mono 22.05 kHz PCM-16 WAV (tone + 120 BPM clicks) covering the horizon, in a per-process temp dir."""
        import soundfile

        seconds = horizon / fps
        path = _example_directory() / f"example_{horizon}f_{fps:g}fps.wav"
        if not path.exists():
            staging = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
            soundfile.write(
                staging, _example_signal(seconds, _EXAMPLE_SAMPLE_RATE), _EXAMPLE_SAMPLE_RATE,
                subtype="PCM_16", format="WAV",
            )
            os.replace(staging, path)
        return str(path)
