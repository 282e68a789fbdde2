"""Paired music for g1-moves, a *proxy*: dance motion time-warped so that its beats land on real music's beats.

g1-moves has no music. To train and evaluate the audio branch anyway, each
dance clip gets a *retimed copy* that dances to a real recording: the copy
replays the clip's own mocap at a smoothly varying speed (within
``[1/MAX_RATE, MAX_RATE]``) so that the clip's kinematic beats fall on the
music's beats. The music is played straight (its tempo stays the recording's,
as at inference); the original clip stays in the dataset unchanged, without
audio. The recipe, per clip:

1. **Motion beats**: local minima of the mean body speed (Bailando's
   definition, :func:`omg_modalities.audio.metrics.motion_beats`) of the clip
   at 30 FPS.
2. **Music**: one recording looped from a seeded start offset; its beats come
   from the same tracker the BeatAlign metric uses
   (:func:`~omg_modalities.audio.metrics.music_beats`).
3. **Alignment**: a dynamic programme pairs music beats with motion beats,
   monotonically, maximizing the music beats that get a motion beat minus a
   penalty for every music beat skipped between two pairs and for speed
   change, with the playback speed between consecutive pairs kept inside
   ``[1/MAX_RATE, MAX_RATE]``. The warp ``ψ`` (music time -> motion time) is a
   monotone cubic (PCHIP) through the pairs, so the retimed motion's velocity
   stays continuous, extended at speed 1 beyond the first and last pair.
4. **Copy**: ``q'(t) = q(ψ(t))`` at 60 FPS (joints and root position linear,
   root rotation slerp) and the music's 35-D features, the audio plugin's own
   extractor, one row per frame at 30 FPS: what ``omg generate --audio``
   computes from the file.

Which music a clip gets is fixed by its split: the dataset's train clips get
``TRAIN_MUSIC``, its val clips ``HELDOUT_MUSIC``, which no training clip hears.
A copy shares its clip's split (the sidecar's ``group``). Karate and the other
non-dance clips get no copy.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MAX_RATE = 1.25  # playback rate bounds [1/1.25, 1.25]: within ±4 semitones
MISS_COST = 0.5  # a music beat whose motion time is not on a motion beat costs this (a hit gains 1 - it)
TEMPO_PENALTY = 0.5  # per unit |log speed| between two music beats
BEAT_SIGMA_S = 0.05  # width of the motion-beat indicator the alignment maximizes
TRAIN_MUSIC = ("brahms_hungarian_dance_5.ogg", "trumpet_loop_90bpm.ogg")
HELDOUT_MUSIC = ("vibe_ace.ogg",)
FPS = 30.0


def _seeded(name: str, salt: str) -> float:
    """A deterministic number in [0, 1) from a clip name."""
    digest = hashlib.sha256(f"{salt}:{name}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2.0**64


def looped(signal: np.ndarray, start: int, length: int) -> np.ndarray:
    """``length`` samples of ``signal`` played from ``start`` and looped."""
    index = (start + np.arange(length)) % signal.shape[0]
    return signal[index]


def align_to_music(
    motion_beats_s: np.ndarray,
    music_beats_s: np.ndarray,
    duration: float,
    *,
    max_rate: float = MAX_RATE,
    grid_fps: float = 60.0,
    edge_s: float = 1.0,
    music_span: tuple[float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """A motion time for each music beat of a chain covering the whole clip: ``(music times, motion times)``.

    Dynamic programme over music beats j and motion time s (a ``grid_fps`` grid):
    ``score_j(s) = g(s) − MISS_COST + max_s' [score_{j−1}(s') − TEMPO_PENALTY·|log speed|]`` with the
    speed ``(s − s') / (b_j − b_{j−1})`` inside ``[1/max_rate, max_rate]`` and ``g`` the motion-beat
    indicator (a Gaussian of σ = BEAT_SIGMA_S around each motion beat). The chain starts within
    ``edge_s`` of the clip's start and ends within ``edge_s`` of its end; with ``music_span`` (start,
    end) its first and last music beats also lie within ``5 edge_s`` of those times.
    """
    frames = int(np.floor(duration * grid_fps)) + 1
    grid = np.arange(frames) / grid_fps
    if motion_beats_s.size:
        nearest = np.abs(grid[:, None] - motion_beats_s[None, :]).min(axis=1)
        indicator = np.exp(-(nearest**2) / (2.0 * BEAT_SIGMA_S**2))
    else:
        indicator = np.zeros(frames)
    gain = indicator - MISS_COST
    edge = int(round(edge_s * grid_fps))
    count = music_beats_s.size
    score = np.full((count, frames), -np.inf)
    back = np.full((count, frames), -1, dtype=np.int64)
    starts = np.ones(count, dtype=bool)
    finals = np.ones(count, dtype=bool)
    if music_span is not None:
        starts = music_beats_s - music_span[0] <= 5.0 * edge_s
        finals = music_span[1] - music_beats_s <= 5.0 * edge_s
    score[starts, : edge + 1] = gain[: edge + 1]  # a chain starts near the clip's start

    for j in range(1, count):
        interval = music_beats_s[j] - music_beats_s[j - 1]
        lo = int(np.ceil(interval / max_rate * grid_fps))
        hi = int(np.floor(interval * max_rate * grid_fps))
        for step in range(max(lo, 1), hi + 1):
            speed = step / (interval * grid_fps)
            candidate = score[j - 1, :-step] - TEMPO_PENALTY * abs(math.log(speed)) + gain[step:]
            target = score[j, step:]
            better = candidate > target
            target[better] = candidate[better]
            back[j, step:][better] = np.flatnonzero(better)
    ends = np.where(finals[:, None], score[:, frames - 1 - edge :], -np.inf)
    if not np.isfinite(ends).any():
        raise RuntimeError("no beat chain covers the clip within the speed bounds")
    j, offset = np.unravel_index(int(np.argmax(ends)), ends.shape)
    s = int(offset) + frames - 1 - edge
    chain = [(int(j), s)]
    while chain[-1][0] > 0 and back[chain[-1]] >= 0:
        j, s = chain[-1]
        chain.append((j - 1, int(back[j, s])))
    chain.reverse()
    beats = np.array([music_beats_s[j] for j, _ in chain])
    times = np.array([grid[s] for _, s in chain])
    return beats, times


def _unused_warp_knots(music_t: np.ndarray, motion_t: np.ndarray, motion_duration: float) -> tuple[np.ndarray, np.ndarray]:
    """Knots (music time, motion time) of ψ, extended at speed 1 to cover the motion [0, motion_duration]."""
    start = music_t[0] - motion_t[0]
    end = music_t[-1] + (motion_duration - motion_t[-1])
    return np.concatenate([[start], music_t, [end]]), np.concatenate([[0.0], motion_t, [motion_duration]])


def sample_qpos(qpos: np.ndarray, fps: float, times: np.ndarray) -> np.ndarray:
    """wxyz qpos ``(T, 36)`` at ``fps`` sampled at arbitrary ``times`` (s): linear, root rotation by slerp."""
    import torch

    from omg_core.motion.rotations import quat_slerp

    position = np.clip(np.asarray(times) * fps, 0.0, qpos.shape[0] - 1)
    lower = np.minimum(np.floor(position).astype(np.int64), qpos.shape[0] - 1)
    upper = np.minimum(lower + 1, qpos.shape[0] - 1)
    frac = position - lower
    a, b = qpos[lower], qpos[upper]
    out = a + frac[:, None] * (b - a)
    out[:, 3:7] = quat_slerp(torch.from_numpy(a[:, 3:7]), torch.from_numpy(b[:, 3:7]), torch.from_numpy(frac)).numpy()
    return out


@dataclass(frozen=True)
class RetimedClip:
    """A clip's copy that dances to ``music``: its qpos at 60 FPS, the music and its features."""

    music: str
    start_s: float  # where in the recording (looped) the copy's music starts
    qpos60: np.ndarray  # (T60, 36) wxyz
    waveform: np.ndarray  # (samples,) float32: the music under the copy, played straight
    sample_rate: int
    features: np.ndarray  # (T30, 35) float32, row i = frame i at 30 FPS
    pairs: int
    music_beats: int
    speed_range: tuple[float, float]
    beat_align_copy: float  # BeatAlign of the copy's motion against its music (the proxy's pairing)
    beat_align_original: float  # ... of the original clip against the same music (no pairing: chance)


def retime_clip(
    clip: str,
    qpos60: np.ndarray,
    music_dir: Path,
    choices: tuple[str, ...],
    *,
    g1=None,  # noqa: ANN001 - omg_core.motion.g1.G1
    seed: str = "omg-audio-proxy",
) -> RetimedClip:
    """The retimed copy of one clip (``qpos60``: its wxyz motion at 60 FPS) dancing to one of ``choices``."""
    from scipy.interpolate import PchipInterpolator

    from omg_modalities.audio.metrics import BEAT_SIGMA_FRAMES, beat_align, motion_beats, music_beats
    from omg_core.motion.g1 import G1
    from omg_modalities.audio.features import extract_features
    from omg_modalities.audio.io import read_audio

    g1 = g1 if g1 is not None else G1.load()
    music = choices[int(_seeded(clip, seed + ":music") * len(choices))]
    source, rate = read_audio(music_dir / music)
    duration = (qpos60.shape[0] - 1) / 60.0
    lead = 8.0  # seconds of music before the offset, so the copy may start before its first beat
    start = int(_seeded(clip, seed + ":start") * source.shape[0])
    stream_start = (start - int(lead * rate)) % source.shape[0]
    stream = looped(source, stream_start, int(math.ceil((duration * MAX_RATE + 2 * lead) * rate)))
    # The copy's features are rows of the stream's, and its beats are tracked from features as the
    # audio metric tracks them, so the alignment uses exactly the beats the evaluation will see.
    stream_features = extract_features(stream, rate, fps=FPS, name=f"{music} (looped)")
    stream_beats = music_beats(stream_features, fps=FPS)
    beats_motion = motion_beats(g1.fk(qpos60[::2].astype(np.float64)), FPS)
    usable = stream_beats[stream_beats >= lead - 4.0]  # keep some lead-in music before the first beat
    # Pass 1 chooses the stretch of music; the tracker's tempo depends on the stretch it sees, so pass 2
    # re-tracks the beats of exactly the copy's feature rows and aligns the motion to those.
    music_t, motion_t = align_to_music(beats_motion, usable, duration)
    first = int(np.ceil(max(music_t[0] - motion_t[0], 0.0) * FPS))
    last = int(np.floor(min(music_t[-1] + duration - motion_t[-1], stream_features.shape[0] / FPS - 0.1) * FPS))
    features = stream_features[first : last + 1]
    beats = music_beats(features, fps=FPS)
    span = (last - first) / FPS
    music_t, motion_t = align_to_music(beats_motion, beats, duration, music_span=(0.0, span))
    # Beyond the first and last pair the motion runs at speed 1 (a little motion may be cut or held there).
    knots_music = np.concatenate([[music_t[0] - 2.0], music_t, [music_t[-1] + 2.0]])
    knots_motion = np.concatenate([[motion_t[0] - 2.0], motion_t, [motion_t[-1] + 2.0]])
    warp = PchipInterpolator(knots_music, knots_motion)
    times = np.arange(2 * (last - first) + 1) / 60.0  # copy time (= music time from row `first`) per 60 FPS frame
    motion_times = np.clip(warp(times), 0.0, duration)
    copy = sample_qpos(qpos60.astype(np.float64), 60.0, motion_times)
    waveform = stream[first * round(rate / FPS) : (last + 1) * round(rate / FPS)]
    speed = np.diff(motion_times) * 60.0
    sigma = BEAT_SIGMA_FRAMES / FPS
    copy_beats = motion_beats(g1.fk(copy[::2]), FPS)
    original = np.asarray(beats_motion)
    return RetimedClip(
        music=music,
        start_s=((stream_start + first * round(rate / FPS)) % source.shape[0]) / rate,
        qpos60=copy.astype(np.float32),
        waveform=waveform.astype(np.float32),
        sample_rate=rate,
        features=features.astype(np.float32),
        pairs=len(music_t),
        music_beats=int(beats.size),
        speed_range=(float(speed.min()), float(speed.max())),
        beat_align_copy=beat_align(beats, copy_beats, sigma),
        beat_align_original=beat_align(beats, original[original <= times[-1]], sigma),
    )
