"""The ``audio`` modality: the paper's 35-D extractor, decoding, the spec contract, and a tiny model using it.

Expected values are computed here independently of ``omg_modalities.audio``:
analytically for pure tones and click tracks, and by a plain per-frame
reference implementation of the documented definition for real music.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import soundfile as sf
import torch
from scipy.signal import get_window

from omg_core.diffusion import (
    HISTORY_KEY,
    CosineSchedule,
    DDIMScheduler,
    Guidance,
    ddim_sample,
    x0_mse,
)
from omg_core.model import Condition
from omg_core.model.denoiser import OMGDenoiser
from omg_core.model.pretrained import load_pretrained, save_pretrained
from omg_core.plugins import (
    ALLOW_ENV,
    DENY_ENV,
    STRICT_ENV,
    ConditionError,
    get_modality,
    reset_plugins,
)
from omg_core.testing import check_modality
from omg_modalities.audio import (
    BAND_FLOOR,
    FEATURE_DIM,
    AudioConfig,
    AudioSpec,
    analyze,
    complete_frames,
    extract_features,
    file_features,
    frame_geometry,
    num_frames,
    read_audio,
)
from omg_core.plugins import resolve_modalities

FPS = 30.0
HORIZON = 60
MUSIC = ("brahms_hungarian_dance_5", "vibe_ace", "trumpet_loop_90bpm", "speech_librispeech")


@pytest.fixture()
def audio_registry(monkeypatch):
    """The registry with only the installed ``audio`` entry point loaded (other plugins may be mid-development)."""
    monkeypatch.setenv(ALLOW_ENV, "audio")
    monkeypatch.delenv(DENY_ENV, raising=False)
    monkeypatch.delenv(STRICT_ENV, raising=False)
    reset_plugins()
    yield
    reset_plugins()


@pytest.fixture(scope="module")
def spec() -> AudioSpec:
    return AudioSpec()


def tone(frequency: float, seconds: float, sample_rate: int, amplitude: float = 1.0) -> np.ndarray:
    t = np.arange(round(seconds * sample_rate)) / sample_rate
    return amplitude * np.sin(2 * np.pi * frequency * t)


def click_track(sample_rate: int = 22050, clicks: int = 16) -> np.ndarray:
    """What ``sox -n click.wav synth 0.05 sine 1000 fade 0 0.05 0.04 pad 0 0.45; sox click.wav beat.wav repeat 15`` makes.

    A 50 ms 1 kHz click (full level for 10 ms, then a linear 40 ms fade-out)
    followed by 450 ms of digital silence, 16 times: 120 BPM, one click every
    15 motion frames at 30 fps.
    """
    t = np.arange(round(0.05 * sample_rate)) / sample_rate
    click = np.sin(2 * np.pi * 1000.0 * t) * np.clip((0.05 - t) / 0.04, 0.0, 1.0)
    period = np.zeros(round(0.5 * sample_rate))
    period[: click.shape[0]] = click
    return np.tile(period, clicks)


def reference_features(signal: np.ndarray, sample_rate: int, fps: float = FPS) -> np.ndarray:
    """The documented definition, one frame at a time (independent of the vectorized implementation)."""
    x = np.asarray(signal, dtype=np.float64)
    if x.ndim == 2:
        x = x.mean(axis=1)
    peak = np.abs(x).max()
    if peak > 0:
        x = x / peak
    hop = round(sample_rate / fps)
    win = max(hop, round(0.05 * sample_rate))
    frames = math.ceil(x.shape[0] / hop)
    padded = np.zeros(frames * hop + win)
    padded[: x.shape[0]] = x
    hann = get_window("hann", win)  # scipy's periodic Hann
    bins = win // 2 + 1
    freqs = np.fft.rfftfreq(win, 1.0 / sample_rate)
    weight = np.array([1.0 if k == 0 or (win % 2 == 0 and k == win // 2) else 2.0 for k in range(bins)])
    norm = win * np.sum(hann**2)
    out = np.zeros((frames, 35))
    previous = None
    for i in range(frames):
        seg = padded[i * hop : i * hop + win]
        mag = np.abs(np.fft.rfft(seg * hann))
        power = weight * mag**2 / norm
        energies = np.array([power[(b * bins) // 32 : ((b + 1) * bins) // 32].sum() for b in range(32)])
        loudest = energies.max()
        for b in range(32):
            ratio = energies[b] / loudest if loudest > 0 else 0.0
            out[i, b] = math.log(max(ratio, 1e-6))
        out[i, 32] = math.sqrt(np.mean(seg**2))
        signs = seg >= 0
        out[i, 33] = np.sum(signs[1:] != signs[:-1]) / (win - 1)
        flux = 0.0 if previous is None else math.sqrt(np.sum(weight * np.maximum(mag - previous, 0.0) ** 2) / norm)
        centroid = (np.sum(freqs * mag) / np.sum(mag)) / (sample_rate / 2) if mag.sum() > 0 else 0.0
        out[i, 34] = flux + centroid
        previous = mag
    return out


# ----------------------------------------------------------------- contract and registration


def test_contract_with_a_small_config(spec):  # the default config: tests/test_modality_contracts.py
    check_modality(spec, config=AudioConfig(encoder_dim=24, sample_rate=16000), hidden_dim=48, num_layers=3)


def test_config_defaults_are_the_papers():
    config = AudioConfig()
    assert (config.kind, config.dropout, config.guidance_scale) == ("audio", 0.1, 1.5)
    assert config.sample_rate is None and config.encoder_dim is None
    with pytest.raises(ValueError, match="sample_rate"):
        AudioConfig(sample_rate=1000)
    with pytest.raises(ValueError, match="dropout"):
        AudioConfig(dropout=1.5)
    with pytest.raises(ValueError, match="extra"):
        AudioConfig(window_ms=50)


# ------------------------------------------------------------------------ frame geometry


@pytest.mark.parametrize(
    ("sample_rate", "hop", "window"),
    [(8000, 267, 400), (11025, 368, 551), (16000, 533, 800), (22050, 735, 1102), (44100, 1470, 2205), (48000, 1600, 2400)],
)
def test_hop_and_window(sample_rate, hop, window):
    geometry = frame_geometry(sample_rate, FPS)
    assert (geometry.hop, geometry.window, geometry.num_bins) == (hop, window, window // 2 + 1)
    assert geometry.lookahead == window - hop
    edges = np.asarray(geometry.band_edges)
    assert edges[0] == 0 and edges[-1] == geometry.num_bins and len(edges) == 33
    assert np.all(np.diff(edges) >= np.floor(geometry.num_bins / 32))  # 32 non-empty, equal-width bands
    assert geometry.band_edges_hz()[-1] == pytest.approx(geometry.num_bins * sample_rate / window)


def test_window_is_at_least_the_hop():
    geometry = frame_geometry(22050, fps=10.0)  # hop 2205 > round(0.05 * 22050)
    assert geometry.hop == geometry.window == 2205


def test_frame_count_and_zero_padded_last_windows():
    rate, hop, window = 22050, 735, 1102
    x = tone(440.0, 1.0, rate)  # 22050 samples = exactly 30 hops
    assert num_frames(x.shape[0], rate) == 30 == extract_features(x, rate).shape[0]
    longer = tone(440.0, 2.0, rate)
    assert extract_features(longer[: 30 * hop + 1], rate).shape[0] == 31  # one more sample starts one more frame
    assert extract_features(x[:100], rate).shape[0] == 1  # shorter than a window: one zero-padded frame
    assert complete_frames(x.shape[0], rate) == (x.shape[0] - window) // hop + 1 == 29

    features = extract_features(x, rate)
    padded = extract_features(np.concatenate([x, np.zeros(2 * window)]), rate)
    np.testing.assert_array_equal(features, padded[:30])  # past the end the window reads zeros
    # the last frame's window holds 735 of 1102 samples of audio: RMS of the zero-padded window
    last = x[29 * hop :] / np.abs(x).max()
    assert features[29, 32] == pytest.approx(math.sqrt(np.sum(last**2) / window), rel=1e-6)


def test_16khz_frames_drift_as_the_papers_rounded_hop_says():
    # s / f = 533.33 is rounded to 533: 2 s of audio start 61 hops, not 60
    assert frame_geometry(16000).hop == 533 and num_frames(32000, 16000) == 61


# ---------------------------------------------------------------- analytic signals


@pytest.mark.parametrize("sample_rate", [16000, 22050, 44100])
def test_pure_tone(sample_rate):
    geometry = frame_geometry(sample_rate)
    edges_hz = geometry.band_edges_hz()
    band = 5
    frequency = float(edges_hz[band] + edges_hz[band + 1]) / 2  # mid-band, away from the edges
    d = analyze(tone(frequency, 2.0, sample_rate, amplitude=0.3), sample_rate)
    steady = slice(1, complete_frames(int(2.0 * sample_rate), sample_rate))  # frame 0 has no flux reference
    assert np.all(d.bands[steady].argmax(axis=1) == band)
    assert np.all(d.bands[steady, band] == 0.0)  # normalized by the frame's loudest band
    assert np.all(d.bands >= BAND_FLOOR) and np.all(d.bands <= 0.0)
    # peak-normalized to 1; a 50 ms window holds a non-integer number of periods, hence the 0.5 % tolerance
    np.testing.assert_allclose(d.rms[steady], 1 / math.sqrt(2), rtol=5e-3)
    np.testing.assert_allclose(d.zcr[steady], 2 * frequency / sample_rate, rtol=0.02)
    np.testing.assert_allclose(d.centroid[steady], frequency / (sample_rate / 2), rtol=5e-3)
    assert np.all(d.flux[steady] < 1e-3) and d.flux[0] == 0.0  # steady sound: no new energy
    features = d.features()
    np.testing.assert_allclose(features[:, 34], d.flux + d.centroid, rtol=1e-6)


def test_same_tone_across_sample_rates(tmp_path, spec):
    frequency = 1000.0
    native = {}
    for rate in (44100, 22050, 16000):
        d = analyze(tone(frequency, 1.0, rate), rate)
        steady = slice(1, complete_frames(rate, rate))
        native[rate] = d
        # the same physical quantities at every rate
        np.testing.assert_allclose(d.rms[steady], 1 / math.sqrt(2), rtol=5e-3)
        np.testing.assert_allclose(d.zcr[steady] * rate / 2, frequency, rtol=0.02)
        np.testing.assert_allclose(d.centroid[steady] * rate / 2, frequency, rtol=5e-3)
        edges_hz = d.geometry.band_edges_hz()
        peak_band = d.bands[steady].argmax(axis=1)
        assert np.all((edges_hz[peak_band] <= frequency) & (frequency < edges_hz[peak_band + 1]))
    assert native[44100].num_frames == native[22050].num_frames == 30

    # resampled to one analysis rate, all 35 channels agree
    config = AudioConfig(sample_rate=22050)
    values = {}
    for rate in (44100, 22050, 16000):
        path = tmp_path / f"tone_{rate}.wav"
        sf.write(path, tone(frequency, 2.0, rate, amplitude=0.5), rate, subtype="PCM_16")
        condition = spec.preprocess(path, config, horizon=HORIZON, fps=FPS)
        assert bool(condition.mask.all())
        values[rate] = condition.value[0, 2:-2].numpy()
    for rate in (44100, 16000):
        np.testing.assert_allclose(values[rate], values[22050], atol=5e-3)


def test_click_track_peaks_every_15_frames():
    rate = 22050
    d = analyze(click_track(rate), rate)
    assert d.num_frames == 240
    for beat in range(1, 16):
        around = slice(15 * beat - 7, 15 * beat + 8)
        assert 15 * beat - 7 + int(np.argmax(d.rms[around])) == 15 * beat
        assert 15 * beat - 7 + int(np.argmax(d.flux[around])) == 15 * beat
        # the window of the frame before a click already reaches 367 samples into it (the look-ahead)
        assert d.flux[15 * beat - 1] > 0.5 * d.flux[15 * beat]
        silent = slice(15 * beat + 2, 15 * beat + 14)  # windows entirely in the 450 ms of silence
        assert np.all(d.rms[silent] == 0) and np.all(d.flux[silent] == 0) and np.all(d.zcr[silent] == 0)
        assert np.all(d.bands[silent] == np.float64(BAND_FLOOR)) and np.all(d.centroid[silent] == 0)
    # flux from digital silence into the click equals the frame's Hann-weighted RMS
    geometry = d.geometry
    frame = click_track(rate)[15 * 735 - 735 : 15 * 735 - 735 + geometry.window] / np.abs(click_track(rate)).max()
    hann = get_window("hann", geometry.window)
    assert d.flux[14] == pytest.approx(math.sqrt(np.sum((frame * hann) ** 2) / np.sum(hann**2)), rel=1e-6)


def test_silence_is_finite_and_documented(tmp_path, spec):
    d = analyze(np.zeros(22050), 22050)
    assert np.all(d.bands == BAND_FLOOR)
    for channel in (d.rms, d.zcr, d.flux, d.centroid):
        assert np.all(channel == 0.0)
    path = tmp_path / "silence.wav"
    sf.write(path, np.zeros(3 * 44100), 44100, subtype="PCM_16")
    condition = spec.preprocess(path, spec.default_config(), horizon=HORIZON, fps=FPS)
    assert bool(torch.isfinite(condition.value).all()) and bool(condition.mask.all())  # silence is valid audio


def test_stereo_is_the_mono_average(tmp_path, spec):
    rate = 22050
    left = tone(440.0, 2.0, rate, 0.8)
    right = np.random.default_rng(0).uniform(-0.3, 0.3, left.shape[0])
    stereo = np.stack([left, right], axis=1)  # [N,2]
    mono = (left + right) / 2
    np.testing.assert_allclose(extract_features(stereo, rate), extract_features(mono, rate), atol=1e-6)
    path = tmp_path / "stereo.wav"
    sf.write(path, stereo.astype(np.float32), rate, subtype="FLOAT")
    condition = spec.preprocess(path, spec.default_config(), horizon=HORIZON, fps=FPS)
    np.testing.assert_allclose(condition.value[0].numpy(), extract_features(mono, rate)[:HORIZON], atol=1e-5)
    flac = tmp_path / "stereo.flac"  # lossless, 16-bit
    sf.write(flac, stereo, rate, subtype="PCM_16")
    assert sf.info(flac).format == "FLAC" and sf.info(flac).channels == 2
    from_flac = spec.preprocess(flac, spec.default_config(), horizon=HORIZON, fps=FPS)
    np.testing.assert_allclose(from_flac.value.numpy(), condition.value.numpy(), atol=1e-3)


# ----------------------------------------------------------------------- real music


@pytest.mark.parametrize("clip", ["brahms_hungarian_dance_5", "speech_librispeech"])
def test_real_audio_matches_the_reference(audio_dir, clip):
    signal, rate = sf.read(audio_dir / f"{clip}.ogg", dtype="float64")
    signal = signal[: 6 * rate]
    np.testing.assert_allclose(extract_features(signal, rate), reference_features(signal, rate), atol=2e-5, rtol=1e-5)


def test_real_music_files(audio_dir):
    for clip in MUSIC:
        signal, rate = read_audio(audio_dir / f"{clip}.ogg")
        assert rate == 22050
        features = file_features(audio_dir / f"{clip}.ogg")
        assert features.shape == (math.ceil(signal.shape[0] / 735), FEATURE_DIM) and features.dtype == np.float32
        assert np.isfinite(features).all()
        bands, rms, zcr, last = features[:, :32], features[:, 32], features[:, 33], features[:, 34]
        # the loudest band is 0, except where the Hann-windowed frame is all zeros (trumpet: the last frame's
        # window holds one sample, at the window's zero) and every band sits at the floor
        silent_window = np.all(bands == np.float32(BAND_FLOOR), axis=1)
        assert np.all((bands.max(axis=1) == 0.0) | silent_window) and silent_window.sum() <= 1
        assert bands.min() >= np.float32(BAND_FLOOR)
        assert 0 <= rms.min() and rms.max() <= 1 and 0 <= zcr.min() and zcr.max() <= 1
        assert 0 <= last.min() and last.max() <= 2
        assert rms.std() > 0.01 and last.std() > 0.01  # real music varies over time
    # speech has pauses; a dance track does not
    speech = file_features(audio_dir / "speech_librispeech.ogg")[:, 32]
    dance = file_features(audio_dir / "vibe_ace.ogg")[:, 32]
    assert np.mean(speech < 0.1 * speech.max()) > 3 * np.mean(dance < 0.1 * dance.max())


def test_windows_are_rows_of_the_whole_signal(audio_dir):
    signal, rate = read_audio(audio_dir / "trumpet_loop_90bpm.ogg")
    whole = extract_features(signal, rate)
    for start, count in ((0, 60), (1, 60), (37, 60), (whole.shape[0] - 10, 60), (whole.shape[0], 5)):
        window = extract_features(signal, rate, start, count)
        assert window.shape[0] == min(count, whole.shape[0] - start)
        np.testing.assert_allclose(window, whole[start : start + count], atol=1e-6)


def test_streaming_is_causal_up_to_the_documented_lookahead(audio_dir):
    signal, rate = read_audio(audio_dir / "vibe_ace.ogg")
    signal = signal[: 10 * rate]
    geometry = frame_geometry(rate)
    peak = float(np.abs(signal).max())  # streaming fixes the peak instead of looking ahead for it
    whole = analyze(signal, rate, peak=peak).features()
    frame = 150
    heard = frame * geometry.hop + geometry.window  # exactly what frame 150 reads
    assert complete_frames(heard, rate) == frame + 1
    partial = analyze(signal[:heard], rate, start_frame=frame - 59, num_frames=60, peak=peak).features()
    np.testing.assert_allclose(partial, whole[frame - 59 : frame + 1], atol=1e-6)
    # ending at the end of frame 150's hop leaves its last w - h = 367 samples unheard: it differs
    early = analyze(signal[: (frame + 1) * geometry.hop], rate, start_frame=frame, num_frames=1, peak=peak).features()
    assert not np.allclose(early[0], whole[frame], atol=1e-3)


def test_extraction_speed(audio_dir):
    """Real time with a wide margin (measured ≈ 600x on the 2-core dev host; the bar is 20x)."""
    import time

    signal, rate = read_audio(audio_dir / "vibe_ace.ogg")
    best = math.inf
    for _ in range(3):
        start = time.perf_counter()
        extract_features(signal, rate)
        best = min(best, time.perf_counter() - start)
    assert signal.shape[0] / rate / best > 20


# ------------------------------------------------------------------ preprocess inputs


def test_preprocess_file_windows_tile_the_song(audio_dir, spec):
    config = spec.default_config()
    path = audio_dir / "brahms_hungarian_dance_5.ogg"
    whole = file_features(path)
    first = spec.preprocess(str(path), config, horizon=HORIZON, fps=FPS)
    assert first.value.shape == (1, HORIZON, 35) and first.value.dtype == torch.float32
    np.testing.assert_array_equal(first.value[0].numpy(), whole[:HORIZON])
    for offset in (2.0, 10.5, 33.3):
        window = spec.preprocess((path, offset), config, horizon=HORIZON, fps=FPS)
        start = round(offset * FPS)
        np.testing.assert_array_equal(window.value[0].numpy(), whole[start : start + HORIZON])
        assert bool(window.mask.all())
    # the last window runs past the end of the song: zero-padded with mask False
    tail = spec.preprocess((path, 45.0), config, horizon=HORIZON, fps=FPS)
    frames_left = whole.shape[0] - 45 * 30
    assert 0 < frames_left < HORIZON
    assert tail.mask[0, :frames_left].all() and not tail.mask[0, frames_left:].any()
    assert torch.count_nonzero(tail.value[0, frames_left:]) == 0


def test_preprocess_precomputed_features(tmp_path, spec, audio_dir):
    config = spec.default_config()
    features = file_features(audio_dir / "trumpet_loop_90bpm.ogg")[:40]  # 40 frames < horizon
    for raw in (features, torch.from_numpy(features.copy()), features.astype(np.float64)):
        condition = spec.preprocess(raw, config, horizon=HORIZON, fps=FPS)
        np.testing.assert_array_equal(condition.value[0, :40].numpy(), features)
        assert condition.mask[0, :40].all() and not condition.mask[0, 40:].any()
    path = tmp_path / "clip.npy"
    np.save(path, features)
    np.testing.assert_array_equal(spec.preprocess(path, config, horizon=30, fps=FPS).value[0].numpy(), features[:30])
    shifted = spec.preprocess((path, 0.5), config, horizon=HORIZON, fps=FPS)
    np.testing.assert_array_equal(shifted.value[0, :25].numpy(), features[15:])


def test_bad_inputs_give_clear_errors(tmp_path, spec):
    config = spec.default_config()

    def preprocess(raw):
        return spec.preprocess(raw, config, horizon=HORIZON, fps=FPS)

    with pytest.raises(ConditionError, match=r"shape \(T, 35\).*got shape \(10, 34\)"):
        preprocess(np.zeros((10, 34)))
    with pytest.raises(ConditionError, match=r"got shape \(35,\)"):
        preprocess(np.zeros(35))
    bad = np.zeros((10, 35), dtype=np.float32)
    bad[4, 33] = np.nan
    with pytest.raises(ConditionError, match=r"frame 4, column 33 \(zcr\)"):
        preprocess(bad)
    with pytest.raises(ConditionError, match="unsupported input int"):
        preprocess(42)
    with pytest.raises(ConditionError, match="fps must be finite and > 0"):
        spec.preprocess(np.zeros((10, 35)), config, horizon=HORIZON, fps=0.0)
    with pytest.raises(ConditionError, match="offset must be finite and >= 0"):
        preprocess(("song.wav", -1.0))
    with pytest.raises(ConditionError, match="offset must be a number of seconds"):
        preprocess(("song.wav", "1.0"))
    with pytest.raises(ConditionError, match=r"\(path, offset_seconds\)"):
        preprocess(("a.wav", 1.0, 2.0))
    with pytest.raises(ConditionError, match="no such file"):
        preprocess(tmp_path / "missing.wav")
    with pytest.raises(ConditionError, match="no such file"):
        preprocess(tmp_path / "missing.npy")
    short = tmp_path / "short.wav"
    sf.write(short, tone(440.0, 1.0, 22050), 22050)
    with pytest.raises(ConditionError, match=r"offset 5 s \(frame 150\) is at or past the end.*30 frames"):
        preprocess((short, 5.0))
    pickled = tmp_path / "features.npy"
    np.save(pickled, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(ConditionError, match="cannot read as a .npy"):
        preprocess(pickled)  # never unpickled

    with pytest.raises(ConditionError, match=r"shape \(samples,\) or \(samples, channels\)"):
        extract_features(np.zeros((2, 2, 100)), 22050)
    with pytest.raises(ConditionError, match="channels-first array"):
        extract_features(np.zeros((2, 44100)), 22050)
    with pytest.raises(ConditionError, match="no samples"):
        extract_features(np.zeros(0), 22050)
    with pytest.raises(ConditionError, match=r"mic: non-finite value nan at sample 7"):
        extract_features(np.where(np.arange(100) == 7, np.nan, 0.0), 22050, name="mic")
    with pytest.raises(ConditionError, match="below the supported minimum of 4000 Hz"):
        extract_features(np.zeros(100), 2000)
    with pytest.raises(ConditionError, match="positive integer in Hz"):
        extract_features(np.zeros(100), 22050.5)
    with pytest.raises(ConditionError, match="start_frame 31 is past the end of the audio \\(30 frames\\)"):
        extract_features(np.zeros(22050), 22050, start_frame=31)
    with pytest.raises(ConditionError, match="peak must be finite and > 0"):
        extract_features(np.zeros(100), 22050, peak=0.0)
    with pytest.raises(ConditionError, match="dtype complex128"):
        extract_features(np.zeros(100, dtype=complex), 22050)


def test_bad_audio_files(tmp_path, spec):
    config = spec.default_config()

    def preprocess(path):
        return spec.preprocess(path, config, horizon=HORIZON, fps=FPS)

    empty = tmp_path / "empty.wav"
    sf.write(empty, np.zeros(0), 22050, subtype="PCM_16")
    with pytest.raises(ConditionError, match=rf"{empty}: the file contains no samples"):
        preprocess(empty)

    nan_wav = tmp_path / "nan.wav"
    samples = tone(440.0, 1.0, 22050).astype(np.float32)
    samples[1234] = np.nan
    sf.write(nan_wav, samples, 22050, subtype="FLOAT")
    with pytest.raises(ConditionError, match=rf"{nan_wav}: non-finite sample nan at sample 1234 \(0.056 s\)"):
        preprocess(nan_wav)

    garbage = tmp_path / "garbage.wav"
    garbage.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(ConditionError, match=rf"{garbage}: cannot decode as audio"):
        preprocess(garbage)
    text = tmp_path / "notes.ogg"
    text.write_text("not audio at all\n")
    with pytest.raises(ConditionError, match="cannot decode as audio"):
        preprocess(text)
    with pytest.raises(ConditionError, match="not a regular file"):
        read_audio(tmp_path)


def test_8bit_wav_decodes_like_16bit(tmp_path):
    import wave

    rate = 22050
    signal = tone(660.0, 1.0, rate, amplitude=0.9)
    paths = {}
    for subtype in ("PCM_U8", "PCM_16"):
        paths[subtype] = tmp_path / f"tone_{subtype}.wav"
        sf.write(paths[subtype], signal, rate, subtype=subtype)
    assert sf.info(paths["PCM_U8"]).subtype == "PCM_U8"
    # 8-bit WAV stores unsigned bytes centred on 128: decode it with the standard library
    with wave.open(str(paths["PCM_U8"])) as handle:
        assert handle.getsampwidth() == 1
        unsigned = np.frombuffer(handle.readframes(handle.getnframes()), dtype=np.uint8)
    expected = (unsigned.astype(np.float64) - 128) / 128
    decoded, decoded_rate = read_audio(paths["PCM_U8"])
    assert decoded_rate == rate
    np.testing.assert_array_equal(decoded, expected.astype(np.float32))
    np.testing.assert_allclose(file_features(paths["PCM_U8"]), extract_features(expected, rate), atol=1e-5)
    # and it describes the same tone as 16-bit audio does (8-bit noise lifts the quiet bands and the centroid)
    eight, sixteen = file_features(paths["PCM_U8"]), file_features(paths["PCM_16"])
    steady = slice(1, 28)
    np.testing.assert_allclose(eight[steady, 32:34], sixteen[steady, 32:34], atol=0.01)  # rms, zcr
    np.testing.assert_array_equal(eight[steady, :32].argmax(axis=1), sixteen[steady, :32].argmax(axis=1))


def test_rewritten_file_is_not_served_from_the_cache(tmp_path, spec):
    path = tmp_path / "changing.wav"
    sf.write(path, tone(300.0, 1.0, 22050), 22050, subtype="PCM_16")
    before = file_features(path)
    os.utime(path, ns=(1, 1))
    sf.write(path, tone(3000.0, 1.0, 22050), 22050, subtype="PCM_16")
    after = file_features(path)
    assert not np.allclose(before[:, 33], after[:, 33])
    assert not after.flags.writeable  # cached arrays are shared: read-only


# ------------------------------------------------------------------------- the model


def test_encoder_ignores_masked_frames(spec):
    config = spec.default_config()
    module = spec.build_module(config, hidden_dim=32, num_layers=2)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=torch.Generator().manual_seed(3)))
    value = torch.randn(2, HORIZON, 35, generator=torch.Generator().manual_seed(4))
    mask = torch.ones(2, HORIZON, dtype=torch.bool)
    mask[1, 40:] = False
    poisoned = value.clone()
    poisoned[1, 40:] = float("nan")
    clean = module(Condition(value, mask))
    dirty = module(Condition(poisoned, mask))
    assert torch.isfinite(dirty.params).all()
    assert torch.equal(clean.params, dirty.params) and torch.equal(dirty.mask, mask)
    with pytest.raises(ConditionError, match=r"expected Condition.value \[B,H,35\]"):
        module.encoder(Condition(torch.zeros(2, HORIZON, 34), mask))


def test_tiny_model_trains_one_step_generates_and_round_trips(audio_registry, audio_dir, tmp_path):
    """A real-ish batch: real audio windows from two songs, unit-variance (normalized-like) motion features."""
    torch.manual_seed(0)
    spec = get_modality("audio")
    config = spec.default_config()
    model = OMGDenoiser("tiny", resolve_modalities(["audio"]))
    horizon, history_len, feature_dim = model.config.horizon, model.config.history_len, model.config.feature_dim
    audio = spec.collate(
        [
            spec.preprocess((audio_dir / "vibe_ace.ogg", 12.5), config, horizon=horizon, fps=FPS),
            spec.preprocess(audio_dir / "brahms_hungarian_dance_5.ogg", config, horizon=horizon, fps=FPS),
        ]
    )
    generator = torch.Generator().manual_seed(0)
    x0 = torch.randn(2, horizon, feature_dim, generator=generator)
    history = Condition(torch.randn(2, history_len, feature_dim, generator=generator), torch.ones(2, dtype=torch.bool))
    conditions = {HISTORY_KEY: history, "audio": audio}
    schedule = CosineSchedule()
    t = schedule.sample_timesteps(2, generator)
    x_t = schedule.add_noise(x0, torch.randn(x0.shape, generator=generator), t)

    adapter = model.modality_modules["audio"].adapter
    assert torch.count_nonzero(adapter.fc2.weight) == 0  # zero-init: audio has no effect yet
    optimizer = torch.optim.AdamW(model.optimizer_groups(weight_decay=0.01), lr=1e-3)
    loss = x0_mse(model(x_t, t, conditions), x0)
    assert torch.isfinite(loss)
    loss.backward()
    optimizer.step()
    assert torch.count_nonzero(adapter.fc2.weight) > 0

    model.eval()
    null = {HISTORY_KEY: history, **model.null_conditions(2)}
    with torch.no_grad():
        assert not torch.allclose(model(x_t, t, conditions), model(x_t, t, null))  # audio now conditions the output
    sample = ddim_sample(
        model,
        (2, horizon, feature_dim),
        DDIMScheduler(schedule),
        guidance=Guidance.per_modality({"audio": config.guidance_scale}),
        conditions=conditions,
        num_inference_steps=5,
        generator=torch.Generator().manual_seed(1),
    )
    assert sample.shape == (2, 60, 125) and torch.isfinite(sample).all()

    checkpoint = save_pretrained(model, tmp_path / "run")
    assert (checkpoint / "modalities" / "audio.safetensors").is_file()
    loaded, _, stored = load_pretrained(checkpoint)
    assert stored.modalities == [config]
    with torch.no_grad():
        assert torch.equal(model(x_t, t, conditions), loaded(x_t, t, conditions))
