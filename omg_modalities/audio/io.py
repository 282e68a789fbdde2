"""Decoding audio files to a mono waveform (libsndfile through ``soundfile``).

``soundfile`` reads WAV (PCM 8/16/24/32-bit, float, u-law, ...), FLAC,
Ogg/Vorbis, Ogg/Opus, AIFF and the other libsndfile formats at any sample
rate; the format is detected from the file's contents, not its name. 8-bit
WAV is unsigned PCM on disk; libsndfile converts it to signed floats, so it
decodes like any other depth. Decoding goes block by block, mixing to mono as
it goes, so a long stereo file never exists as a float array of all its
channels.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from omg_core.plugins.spec import ConditionError
from omg_modalities.audio.features import MAX_CHANNELS, MIN_SAMPLE_RATE

__all__ = ["read_audio", "resample"]

_BLOCK_FRAMES = 1 << 16


def _decode_error(path: Path, exc: BaseException) -> ConditionError:
    return ConditionError(
        f"audio: {path}: cannot decode as audio ({type(exc).__name__}: {exc}); expected a file libsndfile "
        "reads (WAV, FLAC, Ogg/Vorbis, Ogg/Opus, AIFF, ...)"
    )


def read_audio(path: str | os.PathLike, *, sample_rate: int | None = None) -> tuple[np.ndarray, int]:
    """Decode ``path`` to a mono float32 waveform ``(samples,)`` (channel mean) and its sample rate.

    sample_rate: resample to this rate (Hz) after mixing to mono; None keeps the file's rate.

    Raises ConditionError naming the file if it does not exist, cannot be
    decoded, holds no samples, or holds a non-finite sample (float WAV can).
    """
    import soundfile

    from omg_core import limits
    from omg_core.errors import InputFileError, LimitExceededError

    path = Path(path)
    if not path.exists():
        raise ConditionError(f"audio: {path}: no such file")
    try:  # devices, FIFOs (/dev/zero, /dev/stdin) and directories are refused before any read
        limits.check("file_bytes", limits.regular_file(path, "audio"), f"audio: {path}")
    except InputFileError as exc:
        raise ConditionError(f"audio: {exc}") from None
    max_seconds = limits.limit("audio_seconds")
    blocks: list[np.ndarray] = []
    try:
        with soundfile.SoundFile(path) as handle:
            rate = int(handle.samplerate)
            channels = int(handle.channels)
            if not 1 <= channels <= MAX_CHANNELS:
                raise ConditionError(f"audio: {path}: {channels} channels; expected 1..{MAX_CHANNELS}")
            if rate <= 0:
                raise ConditionError(f"audio: {path}: sample rate {rate} Hz")
            if 0 < handle.frames < 2**62:  # the header's length, when it states one: checked before decoding
                limits.check("audio_seconds", handle.frames / rate, f"audio: {path}")
            position = 0
            while True:
                block = handle.read(_BLOCK_FRAMES, dtype="float32", always_2d=True)  # [n, channels]
                if block.shape[0] == 0:
                    break
                if (position + block.shape[0]) / rate > max_seconds:  # a header that understated the length
                    limits.check("audio_seconds", (position + block.shape[0]) / rate, f"audio: {path}")
                finite = np.isfinite(block)
                if not finite.all():
                    sample, channel = np.unravel_index(int(np.argmin(finite)), block.shape)
                    index = position + int(sample)
                    raise ConditionError(
                        f"audio: {path}: non-finite sample {block[sample, channel]} at sample {index} "
                        f"({index / rate:.3f} s), channel {channel}"
                    )
                blocks.append(block.mean(axis=1, dtype=np.float64).astype(np.float32))  # [n, channels] -> [n]
                position += block.shape[0]
    except (ConditionError, LimitExceededError):
        raise
    except (RuntimeError, TypeError, ValueError, OSError) as exc:  # soundfile.LibsndfileError is a RuntimeError
        raise _decode_error(path, exc) from exc
    if not blocks:
        raise ConditionError(f"audio: {path}: the file contains no samples")
    mono = np.concatenate(blocks)
    if rate < MIN_SAMPLE_RATE:
        raise ConditionError(f"audio: {path}: sample rate {rate} Hz is below the supported minimum {MIN_SAMPLE_RATE} Hz")
    if sample_rate is not None and sample_rate != rate:
        mono = resample(mono, rate, sample_rate)
        rate = int(sample_rate)
    return mono, rate


def resample(signal: np.ndarray, source_rate: int, target_rate: int) -> np.ndarray:
    """Polyphase-resample a mono ``(samples,)`` waveform from ``source_rate`` to ``target_rate`` (float32).

    Uses ``scipy.signal.resample_poly`` (Kaiser-windowed FIR anti-aliasing),
    so content above the lower rate's Nyquist frequency is removed.
    """
    from scipy.signal import resample_poly

    for label, rate in (("source_rate", source_rate), ("target_rate", target_rate)):
        if isinstance(rate, bool) or not isinstance(rate, (int, np.integer)) or rate < MIN_SAMPLE_RATE:
            raise ConditionError(f"audio: resample {label} must be an integer >= {MIN_SAMPLE_RATE} Hz, got {rate!r}")
    if signal.ndim != 1:
        raise ConditionError(f"audio: resample expects a mono (samples,) waveform, got shape {signal.shape}")
    if source_rate == target_rate:
        return signal.astype(np.float32, copy=False)
    common = math.gcd(int(source_rate), int(target_rate))
    up, down = int(target_rate) // common, int(source_rate) // common
    return resample_poly(signal.astype(np.float64), up, down).astype(np.float32)
