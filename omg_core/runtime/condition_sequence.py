"""Condition sequences in the official OMG syntax: one condition per plan, written as one string.

::

    text[5]: walk forward | text[3]: turn around      # 5 plans of one prompt, then 3 of another
    wave both hands                                     # bare text: one plan
    audio: song.wav                                     # as many plans as the song lasts
    humanref: reference.npz                             # a human reference motion, 60 frames per plan
    text+audio[4]: dance+song.wav                       # modalities composed with '+', one value each

Chunks are separated by ``|``; a chunk is ``PREFIX: VALUE`` or a bare text.
``PREFIX`` is ``modality`` or ``modality[count]`` with modalities ``text``,
``audio``, ``humanref`` (also ``human``, ``human-reference``, ``human_reference``,
any case) joined by ``+``; a composed chunk splits its value on the first
``+`` signs, one part per modality (a text can still hold ``+`` in its last
part). ``count`` repeats the chunk; without one an audio chunk repeats until
the audio ends (``ceil(audio frames / audio_step_frames)`` plans), anything
else once. Repeats of an audio chunk advance its start by ``audio_step_frames``
(default: one plan), repeats of a human reference by one plan.

:func:`parse_condition_sequence` and :func:`load_condition_sequence` follow the
official ``parse_condition_sequence`` / ``load_pipeline_condition_sequence``
exactly, error messages included; :meth:`ConditionSequence.describe` is the
official ``describe_condition_sequence``. What a chunk *means* for our models
(:meth:`ConditionChunk.inputs`): ``text`` -> the ``text`` modality, ``audio``
-> the ``audio`` modality at the chunk's offset into the file,
``humanref`` -> the ``human_ref`` modality (22 joints, placed at the robot).
"""

from __future__ import annotations

import dataclasses
import errno
import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from omg_core.errors import ConfigError, OMGError
from omg_core.runtime.results import GeneratedMotion

__all__ = [
    "generate_timeline",
    "OFFICIAL_MODALITIES",
    "ConditionChunk",
    "ConditionSequence",
    "ConditionSequenceError",
    "ParsedChunk",
    "load_condition_sequence",
    "parse_condition_sequence",
]

# The official sequence's modality tokens -> the modality of ours that consumes the chunk's value.
OFFICIAL_MODALITIES: Mapping[str, str] = {"text": "text", "audio": "audio", "humanref": "human_ref"}
_HUMANREF_ALIASES = {"human", "human-reference", "humanref"}
_AUDIO_TYPES = {"audio", "feature"}
_PREFIX = re.compile(r"^(?P<modality>[A-Za-z][A-Za-z_+\-]*)(?:\[(?P<count>[0-9]+)\])?$")
_HUMAN_KEYS = ("human_motion", "human_joints", "joints", "poses")
MAX_CHUNKS = 100_000  # a bound on what one string may expand to (text[99999999]: ... is refused)


class ConditionSequenceError(ConfigError):
    """A condition sequence cannot be parsed or loaded (a ValueError, as in the official code)."""


class SequenceFileNotFoundError(FileNotFoundError, OMGError):
    """A file a condition sequence names does not exist (a FileNotFoundError, as in the official code)."""


class SequenceKeyError(KeyError, OMGError):
    """A human reference file lacks the arrays the official loader looks for."""


@dataclass(frozen=True)
class ParsedChunk:
    """One ``|``-separated chunk: its modalities, its raw value and its repeat count (None: not given)."""

    modalities: tuple[str, ...]
    value: str
    count: int | None

    def to_dict(self) -> dict[str, Any]:
        return {"modalities": list(self.modalities), "value": self.value, "count": self.count}


def _canonical_modality(part: str) -> str:
    modality = part.strip().lower().replace("_", "-")
    if modality in _HUMANREF_ALIASES:
        return "humanref"
    if modality not in OFFICIAL_MODALITIES:
        raise ConditionSequenceError(f"Unsupported condition sequence modality {modality!r}")
    return modality


def _parse_prefix(prefix: str) -> tuple[tuple[str, ...], int | None]:
    match = _PREFIX.fullmatch(prefix.strip())
    if match is None:
        raise ConditionSequenceError(f"Condition sequence prefix must be modality or modality[count], got {prefix!r}")
    raw = match.group("modality")
    modalities = tuple(_canonical_modality(part) for part in raw.split("+"))
    if len(set(modalities)) != len(modalities):
        raise ConditionSequenceError(f"Condition sequence modality contains duplicates: {raw!r}")
    count_text = match.group("count")
    count = None if count_text is None else int(count_text)
    if count is not None and count <= 0:
        raise ConditionSequenceError(f"Condition sequence repeat count must be positive, got {count}")
    if count is not None and count > MAX_CHUNKS:
        raise ConditionSequenceError(f"Condition sequence repeat count {count} is over the limit of {MAX_CHUNKS}")
    return modalities, count


def parse_condition_sequence(raw: str) -> list[ParsedChunk]:
    """The chunks of ``raw`` (official semantics: bare text = one text chunk with count 1)."""
    if not isinstance(raw, str):
        raise ConditionSequenceError(f"a condition sequence must be a string, got {type(raw).__name__}")
    items = [item.strip() for item in raw.split("|")]
    items = [item for item in items if item]
    if not items:
        raise ConditionSequenceError("--condition-sequence must contain at least one non-empty chunk")
    chunks: list[ParsedChunk] = []
    for item in items:
        if ":" in item:
            prefix, value = item.split(":", 1)
            modalities, count = _parse_prefix(prefix)
            value = value.strip()
        else:
            modalities, count, value = ("text",), 1, item
        if not value:
            raise ConditionSequenceError(f"Condition sequence chunk {item!r} has an empty value")
        chunks.append(ParsedChunk(modalities=modalities, value=value, count=count))
    return chunks


def _split_values(modalities: tuple[str, ...], value: str) -> dict[str, str]:
    if len(modalities) == 1:
        return {modalities[0]: value}
    parts = [part.strip() for part in value.split("+", len(modalities) - 1)]
    if len(parts) != len(modalities) or not all(parts):
        raise ConditionSequenceError(
            "Composed condition chunks must provide one '+'-separated value per modality: "
            f"{'+'.join(modalities)}: {value!r}"
        )
    return dict(zip(modalities, parts, strict=True))


# --------------------------------------------------------------------------- sources


def _not_found(shown: str) -> FileNotFoundError:
    return SequenceFileNotFoundError(errno.ENOENT, os.strerror(errno.ENOENT), shown)


@dataclass(frozen=True)
class AudioSource:
    """An audio chunk's file as the official loader describes it (``audio_type`` audio or feature)."""

    path: str  # as written (after ~ expansion)
    file: Path  # where it is read from
    audio_type: str
    feature_type: str
    fps: float
    audio_dim: int
    sample_rate: int
    samples: int
    num_frames: int  # feature frames of the loaded window (audio_type "feature")

    def feature_frames(self) -> int:
        hop = max(1, int(round(float(self.sample_rate) / float(int(round(self.fps))))))
        return max(1, int(math.ceil(self.samples / hop)))

    def describe(self) -> dict[str, Any]:
        if self.audio_type == "audio":
            return {
                "type": "realtime_wav",
                "path": self.path,
                "feature_type": self.feature_type,
                "fps": float(self.fps),
                "audio_dim": int(self.audio_dim),
                "sample_rate": int(self.sample_rate),
                "samples": int(self.samples),
                "duration_seconds": float(self.samples) / float(self.sample_rate),
                "realtime_timeline": True,
                "feature_extraction": "per_replan_current35",
            }
        available = self.feature_frames()
        padded = None if available >= self.num_frames else available
        return {
            "type": "wav",
            "path": self.path,
            "feature_type": self.feature_type,
            "fps": float(self.fps),
            "shape": [int(self.num_frames), int(self.audio_dim)],
            "valid_frames": int(min(available, self.num_frames)),
            "padded_from_frames": padded,
            "realtime_timeline": False,
        }


@dataclass(frozen=True)
class HumanSource:
    """A humanref chunk's reference: (T, D) joints; the official loader keeps one plan of it."""

    path: str
    file: Path
    motion: np.ndarray  # (T, D) float32, the whole file
    fps: float
    window: int  # frames the official loader keeps (one plan)

    @property
    def joints(self) -> np.ndarray:
        """(T, J, 3) joint positions."""
        return self.motion.reshape(self.motion.shape[0], -1, 3)

    def describe(self) -> dict[str, Any]:
        frames = int(self.motion.shape[0])
        return {
            "path": self.path,
            "fps": float(self.fps),
            "shape": [int(self.window), int(self.motion.shape[1])],
            "valid_frames": int(min(frames, self.window)),
            "padded_from_frames": None if frames >= self.window else frames,
        }


def _read_wav(file: Path, shown: str) -> tuple[int, np.ndarray]:
    from scipy.io import wavfile

    if not file.exists():
        raise _not_found(shown)
    sample_rate, waveform = wavfile.read(file, mmap=True)  # mmap: only the header is read here
    return int(sample_rate), waveform


def _audio_source(
    value: str,
    base: Path,
    *,
    use_audio: bool,
    audio_type: str,
    feature_type: str,
    fps: float,
    audio_dim: int,
    num_frames: int,
    count_given: bool,
    step: int,
) -> tuple[AudioSource, int | None]:
    shown = str(Path(value).expanduser())
    file = base / shown if not Path(shown).is_absolute() else Path(shown)
    repeat = None
    if not count_given:  # the official loader counts the wav's frames before any other check
        sample_rate, waveform = _read_wav(file, shown)
        if sample_rate <= 0:
            raise ConditionSequenceError(f"Audio sample rate must be positive, got {sample_rate} for {shown}")
        if waveform.shape[0] <= 0:
            raise ConditionSequenceError(f"Audio wav is empty: {shown}")
        frames = max(1, int(math.ceil(float(waveform.shape[0]) * float(fps) / float(sample_rate))))
        repeat = max(1, int(math.ceil(frames / step)))
    if not use_audio:
        raise ConditionSequenceError("audio condition sequence chunks require an audio-conditioned diffusion ONNX")
    if Path(shown).suffix.lower() != ".wav":
        raise ConditionSequenceError(f"audio condition chunks require a .wav path, got {shown}")
    if not file.exists():
        kind = "Realtime audio wav path" if audio_type == "audio" else "Audio condition path"
        raise SequenceFileNotFoundError(f"{kind} does not exist: {shown}")
    sample_rate, waveform = _read_wav(file, shown)
    if waveform.ndim not in (1, 2):
        raise ConditionSequenceError(f"Expected mono or stereo waveform, got shape {waveform.shape}")
    if waveform.shape[0] == 0:
        raise ConditionSequenceError("Raw audio waveform is empty")
    if audio_type == "feature" and int(audio_dim) != 35:
        raise ConditionSequenceError(f"Raw audio encoders currently produce 35-D features, got audio_dim={audio_dim}")
    if feature_type != "current35":
        raise ConditionSequenceError(f"Unsupported audio feature type: {feature_type!r}")
    source = AudioSource(
        path=shown,
        file=file,
        audio_type=audio_type,
        feature_type=feature_type,
        fps=float(fps),
        audio_dim=int(audio_dim),
        sample_rate=sample_rate,
        samples=int(waveform.shape[0]),
        num_frames=int(num_frames),
    )
    return source, repeat


def _human_source(
    value: str, base: Path, *, use_human: bool, human_dim: int, fps: float, window: int
) -> HumanSource:
    if not use_human:
        raise ConditionSequenceError(
            "humanref condition sequence chunks require a human-reference-conditioned diffusion ONNX"
        )
    shown = str(Path(value).expanduser())
    file = base / shown if not Path(shown).is_absolute() else Path(shown)
    if not file.exists():
        raise SequenceFileNotFoundError(f"Human reference motion file does not exist: {shown}")
    suffix = Path(shown).suffix
    if suffix == ".npy":
        motion = np.load(file, allow_pickle=False)
    elif suffix == ".npz":
        with np.load(file, allow_pickle=False) as archive:
            key = next((key for key in _HUMAN_KEYS if key in archive.files), None)
            if key is None:
                raise SequenceKeyError(f"No human_motion/human_joints/joints/poses key found in {shown}")
            motion = np.asarray(archive[key])
    else:
        raise ConditionSequenceError(f"Unsupported human reference motion extension: {suffix}")
    motion = np.asarray(motion, dtype=np.float32)
    if motion.ndim == 3:
        if motion.shape[-1] != 3:
            raise ConditionSequenceError(f"Expected human joints shape (T,J,3), got {motion.shape}")
        motion = motion.reshape(motion.shape[0], -1)
    if motion.ndim != 2 or motion.shape[-1] != int(human_dim):
        raise ConditionSequenceError(f"Expected human reference motion shape (T,{int(human_dim)}), got {motion.shape}")
    if not np.isfinite(motion).all():
        raise ConditionSequenceError("Human reference motion contains non-finite values")
    if motion.shape[0] <= 0:
        raise ConditionSequenceError("Human reference motion must contain at least one frame")
    return HumanSource(path=shown, file=file, motion=motion, fps=float(fps), window=int(window))


# --------------------------------------------------------------------------- loaded sequence


@dataclass(frozen=True)
class ConditionChunk:
    """The condition of one plan (official ``PipelineConditionChunk``)."""

    modality: str  # "text", "audio", "text+audio", ...
    text: str = ""
    audio: AudioSource | None = None
    human: HumanSource | None = None
    audio_start_frame: int = 0
    human_start_frame: int = 0
    audio_timeline_key: str | None = None

    @property
    def source_path(self) -> str | None:
        paths = [source.path for source in (self.audio, self.human) if source is not None]
        return "+".join(paths) if paths else None

    def describe(self) -> dict[str, Any]:
        payload: dict[str, Any] = {
            "modality": self.modality,
            "text": self.text,
            "source_path": self.source_path,
            "audio_source_path": None if self.audio is None else self.audio.path,
            "human_source_path": None if self.human is None else self.human.path,
            "audio_start_frame": int(self.audio_start_frame),
            "human_start_frame": int(self.human_start_frame),
            "audio_timeline_key": self.audio_timeline_key,
        }
        if self.audio is not None:
            payload["audio_features"] = self.audio.describe()
        if self.human is not None:
            payload["human_motion"] = self.human.describe()
        return payload

    def inputs(
        self, *, fps: float, audio_start_frame: int | None = None, human_start_frame: int | None = None
    ) -> dict[str, Any]:
        """``{modality: raw input}`` of our modalities for one plan starting at this chunk's offsets.

        audio_start_frame / human_start_frame override the chunk's (the realtime server
        places audio by the time elapsed since the chunk's audio first played).
        """
        out: dict[str, Any] = {}
        if self.text:
            out[OFFICIAL_MODALITIES["text"]] = self.text
        if self.audio is not None:
            start = self.audio_start_frame if audio_start_frame is None else audio_start_frame
            if start < self.audio.feature_frames():  # past its end the audio is silent: no audio condition
                out[OFFICIAL_MODALITIES["audio"]] = (str(self.audio.file), start / self.audio.fps)
        if self.human is not None:
            start = self.human_start_frame if human_start_frame is None else human_start_frame
            out[OFFICIAL_MODALITIES["humanref"]] = {
                "joints": self.human.joints,
                "fps": self.human.fps,
                "start_time": start / self.human.fps,
                "align_to_anchor": True,
            }
        return out


@dataclass
class ConditionSequence:
    """A loaded sequence: one :class:`ConditionChunk` per plan, ``frames_per_chunk`` frames each."""

    chunks: list[ConditionChunk]
    raw: str
    fps: float = 30.0
    frames_per_chunk: int = 60
    audio_step_frames: int = 60
    audio_type: str = "audio"
    parsed: list[ParsedChunk] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.chunks)

    def __getitem__(self, index: int) -> ConditionChunk:
        return self.chunks[index]

    def chunk(self, index: int) -> ConditionChunk:
        """The chunk of plan ``index``, holding the last chunk once the sequence is used up."""
        return self.chunks[min(max(int(index), 0), len(self.chunks) - 1)]

    def describe(self) -> dict[str, Any]:
        return {"chunks": [chunk.describe() for chunk in self.chunks], "length": len(self.chunks)}

    @property
    def modalities(self) -> list[str]:
        """Our modality names the sequence uses."""
        names: set[str] = set()
        for chunk in self.chunks:
            names.update(chunk.inputs(fps=self.fps))
        return sorted(names)

    def segments(self) -> list[tuple[float, float, dict[str, Any]]]:
        """``(start_s, end_s, {modality: raw})`` per chunk: chunk i runs from ``i`` plans in, one plan long."""
        seconds = self.frames_per_chunk / self.fps
        out = []
        for index, chunk in enumerate(self.chunks):
            inputs = chunk.inputs(fps=self.fps)
            if inputs:
                out.append((index * seconds, (index + 1) * seconds, inputs))
        return out

    @property
    def seconds(self) -> float:
        return len(self.chunks) * self.frames_per_chunk / self.fps


def load_condition_sequence(
    raw: str,
    *,
    use_audio: bool = True,
    use_human_motion: bool = True,
    audio_dim: int = 35,
    human_motion_dim: int = 66,
    target_fps: float = 30.0,
    audio_feature_type: str = "current35",
    num_frames_per_chunk: int = 60,
    audio_step_frames: int | None = None,
    audio_type: str = "audio",
    base_dir: str | os.PathLike[str] | None = None,
) -> ConditionSequence:
    """Parse ``raw`` and load its files (relative paths from ``base_dir``, default the working directory).

    use_audio / use_human_motion: whether the model takes audio / a human reference
    (chunks needing one it lacks are refused, with the official messages).
    """
    base = Path.cwd() if base_dir is None else Path(base_dir)
    mode = str(audio_type).strip().lower()
    if mode not in _AUDIO_TYPES:
        raise ConditionSequenceError(f"Unsupported audio_type={audio_type!r}; expected audio or feature")
    step = int(num_frames_per_chunk if audio_step_frames is None else audio_step_frames)
    if step <= 0:
        raise ConditionSequenceError(f"audio_step_frames must be positive, got {step}")
    parsed = parse_condition_sequence(raw)
    chunks: list[ConditionChunk] = []
    audio_offsets: dict[tuple[str, str], int] = {}
    human_offsets: dict[tuple[str, str], int] = {}
    audio_group = 0
    for spec in parsed:
        values = _split_values(spec.modalities, spec.value)
        modality = "+".join(spec.modalities)
        audio = human = None
        repeat = 1 if spec.count is None else spec.count
        audio_key = None
        if "audio" in values:
            provisional = repeat if spec.count is not None else None
            frames_hint = ((provisional or 1) - 1) * step + int(num_frames_per_chunk)
            audio, counted = _audio_source(
                values["audio"],
                base,
                use_audio=use_audio,
                audio_type=mode,
                feature_type=str(audio_feature_type),
                fps=target_fps,
                audio_dim=audio_dim,
                num_frames=frames_hint,
                count_given=spec.count is not None,
                step=step,
            )
            if counted is not None:
                repeat = counted
                audio = dataclasses.replace(audio, num_frames=(repeat - 1) * step + int(num_frames_per_chunk))
            audio_key = f"audio:{audio_group}"
            audio_group += 1
        if "humanref" in values:
            human = _human_source(
                values["humanref"],
                base,
                use_human=use_human_motion,
                human_dim=human_motion_dim,
                fps=target_fps,
                window=num_frames_per_chunk,
            )
        if len(chunks) + repeat > MAX_CHUNKS:
            raise ConditionSequenceError(f"the condition sequence expands to more than {MAX_CHUNKS} chunks")
        for _ in range(repeat):
            audio_start = human_start = 0
            if audio is not None:
                key = (modality, audio.path)
                audio_start = audio_offsets.get(key, 0)
                audio_offsets[key] = audio_start + step
            if human is not None:
                key = (modality, human.path)
                human_start = human_offsets.get(key, 0)
                human_offsets[key] = human_start + int(num_frames_per_chunk)
            chunks.append(
                ConditionChunk(
                    modality=modality,
                    text=values.get("text", ""),
                    audio=audio,
                    human=human,
                    audio_start_frame=audio_start,
                    human_start_frame=human_start,
                    audio_timeline_key=audio_key,
                )
            )
    return ConditionSequence(
        chunks=chunks,
        raw=raw,
        fps=float(target_fps),
        frames_per_chunk=int(num_frames_per_chunk),
        audio_step_frames=step,
        audio_type=mode,
        parsed=parsed,
    )


def generate_timeline(
    pipe: Any,
    timeline: Any,
    *,
    seconds: float | None = None,
    history: Any = None,
    seed: int = 0,
    steps: int | None = None,
    guidance: Any = None,
    execute_seconds: float | None = None,
    description: Any = None,
    **stream_options: Any,
) -> Any:
    """``pipe.stream`` over ``timeline`` collected into a :class:`~omg_core.runtime.results.GeneratedMotion`.

    seconds: default the timeline's end; execute_seconds: default a whole plan per replan
    (one plan per chunk of a condition sequence, as the official offline pipeline does).
    description: what goes into ``meta["conditions"]`` (default: the timeline's segments).
    """
    import time as _time

    from omg_core._version import __version__

    fps, horizon = pipe.fps, pipe.horizon
    plan_seconds = horizon / fps
    total = seconds if seconds is not None else timeline.end
    if total is None:
        raise ConfigError("generate_timeline: the timeline is open-ended; give seconds")
    begin = _time.perf_counter()
    chunks = list(
        pipe.stream(
            history,
            timeline,
            plan_seconds=plan_seconds,
            execute_seconds=plan_seconds if execute_seconds is None else execute_seconds,
            seconds=total,
            seed=seed,
            steps=steps,
            guidance=guidance,
            **stream_options,
        )
    )
    qpos = np.concatenate([chunk.executed_qpos for chunk in chunks], axis=0)
    raw = np.concatenate([chunk.features[: chunk.num_executed] for chunk in chunks], axis=0)
    normalized = np.concatenate([chunk.features_normalized[: chunk.num_executed] for chunk in chunks], axis=0)
    meta = {
        "generator": "omg_core.runtime.condition_sequence.generate_timeline",
        "model": pipe.describe(),
        "conditions": timeline.describe() if description is None else description,
        "seed": int(seed),
        "steps": pipe.resolve_sampler(stream_options.get("sampler"), steps=steps).steps,
        "seconds": float(total),
        "fps": fps,
        "plans": [
            {
                "start_frame": chunk.start_frame,
                "frames": chunk.num_executed,
                "conditions": chunk.conditions,
                "guidance": chunk.stats.get("guidance"),
                "sampling_ms": chunk.stats.get("sampling_ms"),
                "nfe": chunk.stats.get("nfe"),
            }
            for chunk in chunks
        ],
        "wall_seconds": _time.perf_counter() - begin,
        "omg_version": __version__,
    }
    return GeneratedMotion(
        qpos=qpos.astype(np.float32),
        features=raw.astype(np.float32),
        features_normalized=normalized.astype(np.float32),
        fps=fps,
        meta=meta,
        anchors=np.stack([chunk.anchor_qpos for chunk in chunks]).astype(np.float32),
        plan_starts=[chunk.start_frame for chunk in chunks],
    )
