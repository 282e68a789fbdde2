"""Typed options of ``omg data build`` (pydantic v2; unknown fields are errors).

Every option that changes what a clip becomes is part of that clip's cache key
(:meth:`BuildOptions.clip_key`), so a resumed build with different options
redoes exactly the clips they affect; the full options are recorded in the
dataset manifest.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from omg_core.motion.validation import LIMIT_TOLERANCE

__all__ = [
    "SOURCE_FORMATS",
    "BuildOptions",
    "SegmentOptions",
    "SourceFormat",
    "ValidationOptions",
    "WindowOptions",
]

SourceFormat = Literal["g1-csv", "qpos-npz", "lerobot"]
SOURCE_FORMATS: tuple[str, ...] = ("g1-csv", "qpos-npz", "lerobot")


class ValidationOptions(BaseModel):
    """What makes a clip unusable (paper, sec. "Data Curation": corrupted files, broken links,
    severe missing frames and invalid joints are purged)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    joint_limits: Literal["reject", "clamp", "keep"] = Field(
        "reject",
        description="Joints outside the G1 limits by more than joint_limit_tolerance: reject the clip, "
        "clamp the values into the limits, or keep them (the report lists them either way).",
    )
    joint_limit_tolerance: float = Field(LIMIT_TOLERANCE, ge=0.0, description="Slack in rad before a limit counts.")
    max_root_speed: float = Field(
        15.0,
        gt=0.0,
        description="Root speed (m/s) between consecutive frames above which the clip has a jump "
        "(missing frames or a broken capture). Real g1-moves peaks at 3.6 m/s.",
    )
    max_joint_speed_factor: float = Field(
        4.0,
        gt=0.0,
        description="Joint speed above this multiple of the G1 velocity limit is a jump. "
        "Real g1-moves peaks at 1.7x (arm swings in dance).",
    )
    timestamp_tolerance_s: float = Field(
        1e-3,
        gt=0.0,
        description="LeRobot sources: a frame-to-frame timestamp step may differ from 1/fps by this much "
        "(float32 timestamps are exact to ~5e-4 s up to 2 h); more is a time gap.",
    )
    quat_tolerance: float = Field(
        1e-2, gt=0.0, description="Root quaternions with |norm - 1| above this are corrupt (below: renormalized)."
    )


class SegmentOptions(BaseModel):
    """How clips are cut into segments (paper, app. "Segmentation Details").

    Modes: ``auto`` uses a clip's text annotation spans if it has any, else its
    audio phrase cuts, else the whole clip; ``text`` / ``audio`` force one
    kind of boundary (clips without it stay whole); ``clip`` keeps every clip
    whole; ``uniform`` cuts every clip into consecutive pieces of
    ``segment_seconds``. Afterwards, any segment longer than
    ``max_segment_seconds`` is decomposed into overlapping sub-clips of that
    length every ``slide_seconds`` (sliding windows for long sequences).
    Segments shorter than one training window are dropped and reported.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Literal["auto", "clip", "text", "audio", "uniform"] = "auto"
    segment_seconds: float | None = Field(None, gt=0.0, description="Length of uniform segments (mode=uniform).")
    max_segment_seconds: float | None = Field(
        None, gt=0.0, description="Split longer segments into sliding sub-clips of this length."
    )
    slide_seconds: float | None = Field(
        None, gt=0.0, description="Stride of the sliding sub-clips (default: max_segment_seconds / 2)."
    )
    keep_uncaptioned: bool = Field(
        True,
        description="mode text/auto: keep the stretches between text spans as segments without a caption "
        "(text_mask False), so their motion still trains the unconditional branch.",
    )

    @model_validator(mode="after")
    def _uniform_needs_length(self) -> SegmentOptions:
        if self.mode == "uniform" and self.segment_seconds is None:
            raise ValueError("segment mode 'uniform' needs segment_seconds")
        if self.slide_seconds is not None and self.max_segment_seconds is None:
            raise ValueError("slide_seconds needs max_segment_seconds")
        return self


class WindowOptions(BaseModel):
    """Training window geometry: ``history`` frames then ``future`` frames, anchored at the last history frame.

    A segment needs only ``future`` frames: a window's history is clamped at the segment's first frame.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    history: int = Field(10, ge=1)
    future: int = Field(60, ge=1)

    @property
    def length(self) -> int:
        return self.history + self.future


class BuildOptions(BaseModel):
    """Everything ``build_dataset`` needs besides the source paths and the output directory."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    format: SourceFormat | None = Field(None, description="Source format; None detects it per source path.")
    fps: float = Field(30.0, gt=0.0, description="Frame rate of the dataset; sources are resampled to it.")
    source_fps: float | None = Field(
        None, gt=0.0, description="Frame rate of sources that record none (g1-csv: 60, qpos-npz without fps: 30)."
    )
    captions: Path | None = Field(None, description="captions.json: {clip: {captions: [...], category, ...}}.")
    modality_data: dict[str, Path] = Field(
        default_factory=dict,
        description="Recorded signals of plugin modalities: {modality or signal name: folder of "
        "<clip name>.<signal>.npy files} (omg data build --modality-data NAME=DIR).",
    )
    val_fraction: float = Field(0.1, ge=0.0, lt=1.0, description="Expected share of clips in the val split.")
    seed: int = Field(0, description="Seed of the train/val split hash.")
    robot: str | None = Field(None, description="G1 MJCF for forward kinematics (default: the shipped model).")
    validation: ValidationOptions = Field(default_factory=ValidationOptions)
    segment: SegmentOptions = Field(default_factory=SegmentOptions)
    window: WindowOptions = Field(default_factory=WindowOptions)
    shard_frames: int = Field(1 << 22, ge=1024, description="Frames per storage shard (a clip never straddles two).")
    stats_max_windows: int | None = Field(
        100_000,
        ge=1,
        description="Normalization statistics use every training window up to this many, else this many "
        "evenly spaced ones (None: always all).",
    )

    @field_validator("fps", "source_fps")
    @classmethod
    def _finite(cls, value: float | None) -> float | None:
        if value is not None and not math.isfinite(value):
            raise ValueError("must be a finite frame rate")
        return value

    def clip_key(self) -> dict[str, Any]:
        """The options that change what one clip becomes (its cache key)."""
        return {
            "fps": self.fps,
            "source_fps": self.source_fps,
            "validation": self.validation.model_dump(mode="json"),
            "min_frames": self.window.future,
        }
