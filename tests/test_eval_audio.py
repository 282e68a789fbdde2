"""Audio-to-motion metrics: the beat detector, BeatAlign, FID_k / FID_g features and PFC, with known answers.

Music is a synthetic click track, the real 90 BPM trumpet loop of
../shared/data/audio, and the paper's 35-D features of both (computed by the
audio plugin, ``omg_modalities.audio``; omg_core itself does not use it).
"""

from __future__ import annotations

import numpy as np
import pytest

from omg_core.errors import ConfigError, MotionFormatError
from omg_modalities.audio.metrics import (
    audio_metrics,
    beat_align,
    beat_align_batch,
    fid_features,
    geometric_features,
    kinetic_features,
    motion_beats,
    music_beats,
    MEDIAN_STD_FLOOR,
    normalized_fid,
    onset_envelope_from_features,
    onset_envelope_from_waveform,
    pfc,
    track_beats,
)
from omg_core.motion.g1 import G1
from omg_core.motion.io import load_motion

SR = 22050
FPS = 30.0


def _clicks(period: float, seconds: float, start: float = 0.25) -> np.ndarray:
    """1 kHz clicks (30 ms, decaying) every ``period`` seconds from ``start``."""
    signal = np.zeros(int(seconds * SR))
    t = np.arange(int(0.03 * SR)) / SR
    click = np.sin(2 * np.pi * 1000 * t) * np.exp(-80 * t)
    for beat in np.arange(start, seconds - 0.05, period):
        i = round(beat * SR)
        signal[i : i + click.size] += click
    return signal


@pytest.fixture(scope="module")
def g1() -> G1:
    return G1.load()


@pytest.fixture(scope="module")
def windows(g1_moves_dir) -> np.ndarray:
    clips = ["B_AttackKarate", "J_ShortDance13_SingleLadies", "M_Move4", "B_BowKarate", "J_Dance3_Woah"]
    out = [load_motion(g1_moves_dir / f"{name}.csv").qpos[:240].astype(np.float64) for name in clips]
    return np.concatenate([clip.reshape(4, 60, 36) for clip in out])  # 20 real 2 s windows


# ----------------------------------------------------------------------------- music beats


def test_click_track_beats_from_the_waveform():
    signal = _clicks(0.5, 8.0)
    beats, tempo = track_beats(onset_envelope_from_waveform(signal, SR, FPS))
    assert tempo == pytest.approx(120.0, rel=0.02)
    expected = np.arange(0.25, 7.9, 0.5)
    assert beats.size == expected.size
    np.testing.assert_allclose(beats, expected, atol=1.0 / FPS)  # within one motion frame
    onsets = music_beats(signal, fps=FPS, sample_rate=SR, method="onsets")
    np.testing.assert_allclose(onsets, expected, atol=1.0 / FPS)


def test_click_track_beats_from_the_papers_35d_features():
    from omg_modalities.audio.features import extract_features

    signal = _clicks(0.5, 8.0, start=0.45)
    features = extract_features(signal, SR, fps=FPS)  # (240, 35)
    beats = music_beats(features, fps=FPS)
    np.testing.assert_allclose(beats, np.arange(0.45, 7.9, 0.5), atol=1.0 / FPS)
    envelope = onset_envelope_from_features(features, FPS)
    assert envelope.values.shape == (240,) and envelope.values[0] == 0.0
    with pytest.raises(MotionFormatError, match=r"\(T, 35\)"):
        onset_envelope_from_features(features[:, :34], FPS)


def test_tempo_of_a_real_90_bpm_loop(audio_dir):
    import soundfile

    signal, rate = soundfile.read(audio_dir / "trumpet_loop_90bpm.ogg")
    beats, tempo = track_beats(onset_envelope_from_waveform(signal, rate, FPS))
    # 90 BPM or one of its octaves (beat trackers may lock onto half or double time).
    assert min(abs(tempo / octave - 90.0) for octave in (0.5, 1.0, 2.0)) < 90.0 * 0.05, tempo
    intervals = np.diff(beats)
    assert np.median(intervals) == pytest.approx(60.0 / tempo, abs=1.0 / FPS)


# ----------------------------------------------------------------------------- BeatAlign


def _pulsing(beat_times: np.ndarray, seconds: float, period: float) -> np.ndarray:
    """Body positions (T, 30, 3) whose speed drops to zero exactly at ``beat_times`` (a sine swing)."""
    t = np.arange(int(seconds * FPS)) / FPS
    phase = t - beat_times[0]
    x = 0.1 * np.cos(np.pi * phase / period)  # velocity ∝ sin(π (t − b0)/P): zero at every beat
    positions = np.zeros((t.size, 30, 3))
    positions[:, :, 0] = x[:, None]
    return positions


def test_beat_align_of_aligned_and_shifted_motion():
    period = 0.5
    music = np.arange(0.51, 3.6, period)  # between frames, as real beats are (an exact tie has no strict minimum)
    aligned = _pulsing(music, 4.0, period)
    beats = motion_beats(aligned, FPS)
    assert beats.size >= 6
    sigma = 3.0 / FPS
    assert beat_align(music, beats, sigma) > 0.9
    shifted = motion_beats(_pulsing(music + period / 2, 4.0, period), FPS)  # minima halfway between beats
    score_shifted = beat_align(music, shifted, sigma)
    assert score_shifted < 0.1  # exp(-0.25² / 0.02) = 0.044
    # Direction: each music beat to its nearest motion beat (not the other way round).
    assert beat_align(np.array([0.5]), np.array([0.5, 5.0, 9.0]), sigma) == 1.0
    assert beat_align(np.array([0.5, 5.0]), np.array([0.5]), sigma) == pytest.approx(0.5)
    assert beat_align(music, np.empty(0), sigma) == 0.0
    assert np.isnan(beat_align(np.empty(0), beats, sigma))
    mean, scores = beat_align_batch([music, music, np.empty(0)], [aligned, _pulsing(music + 0.25, 4.0, period), aligned])
    assert np.isnan(scores[2]) and mean == pytest.approx(np.mean(scores[:2]))


# ----------------------------------------------------------------------------- FID features


def test_kinetic_features_of_known_motions():
    still = np.zeros((30, 30, 3))
    np.testing.assert_allclose(kinetic_features(still, FPS), 0.0)
    t = np.arange(30) / FPS
    moving = np.zeros((30, 30, 3))
    moving[..., 0] = 0.5 * t[:, None]  # 0.5 m/s horizontally
    moving[..., 2] = -0.2 * t[:, None]  # and 0.2 m/s down
    features = kinetic_features(moving, FPS).reshape(30, 3)
    np.testing.assert_allclose(features[:, 0], 0.25, rtol=1e-9)  # horizontal ‖v‖²
    np.testing.assert_allclose(features[:, 1], 0.04, rtol=1e-9)  # vertical v²
    np.testing.assert_allclose(features[:, 2], 0.0, atol=1e-9)  # no acceleration
    falling = np.zeros((30, 1, 3))
    falling[:, 0, 2] = -0.5 * 9.81 * t**2
    assert kinetic_features(falling, FPS)[2] == pytest.approx(9.81, rel=1e-6)  # mean ‖a‖


def test_geometric_features_of_a_standing_robot(g1):
    standing = np.repeat(np.array(g1.stand_qpos)[None], 20, axis=0)
    features = geometric_features(standing, FPS, g1)
    assert features.shape == (32,)
    assert set(np.unique(features)) <= {0.0, 1.0}  # a still pose: every relation holds always or never
    velocity_features = [0, 1, 4, 5, 9, 10, 11, 12, 13, 21, 22, 31]
    np.testing.assert_array_equal(features[velocity_features], 0.0)
    assert features[28] == 0.0  # the torso is upright, not horizontal
    assert features[16] == 0.0 and features[17] == 0.0  # ankles are not raised


def test_normalized_fid_known_answers(g1, windows):
    kinetic, geometric = fid_features(windows, FPS, g1)
    assert kinetic.shape == (20, 90) and geometric.shape == (20, 32)
    assert normalized_fid(kinetic, kinetic) == pytest.approx(0.0, abs=1e-8)
    assert normalized_fid(geometric, geometric) == pytest.approx(0.0, abs=1e-8)
    std = kinetic.std(axis=0)
    # The literature's (Bailando / EDGE) default: channels divided by std + 1e-10, so shifting every
    # channel by 2 of its std moves the standardized mean by 2 in each of the D channels: FID = 4 D.
    assert normalized_fid(kinetic, kinetic + 2.0 * std) == pytest.approx(4.0 * 90, rel=1e-6)
    # The named option: std floored at 0.3 x the median std.
    scale = np.maximum(std, MEDIAN_STD_FLOOR * np.median(std))
    assert normalized_fid(kinetic, kinetic + 2.0 * scale, MEDIAN_STD_FLOOR) == pytest.approx(4.0 * 90, rel=1e-6)
    tiny = np.argmin(std)  # a near-constant channel cannot dominate: its shift counts at most (2 std / floor)²
    shifted = kinetic.copy()
    shifted[:, tiny] += 2.0 * std[tiny]
    floored = normalized_fid(kinetic, shifted, MEDIAN_STD_FLOOR)
    assert floored == pytest.approx((2.0 * std[tiny] / scale[tiny]) ** 2, rel=1e-6)
    assert normalized_fid(kinetic, shifted) == pytest.approx(4.0, rel=1e-6)  # without the floor it counts fully
    with pytest.raises(ConfigError, match="std_floor"):
        normalized_fid(kinetic, kinetic, 0.0)
    batch_k, batch_g = fid_features(list(windows[:3]), FPS, g1)
    np.testing.assert_allclose(batch_k, kinetic[:3])
    np.testing.assert_allclose(batch_g, geometric[:3])


# ----------------------------------------------------------------------------- PFC


def test_pfc_of_known_motions(g1):
    standing = np.repeat(np.array(g1.stand_qpos)[None], 30, axis=0)
    assert pfc(standing[None], FPS, g1) == 0.0
    # The whole robot slides at 0.3 m/s while accelerating upward: both feet slide 1 cm/frame and Â = 1.
    t = np.arange(30) / FPS
    sliding = standing.copy()
    sliding[:, 0] += 0.3 * t
    sliding[:, 2] += 0.5 * 2.0 * t**2
    assert pfc(sliding[None], FPS, g1) == pytest.approx(10000.0 * (0.3 / FPS) ** 2, rel=1e-6)
    # A planted foot makes it vanish: with one foot still, L_t R_t = 0.
    assert pfc(np.stack([standing, sliding]), FPS, g1) == pytest.approx(0.5)


def test_audio_metrics_on_real_windows(g1, windows):
    music = [np.arange(0.25, 2.0, 0.5)] * len(windows)
    result = audio_metrics(windows, windows, music, FPS, g1)
    assert result.fid_k == pytest.approx(0.0, abs=1e-8) and result.fid_g == pytest.approx(0.0, abs=1e-8)
    assert result.beat_align == result.real_beat_align and 0.0 < result.beat_align < 1.0
    assert result.pfc == result.real_pfc and result.pfc >= 0.0
    assert result.num_samples == 20 and result.num_with_music_beats == 20
