"""The dataset manifest and clip table as strict schemas, and the full check behind ``omg data verify``.

A dataset is input like any other: a manifest may be edited by hand, damaged,
or written to make omg read something it should not. So ``manifest.json`` is
validated by :class:`DatasetManifest` (pydantic, strict types, unknown fields
refused): ``fps`` must be a positive number (not ``"abc"``, not 0), the format
must be named, and every ``files`` entry must be one of the names a dataset has
(``clips.json``, ``shards/qpos-00000.npy``, ...), resolved inside the dataset
folder — ``/etc/shadow`` or ``../x`` is refused before it is even stat'ed.
``clips.json`` is validated by :class:`ClipRecord`, and every clip's rows and
every segment must lie inside their shard and clip, so a window can never read
past the data it belongs to.

The manifest carries a ``digest`` (SHA-256 of its own canonical JSON without
that field): an edited manifest is refused, and the digest is the dataset's
fingerprint a training run records. Manifests written before the digest
existed load as before (their fingerprint is the SHA-256 of the file).
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StringConstraints,
    TypeAdapter,
    ValidationError,
    field_validator,
    model_validator,
)

from omg_core.data.errors import DatasetError, DatasetIncompleteError

__all__ = [
    "ClipRecord",
    "DatasetManifest",
    "FileRecord",
    "manifest_digest",
    "parse_clips",
    "parse_manifest",
    "validation_message",
]

FILE_NAME_PATTERN = (
    r"^(clips\.json|segments\.npy|captions\.json|report\.json|normalizer\.safetensors|"
    r"shards/[a-z][a-z0-9_]{0,63}-[0-9]{5}\.npy)$"
)
Hex64 = Annotated[str, StringConstraints(pattern=r"^[0-9a-f]{64}$")]
FileName = Annotated[str, StringConstraints(pattern=FILE_NAME_PATTERN)]
# the core's kinds; any other kind must be a recorded signal the manifest describes (``signals``), or its mask
CORE_SHARD_KINDS = ("qpos", "world")
ShardKind = Annotated[str, StringConstraints(pattern=r"^[a-z][a-z0-9_]{0,63}$")]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class FileRecord(_Strict):
    """Size and hashes of one dataset file."""

    size: int = Field(ge=0)
    sha256: Hex64
    quick_sha256: Hex64


class WindowRecord(_Strict):
    history: int = Field(ge=1, le=100_000)
    future: int = Field(ge=1, le=100_000)


class CountsRecord(_Strict):
    clips: int = Field(ge=0)
    segments: int = Field(ge=0)
    frames: int = Field(0, ge=0)
    hours: float = Field(0.0, ge=0.0, allow_inf_nan=False)
    windows: dict[str, Annotated[int, Field(ge=0)]] = Field(default_factory=dict)
    split_clips: dict[str, Annotated[int, Field(ge=0)]] = Field(default_factory=dict)


class SignalRecord(_Strict):
    """A recorded plugin signal of the dataset (:mod:`omg_core.plugins.signals`): its stored layout."""

    channels: int = Field(ge=1, le=1 << 16)
    dtype: Literal["float32"]
    description: str = Field("", max_length=4096)


class DatasetManifest(_Strict):
    """``manifest.json`` of an ``omg-dataset``."""

    format: Literal["omg-dataset"]
    format_version: int = Field(ge=1)  # the supported version is checked first (DatasetStore.open), with advice
    omg_version: str
    created: str | None = None  # written by omg before 0.1 builds became byte-reproducible
    build_key: str
    build_options: dict[str, Any]
    sources: list[dict[str, Any]]
    robot: dict[str, Any]
    fps: float = Field(gt=0.0, le=10_000.0, allow_inf_nan=False)
    window: WindowRecord
    split: dict[str, Any]
    world_features: str | None = None
    feature_codec: str | None = None  # the 125-D feature convention of the world shards (newer formats)
    num_shards: int = Field(ge=0)
    shard_kinds: list[ShardKind] = Field(min_length=2)
    signals: dict[Annotated[str, StringConstraints(pattern=r"^[a-z][a-z0-9_]{0,47}$")], SignalRecord] = Field(
        default_factory=dict
    )
    report: dict[str, Any]
    counts: CountsRecord
    normalizer: dict[str, Any] = Field(default_factory=dict)
    derived_from: dict[str, Any] | None = None
    files: dict[FileName, FileRecord] = Field(min_length=1)
    complete: Literal[True]
    digest: Hex64 | None = None

    @field_validator("shard_kinds")
    @classmethod
    def _has_motion(cls, kinds: list[str]) -> list[str]:
        if "qpos" not in kinds or "world" not in kinds or len(set(kinds)) != len(kinds):
            raise ValueError(f"must list 'qpos' and 'world' once each, got {kinds}")
        return kinds

    @model_validator(mode="after")
    def _kinds_are_known(self) -> DatasetManifest:
        kinds = set(self.shard_kinds)
        for kind in self.shard_kinds:
            signal = kind[: -len("_mask")] if kind.endswith("_mask") else kind
            # a signal is described in 'signals', or (datasets from before that record) listed with its mask
            paired = signal != kind or f"{kind}_mask" in kinds
            if kind not in CORE_SHARD_KINDS and signal not in self.signals and not (paired and signal in kinds):
                raise ValueError(
                    f"shard kind {kind!r} is neither a motion kind ({', '.join(CORE_SHARD_KINDS)}) nor a signal "
                    f"described in 'signals' ({sorted(self.signals) or 'none'}) or listed with its mask"
                )
        for name in self.signals:
            if name not in self.shard_kinds or f"{name}_mask" not in self.shard_kinds:
                raise ValueError(f"signal {name!r} is described in 'signals' but its shard kinds are not listed")
        return self


def manifest_digest(manifest: dict[str, Any]) -> str:
    """SHA-256 of the manifest's canonical JSON (sorted keys, compact) without its ``digest`` field."""
    body = {key: value for key, value in manifest.items() if key != "digest"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def validation_message(exc: ValidationError, limit: int = 3) -> str:
    """``field 'a.b': message (got ...)`` for the first ``limit`` errors of a pydantic error."""
    parts = []
    for error in exc.errors()[:limit]:
        where = ".".join(str(part) for part in error["loc"]) or "(root)"
        got = error.get("input")
        shown = "" if isinstance(got, (dict, list)) else f" (got {got!r})"
        parts.append(f"field {where!r}: {error['msg']}{shown}")
    more = exc.error_count() - limit
    return "; ".join(parts) + (f"; ... {more} more" if more > 0 else "")


def parse_manifest(path: Path, raw: Any) -> DatasetManifest:
    """Validate the parsed ``manifest.json`` at ``path`` (format and completeness first, for clear messages)."""
    if not isinstance(raw, dict):
        raise DatasetError(f"{path}: expected a JSON object, got {type(raw).__name__}: not an OMG dataset")
    if raw.get("format") != "omg-dataset":
        raise DatasetError(f"{path}: field 'format' is not 'omg-dataset': not an OMG dataset")
    if raw.get("complete") is not True:
        raise DatasetIncompleteError(f"{path}: the manifest does not mark the dataset complete")
    files = raw.get("files")
    if isinstance(files, dict):
        import re

        strange = [name for name in files if not isinstance(name, str) or not re.match(FILE_NAME_PATTERN, name)]
        if strange:
            raise DatasetError(
                f"{path}: invalid dataset manifest: field 'files' names {str(strange[0])[:200]!r}, which is not a "
                "file of a dataset (clips.json, segments.npy, captions.json, report.json, normalizer.safetensors or "
                "shards/KIND-NNNNN.npy, inside the dataset folder)"
            )
    try:
        manifest = DatasetManifest.model_validate_json(json.dumps(raw, allow_nan=True))
    except ValidationError as exc:
        raise DatasetError(f"{path}: invalid dataset manifest: {validation_message(exc)}") from None
    if manifest.digest is not None and manifest.digest != manifest_digest(raw):
        raise DatasetError(
            f"{path}: the manifest's digest does not match its content (edited or damaged); rebuild the dataset "
            "with `omg data build`, or check it with `omg data verify`"
        )
    return manifest


class ModalityFlags(BaseModel):
    model_config = ConfigDict(extra="allow", strict=True)

    text: bool
    signals: dict[str, dict[str, int]] = Field(default_factory=dict)  # name -> frames, channels (older: NAME_frames)


class ClipRecord(BaseModel):
    """The fields of a ``clips.json`` entry that address data; the rest (captions, meta, ...) is free-form."""

    model_config = ConfigDict(extra="allow", strict=True)

    id: str = Field(min_length=1)
    source: str
    group: str
    split: Literal["train", "val"]
    fps: float = Field(gt=0.0, allow_inf_nan=False)
    frames: int = Field(ge=1)
    shard: int = Field(ge=0)
    row: int = Field(ge=0)
    modalities: ModalityFlags


_CLIPS = TypeAdapter(list[ClipRecord])


def parse_clips(path: Path, data: bytes, manifest: DatasetManifest) -> list[dict[str, Any]]:
    """Validate ``clips.json`` (bytes): each clip's fields, its shard number and frame rate."""
    try:
        records = _CLIPS.validate_json(data)
    except ValidationError as exc:
        raise DatasetError(f"{path}: invalid clip table: {validation_message(exc)}") from None
    for number, clip in enumerate(records):
        if clip.shard >= max(manifest.num_shards, 1):
            raise DatasetError(f"{path}: clip {number} ({clip.id}) names shard {clip.shard} of {manifest.num_shards}")
        if not math.isclose(clip.fps, manifest.fps, rel_tol=1e-9):
            raise DatasetError(f"{path}: clip {number} ({clip.id}) has fps {clip.fps}, the dataset {manifest.fps}")
    return json.loads(data)
