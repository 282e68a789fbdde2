"""Audio-to-motion metrics: BeatAlign, FID_k, FID_g, PFC, and the music beat detector they need.

Paper app/exp_details, "Audio-to-Motion Metrics". Everything here works on G1
motion (qpos36 -> FK) and on audio given either as a waveform or as the
paper's precomputed 35-D features. They belong to the audio plugin: its
``omg eval --task audio`` (:mod:`omg_modalities.audio.eval_task`) composes them
with the core's shared columns.

**Music beats.** An *onset envelope* at the motion frame rate is the
log-band spectral flux, ``o_i = mean_b max(0, L_b[i] − L_b[i−1])`` with
``L_b`` the band energies in dB (floored 80 dB below the loudest), like
librosa's ``onset_strength``:

* from a waveform: mono, peak-normalized, centred Hann windows of
  ``n_fft = 2048`` samples at 22.05 kHz (scaled with the rate) every
  ``hop = round(sr / fps)`` samples, power summed into 40 log-spaced bands
  from 30 Hz to Nyquist;
* from 35-D features ``[e_1..32, rms, zcr, flux+centroid]``: the 32 bands are
  normalized to the frame's loudest band, so their absolute level is restored
  with the frame's energy, ``L_b = e_b + 2 ln rms − ln Σ_b exp(e_b)`` (the
  bands' powers sum to the frame's Hann-weighted mean square ≈ rms²). The last
  channel mixes flux with the spectral centroid and is not used.

Beats are then tracked on the envelope with Ellis' dynamic programme (the
algorithm of librosa's ``beat_track``, which Bailando's AIST++ preprocessing
uses): a global tempo from the envelope's autocorrelation weighted by a
log-normal prior around 120 BPM, then the beat sequence maximizing onset
strength minus ``tightness · log²(interval / period)``; weak leading / trailing
beats are trimmed. ``method="onsets"`` instead picks envelope peaks.

**Motion beats** (Bailando, AIST++): local minima of the mean joint speed
``v_t = mean_j ‖p[t+1] − p[t]‖`` over the 30 FK bodies after Gaussian
smoothing with σ = 1/12 s (Bailando's 5 frames at 60 FPS, kept in seconds).

**BeatAlign** (direction as the paper and Bailando): for each *music* beat,
the distance ``d_i`` to the nearest *motion* beat,
``BA = 1/|B^a| Σ_i exp(−d_i² / (2σ²))`` with σ = 3 / fps s (0.1 s at
30 FPS); times are in seconds (a speed sample sits between its two frames).
A sequence without music beats has no score (left out); one without motion
beats scores 0. The batch value is the mean over sequences.

**FID_k / FID_g** follow AIST++ / Bailando's feature definitions, adapted to
the G1 (both on positions relative to the first frame's root):

* kinetic (90-D = 3 x 30 FK bodies): per body the mean horizontal and
  vertical squared speed and the mean acceleration magnitude, velocities and
  accelerations averaged over a ±2-frame sliding window (AIST++
  ``KineticFeatures``); unlike that code, the acceleration's first difference
  is divided by the frame time as intended (an operator-precedence slip there).
* geometric (32-D): the AIST++ ``ManualFeatures`` list of Müller et al.'s
  boolean relational features (hands above the neck, feet apart, knees bent,
  fast wrists, ...), each averaged over frames, on G1 keypoints (see
  :data:`G1_KEYPOINTS`) with the thresholds scaled by the G1's own humerus
  length, shoulder width and hip width. Velocities use the true frame time
  (AIST++ divides by 1/120 s at 60 FPS) and ``move`` features measure the
  velocity of their 4th point relative to the 3rd, as Müller defines them.

Both sets are standardized with the *real* set's mean and std before the
Fréchet distance, by default exactly as Bailando's and EDGE's evaluation code
does it (``(x − μ_real) / (σ_real + 1e-10)``), so the numbers compare with
published ones. The named option ``std_floor`` (:data:`MEDIAN_STD_FLOOR` = 0.3)
instead floors each channel's std at that fraction of the median channel std:
with the literature's definition a relation that fires in one real window out
of a hundred dominates the distance (see :func:`normalized_fid`).

**PFC** (EDGE's physical foot contact score): with the root (pelvis)
acceleration ``a_t`` (its vertical part clamped at 0), ``Â_t = ‖a_t‖ / max_t‖a_t‖``
and ``L_t, R_t`` each foot's smaller horizontal displacement (m/frame) of its
ankle and toe points, ``PFC = 10000 · 1/(T−2) Σ_t L_t R_t Â_t`` per sequence,
averaged over sequences.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
import torch
from scipy.ndimage import gaussian_filter1d
from scipy.signal import argrelextrema

from omg_core.errors import ConfigError, MotionFormatError
from omg_core.eval.metrics import frechet_distance_from_stats, gaussian_statistics

__all__ = [
    "BEAT_SIGMA_FRAMES",
    "G1_KEYPOINTS",
    "AudioMetrics",
    "OnsetEnvelope",
    "audio_metrics",
    "beat_align",
    "beat_align_batch",
    "fid_features",
    "foot_keypoints",
    "geometric_features",
    "kinetic_features",
    "motion_beats",
    "music_beats",
    "LITERATURE_FID_EPS",
    "MEDIAN_STD_FLOOR",
    "normalized_fid",
    "onset_envelope_from_features",
    "onset_envelope_from_waveform",
    "pfc",
    "track_beats",
]

BEAT_SIGMA_FRAMES = 3.0  # the paper's σ = 3 / fps
MOTION_SMOOTHING_S = 5.0 / 60.0  # Bailando: gaussian_filter(σ = 5 frames) at 60 FPS
_DB_RANGE = 80.0  # band energies are floored this far below the loudest (librosa's top_db)
_FEATURE_BANDS = 32
_FEATURE_DIM = 35
_FEATURE_WINDOW_S = 0.05  # the 35-D extractor's window, starting at the frame's hop
_LN_TO_DB = 10.0 / math.log(10.0)
LITERATURE_FID_EPS = 1e-10  # Bailando / EDGE: features / (std + 1e-10)
MEDIAN_STD_FLOOR = 0.3  # the optional floor: std at least 0.3 x the median channel std


# ----------------------------------------------------------------------------- onset envelopes


@dataclass(frozen=True)
class OnsetEnvelope:
    """Onset strength ``values`` (T,) at ``fps``; sample i lies at ``i / fps + offset_s`` seconds."""

    values: np.ndarray
    fps: float
    offset_s: float = 0.0

    def times(self, indices: np.ndarray | None = None) -> np.ndarray:
        index = np.arange(self.values.shape[0]) if indices is None else np.asarray(indices)
        return index / self.fps + self.offset_s


def _check_fps(fps: float) -> float:
    if isinstance(fps, bool) or not np.isfinite(fps) or fps <= 0:
        raise ConfigError(f"fps must be a positive number, got {fps!r}")
    return float(fps)


def _band_flux(log_bands_db: np.ndarray) -> np.ndarray:
    """Mean half-wave-rectified first difference over bands of dB energies ``(T, B)`` -> ``(T,)`` (o_0 = 0)."""
    floor = np.max(log_bands_db) - _DB_RANGE
    bands = np.maximum(log_bands_db, floor)
    flux = np.zeros(bands.shape[0])
    if bands.shape[0] > 1:
        flux[1:] = np.maximum(np.diff(bands, axis=0), 0.0).mean(axis=1)
    return flux


def onset_envelope_from_waveform(
    signal: np.ndarray, sample_rate: int, fps: float = 30.0, num_bands: int = 40, min_hz: float = 30.0
) -> OnsetEnvelope:
    """Log-band spectral flux of a waveform ``(samples,)`` or ``(samples, channels)``, one value per motion frame.

    Frame i is the Hann window centred on sample ``i · hop`` (the signal is
    zero-padded by half a window at both ends); the flux between frames
    ``i − 1`` and ``i`` is placed halfway between them.
    """
    fps = _check_fps(fps)
    audio = np.asarray(signal, dtype=np.float64)
    if audio.ndim == 2:
        audio = audio.mean(axis=1)  # (samples, channels) -> (samples,)
    if audio.ndim != 1 or audio.size == 0:
        raise MotionFormatError(f"waveform: expected (samples,) or (samples, channels), got shape {np.shape(signal)}")
    if not np.isfinite(audio).all():
        raise MotionFormatError(f"waveform: non-finite sample at index {int(np.flatnonzero(~np.isfinite(audio))[0])}")
    if isinstance(sample_rate, bool) or int(sample_rate) != sample_rate or sample_rate < 1000:
        raise ConfigError(f"waveform: sample rate must be an integer >= 1000 Hz, got {sample_rate!r}")
    sample_rate = int(sample_rate)
    peak = np.abs(audio).max()
    if peak > 0:
        audio = audio / peak
    hop = round(sample_rate / fps)
    n_fft = max(2 * hop, int(2 ** round(math.log2(2048 * sample_rate / 22050))))
    num_frames = -(-audio.size // hop)
    padded = np.concatenate([np.zeros(n_fft // 2), audio, np.zeros(n_fft)])
    window = np.hanning(n_fft + 1)[:-1]  # periodic Hann
    starts = np.arange(num_frames) * hop
    frames = padded[starts[:, None] + np.arange(n_fft)[None, :]] * window  # (T, n_fft)
    power = np.abs(np.fft.rfft(frames, axis=1)) ** 2  # (T, n_fft/2 + 1)
    freqs = np.fft.rfftfreq(n_fft, 1.0 / sample_rate)
    edges = np.geomspace(min_hz, sample_rate / 2.0, num_bands + 1)
    band_index = np.searchsorted(edges, freqs, side="right") - 1  # bins below min_hz -> -1 (dropped)
    bands = np.zeros((num_frames, num_bands))
    for band in range(num_bands):
        members = band_index == band
        if members.any():
            bands[:, band] = power[:, members].sum(axis=1)
    used = bands.max(axis=0) > 0
    log_bands = 10.0 * np.log10(np.maximum(bands[:, used] if used.any() else bands, 1e-20))
    # A log-domain flux responds as soon as an onset enters the window's leading edge, half a window
    # before the frame centre reaches it (librosa pads its envelope by n_fft / 2 for the same reason).
    return OnsetEnvelope(_band_flux(log_bands), fps, offset_s=(n_fft // 2) / sample_rate - 0.5 / fps)


def onset_envelope_from_features(features: np.ndarray, fps: float = 30.0) -> OnsetEnvelope:
    """Log-band spectral flux recovered from the paper's 35-D audio features ``(T, 35)``.

    The features' windows start at their frame's hop and last 50 ms, so frame i
    is centred 25 ms after ``i / fps``; the flux sits half a frame before that.
    """
    fps = _check_fps(fps)
    feats = np.asarray(features, dtype=np.float64)
    if feats.ndim != 2 or feats.shape[1] != _FEATURE_DIM:
        raise MotionFormatError(f"audio features: expected shape (T, {_FEATURE_DIM}), got {tuple(feats.shape)}")
    if not np.isfinite(feats).all():
        row, column = np.argwhere(~np.isfinite(feats))[0]
        raise MotionFormatError(f"audio features: non-finite value at frame {row}, channel {column}")
    ratios_ln = feats[:, :_FEATURE_BANDS]  # ln(E_b / E_max), <= 0
    rms = feats[:, _FEATURE_BANDS]
    if (rms < 0).any():
        frame = int(np.flatnonzero(rms < 0)[0])
        raise MotionFormatError(f"audio features: negative rms (channel {_FEATURE_BANDS}) at frame {frame}")
    total_ln = 2.0 * np.log(np.maximum(rms, 1e-10))  # ln Σ_b E_b ≈ ln rms²
    max_ln = total_ln - np.log(np.exp(ratios_ln).sum(axis=1))  # ln E_max
    log_bands_db = (ratios_ln + max_ln[:, None]) * _LN_TO_DB  # (T, 32)
    window_s = max(1.0 / fps, _FEATURE_WINDOW_S)
    return OnsetEnvelope(_band_flux(log_bands_db), fps, offset_s=window_s / 2.0 - 0.5 / fps)


# ----------------------------------------------------------------------------- beat tracking


def _estimate_period(envelope: np.ndarray, fps: float, start_bpm: float, min_bpm: float, max_bpm: float) -> float:
    """Beat period in frames: envelope autocorrelation times a log-normal tempo prior (σ = 1 octave)."""
    centred = envelope - envelope.mean()
    count = centred.size
    lags = np.arange(1, count)
    autocorr = np.array([np.dot(centred[:-lag], centred[lag:]) / (count - lag) for lag in lags])
    bpm = 60.0 * fps / lags
    allowed = (bpm >= min_bpm) & (bpm <= max_bpm)
    if not allowed.any():
        return 60.0 * fps / start_bpm
    prior = np.exp(-0.5 * np.log2(bpm / start_bpm) ** 2)
    weighted = np.where(allowed, np.maximum(autocorr, 0.0) * prior, -np.inf)
    if not np.isfinite(weighted).any() or np.max(weighted) <= 0:
        return 60.0 * fps / start_bpm
    return float(lags[int(np.argmax(weighted))])


def track_beats(
    envelope: OnsetEnvelope,
    *,
    start_bpm: float = 120.0,
    tightness: float = 100.0,
    min_bpm: float = 40.0,
    max_bpm: float = 240.0,
) -> tuple[np.ndarray, float]:
    """Ellis' dynamic-programming beat tracker on an onset envelope: ``(beat times in s, tempo in BPM)``."""
    values = np.asarray(envelope.values, dtype=np.float64)
    if values.size < 3 or not np.any(values > 0):
        return np.empty(0), float("nan")
    norm = values / (values.std(ddof=1) + 1e-12)
    period = _estimate_period(norm, envelope.fps, start_bpm, min_bpm, max_bpm)
    # Local score: the envelope smoothed at the beat scale (Gaussian of σ = period / 32, ±period wide).
    offsets = np.arange(-round(period), round(period) + 1)
    kernel = np.exp(-0.5 * (offsets * 32.0 / period) ** 2)
    local = np.convolve(norm, kernel, mode="same")
    count = local.size
    cumulative = np.zeros(count)
    backlink = np.full(count, -1)
    steps = np.arange(round(-2 * period), -round(period / 2) + 1)  # candidate previous-beat offsets, all < 0
    penalty = -tightness * np.log(-steps / period) ** 2
    weak = 0.01 * local.max()
    first_beat = True
    for t in range(count):
        previous = t + steps
        valid = previous >= 0
        if not valid.any():
            cumulative[t] = local[t]
            continue
        scores = cumulative[previous[valid]] + penalty[valid]
        best = int(np.argmax(scores))
        cumulative[t] = local[t] + scores[best]
        # No predecessor until the first real onset (librosa's rule), so silence does not start the chain.
        if first_beat and local[t] < weak:
            continue
        backlink[t] = previous[valid][best]
        first_beat = False
    # The last beat: the last local maximum of the cumulative score above half its typical maximum.
    maxima = np.flatnonzero((cumulative >= np.roll(cumulative, 1)) & (cumulative >= np.roll(cumulative, -1)))
    if maxima.size == 0:
        return np.empty(0), 60.0 * envelope.fps / period
    threshold = 0.5 * np.median(cumulative[maxima])
    tail = int(maxima[cumulative[maxima] >= threshold][-1])
    beats = [tail]
    while backlink[beats[-1]] >= 0:
        beats.append(int(backlink[beats[-1]]))
    beat_frames = np.array(beats[::-1])
    # Trim weak beats at both ends (below half the RMS of the local score at the beats).
    strength = local[beat_frames]
    floor = 0.5 * np.sqrt(np.mean(strength**2))
    strong = np.flatnonzero(strength >= floor)
    if strong.size:
        beat_frames = beat_frames[strong[0] : strong[-1] + 1]
    return envelope.times(beat_frames), 60.0 * envelope.fps / period


def _pick_peaks(envelope: OnsetEnvelope, wait_s: float = 0.1, delta: float = 0.07) -> np.ndarray:
    """Onset times: local maxima within ±3 frames, above the local mean (±0.1 s) by ``delta`` · max."""
    values = np.asarray(envelope.values, dtype=np.float64)
    if values.size == 0 or values.max() <= 0:
        return np.empty(0)
    norm = values / values.max()
    fps = envelope.fps
    half_max, half_avg = 3, max(1, round(0.1 * fps))
    wait = max(1, round(wait_s * fps))
    peaks: list[int] = []
    for i in range(norm.size):
        lo, hi = max(0, i - half_max), min(norm.size, i + half_max + 1)
        if norm[i] < norm[lo:hi].max() or norm[i] <= 0:
            continue
        mean = norm[max(0, i - half_avg) : min(norm.size, i + half_avg + 1)].mean()
        if norm[i] < mean + delta:
            continue
        if peaks and i - peaks[-1] < wait:
            continue
        peaks.append(i)
    return envelope.times(np.array(peaks, dtype=np.int64))


def music_beats(
    audio: np.ndarray,
    *,
    fps: float = 30.0,
    sample_rate: int | None = None,
    method: Literal["beats", "onsets"] = "beats",
) -> np.ndarray:
    """Music beat times (s) of a waveform (give ``sample_rate``) or of 35-D features ``(T, 35)`` (no rate).

    method: ``"beats"`` (tempo + dynamic programme, the default) or ``"onsets"`` (envelope peaks).
    """
    array = np.asarray(audio)
    if sample_rate is None:
        envelope = onset_envelope_from_features(array, fps)
    else:
        envelope = onset_envelope_from_waveform(array, sample_rate, fps)
    if method == "beats":
        return track_beats(envelope)[0]
    if method == "onsets":
        return _pick_peaks(envelope)
    raise ConfigError(f"music beats: method must be 'beats' or 'onsets', got {method!r}")


# ----------------------------------------------------------------------------- motion beats, BeatAlign


def _body_positions(positions: object, name: str) -> np.ndarray:
    array = np.asarray(positions, dtype=np.float64)
    if array.ndim != 3 or array.shape[-1] != 3:
        raise MotionFormatError(f"{name}: expected body positions (T, J, 3), got {tuple(array.shape)}")
    if not np.isfinite(array).all():
        frame = int(np.flatnonzero(~np.isfinite(array).reshape(array.shape[0], -1).all(axis=1))[0])
        raise MotionFormatError(f"{name}: non-finite body position at frame {frame}")
    return array


def motion_beats(positions: np.ndarray, fps: float = 30.0, smoothing_s: float = MOTION_SMOOTHING_S) -> np.ndarray:
    """Motion beat times (s): local minima of the smoothed mean body speed of positions ``(T, J, 3)``."""
    fps = _check_fps(fps)
    positions = _body_positions(positions, "motion beats")
    if positions.shape[0] < 3:
        return np.empty(0)
    speed = np.linalg.norm(np.diff(positions, axis=0), axis=-1).mean(axis=1)  # (T-1,)
    smooth = gaussian_filter1d(speed, smoothing_s * fps, mode="reflect") if smoothing_s > 0 else speed
    minima = argrelextrema(smooth, np.less)[0]
    return (minima + 0.5) / fps  # speed sample t lies between frames t and t+1


def beat_align(music: np.ndarray, motion: np.ndarray, sigma_s: float) -> float:
    """``1/|B^a| Σ_i exp(−d_i²/(2σ²))``, d_i = distance (s) from music beat i to the nearest motion beat.

    NaN without music beats; 0 without motion beats.
    """
    music = np.asarray(music, dtype=np.float64).ravel()
    motion = np.asarray(motion, dtype=np.float64).ravel()
    if not sigma_s > 0:
        raise ConfigError(f"BeatAlign: sigma must be > 0 s, got {sigma_s!r}")
    if music.size == 0:
        return float("nan")
    if motion.size == 0:
        return 0.0
    distances = np.abs(music[:, None] - motion[None, :]).min(axis=1)  # (|B^a|,)
    return float(np.exp(-(distances**2) / (2.0 * sigma_s**2)).mean())


def beat_align_batch(
    music: Sequence[np.ndarray], positions: np.ndarray | Sequence[np.ndarray], fps: float = 30.0
) -> tuple[float, np.ndarray]:
    """Mean BeatAlign over sequences (those with music beats) and the per-sequence scores (NaN = no music beats).

    music: beat times (s) per sequence, in the sequence's own time (frame 0 at 0 s).
    positions: ``(N, T, J, 3)`` or a list of ``(T_i, J, 3)``.
    """
    fps = _check_fps(fps)
    sequences = list(positions)
    if len(sequences) != len(music):
        raise ConfigError(f"BeatAlign: {len(music)} music beat lists for {len(sequences)} motions")
    sigma = BEAT_SIGMA_FRAMES / fps
    scores = np.array([beat_align(beats, motion_beats(seq, fps), sigma) for beats, seq in zip(music, sequences)])
    valid = np.isfinite(scores)
    return (float(scores[valid].mean()) if valid.any() else float("nan")), scores


# ----------------------------------------------------------------------------- keypoints


G1_KEYPOINTS: dict[str, str] = {
    "root": "pelvis",
    "lhip": "left_hip_pitch_link",
    "rhip": "right_hip_pitch_link",
    "lknee": "left_knee_link",
    "rknee": "right_knee_link",
    "lankle": "left_ankle_roll_link",
    "rankle": "right_ankle_roll_link",
    "ltoes": "left sole: toe edge centre",
    "rtoes": "right sole: toe edge centre",
    "belly": "waist_roll_link",
    "chest": "midpoint of torso_link and neck",
    "neck": "midpoint of the two shoulder_pitch_links",
    "lshoulder": "left_shoulder_roll_link",
    "rshoulder": "right_shoulder_roll_link",
    "lelbow": "left_elbow_link",
    "relbow": "right_elbow_link",
    "lwrist": "left_wrist_roll_link",
    "rwrist": "right_wrist_roll_link",
}
"""The AIST++ joint names used by the geometric features and the G1 point each one is."""


def _robot(g1: Any) -> Any:
    if g1 is not None:
        return g1
    from omg_core.motion.g1 import G1

    return G1.load()


def _qpos_sequences(qpos: object, name: str) -> list[np.ndarray]:
    if isinstance(qpos, (np.ndarray, torch.Tensor)):
        array = np.asarray(qpos, dtype=np.float64)
        if array.ndim == 2:
            array = array[None]  # (T, 36) -> (1, T, 36)
        sequences = list(array)
    else:
        sequences = [np.asarray(item, dtype=np.float64) for item in qpos]  # type: ignore[union-attr]
    if not sequences:
        raise ConfigError(f"{name}: no motions given")
    for index, sequence in enumerate(sequences):
        if sequence.ndim != 2 or sequence.shape[1] != 36:
            raise MotionFormatError(f"{name}: motion {index}: expected qpos (T, 36), got {tuple(sequence.shape)}")
        if not np.isfinite(sequence).all():
            frame = int(np.flatnonzero(~np.isfinite(sequence).all(axis=1))[0])
            raise MotionFormatError(f"{name}: motion {index}: non-finite qpos at frame {frame}")
    return sequences


def foot_keypoints(qpos: np.ndarray, g1: Any = None) -> np.ndarray:
    """Toe and heel edge centres of both soles, ``(..., T, 2 feet, 2 [toe, heel], 3)`` for qpos ``(..., T, 36)``."""
    robot = _robot(g1)
    corners = robot.sole_points(torch.as_tensor(np.asarray(qpos, dtype=np.float64))).numpy()  # (..., T, 2, 4, 3)
    toe = corners[..., 0:2, :].mean(axis=-2)  # toe-left, toe-right
    heel = corners[..., 2:4, :].mean(axis=-2)  # heel-right, heel-left
    return np.stack([toe, heel], axis=-2)


def _named_points(qpos: np.ndarray, g1: Any) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """AIST++-named G1 keypoints ``{name: (..., T, 3)}`` and all body points ``(..., T, 30, 3)`` of qpos ``(..., T, 36)``."""
    from omg_core.motion.g1 import BODY_NAMES

    robot = _robot(g1)
    bodies = robot.fk(qpos)  # (..., T, 30, 3)
    feet = foot_keypoints(qpos, robot)  # (..., T, 2, 2, 3)
    index = {name: i for i, name in enumerate(BODY_NAMES)}
    points = {key: bodies[..., index[body], :] for key, body in G1_KEYPOINTS.items() if body in index}
    points["ltoes"], points["rtoes"] = feet[..., 0, 0, :], feet[..., 1, 0, :]
    points["neck"] = 0.5 * (
        bodies[..., index["left_shoulder_pitch_link"], :] + bodies[..., index["right_shoulder_pitch_link"], :]
    )
    points["chest"] = 0.5 * (bodies[..., index["torso_link"], :] + points["neck"])
    return points, bodies


# ----------------------------------------------------------------------------- kinetic features


def kinetic_features(positions: np.ndarray, fps: float = 30.0, window: int = 2) -> np.ndarray:
    """AIST++ kinetic features of positions ``(T, J, 3)`` (z up): ``(3 J,)`` [h-KE, v-KE, energy] per body.

    For each frame i in 1..T-1 the velocity is the mean of the per-frame
    displacements ``p[k] − p[k−1]`` for k in [i−w, i+w] ∩ [1, T−1], over dt;
    the acceleration the mean of ``p[k+1] − 2p[k] + p[k−1]`` for k in
    [i−w, i+w] ∩ [1, T−2], over dt². Features are means over i of ``‖v_xy‖²``,
    ``v_z²`` and ``‖a‖``.
    """
    fps = _check_fps(fps)
    positions = _body_positions(positions, "kinetic features")
    frames = positions.shape[0]
    if frames < 3:
        raise MotionFormatError(f"kinetic features: need at least 3 frames, got {frames}")
    dt = 1.0 / fps
    step = np.diff(positions, axis=0)  # (T-1, J, 3): step[k-1] = p[k] - p[k-1]
    second = positions[2:] - 2.0 * positions[1:-1] + positions[:-2]  # (T-2, J, 3): second[k-1] at k
    frame_index = np.arange(1, frames)  # i = 1..T-1

    def window_mean(values: np.ndarray, first: int, last: int) -> np.ndarray:
        """Mean of values[k - 1] over k in [i-w, i+w] ∩ [first, last], for every i."""
        cumulative = np.concatenate([np.zeros((1,) + values.shape[1:]), np.cumsum(values, axis=0)])
        lo = np.clip(frame_index - window, first, last + 1)
        hi = np.clip(frame_index + window, first - 1, last)
        count = (hi - lo + 1).astype(np.float64)
        total = cumulative[hi - first + 1] - cumulative[lo - first]  # sum of values[lo-1 .. hi-1]
        return total / count[:, None, None]

    velocity = window_mean(step, 1, frames - 1) / dt  # (T-1, J, 3)
    acceleration = window_mean(second, 1, frames - 2) / dt**2  # (T-1, J, 3)
    horizontal = (velocity[..., :2] ** 2).sum(-1).mean(0)  # (J,)
    vertical = (velocity[..., 2] ** 2).mean(0)  # (J,)
    energy = np.linalg.norm(acceleration, axis=-1).mean(0)  # (J,)
    return np.stack([horizontal, vertical, energy], axis=-1).reshape(-1)  # (J, 3) -> (3 J,)


# ----------------------------------------------------------------------------- geometric features


def _unit(vectors: np.ndarray) -> np.ndarray:
    return vectors / np.maximum(np.linalg.norm(vectors, axis=-1, keepdims=True), 1e-12)


def _body_scale(g1: Any) -> tuple[float, float, float]:
    """(humerus length, shoulder width, hip width) of the G1 in its standing pose, metres."""
    robot = _robot(g1)
    points, _ = _named_points(np.array(robot.stand_qpos, dtype=np.float64)[None], robot)  # a writable copy
    humerus = float(np.linalg.norm(points["lshoulder"][0] - points["lelbow"][0]))
    shoulders = float(np.linalg.norm(points["lshoulder"][0] - points["rshoulder"][0]))
    hips = float(np.linalg.norm(points["lhip"][0] - points["rhip"][0]))
    return humerus, shoulders, hips


_UP = np.array([0.0, 0.0, 1.0])


def _geometric(named: dict[str, np.ndarray], bodies: np.ndarray, fps: float, scale: tuple[float, float, float]) -> np.ndarray:
    """The 32 relational features ``(..., 32)`` of keypoints ``{name: (..., T, 3)}`` and bodies ``(..., T, 30, 3)``."""
    hl, sw, hw = scale
    origin = named["root"][..., :1, :]  # (..., 1, 3): positions relative to the first frame's root (Bailando)
    cur = {k: v[..., 1:, :] - origin for k, v in named.items()}  # frames 1..T-1
    prev = {k: v[..., :-1, :] - origin for k, v in named.items()}  # frames 0..T-2
    relative_bodies = bodies[..., 1:, :, :] - origin[..., None, :]  # (..., T-1, 30, 3)
    lowest = np.minimum(relative_bodies[..., 2].min(axis=-1), np.minimum(cur["ltoes"][..., 2], cur["rtoes"][..., 2]))
    z_min = np.zeros_like(cur["root"])
    z_min[..., 2] = lowest  # the lowest point of the body, as a point on the z axis
    zero = np.zeros_like(cur["root"])
    up = np.broadcast_to(_UP, zero.shape)
    special = {"zero": zero, "up": up, "down": -up, "z_min": z_min}

    def point(name: str) -> np.ndarray:
        return special[name] if name in special else cur[name]

    def plane(a: str, b: str, c: str, p: str, threshold: float) -> np.ndarray:
        normal = _unit(np.cross(point(c) - point(a), point(b) - point(a)))
        return (normal * (point(p) - point(a))).sum(-1) > threshold

    def nplane(n1: str, n2: str, a: str, p: str, threshold: float) -> np.ndarray:
        normal = _unit(point(n2) - point(n1))
        return (normal * (point(p) - point(a))).sum(-1) > threshold

    def angle(j1: str, j2: str, k1: str, k2: str, low: float, high: float) -> np.ndarray:
        cosine = (_unit(point(j2) - point(j1)) * _unit(point(k2) - point(k1))).sum(-1)
        degrees = np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))
        return (degrees > low) & (degrees < high)

    def move(j1: str, j2: str, j3: str, j4: str, threshold: float) -> np.ndarray:
        # Velocity of j4 relative to j3, along j1 -> j2.
        velocity = ((cur[j4] - cur[j3]) - (prev[j4] - prev[j3])) * fps
        return (velocity * _unit(cur[j2] - cur[j1])).sum(-1) > threshold

    def nmove(j1: str, j2: str, j3: str, j4: str, threshold: float) -> np.ndarray:
        # Velocity of j4 relative to j1, along the normal of the plane (j1, j2, j3).
        velocity = ((cur[j4] - cur[j1]) - (prev[j4] - prev[j1])) * fps
        normal = _unit(np.cross(cur[j3] - cur[j1], cur[j2] - cur[j1]))
        return (velocity * normal).sum(-1) > threshold

    def fast(j: str, threshold: float) -> np.ndarray:
        return np.linalg.norm(cur[j] - prev[j], axis=-1) * fps > threshold

    flags = [
        nmove("neck", "rhip", "lhip", "rwrist", 1.8 * hl),
        nmove("neck", "lhip", "rhip", "lwrist", 1.8 * hl),
        nplane("chest", "neck", "neck", "rwrist", 0.2 * hl),
        nplane("chest", "neck", "neck", "lwrist", 0.2 * hl),
        move("belly", "chest", "chest", "rwrist", 1.8 * hl),
        move("belly", "chest", "chest", "lwrist", 1.8 * hl),
        angle("relbow", "rshoulder", "relbow", "rwrist", 0, 110),
        angle("lelbow", "lshoulder", "lelbow", "lwrist", 0, 110),
        nplane("lshoulder", "rshoulder", "lwrist", "rwrist", 2.5 * sw),
        move("lwrist", "rwrist", "rwrist", "lwrist", 1.4 * hl),
        move("rwrist", "root", "lwrist", "root", 1.4 * hl),
        move("lwrist", "root", "rwrist", "root", 1.4 * hl),
        fast("rwrist", 2.5 * hl),
        fast("lwrist", 2.5 * hl),
        plane("root", "lhip", "ltoes", "rankle", 0.38 * hl),
        plane("root", "rhip", "rtoes", "lankle", 0.38 * hl),
        nplane("zero", "up", "z_min", "rankle", 1.2 * hl),
        nplane("zero", "up", "z_min", "lankle", 1.2 * hl),
        nplane("lhip", "rhip", "lankle", "rankle", 2.1 * hw),
        angle("rknee", "rhip", "rknee", "rankle", 0, 110),
        angle("lknee", "lhip", "lknee", "lankle", 0, 110),
        fast("rankle", 2.5 * hl),
        fast("lankle", 2.5 * hl),
        angle("neck", "root", "rshoulder", "relbow", 25, 180),
        angle("neck", "root", "lshoulder", "lelbow", 25, 180),
        angle("neck", "root", "rhip", "rknee", 50, 180),
        angle("neck", "root", "lhip", "lknee", 50, 180),
        plane("rankle", "neck", "lankle", "root", 0.5 * hl),
        angle("neck", "root", "zero", "up", 70, 110),
        nplane("zero", "down", "z_min", "rwrist", -1.2 * hl),
        nplane("zero", "down", "z_min", "lwrist", -1.2 * hl),
        fast("root", 2.3 * hl),
    ]
    return np.stack(flags, axis=-1).astype(np.float64).mean(axis=-2)  # (..., T-1, 32) -> (..., 32)


def geometric_features(qpos: np.ndarray, fps: float = 30.0, g1: Any = None) -> np.ndarray:
    """The 32 AIST++ manual (Müller relational) features of G1 motion ``(T, 36)`` -> ``(32,)`` (or ``(N, T, 36)`` -> ``(N, 32)``).

    Each feature is the fraction of frames 1..T-1 in which its relation holds.
    """
    fps = _check_fps(fps)
    array = np.asarray(qpos, dtype=np.float64)
    if array.ndim not in (2, 3) or array.shape[-1] != 36 or array.shape[-2] < 2:
        raise MotionFormatError(f"geometric features: expected qpos (T >= 2, 36) or (N, T, 36), got {array.shape}")
    if not np.isfinite(array).all():
        raise MotionFormatError("geometric features: qpos has non-finite values")
    robot = _robot(g1)
    named, bodies = _named_points(array, robot)
    return _geometric(named, bodies, fps, _body_scale(robot))


def fid_features(
    qpos: np.ndarray | Sequence[np.ndarray], fps: float = 30.0, g1: Any = None
) -> tuple[np.ndarray, np.ndarray]:
    """Kinetic ``(N, 90)`` and geometric ``(N, 32)`` features of motions ``(N, T, 36)`` (or a list of ``(T_i, 36)``)."""
    fps = _check_fps(fps)
    robot = _robot(g1)
    sequences = _qpos_sequences(qpos, "FID features")
    scale = _body_scale(robot)
    kinetic = np.empty((len(sequences), 3 * 30))
    geometric = np.empty((len(sequences), 32))
    by_length: dict[int, list[int]] = {}
    for index, sequence in enumerate(sequences):
        by_length.setdefault(sequence.shape[0], []).append(index)
    for length, members in by_length.items():
        if length < 3:
            raise MotionFormatError(f"FID features: motions need at least 3 frames, got {length}")
        batch = np.stack([sequences[i] for i in members])  # (n, T, 36): one FK pass per length
        named, bodies = _named_points(batch, robot)
        geometric[members] = _geometric(named, bodies, fps, scale)
        for row, index in enumerate(members):
            kinetic[index] = kinetic_features(bodies[row] - bodies[row, :1, :1], fps)
    return kinetic, geometric


def normalized_fid(real: np.ndarray, generated: np.ndarray, std_floor: float | None = None) -> float:
    """Fréchet distance after standardizing both sets with the real set's mean and std.

    std_floor None (default): the literature's definition (Bailando's and EDGE's
    ``quantized_metrics``): each channel is divided by ``std_c + 1e-10``.
    std_floor f: each channel's scale is ``max(std_c, f · median_c' std_c')``, so a
    feature that (almost) never varies over the real set is scaled as if it had
    ``f`` of the typical spread and sampling noise in a rarely firing relation
    cannot dominate the distance (on two halves of 175 real g1-moves windows,
    FID_g is 58 with a floor of 0.1, 10 with :data:`MEDIAN_STD_FLOOR` = 0.3 —
    the same as FID_k's 10). Numbers with a floor are not comparable with
    published ones; say which was used.
    """
    real = np.asarray(real, dtype=np.float64)
    generated = np.asarray(generated, dtype=np.float64)
    if real.ndim != 2 or generated.ndim != 2 or real.shape[1] != generated.shape[1]:
        raise MotionFormatError(f"FID: feature sets must be (N, D) and (M, D), got {real.shape} and {generated.shape}")
    mean = real.mean(axis=0)
    std = real.std(axis=0)
    if std_floor is None:
        scale = std + LITERATURE_FID_EPS
    else:
        if isinstance(std_floor, bool) or not (math.isfinite(std_floor) and std_floor > 0):
            raise ConfigError(f"FID std_floor: expected a number > 0 (or None for the literature's), got {std_floor!r}")
        typical = float(np.median(std))
        scale = np.maximum(std, std_floor * typical) if typical > 0 else np.where(std > 0, std, 1.0)
    mu_r, sigma_r = gaussian_statistics((real - mean) / scale, "real features")
    mu_g, sigma_g = gaussian_statistics((generated - mean) / scale, "generated features")
    return frechet_distance_from_stats(mu_r, sigma_r, mu_g, sigma_g)


# ----------------------------------------------------------------------------- PFC


def pfc(qpos: np.ndarray | Sequence[np.ndarray], fps: float = 30.0, g1: Any = None) -> float:
    """EDGE's Physical Foot Contact score, mean over sequences (see the module docstring)."""
    fps = _check_fps(fps)
    robot = _robot(g1)
    from omg_core.motion.g1 import BODY_NAMES

    ankles = [BODY_NAMES.index("left_ankle_roll_link"), BODY_NAMES.index("right_ankle_roll_link")]
    scores = []
    for sequence in _qpos_sequences(qpos, "PFC"):
        if sequence.shape[0] < 3:
            raise MotionFormatError(f"PFC: need at least 3 frames, got {sequence.shape[0]}")
        bodies = robot.fk(sequence)  # (T, 30, 3)
        root_velocity = np.diff(bodies[:, 0], axis=0) * fps  # (T-1, 3)
        root_acc = np.diff(root_velocity, axis=0) * fps  # (T-2, 3)
        root_acc[:, 2] = np.maximum(root_acc[:, 2], 0.0)  # only upward vertical acceleration counts
        magnitude = np.linalg.norm(root_acc, axis=-1)  # (T-2,)
        peak = magnitude.max()
        normalized = magnitude / peak if peak > 0 else np.zeros_like(magnitude)
        toes = foot_keypoints(sequence, robot)[:, :, 0]  # (T, 2, 3)
        points = np.stack([bodies[:, ankles], toes], axis=2)  # (T, 2 feet, 2 [ankle, toe], 3)
        displacement = np.linalg.norm(points[2:, ..., :2] - points[1:-1, ..., :2], axis=-1)  # (T-2, 2, 2)
        per_foot = displacement.min(axis=-1)  # (T-2, 2): the foot's slower point
        scores.append(float((per_foot[:, 0] * per_foot[:, 1] * normalized).mean()))
    return 10000.0 * float(np.mean(scores))


# ----------------------------------------------------------------------------- the table


@dataclass(frozen=True)
class AudioMetrics:
    """The audio columns of the paper's table (raw values)."""

    beat_align: float
    fid_k: float
    fid_g: float
    pfc: float
    real_beat_align: float
    real_pfc: float
    num_samples: int
    num_with_music_beats: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def audio_metrics(
    generated_qpos: np.ndarray | Sequence[np.ndarray],
    real_qpos: np.ndarray | Sequence[np.ndarray],
    music: Sequence[np.ndarray],
    fps: float = 30.0,
    g1: Any = None,
    real_music: Sequence[np.ndarray] | None = None,
    fid_std_floor: float | None = None,
) -> AudioMetrics:
    """BeatAlign, FID_k, FID_g and PFC of generated motions against real ones.

    fid_std_floor: None (default) for the literature's FID_k / FID_g; a number for the
    median std floor of :func:`normalized_fid` (e.g. :data:`MEDIAN_STD_FLOOR`).

    music: beat times (s) for each generated motion (from :func:`music_beats`).
    real_music: beat times for each real motion (default: ``music`` when the
    counts match, i.e. the real motions are the ground truth of the same audio).
    """
    robot = _robot(g1)
    generated = _qpos_sequences(generated_qpos, "generated motions")
    real = _qpos_sequences(real_qpos, "real motions")
    gen_bodies = [robot.fk(seq) for seq in generated]
    real_bodies = [robot.fk(seq) for seq in real]
    score, per_sample = beat_align_batch(music, gen_bodies, fps)
    if real_music is None and len(real) == len(music):
        real_music = music
    real_score = beat_align_batch(real_music, real_bodies, fps)[0] if real_music is not None else float("nan")
    gen_k, gen_g = fid_features(generated, fps, robot)
    real_k, real_g = fid_features(real, fps, robot)
    return AudioMetrics(
        beat_align=score,
        fid_k=normalized_fid(real_k, gen_k, fid_std_floor),
        fid_g=normalized_fid(real_g, gen_g, fid_std_floor),
        pfc=pfc(generated, fps, robot),
        real_beat_align=real_score,
        real_pfc=pfc(real, fps, robot),
        num_samples=len(generated),
        num_with_music_beats=int(np.isfinite(per_sample).sum()),
    )
