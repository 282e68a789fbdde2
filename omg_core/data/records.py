"""What a source reader hands to the build: one clip of G1 motion with its frame-aligned modalities.

Frames are at the dataset rate and 0-based; spans are half-open ``[start, end)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


from omg_core.motion.io import Motion
from omg_core.motion.validation import ValidationIssue

__all__ = ["AudioRef", "Rejection", "SourceClip", "SourceItem", "TextSpan"]


@dataclass(frozen=True)
class TextSpan:
    """A text annotation over frames ``[start, end)``; several captions describe the same span."""

    start: int
    end: int
    captions: tuple[str, ...]

    def to_dict(self) -> dict[str, Any]:
        return {"start": self.start, "end": self.end, "captions": list(self.captions)}


@dataclass(frozen=True)
class AudioRef:
    """A clip's audio as a reference: the file, where motion frame 0 falls in it, and its sample rate.

    Features are computed from it later by the audio plugin; a dataset stores the
    reference (and precomputed features when the source has them).
    """

    path: str
    offset_s: float = 0.0
    sample_rate: int | None = None
    sha256: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"path": self.path, "offset_s": self.offset_s, "sample_rate": self.sample_rate, "sha256": self.sha256}


@dataclass
class SourceClip:
    """One validated clip, resampled to the dataset frame rate.

    Attributes:
        clip_id: unique within the dataset, ``<source>/<name>``.
        source: the source it came from (what the sampler balances), e.g. ``g1-moves``.
        group: what the train/val split hashes; clips of one group share a split
            (LeRobot: segments of one source sequence).
        motion: qpos (T, 36) float32 at the dataset fps.
        captions: clip-level captions (used where no text span applies).
        category: optional label (``dance``, ``karate``, ...).
        text_spans: text annotations with frame boundaries.
        phrase_cuts: audio phrase boundaries (frames) to segment at.
        audio: reference to the audio file, if any.
        signals: recorded signals (:mod:`omg_core.plugins.signals`) by name, each a
            :class:`~omg_core.data.signals.StoredSignal` at the dataset fps (e.g. a sidecar's precomputed
            ``audio`` features, its ``human`` reference joints, a plugin's IMU recording).
        files: every file whose content defines this clip (hashed for the cache and the manifest).
        sidecars: where the optional modalities came from (JSON-ready).
        meta: source-specific extras (JSON-ready).
        issues: non-fatal findings of validation.
    """

    clip_id: str
    source: str
    group: str
    motion: Motion
    captions: tuple[str, ...] = ()
    category: str | None = None
    text_spans: tuple[TextSpan, ...] = ()
    phrase_cuts: tuple[int, ...] = ()
    audio: AudioRef | None = None
    signals: dict[str, Any] = field(default_factory=dict)  # plugin signals: name -> data.signals.StoredSignal
    files: tuple[Path, ...] = ()
    sidecars: dict[str, Any] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)
    issues: list[ValidationIssue] = field(default_factory=list)

    @property
    def num_frames(self) -> int:
        return self.motion.num_frames


@dataclass(frozen=True)
class SourceItem:
    """A clip a reader can load, named before it is read (so a resumed build can skip it).

    ``files`` are hashed into the clip's cache key together with ``extra``
    (anything else that shapes the clip, e.g. its captions entry) and the
    build options.
    """

    clip_id: str
    source: str
    label: str  # the file (or file#episode) shown in messages
    files: tuple[Path, ...]
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Rejection:
    """Why a clip is not in the dataset."""

    clip: str
    source: str
    path: str
    kind: str
    message: str
    frame: int | None = None
    line: int | None = None
    column: str | None = None

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "clip": self.clip,
            "source": self.source,
            "path": self.path,
            "kind": self.kind,
            "message": self.message,
        }
        for name in ("frame", "line", "column"):
            value = getattr(self, name)
            if value is not None:
                out[name] = value
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Rejection:
        return cls(
            clip=str(data["clip"]),
            source=str(data["source"]),
            path=str(data["path"]),
            kind=str(data["kind"]),
            message=str(data["message"]),
            frame=data.get("frame"),
            line=data.get("line"),
            column=data.get("column"),
        )
