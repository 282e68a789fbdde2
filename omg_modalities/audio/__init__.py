"""The built-in ``audio`` modality plugin (entry point ``audio = "omg_modalities.audio"``).

Music or speech becomes the paper's 35-D frame-aligned features
(:func:`extract_features`: 32 log band energies, RMS, zero-crossing rate,
spectral flux + centroid per 30 Hz motion frame), encoded by a LayerNorm + MLP
and injected into every DiT block by a zero-initialized FiLM adapter. See
``docs/modalities/audio.md`` for the exact definition.

Importing this package is cheap (numpy, torch, pydantic); ``soundfile`` and
``scipy`` are imported when a file is decoded or resampled.
"""

from __future__ import annotations

from omg_core.plugins import hookimpl
from omg_modalities.audio.features import (
    BAND_FLOOR,
    FEATURE_DIM,
    FEATURE_NAMES,
    NUM_BANDS,
    AudioDescriptors,
    FrameGeometry,
    analyze,
    complete_frames,
    extract_features,
    frame_geometry,
    num_frames,
    pad_to_horizon,
    to_mono,
)
from omg_modalities.audio.io import read_audio, resample
from omg_modalities.audio.spec import (
    AudioConfig,
    AudioEncoder,
    AudioSpec,
    file_features,
    validate_features,
)

__all__ = [
    "BAND_FLOOR",
    "FEATURE_DIM",
    "FEATURE_NAMES",
    "NUM_BANDS",
    "AudioConfig",
    "AudioDescriptors",
    "AudioEncoder",
    "AudioSpec",
    "FrameGeometry",
    "analyze",
    "complete_frames",
    "extract_features",
    "file_features",
    "frame_geometry",
    "num_frames",
    "omg_register_eval_tasks",
    "omg_register_modalities",
    "pad_to_horizon",
    "read_audio",
    "resample",
    "to_mono",
    "validate_features",
]


@hookimpl
def omg_register_modalities(register):
    """Register the audio modality."""
    register(AudioSpec())


@hookimpl
def omg_register_eval_tasks(register):
    """Register ``omg eval --task audio``."""
    from omg_modalities.audio.eval_task import AudioTask

    register(AudioTask())
