"""The paper's 35-D frame-aligned audio features (app. "Omni-Modal Condition Encoders", "Audio").

For a mono waveform ``x`` at sample rate ``s`` and motion frame rate ``f``
(30 Hz), motion frame ``i`` is described by the analysis window of
``w = max(h, round(s / 20))`` samples (at least 50 ms) that starts at sample
``i·h``, with hop ``h = round(s / f)`` (Python ``round``: ties to even)::

    a_i = [e_i^(1..32), rms_i, zcr_i, flux_i + centroid_i]  ∈ R^35

Every choice the paper leaves open is fixed here (and in
``docs/modalities/audio.md``):

* **Mono, peak normalization.** Channels are averaged; the signal is divided
  by its peak ``max |x|`` (by default over the whole signal given; see
  ``peak`` below). An all-zero signal is left as is (no division by zero).
* **Frames.** A signal of ``N`` samples has ``ceil(N / h)`` frames: one for
  every motion frame whose hop starts inside the audio. A window that runs
  past the end is zero-padded *inside the window*: the frames from
  :func:`complete_frames` on (at most ``ceil(w / h)`` of them, one or two at
  30 fps) see zeros where audio would follow.
* **Spectrum.** Periodic Hann window ``v_n = sin²(π n / w)``, FFT size ``w``
  (no further zero-padding), bins ``k = 0 .. w // 2`` at ``k·s / w`` Hz.
  Power per bin is the one-sided, window-normalized periodogram
  ``P_k = c_k |X_k|² / (w Σ v_n²)`` with ``c_k = 1`` for DC (and the Nyquist
  bin when ``w`` is even) and 2 otherwise, so that ``Σ_k P_k`` equals the
  Hann-weighted mean square of the frame exactly (Parseval).
* **32 band energies** ``e``: the ``B = w // 2 + 1`` bins are split into 32
  contiguous bands of equal width in bins, band ``b`` holding bins
  ``floor(b B / 32) .. floor((b + 1) B / 32) - 1`` (DC in band 0, Nyquist in
  band 31); the band energy is the sum of its bins' power ``P_k``, divided by
  the frame's largest band energy, then ``e = ln(max(ratio, 1e-6))``: the
  loudest band is exactly 0, anything 60 dB or more below it sits at the
  floor ``ln(1e-6) ≈ -13.8155``. A silent frame (all band energies 0) has
  every band at the floor. The bands span 0 .. s/2, so at different sample
  rates a band covers different frequencies (see ``AudioConfig.sample_rate``
  for resampling to one analysis rate).
* **rms**: ``sqrt(mean(x²))`` over the ``w`` window samples, unwindowed
  (zero padding included). A full-scale sine gives ``1/√2``.
* **zcr**: the fraction of the ``w - 1`` adjacent sample pairs of the window
  whose signs differ, with ``x >= 0`` counted as positive; a sine of
  frequency ``F`` gives ``≈ 2F / s``. Silence gives 0.
* **flux**: half-wave rectified spectral flux from the previous frame, as an
  L2 norm in the units of ``P``:
  ``flux_i = sqrt(Σ_k c_k max(0, |X_i,k| - |X_i-1,k|)² / (w Σ v²))``. It is 0
  for steady sound, and from silence into sound it equals that frame's
  Hann-weighted RMS; so ``0 <= flux_i <= 1`` after peak normalization. Frame
  0 of a signal has no previous frame: ``flux_0 = 0``. Frame ``i > 0`` of a
  window starting mid-signal uses frame ``i - 1``, which lies earlier in the
  signal, so a window's features equal the same rows of the whole signal's.
* **centroid**: magnitude-weighted mean frequency ``Σ f_k |X_k| / Σ |X_k|``
  divided by the Nyquist frequency ``s / 2``, in ``[0, 1]``; 0 for silence.
* The paper's last channel is the *sum* ``flux_i + centroid_i`` (32 + 1 + 1 +
  1 = 35 channels), in ``[0, 2]``. :func:`analyze` also returns both terms
  separately.

**Causality and streaming.** Frame ``i`` depends on samples
``[i·h, i·h + w)`` and, for its flux, on frame ``i - 1`` (samples from
``(i-1)·h``) only. It therefore looks ``w - h`` samples past the end of its
own hop (at 22.05 kHz: 367 samples = 16.6 ms) — the paper's windows start at
``i·h``, so this look-ahead is part of its definition. A frame is *final*
once ``i·h + w`` samples exist (:func:`complete_frames`); before that its
window is zero-padded. Peak normalization is the only whole-signal step: with
``peak=None`` the rms and flux channels (the others are scale-invariant)
depend on the loudest sample anywhere in ``signal``, including after the
frames asked for. For live audio pass a fixed ``peak`` (e.g. 1.0 for
full-scale input, or the peak of what has been heard); then
``analyze(signal[:n], ...)`` and ``analyze(signal, ...)`` agree on every
frame that is complete within the first ``n`` samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from omg_core.plugins.spec import ConditionError

__all__ = [
    "BAND_FLOOR",
    "FEATURE_DIM",
    "FEATURE_NAMES",
    "MAX_CHANNELS",
    "MIN_SAMPLE_RATE",
    "NUM_BANDS",
    "WINDOW_SECONDS",
    "AudioDescriptors",
    "FrameGeometry",
    "analyze",
    "complete_frames",
    "extract_features",
    "frame_geometry",
    "num_frames",
    "pad_to_horizon",
    "to_mono",
]

NUM_BANDS = 32
FEATURE_DIM = NUM_BANDS + 3
# Energy ratio floor of the log band energies: 60 dB below the frame's loudest band.
BAND_RATIO_FLOOR = 1e-6
BAND_FLOOR = math.log(BAND_RATIO_FLOOR)
# Minimum analysis window (the paper's 0.05 s), written as s / 20 so round() sees an exact tie (1102.5 at 22.05 kHz).
WINDOW_SECONDS = 0.05
_WINDOW_DIVISOR = 20
# Below this rate a 50 ms window has fewer FFT bins than bands (telephony's 8 kHz is the lowest real rate).
MIN_SAMPLE_RATE = 4000
# More "channels" than this almost always means a channels-first array (soundfile is (samples, channels)).
MAX_CHANNELS = 64
# Samples per processing chunk: bounds memory (a few arrays of this many float64) for hours-long inputs.
_CHUNK_SAMPLES = 1 << 19

FEATURE_NAMES: tuple[str, ...] = (
    *(f"band_{band:02d}" for band in range(NUM_BANDS)),
    "rms",
    "zcr",
    "flux_plus_centroid",
)


@dataclass(frozen=True)
class FrameGeometry:
    """How a signal at ``sample_rate`` is cut into frames at ``fps``.

    hop: samples between frame starts, ``round(sample_rate / fps)``.
    window: analysis window and FFT length, ``max(hop, round(sample_rate / 20))``.
    num_bins: one-sided spectrum bins, ``window // 2 + 1``.
    band_edges: ``[33]`` bin indices; band b holds bins ``band_edges[b] .. band_edges[b+1] - 1``.
    """

    sample_rate: int
    fps: float
    hop: int
    window: int
    num_bins: int
    band_edges: tuple[int, ...]

    @property
    def lookahead(self) -> int:
        """Samples a frame's window reaches past the end of its own hop (``window - hop``)."""
        return self.window - self.hop

    def band_edges_hz(self) -> np.ndarray:
        """[33] frequencies (Hz) of the band edges: band b covers [edges[b], edges[b+1])."""
        return np.asarray(self.band_edges, dtype=np.float64) * self.sample_rate / self.window


def _check_sample_rate(sample_rate: Any, name: str) -> int:
    if isinstance(sample_rate, bool) or not isinstance(sample_rate, (int, np.integer)):
        if isinstance(sample_rate, (float, np.floating)) and float(sample_rate).is_integer():
            sample_rate = int(sample_rate)
        else:
            raise ConditionError(f"audio: {name}: sample rate must be a positive integer in Hz, got {sample_rate!r}")
    sample_rate = int(sample_rate)
    if sample_rate < MIN_SAMPLE_RATE:
        raise ConditionError(
            f"audio: {name}: sample rate {sample_rate} Hz is below the supported minimum of {MIN_SAMPLE_RATE} Hz "
            f"(its {WINDOW_SECONDS * 1000:.0f} ms window must give at least one spectrum bin per band)"
        )
    return sample_rate


def _check_fps(fps: Any) -> float:
    if isinstance(fps, bool) or not isinstance(fps, (int, float, np.integer, np.floating)):
        raise ConditionError(f"audio: fps must be a positive number, got {fps!r}")
    fps = float(fps)
    if not (math.isfinite(fps) and fps > 0):
        raise ConditionError(f"audio: fps must be finite and > 0, got {fps}")
    return fps


def frame_geometry(sample_rate: int, fps: float = 30.0, *, name: str = "signal") -> FrameGeometry:
    """The hop, window and band layout for ``sample_rate`` (Hz) at ``fps`` motion frames per second."""
    sample_rate = _check_sample_rate(sample_rate, name)
    fps = _check_fps(fps)
    hop = round(sample_rate / fps)
    if hop < 1:
        raise ConditionError(f"audio: {name}: fps {fps} is above the sample rate {sample_rate} Hz (hop < 1 sample)")
    window = max(hop, round(sample_rate / _WINDOW_DIVISOR))
    num_bins = window // 2 + 1
    edges = tuple((band * num_bins) // NUM_BANDS for band in range(NUM_BANDS + 1))
    return FrameGeometry(sample_rate, fps, hop, window, num_bins, edges)


def num_frames(num_samples: int, sample_rate: int, fps: float = 30.0) -> int:
    """Frames of a signal of ``num_samples`` samples: ``ceil(num_samples / hop)`` (every hop that starts inside it)."""
    hop = frame_geometry(sample_rate, fps).hop
    return -(-int(num_samples) // hop)


def complete_frames(num_samples: int, sample_rate: int, fps: float = 30.0) -> int:
    """Frames whose whole window lies inside the first ``num_samples`` samples.

    Their features no longer change when more audio is appended (given a fixed
    ``peak``); the frames after them are still zero-padded at the end.
    """
    geometry = frame_geometry(sample_rate, fps)
    if num_samples < geometry.window:
        return 0
    return (int(num_samples) - geometry.window) // geometry.hop + 1


def to_mono(signal: Any, *, name: str = "signal") -> np.ndarray:
    """A waveform ``(samples,)`` or ``(samples, channels)`` as a finite mono ``(samples,)`` array (channel mean).

    Float arrays keep their dtype (float32 or float64); integer PCM becomes
    float64 (its scale does not matter: features are peak-normalized).
    """
    try:
        import torch

        if isinstance(signal, torch.Tensor):
            signal = signal.detach().to("cpu").numpy()
    except ImportError:  # pragma: no cover - torch is a core dependency
        pass
    array = np.asarray(signal)
    if array.dtype == object or not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise ConditionError(
            f"audio: {name}: expected real-valued samples (float or integer PCM), got dtype {array.dtype}"
        )
    if array.ndim not in (1, 2):
        raise ConditionError(
            f"audio: {name}: expected a waveform of shape (samples,) or (samples, channels), got shape {array.shape}"
        )
    if array.ndim == 2 and not (1 <= array.shape[1] <= MAX_CHANNELS):
        raise ConditionError(
            f"audio: {name}: expected (samples, channels) with 1..{MAX_CHANNELS} channels, got shape {array.shape}"
            + (" (a channels-first array? transpose it)" if array.shape[0] <= MAX_CHANNELS else "")
        )
    if array.shape[0] == 0:
        raise ConditionError(f"audio: {name}: the waveform has no samples (shape {array.shape})")
    if not np.issubdtype(array.dtype, np.floating) or array.dtype == np.float16:
        array = array.astype(np.float64)
    finite = np.isfinite(array)
    if not finite.all():
        sample, *channel = np.unravel_index(int(np.argmin(finite)), array.shape)
        where = f"sample {sample}" + (f", channel {channel[0]}" if channel else "")
        raise ConditionError(
            f"audio: {name}: non-finite value {array[(sample, *channel)]} at {where}; samples must be finite"
        )
    if array.ndim == 2:
        array = array.mean(axis=1, dtype=np.float64).astype(array.dtype, copy=False)  # [N,C] -> [N]
    return array


@dataclass(frozen=True)
class AudioDescriptors:
    """Per-frame descriptors of frames ``start_frame .. start_frame + T - 1`` of a signal.

    bands: [T,32] log band energies (<= 0, >= BAND_FLOOR); rms, zcr, flux,
    centroid: [T] each. :meth:`features` assembles the paper's [T,35] vector.
    """

    geometry: FrameGeometry
    start_frame: int
    bands: np.ndarray
    rms: np.ndarray
    zcr: np.ndarray
    flux: np.ndarray
    centroid: np.ndarray

    @property
    def num_frames(self) -> int:
        return self.bands.shape[0]

    def features(self) -> np.ndarray:
        """[T,35] float32: ``[bands 32, rms, zcr, flux + centroid]``."""
        out = np.empty((self.num_frames, FEATURE_DIM), dtype=np.float32)
        out[:, :NUM_BANDS] = self.bands
        out[:, NUM_BANDS] = self.rms
        out[:, NUM_BANDS + 1] = self.zcr
        out[:, NUM_BANDS + 2] = self.flux + self.centroid
        return out


def _check_frame_range(start_frame: Any, count: Any, total: int, name: str) -> tuple[int, int]:
    if isinstance(start_frame, bool) or not isinstance(start_frame, (int, np.integer)) or start_frame < 0:
        raise ConditionError(f"audio: {name}: start_frame must be an integer >= 0, got {start_frame!r}")
    start_frame = int(start_frame)
    if start_frame > total:
        raise ConditionError(
            f"audio: {name}: start_frame {start_frame} is past the end of the audio ({total} frames)"
        )
    available = total - start_frame
    if count is None:
        return start_frame, available
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 0:
        raise ConditionError(f"audio: {name}: num_frames must be an integer >= 0 or None, got {count!r}")
    return start_frame, min(int(count), available)


def _resolve_scale(mono: np.ndarray, peak: float | None, name: str) -> float:
    """The factor that peak-normalizes ``mono`` (1 for an all-zero signal)."""
    if peak is None:
        peak = float(np.max(np.abs(mono)))
        return 1.0 / peak if peak > 0 else 1.0
    if isinstance(peak, bool) or not isinstance(peak, (int, float, np.integer, np.floating)):
        raise ConditionError(f"audio: {name}: peak must be a positive number or None, got {peak!r}")
    peak = float(peak)
    if not (math.isfinite(peak) and peak > 0):
        raise ConditionError(f"audio: {name}: peak must be finite and > 0, got {peak}")
    return 1.0 / peak


def _frame_block(mono: np.ndarray, first: int, count: int, geometry: FrameGeometry) -> np.ndarray:
    """[count, window] samples of frames first .. first+count-1, zero-padded past the end of ``mono``."""
    low = first * geometry.hop
    high = (first + count - 1) * geometry.hop + geometry.window
    segment = np.asarray(mono[low : min(high, mono.shape[0])], dtype=np.float64)
    if segment.shape[0] < high - low:
        segment = np.concatenate([segment, np.zeros(high - low - segment.shape[0])])
    windows = np.lib.stride_tricks.sliding_window_view(segment, geometry.window)  # [high-low-window+1, window]
    return windows[:: geometry.hop]  # every hop-th start -> [count, window]


def analyze(
    signal: Any,
    sample_rate: int,
    start_frame: int = 0,
    num_frames: int | None = None,
    *,
    fps: float = 30.0,
    peak: float | None = None,
    name: str = "signal",
) -> AudioDescriptors:
    """Descriptors of frames ``start_frame ..`` (at most ``num_frames``; None = to the end) of ``signal``.

    signal: waveform ``(samples,)`` or ``(samples, channels)``; channels are averaged.
    sample_rate: Hz (>= 4000). fps: motion frames per second (the paper: 30).
    peak: divide the mono signal by this instead of its own peak ``max|x|``
        (use a fixed value for streaming; see the module docstring).
    name: how error messages refer to the signal (e.g. its file path).

    Frame ``start_frame`` may equal the number of frames (an empty result).
    """
    mono = to_mono(signal, name=name)
    geometry = frame_geometry(sample_rate, fps, name=name)
    total = -(-mono.shape[0] // geometry.hop)
    start_frame, count = _check_frame_range(start_frame, num_frames, total, name)
    scale = _resolve_scale(mono, peak, name)

    window = geometry.window
    hann = np.sin(np.pi * np.arange(window) / window) ** 2  # periodic Hann, [window]
    bin_weight = np.full(geometry.num_bins, 2.0)  # one-sided spectrum: interior bins stand for two
    bin_weight[0] = 1.0
    if window % 2 == 0:
        bin_weight[-1] = 1.0
    power_norm = bin_weight / (window * float(np.sum(hann**2)))  # [bins]: |X|^2 -> P
    bin_freq = np.arange(geometry.num_bins) * (sample_rate / window)  # [bins] Hz
    nyquist = sample_rate / 2.0
    band_starts = np.asarray(geometry.band_edges[:-1])

    bands = np.empty((count, NUM_BANDS))
    rms = np.empty(count)
    zcr = np.empty(count)
    flux = np.empty(count)
    centroid = np.empty(count)

    # The magnitude spectrum of the frame before the current chunk, for the flux (None before frame 0).
    previous: np.ndarray | None = None
    if count > 0 and start_frame > 0:
        frame = _frame_block(mono, start_frame - 1, 1, geometry) * scale  # [1, window]
        previous = np.abs(np.fft.rfft(frame * hann, axis=1))[0]  # [bins]

    frames_per_chunk = max(1, _CHUNK_SAMPLES // window)
    for offset in range(0, count, frames_per_chunk):
        n = min(frames_per_chunk, count - offset)
        frames = _frame_block(mono, start_frame + offset, n, geometry) * scale  # [n, window] (a copy)
        out = slice(offset, offset + n)

        rms[out] = np.sqrt(np.mean(frames**2, axis=1))
        positive = frames >= 0
        zcr[out] = np.count_nonzero(positive[:, 1:] != positive[:, :-1], axis=1) / (window - 1)

        magnitude = np.abs(np.fft.rfft(frames * hann, axis=1))  # [n, bins]
        power = magnitude**2 * power_norm  # [n, bins]
        band_energy = np.add.reduceat(power, band_starts, axis=1)  # [n, 32]
        loudest = band_energy.max(axis=1, keepdims=True)  # [n, 1]
        ratio = np.divide(band_energy, loudest, out=np.zeros_like(band_energy), where=loudest > 0)
        bands[out] = np.log(np.maximum(ratio, BAND_RATIO_FLOOR))

        total_magnitude = magnitude.sum(axis=1)  # [n]
        weighted = magnitude @ bin_freq  # [n]
        centroid[out] = np.divide(weighted, total_magnitude, out=np.zeros(n), where=total_magnitude > 0) / nyquist

        if previous is None:  # frame 0 of the signal: no previous frame, flux 0
            earlier = np.concatenate([magnitude[:1], magnitude[:-1]])  # [n, bins]
        else:
            earlier = np.concatenate([previous[None], magnitude[:-1]])  # [1,bins] + [n-1,bins] -> [n, bins]
        rise = np.maximum(magnitude - earlier, 0.0)
        flux[out] = np.sqrt(rise**2 @ power_norm)
        previous = magnitude[-1]

    return AudioDescriptors(
        geometry=geometry,
        start_frame=start_frame,
        bands=bands,
        rms=rms,
        zcr=zcr,
        flux=flux,
        centroid=centroid,
    )


def extract_features(
    signal: Any,
    sample_rate: int,
    start_frame: int = 0,
    num_frames: int | None = None,
    *,
    fps: float = 30.0,
    peak: float | None = None,
    name: str = "signal",
) -> np.ndarray:
    """The paper's [T,35] float32 features of frames ``start_frame ..`` (at most ``num_frames``) of ``signal``.

    ``extract_features(x, s, k, n)`` equals rows ``k .. k+n-1`` of
    ``extract_features(x, s)``; see :func:`analyze` for the arguments and the
    module docstring for the exact definition.
    """
    return analyze(signal, sample_rate, start_frame, num_frames, fps=fps, peak=peak, name=name).features()


def pad_to_horizon(features: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Trim or zero-pad [T,35] features to ``horizon`` frames: (values [H,35] float32, mask [H] bool, True = audio)."""
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
        raise ConditionError(f"audio: horizon must be a positive integer, got {horizon!r}")
    features = np.asarray(features)
    if features.ndim != 2 or features.shape[1] != FEATURE_DIM:
        raise ConditionError(f"audio: expected features of shape (T, {FEATURE_DIM}), got {features.shape}")
    frames = min(int(horizon), features.shape[0])
    values = np.zeros((horizon, FEATURE_DIM), dtype=np.float32)
    values[:frames] = features[:frames]
    mask = np.zeros(horizon, dtype=bool)
    mask[:frames] = True
    return values, mask
