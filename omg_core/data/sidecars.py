"""Optional per-clip inputs next to a motion file: captions tables and ``<clip>.sidecar.json``.

A sidecar describes a clip's other modalities; every path in it is relative
to the sidecar's folder; times are seconds of motion time (motion frame 0 is
t = 0)::

    {
      "group": "take_01",
      "text": [{"start": 0.0, "end": 3.2, "captions": ["a karate front kick"]}],
      "audio": {"path": "song.ogg", "offset_s": 12.5, "sample_rate": 22050,
                "features": "clip.audio.npy", "phrase_cuts": [4.0, 8.0]},
      "human_ref": {"path": "clip.human.npy", "fps": 60.0, "offset_s": 0.0},
      "signals": {"imu": {"path": "clip.imu.npy", "fps": 100.0, "offset_s": 0.0}}
    }

- ``group``: the clip whose train/val split this clip shares (a clip name
  of the same source, e.g. the take a retimed or mirrored copy was made
  from), so that derived copies never straddle the split.
- ``text``: annotation spans (``caption`` may replace ``captions`` for one).
- ``audio.path`` / ``offset_s``: the audio file and the audio time at motion
  frame 0 — stored as a reference; ``features``: optional precomputed
  ``(T, 35)`` float array, row i = motion frame i at the dataset rate — the
  recorded signal ``audio`` of the audio plugin;
  ``phrase_cuts``: music phrase boundaries to segment at.
- ``human_ref``: ``.npy`` of ``(T, 22, 3)`` (or ``(T, 66)``) world-frame joint
  positions at ``fps`` (default: the motion file's own rate), human time
  ``offset_s`` at motion frame 0 — the recorded signal ``human`` of the
  human_ref plugin.

- ``signals``: recorded signals of plugin modalities by signal name
  (:mod:`omg_core.plugins.signals`): a float ``.npy`` ``(T, channels)`` at
  ``fps`` (default: the motion file's rate), signal time ``offset_s`` at motion
  frame 0. Without an entry, ``<clip>.<signal>.npy`` next to the motion file is used.

A sidecar that is malformed or names a missing file ("broken link") rejects
its clip, with the reason in the build report.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from omg_core.errors import InputFileError
from omg_core.integrity import file_sha256  # re-exported: one hashing helper
from omg_core.limits import read_bytes
from omg_core.data.errors import ClipRejected, SourceError
from omg_core.data.records import AudioRef, TextSpan
from omg_core.data.signals import SignalFile, resample_frames

__all__ = [
    "SIDECAR_SUFFIX",
    "CaptionEntry",
    "ClipSidecar",
    "LoadedSidecar",
    "SignalRef",
    "file_sha256",
    "load_sidecar",
    "read_captions_file",
    "resample_frames",
    "sidecar_path",
]

SIDECAR_SUFFIX = ".sidecar.json"
# The sidecar's first fields name two recorded signals by their modality: ``audio.features`` is the signal
# "audio", ``human_ref`` the signal "human" (read by the plugins' SignalSpecs like any "signals" entry).
_AUDIO_SIGNAL = "audio"
_HUMAN_SIGNAL = "human"




# --------------------------------------------------------------------------- captions table


@dataclass(frozen=True)
class CaptionEntry:
    captions: tuple[str, ...]
    category: str | None = None


def read_captions_file(path: Path) -> dict[str, CaptionEntry]:
    """A captions table: ``{clip: {"captions": [...], "category": ...}}``, ``{clip: [...]}`` or ``{clip: "..."}``.

    Keys are clip names (file stems, or paths relative to the source folder without suffix).
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise SourceError(f"{path}: cannot read captions file: {exc.strerror or exc}") from exc
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SourceError(f"{path}: captions file is not valid JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise SourceError(f"{path}: expected a JSON object {{clip: {{captions: [...]}}}}, got {type(data).__name__}")
    entries: dict[str, CaptionEntry] = {}
    for clip, value in data.items():
        category = None
        if isinstance(value, str):
            captions: Any = [value]
        elif isinstance(value, list):
            captions = value
        elif isinstance(value, dict):
            captions = value.get("captions", value.get("caption", []))
            if isinstance(captions, str):
                captions = [captions]
            category = value.get("category")
            if category is not None and not isinstance(category, str):
                raise SourceError(f"{path}: {clip!r}: field 'category' must be a string, got {category!r}")
        else:
            raise SourceError(f"{path}: {clip!r}: expected captions as a string, a list or an object, got {value!r}")
        if not isinstance(captions, list) or not all(isinstance(c, str) for c in captions):
            raise SourceError(f"{path}: {clip!r}: field 'captions' must be a list of strings, got {captions!r}")
        cleaned = tuple(c.strip() for c in captions if c.strip())
        entries[str(clip)] = CaptionEntry(cleaned, category)
    return entries


# --------------------------------------------------------------------------- sidecar schema


class _TextSpanSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    start: float = Field(ge=0.0)
    end: float
    captions: list[str] = Field(default_factory=list)
    caption: str | None = None

    @model_validator(mode="after")
    def _check(self) -> _TextSpanSpec:
        if self.end <= self.start:
            raise ValueError(f"end ({self.end}) must be after start ({self.start})")
        if self.caption is not None:
            self.captions = [self.caption, *self.captions]
            self.caption = None
        if not any(c.strip() for c in self.captions):
            raise ValueError("a text span needs at least one non-empty caption")
        return self


class _AudioSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    path: str | None = None
    offset_s: float = 0.0
    sample_rate: int | None = Field(None, gt=0)
    features: str | None = None
    phrase_cuts: list[float] = Field(default_factory=list)

    @model_validator(mode="after")
    def _check(self) -> _AudioSpec:
        if self.path is None and self.features is None and not self.phrase_cuts:
            raise ValueError("audio needs a path, features or phrase_cuts")
        if any(t < 0 for t in self.phrase_cuts):
            raise ValueError("phrase_cuts must be times >= 0")
        return self


class _HumanRefSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    path: str
    fps: float | None = Field(None, gt=0.0)
    offset_s: float = 0.0


class SignalRef(BaseModel):
    """A recorded signal of a plugin modality: ``"signals": {"imu": {"path": "clip.imu.npy", "fps": 100}}``."""

    model_config = ConfigDict(extra="forbid")

    path: str = Field(min_length=1, max_length=4096)
    fps: float | None = Field(None, gt=0.0, le=100_000.0, description="Rate of the file (default: the motion file's).")
    offset_s: float = Field(0.0, description="Signal time at motion frame 0.")


class ClipSidecar(BaseModel):
    """The schema of ``<clip>.sidecar.json``."""

    model_config = ConfigDict(extra="forbid")

    group: str | None = Field(None, min_length=1, max_length=512)
    text: list[_TextSpanSpec] = Field(default_factory=list)
    audio: _AudioSpec | None = None
    human_ref: _HumanRefSpec | None = None
    signals: dict[str, SignalRef] = Field(default_factory=dict, max_length=256)


def sidecar_path(motion_path: Path) -> Path:
    """``dir/clip.csv`` -> ``dir/clip.sidecar.json``."""
    return motion_path.with_name(motion_path.stem + SIDECAR_SUFFIX)


@dataclass
class LoadedSidecar:
    """A sidecar resolved against one clip: spans in frames, arrays aligned with the motion frames."""

    path: Path
    group: str | None = None
    text_spans: tuple[TextSpan, ...] = ()
    phrase_cuts: tuple[int, ...] = ()
    audio: AudioRef | None = None
    signal_files: dict[str, Any] = field(default_factory=dict)  # name -> data.signals.SignalFile
    files: tuple[Path, ...] = ()
    description: dict[str, Any] | None = None


def _resolve(base: Path, relative: str, what: str, sidecar: Path) -> Path:
    path = (base / relative).resolve()
    if not path.is_file():
        raise ClipRejected("broken_link", f"{sidecar}: {what} {relative!r} not found (looked for {path})", column=what)
    return path


def load_sidecar(path: Path, *, num_frames: int, fps: float, motion_source_fps: float) -> LoadedSidecar:
    """Read and check ``path`` for a clip of ``num_frames`` at ``fps`` (read from a file at ``motion_source_fps``)."""
    try:
        spec = ClipSidecar.model_validate_json(read_bytes(path, "clip sidecar", bound="json_bytes"))
    except InputFileError as exc:
        raise ClipRejected("unreadable", f"{path}: cannot read sidecar: {exc}") from exc
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "(top level)"
        raise ClipRejected(
            "sidecar", f"{path}: field {where}: {first['msg']} ({exc.error_count()} problems)", column=where
        ) from exc
    base = path.parent
    loaded = LoadedSidecar(path=path, group=spec.group, description=spec.model_dump(mode="json", exclude_none=True))
    files: list[Path] = [path]

    spans = []
    for index, span in enumerate(spec.text):
        start = int(round(span.start * fps))
        end = min(int(round(span.end * fps)), num_frames)
        if start >= num_frames or end <= start:
            raise ClipRejected(
                "sidecar",
                f"{path}: text[{index}] [{span.start:g}, {span.end:g}] s lies outside the clip "
                f"({num_frames} frames = {num_frames / fps:.3f} s)",
                frame=start,
                column=f"text[{index}]",
            )
        spans.append(TextSpan(start, end, tuple(c.strip() for c in span.captions if c.strip())))
    loaded.text_spans = tuple(spans)

    if spec.audio is not None:
        audio = spec.audio
        loaded.phrase_cuts = tuple(sorted({int(round(t * fps)) for t in audio.phrase_cuts if 0 < t * fps < num_frames}))
        if audio.path is not None:
            audio_path = _resolve(base, audio.path, "audio.path", path)
            files.append(audio_path)
            loaded.audio = AudioRef(str(audio_path), audio.offset_s, audio.sample_rate, file_sha256(audio_path))
        if audio.features is not None:  # the recorded signal "audio" (precomputed features, the dataset's frames)
            features_path = _resolve(base, audio.features, "audio.features", path)
            files.append(features_path)
            loaded.signal_files[_AUDIO_SIGNAL] = SignalFile(features_path)

    if spec.human_ref is not None:  # the recorded signal "human" (world-frame joints at fps)
        human_path = _resolve(base, spec.human_ref.path, "human_ref.path", path)
        files.append(human_path)
        loaded.signal_files[_HUMAN_SIGNAL] = SignalFile(human_path, spec.human_ref.fps, spec.human_ref.offset_s)

    for name, ref in sorted(spec.signals.items()):
        if name in loaded.signal_files:
            raise ClipRejected("sidecar", f"{path}: field signals.{name}: signal {name!r} is given twice", column=f"signals.{name}")
        signal_path = _resolve(base, ref.path, f"signals.{name}.path", path)
        files.append(signal_path)
        loaded.signal_files[name] = SignalFile(signal_path, ref.fps, ref.offset_s)
    loaded.files = tuple(files)
    return loaded
