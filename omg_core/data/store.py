"""The on-disk dataset: memory-mappable shards, per-clip metadata, segments, statistics and a manifest.

Layout of ``DATASET/`` (format ``omg-dataset``, version :data:`FORMAT_VERSION`)::

    manifest.json            written last: format, omg version, build options, sources (with file hashes),
                             robot, counts, and size + SHA-256 of every other file below
    clips.json               one object per clip: id, source, group, split, fps, frames, shard, row,
                             captions, category, modalities, sidecars, source files, meta
    segments.npy             int64 (S, 4): clip index, start frame, end frame (exclusive), caption set (-1: none)
    captions.json            the caption sets segments point at: [["a karate kick", ...], ...]
    normalizer.safetensors   per-channel μ, σ of the 125-D canonical features of all training windows
    report.json              rejected clips with reasons, non-fatal findings, dropped segments
    shards/qpos-00000.npy    float32 (N, 36)   world-frame qpos (root xyz, quat wxyz, 29 joints)
    shards/world-00000.npy   float32 (N, 125)  world features [p, rot6d, θ, FK links]: canonical-ready
    shards/NAME-00000.npy    float32 (N, C)    + NAME_mask-00000.npy bool (N,)    a recorded signal NAME of a
                             modality (:mod:`omg_core.plugins.signals`), only if any clip has it; the manifest's
                             ``signals`` entry records its channels, so it reads without the plugin (datasets
                             built before it: the channels are read from the shard's header)

Clips are stored back to back in a shard (rows ``row .. row + frames``) and
never straddle two. Shards are plain ``.npy`` files opened with
``np.load(mmap_mode="r")``; nothing is ever unpickled.

A dataset is written into ``DATASET.partial/`` and moved into place with one
``os.replace`` after the manifest is written, so ``DATASET/`` either does not
exist or is complete; the same sources and options give the same bytes.
:meth:`DatasetStore.open` refuses a directory without a manifest, validates
the manifest and the clip table strictly (:mod:`omg_core.data.manifest`: paths
confined to the dataset, every clip's rows inside its shard) and checks every
listed file's size and SHA-256 — hashed once per process (``verify="once"``,
the default); ``"quick"`` hashes only the first and last MiB, ``"full"``
re-hashes every time (``omg data verify``).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from omg_core._version import __version__
from omg_core.data.errors import DatasetError, DatasetIncompleteError, DatasetOverwriteError
from omg_core.data.validate import BuildReport
from omg_core.motion.features import FEATURE_DIM
from omg_core.motion.g1 import QPOS_DIM
from omg_core.errors import InputFileError, OMGError, UntrustedFileError
from omg_core.fileio import check_replaceable, fsync_directory, preallocate, replace_directory
from omg_core.fileio import write_json_atomic as _write_json
from omg_core.fileio import write_npy_atomic as _write_npy
from omg_core.integrity import file_record, quick_sha256  # re-exported: one place for the file hashes
from omg_core.motion.normalizer import Normalizer

__all__ = [
    "CAPTIONS_FILE",
    "CLIPS_FILE",
    "FORMAT",
    "FORMAT_VERSION",
    "MANIFEST_FILE",
    "NORMALIZER_FILE",
    "REPORT_FILE",
    "SEGMENTS_FILE",
    "SHARD_KINDS",
    "SPLITS",
    "ClipArrays",
    "DatasetStore",
    "StagedClip",
    "file_record",
    "partial_dir",
    "quick_sha256",
    "window_counts",
    "write_dataset",
    "write_json_atomic",
    "write_npy_atomic",
]

FORMAT = "omg-dataset"
FORMAT_VERSION = 2
# Version 1 stored the root 6D as the rotation's first two columns; 2 stores the official codec's rows.
_FORMAT_CHANGES = {1: "its world features hold the root 6D as matrix columns, not the official codec's rows"}
MANIFEST_FILE = "manifest.json"
CLIPS_FILE = "clips.json"
SEGMENTS_FILE = "segments.npy"
CAPTIONS_FILE = "captions.json"
NORMALIZER_FILE = "normalizer.safetensors"
REPORT_FILE = "report.json"
SHARDS_DIR = "shards"
SPLITS: tuple[str, ...] = ("train", "val")
# the motion's kinds -> (dtype, channels); every other kind is a recorded signal (float32) or its mask (bool)
SHARD_KINDS: dict[str, tuple[str, int | None]] = {
    "qpos": ("float32", QPOS_DIM),
    "world": ("float32", FEATURE_DIM),
}


# --------------------------------------------------------------------------- files


def write_json_atomic(path: Path, data: Any) -> None:
    _write_json(path, data)


def write_npy_atomic(path: Path, array: np.ndarray) -> None:
    _write_npy(path, array)


def is_dataset_dir(path: Path) -> bool:
    """Does ``path`` carry a dataset's marker (an ``omg-dataset`` manifest, or an unfinished build's cache)?"""
    manifest = Path(path) / MANIFEST_FILE
    if manifest.is_file():
        try:
            with open(manifest, "rb") as handle:
                head = handle.read(4096)
        except OSError:
            return False
        return b'"format": "omg-dataset"' in head or b'"format":"omg-dataset"' in head
    return Path(path).name.endswith(".partial") and (Path(path) / "cache").is_dir()


def partial_dir(out: Path) -> Path:
    """Where a build of ``out`` works until it is complete: ``<out>.partial``."""
    out = Path(out)
    return out.with_name(out.name + ".partial")


def shard_name(kind: str, index: int) -> str:
    return f"{SHARDS_DIR}/{kind}-{index:05d}.npy"


def window_counts(lengths: np.ndarray, window: int, stride: int = 1) -> np.ndarray:
    """Windows of ``window`` frames at ``stride`` in segments of ``lengths`` frames: ``max(0, (L − w) // s + 1)``.

    A training window needs its *future* frames inside the segment (``window`` = H); its history is
    clamped at the segment's first frame, as the official dataset does.
    """
    lengths = np.asarray(lengths, dtype=np.int64)
    return np.where(lengths >= window, (lengths - window) // stride + 1, 0)


# --------------------------------------------------------------------------- the store


class DatasetStore:
    """An opened dataset: metadata in memory, shards memory-mapped on first use (per process).

    Build one with :meth:`open`. Per-clip arrays are numpy int64 vectors indexed
    by clip number: ``clip_shard``, ``clip_row``, ``clip_frames``, ``clip_split``
    (index into :data:`SPLITS`), ``clip_source`` (index into ``source_names``).
    """

    def __init__(
        self,
        root: Path,
        manifest: dict[str, Any],
        clips: list[dict[str, Any]],
        segments: np.ndarray,
        caption_sets: list[list[str]],
    ) -> None:
        self.root = Path(root)
        self.manifest = manifest
        self._clips: list[dict[str, Any]] | None = clips
        self.segments = np.asarray(segments, dtype=np.int64).reshape(-1, 4)  # (S, 4)
        self.caption_sets = caption_sets
        self.clip_ids: list[str] = [c["id"] for c in clips]
        self.clip_index: dict[str, int] = {cid: i for i, cid in enumerate(self.clip_ids)}
        self.source_names: list[str] = sorted({c["source"] for c in clips})
        source_number = {name: i for i, name in enumerate(self.source_names)}
        self.clip_source = np.array([source_number[c["source"]] for c in clips], dtype=np.int64)
        self.clip_shard = np.array([c["shard"] for c in clips], dtype=np.int64)
        self.clip_row = np.array([c["row"] for c in clips], dtype=np.int64)
        self.clip_frames = np.array([c["frames"] for c in clips], dtype=np.int64)
        self.clip_split = np.array([SPLITS.index(c["split"]) for c in clips], dtype=np.int64)
        self.num_shards = int(manifest.get("num_shards", 0))
        self.shard_kinds: tuple[str, ...] = tuple(manifest.get("shard_kinds", ("qpos", "world")))
        # recorded plugin signals: name -> channels (the manifest's record; the values shard kind is the name)
        self.signals: dict[str, int] = _signal_channels(Path(root), manifest)
        self._mapped: dict[tuple[str, int], np.ndarray] = {}
        self._normalizer: Normalizer | None = None

    # ----------------------------------------------------------------- opening

    @classmethod
    def open(
        cls, root: str | os.PathLike[str], verify: Literal["none", "quick", "once", "full"] = "once"
    ) -> DatasetStore:
        """Open a complete dataset; raise :class:`DatasetIncompleteError` for a half-built or damaged one."""
        from omg_core.data.manifest import parse_clips, parse_manifest
        from omg_core.limits import read_bytes, read_json

        root = Path(root)
        if not root.is_dir():
            hint = ""
            if partial_dir(root).is_dir():
                hint = f" (an unfinished build is in {partial_dir(root)}: rerun the same `omg data build` to resume)"
            raise DatasetError(f"{root}: no such dataset directory{hint}")
        manifest_path = root / MANIFEST_FILE
        if not manifest_path.is_file():
            if root.name.endswith(".partial"):
                raise DatasetIncompleteError(
                    f"{root}: an unfinished build directory (no {MANIFEST_FILE}); rerun `omg data build` to resume it"
                )
            raise DatasetIncompleteError(f"{root}: no {MANIFEST_FILE}: not a (complete) OMG dataset")
        try:
            raw = read_json(manifest_path, "an OMG dataset manifest")
        except OMGError as exc:
            raise DatasetIncompleteError(f"unreadable manifest: {exc}") from None
        if isinstance(raw, dict) and raw.get("format") == FORMAT and raw.get("format_version") != FORMAT_VERSION:
            version = raw.get("format_version")
            why = f" ({_FORMAT_CHANGES[version]}): rebuild it with `omg data build`" if version in _FORMAT_CHANGES else ""
            raise DatasetError(
                f"{manifest_path}: format_version {version!r}, this omg ({__version__}) reads {FORMAT_VERSION}{why}"
            )
        parsed = parse_manifest(manifest_path, raw)
        manifest = raw
        for name, record in parsed.files.items():
            _verify_file(root, name, record.model_dump(), mode=verify)
        for required in (CLIPS_FILE, SEGMENTS_FILE, CAPTIONS_FILE):
            if required not in parsed.files:
                raise DatasetIncompleteError(f"{manifest_path}: field 'files' does not list {required}")
        try:
            clips = parse_clips(root / CLIPS_FILE, read_bytes(root / CLIPS_FILE, "clip table", bound="json_bytes"), parsed)
        except InputFileError as exc:
            raise DatasetIncompleteError(str(exc)) from None
        caption_sets = _read_json(root / CAPTIONS_FILE)
        if not isinstance(caption_sets, list) or not all(
            isinstance(entry, list) and all(isinstance(text, str) for text in entry) for entry in caption_sets
        ):
            raise DatasetError(f"{root / CAPTIONS_FILE}: expected a list of lists of captions")
        from omg_core.limits import load_npy

        try:
            segments = load_npy(root / SEGMENTS_FILE, "segment table")
        except OMGError as exc:
            raise DatasetError(str(exc)) from None
        if segments.ndim != 2 or segments.shape[1] != 4 or segments.dtype != np.int64:
            raise DatasetError(f"{root / SEGMENTS_FILE}: expected int64 (S, 4), got {segments.dtype} {segments.shape}")
        store = cls(root, manifest, clips, segments, caption_sets)
        store._check_consistency()
        return store

    def _check_consistency(self) -> None:
        """Counts match the manifest; every clip's rows lie in its shard, every segment in its clip and captions."""
        counts = self.manifest.get("counts", {})
        if counts.get("clips") != len(self.clips) or counts.get("segments") != len(self.segments):
            raise DatasetIncompleteError(
                f"{self.root}: {len(self.clips)} clips / {len(self.segments)} segments on disk, the manifest says "
                f"{counts.get('clips')} / {counts.get('segments')}"
            )
        if len(self.segments) and (self.segments[:, 0].max() >= len(self.clips) or self.segments[:, 0].min() < 0):
            raise DatasetError(f"{self.root / SEGMENTS_FILE}: a segment names a clip that does not exist")
        for kind in self.shard_kinds:
            for shard in range(self.num_shards):
                if shard_name(kind, shard) not in self.manifest["files"]:
                    raise DatasetIncompleteError(f"{self.root}: the manifest does not list {shard_name(kind, shard)}")
        rows = self.shard_rows()
        end = self.clip_row + self.clip_frames
        past = np.flatnonzero(end > rows[self.clip_shard]) if len(self.clip_shard) else np.zeros(0, dtype=np.int64)
        if past.size:
            number = int(past[0])
            raise DatasetError(
                f"{self.root / CLIPS_FILE}: clip {number} ({self.clip_ids[number]}) covers rows {self.clip_row[number]}.."
                f"{end[number]} of shard {self.clip_shard[number]}, which has {rows[self.clip_shard[number]]} rows"
            )
        if len(self.segments):
            start, stop, captions = self.segments[:, 1], self.segments[:, 2], self.segments[:, 3]
            bad = (start < 0) | (stop <= start) | (stop > self.clip_frames[self.segments[:, 0]])
            bad |= (captions < -1) | (captions >= len(self.caption_sets))
            if bad.any():
                row = int(np.flatnonzero(bad)[0])
                raise DatasetError(
                    f"{self.root / SEGMENTS_FILE}: segment {row} {self.segments[row].tolist()} lies outside its clip "
                    f"({self.clip_frames[self.segments[row, 0]]} frames) or names a caption set that does not exist"
                )

    def shard_rows(self) -> np.ndarray:
        """Rows of each shard (from the qpos and world shards' headers; they must agree)."""
        from omg_core.limits import load_npy

        rows = np.zeros(max(self.num_shards, 1), dtype=np.int64)
        for shard in range(self.num_shards):
            found = set()
            for kind in self.shard_kinds:
                dtype, channels = self.kind_layout(kind)
                try:
                    array = load_npy(self.root / shard_name(kind, shard), f"{kind} shard", mmap=True)
                except OMGError as exc:
                    raise DatasetError(str(exc)) from None
                expected = (array.shape[0], channels) if channels is not None else (array.shape[0],)
                if array.shape != expected or array.dtype != np.dtype(dtype):
                    raise DatasetError(
                        f"{self.root / shard_name(kind, shard)}: expected {dtype} {expected}, got {array.dtype} "
                        f"{array.shape}"
                    )
                found.add(array.shape[0])
            if len(found) > 1:
                raise DatasetError(f"{self.root}: the shards numbered {shard} disagree on their rows ({sorted(found)})")
            rows[shard] = found.pop() if found else 0
        return rows

    def kind_layout(self, kind: str) -> tuple[str, int | None]:
        """(dtype, channels or None for a per-frame flag) of shard kind ``kind``."""
        return _kind_layout(kind, self.signals)

    def fingerprint(self) -> str:
        """What identifies this dataset's content: its manifest digest (SHA-256 of the manifest for older builds)."""
        from omg_core.data.manifest import manifest_digest

        digest = self.manifest.get("digest")
        if isinstance(digest, str):
            return digest
        return manifest_digest(self.manifest)

    # ----------------------------------------------------------------- properties

    @property
    def fps(self) -> float:
        return float(self.manifest["fps"])

    @property
    def history(self) -> int:
        return int(self.manifest["window"]["history"])

    @property
    def future(self) -> int:
        return int(self.manifest["window"]["future"])

    @property
    def window_length(self) -> int:
        return self.history + self.future

    @property
    def normalizer(self) -> Normalizer:
        if self._normalizer is None:
            self._normalizer = Normalizer.load(self.root / NORMALIZER_FILE, num_channels=FEATURE_DIM)
        return self._normalizer

    def report(self) -> BuildReport:
        return BuildReport.from_dict(_read_json(self.root / REPORT_FILE))

    # ----------------------------------------------------------------- arrays

    def shard(self, kind: str, index: int) -> np.ndarray:
        """Shard ``index`` of ``kind`` (see :data:`SHARD_KINDS`), memory-mapped read-only."""
        key = (kind, index)
        array = self._mapped.get(key)
        if array is None:
            if kind not in self.shard_kinds:
                raise DatasetError(f"{self.root}: this dataset has no {kind!r} data")
            array = np.load(self.root / shard_name(kind, index), mmap_mode="r", allow_pickle=False)
            self._mapped[key] = array
        return array

    def clip_array(self, kind: str, clip: int | str) -> np.ndarray:
        """One clip's rows of a shard kind (a read-only view, no copy): e.g. ``clip_array("qpos", "g1-moves/x")``."""
        number = self.clip_index[clip] if isinstance(clip, str) else int(clip)
        row, frames = int(self.clip_row[number]), int(self.clip_frames[number])
        return self.shard(kind, int(self.clip_shard[number]))[row : row + frames]

    @property
    def clips(self) -> list[dict[str, Any]]:
        """Per-clip metadata (``clips.json``); read again on first use after unpickling."""
        if self._clips is None:
            self._clips = _read_json(self.root / CLIPS_FILE)
        return self._clips

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_mapped"] = {}  # memory maps are reopened in each worker, never pickled
        state["_clips"] = None  # windows need only the arrays; workers stay small
        return state

    # ----------------------------------------------------------------- summary

    def split_clips(self, split: str) -> np.ndarray:
        return np.flatnonzero(self.clip_split == SPLITS.index(split))

    def summary(self) -> dict[str, Any]:
        """Clips, hours, windows, modalities, split sizes and rejections (what ``omg data info`` shows)."""
        seg_clip, seg_len = self.segments[:, 0], self.segments[:, 2] - self.segments[:, 1]
        windows = window_counts(seg_len, self.future)
        splits = {}
        for number, name in enumerate(SPLITS):
            clips = self.clip_split == number
            in_split = clips[seg_clip] if len(seg_clip) else np.zeros(0, dtype=bool)
            splits[name] = {
                "clips": int(clips.sum()),
                "frames": int(self.clip_frames[clips].sum()),
                "hours": float(self.clip_frames[clips].sum() / self.fps / 3600.0),
                "segments": int(in_split.sum()),
                "windows": int(windows[in_split].sum()),
            }
        sources = {}
        for number, name in enumerate(self.source_names):
            clips = self.clip_source == number
            sources[name] = {
                "clips": int(clips.sum()),
                "hours": float(self.clip_frames[clips].sum() / self.fps / 3600.0),
                "windows": int(windows[clips[seg_clip]].sum()) if len(seg_clip) else 0,
            }
        modalities = {
            "text": {
                "clips": sum(1 for c in self.clips if c["modalities"]["text"]),
                "segments": int((self.segments[:, 3] >= 0).sum()),
                "windows": int(windows[self.segments[:, 3] >= 0].sum()),
            },
        }
        signals = {
            name: {
                "channels": channels,
                "clips": sum(1 for c in self.clips if clip_signal_frames(c, name) > 0),
                "frames": int(sum(clip_signal_frames(c, name) for c in self.clips)),
            }
            for name, channels in self.signals.items()
        }
        report = self.manifest.get("report", {})
        return {
            "path": str(self.root),
            "format": f"{FORMAT} v{self.manifest['format_version']}",
            "omg_version": self.manifest.get("omg_version"),
            "created": self.manifest.get("created"),
            "fps": self.fps,
            "window": {"history": self.history, "future": self.future},
            "clips": len(self.clips),
            "frames": int(self.clip_frames.sum()),
            "hours": float(self.clip_frames.sum() / self.fps / 3600.0),
            "segments": len(self.segments),
            "windows": int(windows.sum()),
            "splits": splits,
            "sources": sources,
            "modalities": modalities,
            "signals": signals,
            "rejected": report.get("num_rejected", 0),
            "rejection_counts": report.get("rejection_counts", {}),
            "dropped_segments": report.get("num_dropped_segments", 0),
            "shards": self.num_shards,
            "bytes": int(sum(r["size"] for r in self.manifest.get("files", {}).values())),
            "build_options": self.manifest.get("build_options"),
        }


def clip_signal_frames(clip: dict[str, Any], name: str) -> int:
    """Frames of ``clip`` (a ``clips.json`` entry) that carry signal ``name`` (older datasets: ``NAME_frames``)."""
    flags = clip.get("modalities", {})
    stored = flags.get("signals", {}).get(name)
    if isinstance(stored, dict):
        return int(stored.get("frames", 0))
    return int(flags.get(f"{name}_frames", 0))


def _signal_channels(root: Path, manifest: dict[str, Any]) -> dict[str, int]:
    """``{signal: channels}`` of a dataset: the manifest's ``signals`` record, else (older datasets) every non-motion
    shard kind with a ``_mask`` partner, its channels read from the header of its first shard."""
    recorded = manifest.get("signals")
    if recorded:
        return {name: int(record["channels"]) for name, record in sorted(recorded.items())}
    kinds = list(manifest.get("shard_kinds", ()))
    out: dict[str, int] = {}
    for kind in kinds:
        if kind in SHARD_KINDS or kind.endswith("_mask") or f"{kind}_mask" not in kinds:
            continue
        if int(manifest.get("num_shards", 0)) == 0:
            continue
        from omg_core.limits import load_npy

        try:
            array = load_npy(root / shard_name(kind, 0), f"{kind} shard", mmap=True)
        except (OMGError, OSError) as exc:
            raise DatasetError(f"{root}: cannot read the {kind!r} shard's header: {exc}") from None
        if array.ndim != 2:
            raise DatasetError(f"{root / shard_name(kind, 0)}: expected a (N, C) signal shard, got {array.shape}")
        out[kind] = int(array.shape[1])
    return dict(sorted(out.items()))


def _kind_layout(kind: str, signals: dict[str, int]) -> tuple[str, int | None]:
    if kind in SHARD_KINDS:
        return SHARD_KINDS[kind]
    if kind in signals:
        return "float32", signals[kind]
    if kind.endswith("_mask") and kind[: -len("_mask")] in signals:
        return "bool", None
    raise DatasetError(f"shard kind {kind!r} is neither a core kind ({', '.join(SHARD_KINDS)}) nor a recorded signal")


def _read_json(path: Path) -> Any:
    from omg_core.limits import read_json

    if not path.exists():
        raise DatasetIncompleteError(f"{path}: missing")
    try:
        return read_json(path, "a dataset file")
    except OMGError as exc:
        raise DatasetError(f"unreadable: {exc}") from None


def _verify_file(root: Path, name: str, record: dict[str, Any], *, mode: str) -> None:
    """Size and hash of a manifest-listed file; ``name`` must stay inside ``root`` (checked before any stat)."""
    from omg_core.integrity import file_sha256, verified_once
    from omg_core.limits import path_confined

    try:
        path = path_confined(name, root, "manifest file entry")
    except UntrustedFileError as exc:
        raise DatasetError(str(exc)) from None
    if not path.is_file():
        raise DatasetIncompleteError(f"{root / name}: listed in the manifest but missing")
    if mode == "none":
        return
    size = path.stat().st_size
    if size != record.get("size"):
        raise DatasetIncompleteError(f"{root / name}: {size} bytes, the manifest says {record.get('size')} (truncated?)")
    if mode == "quick":
        same = quick_sha256(path) == record.get("quick_sha256")
    elif mode == "once":
        same = verified_once(path, str(record.get("sha256")))
    else:
        same = file_sha256(path) == record.get("sha256")
    if not same:
        raise DatasetIncompleteError(
            f"{root / name}: content differs from the manifest's SHA-256 (file changed or damaged; "
            "`omg data verify` checks every file)"
        )


# --------------------------------------------------------------------------- writing


@dataclass
class ClipArrays:
    """What one clip stores: its motion, and its recorded signals by shard kind (``NAME`` (T, C) float32,
    ``NAME_mask`` (T,) bool); a signal a clip lacks is stored as zeros / False."""

    qpos: np.ndarray  # (T, 36) float32
    world: np.ndarray  # (T, 125) float32
    signals: dict[str, np.ndarray] = field(default_factory=dict)

    def kind(self, kind: str) -> np.ndarray | None:
        """The array stored as shard kind ``kind`` (None: absent, stored as zeros)."""
        if kind in SHARD_KINDS:
            return getattr(self, kind)
        return self.signals.get(kind)


@dataclass
class StagedClip:
    """A clip ready to be stored: its metadata (without placement) and how to get its arrays."""

    meta: dict[str, Any]
    arrays: Callable[[], ClipArrays]


def _place(frames: Sequence[int], shard_frames: int) -> list[tuple[int, int]]:
    """(shard, row) of each clip: back to back, a new shard when the next clip would not fit."""
    placements, shard, row = [], 0, 0
    for count in frames:
        if row and row + count > shard_frames:
            shard, row = shard + 1, 0
        placements.append((shard, row))
        row += count
    return placements


def _write_shards(
    root: Path,
    clips: Sequence[StagedClip],
    placements: list[tuple[int, int]],
    kinds: tuple[str, ...],
    signals: dict[str, int],
) -> int:
    num_shards = (placements[-1][0] + 1) if placements else 0
    (root / SHARDS_DIR).mkdir(parents=True, exist_ok=True)
    for shard in range(num_shards):
        members = [i for i, (s, _) in enumerate(placements) if s == shard]
        rows = sum(int(clips[i].meta["frames"]) for i in members)
        outputs: dict[str, tuple[Path, np.ndarray]] = {}
        for kind in kinds:
            dtype, channels = _kind_layout(kind, signals)
            final = root / shard_name(kind, shard)
            temp = final.with_name(f".{final.name}.{uuid.uuid4().hex}.tmp")
            shape = (rows, channels) if channels is not None else (rows,)
            target = np.lib.format.open_memmap(temp, mode="w+", dtype=dtype, shape=shape)
            outputs[kind] = (temp, target)
            with open(temp, "r+b") as handle:  # a full disk fails here, not as SIGBUS on a mapped page
                preallocate(handle.fileno(), target.offset + target.nbytes, final)
        try:
            for i in members:
                row, frames = placements[i][1], int(clips[i].meta["frames"])
                arrays = clips[i].arrays()
                for kind, (_, target) in outputs.items():
                    value = arrays.kind(kind)
                    if value is None:
                        target[row : row + frames] = 0  # absent modality: zeros, mask False
                    else:
                        target[row : row + frames] = value
            for kind, (temp, target) in outputs.items():
                target.flush()
                del target
                os.chmod(temp, 0o666 & ~_umask())
                os.replace(temp, root / shard_name(kind, shard))
        finally:
            for temp, _ in outputs.values():
                with contextlib.suppress(FileNotFoundError):
                    temp.unlink()
    return num_shards


def write_dataset(
    out: Path,
    *,
    clips: Sequence[StagedClip],
    segments: np.ndarray,
    caption_sets: list[list[str]],
    report: BuildReport,
    manifest: dict[str, Any],
    shard_frames: int,
    stats_max_windows: int | None,
    overwrite: bool = False,
    on_stage: Callable[[str], None] | None = None,
    inputs: Sequence[str | os.PathLike[str]] = (),
) -> Path:
    """Write a complete dataset into ``<out>.partial`` and move it to ``out``.

    ``manifest`` holds the caller's fields (build options, sources, robot,
    window, fps); this adds counts, file records and the completion flag.
    Anything already in ``<out>.partial`` other than a ``cache/`` folder is
    replaced. ``out`` may replace only an omg dataset, and never one of ``inputs``
    (:func:`~omg_core.fileio.check_replaceable`). Returns ``out``.
    """
    out = Path(out)
    check_replaceable(
        out, overwrite=overwrite, is_ours=is_dataset_dir, inputs=inputs, what="dataset", error=DatasetOverwriteError
    )
    if not clips:
        raise DatasetError(f"{out}: no clip passed validation; nothing to write (see the rejections)")
    stage = on_stage or (lambda name: None)
    work = partial_dir(out)
    work.mkdir(parents=True, exist_ok=True)
    for stale in (MANIFEST_FILE, SHARDS_DIR):
        target = work / stale
        if target.is_dir():
            shutil.rmtree(target)
        elif target.exists():
            target.unlink()

    stage("shards")
    kinds: tuple[str, ...] = ("qpos", "world")
    manifest = dict(manifest)
    declared = manifest.pop("signals", None) or {}
    signal_records: dict[str, Any] = {}
    for c in clips:  # in name order; a signal no installed plugin describes is recorded by its stored width
        for name, stored in sorted(c.meta["modalities"].get("signals", {}).items()):
            channels = int(stored["channels"])
            record = signal_records.setdefault(
                name, declared.get(name) or {"channels": channels, "dtype": "float32", "description": ""}
            )
            if int(record["channels"]) != channels:
                raise DatasetError(
                    f"{out}: clip {c.meta['id']} stores signal {name!r} with {channels} channels, other clips or the "
                    f"signal's modality {record['channels']}"
                )
    signal_records = dict(sorted(signal_records.items()))
    present = list(signal_records)
    signal_channels = {name: int(record["channels"]) for name, record in signal_records.items()}
    kinds += tuple(kind for name in present for kind in (name, f"{name}_mask"))
    placements = _place([int(c.meta["frames"]) for c in clips], shard_frames)
    num_shards = _write_shards(work, clips, placements, kinds, signal_channels)
    metas = [{**c.meta, "shard": s, "row": r} for c, (s, r) in zip(clips, placements)]

    segments = np.asarray(segments, dtype=np.int64).reshape(-1, 4)  # (S, 4)
    write_json_atomic(work / CLIPS_FILE, metas)
    write_npy_atomic(work / SEGMENTS_FILE, segments)
    write_json_atomic(work / CAPTIONS_FILE, caption_sets)
    report_dict = report.to_dict()
    write_json_atomic(work / REPORT_FILE, report_dict)

    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "omg_version": __version__,
        **_created(),
        **manifest,
        "num_shards": num_shards,
        "shard_kinds": list(kinds),
        **({"signals": signal_records} if signal_records else {}),
        "report": {
            k: report_dict[k] for k in ("num_rejected", "rejection_counts", "num_issues", "num_dropped_segments")
        },
    }
    manifest["counts"] = {"clips": len(metas), "segments": int(segments.shape[0])}
    store = DatasetStore(work, manifest, metas, segments, caption_sets)

    stage("statistics")
    from omg_core.data.windows import feature_statistics  # windows builds on this module

    accumulator, used = feature_statistics(store, split="train", max_windows=stats_max_windows)
    accumulator.to_normalizer().save(work / NORMALIZER_FILE)  # μ, σ and the data range of the train split
    summary = store.summary()
    manifest["counts"].update(
        {
            "frames": summary["frames"],
            "hours": summary["hours"],
            "windows": {name: summary["splits"][name]["windows"] for name in SPLITS},
            "split_clips": {name: summary["splits"][name]["clips"] for name in SPLITS},
        }
    )
    manifest["normalizer"] = {"split": "train", "windows": used, "frames": accumulator.count}

    stage("manifest")
    names = [CLIPS_FILE, SEGMENTS_FILE, CAPTIONS_FILE, REPORT_FILE, NORMALIZER_FILE]
    names += [shard_name(kind, shard) for shard in range(num_shards) for kind in kinds]
    manifest["files"] = {name: file_record(work / name) for name in names}
    manifest["complete"] = True
    from omg_core.data.manifest import manifest_digest

    manifest["digest"] = manifest_digest(manifest)
    write_json_atomic(work / MANIFEST_FILE, manifest)
    finish_partial(work, out, overwrite=overwrite)
    return out


def _created() -> dict[str, str]:
    """A build time only when ``SOURCE_DATE_EPOCH`` gives one: builds are byte-reproducible by default."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH", "").strip()
    if not epoch.isdigit():
        return {}
    from datetime import datetime, timezone

    return {"created": datetime.fromtimestamp(int(epoch), timezone.utc).isoformat(timespec="seconds")}


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def finish_partial(work: Path, out: Path, *, overwrite: bool) -> None:
    """Drop the build cache and move a finished ``work`` directory to ``out`` (replacing a dataset if allowed)."""
    cache = work / "cache"
    if cache.exists():
        shutil.rmtree(cache)
    umask = _umask()
    for path in work.rglob("*"):  # temp files are created 0600; a dataset is shared like any other output
        if path.is_file():
            path.chmod(0o666 & ~umask)
    check_replaceable(out, overwrite=overwrite, is_ours=is_dataset_dir, error=DatasetOverwriteError)
    replace_directory(work, out, is_ours=is_dataset_dir, error=DatasetOverwriteError)
    fsync_directory(out.parent)


def subset_dataset(
    dataset: str | os.PathLike[str] | DatasetStore,
    out: str | os.PathLike[str],
    keep: Sequence[str],
    *,
    rejected: Sequence[Any] = (),
    step: str = "subset",
    details: dict[str, Any] | None = None,
    overwrite: bool = False,
) -> Path:
    """A new dataset at ``out`` with only the clips ``keep`` of ``dataset`` (e.g. after a simulation filter).

    Clips keep their splits, segments and captions; shards are rewritten and the
    normalizer is recomputed on the remaining training windows. Every clip left
    out is reported: ``rejected`` (:class:`~omg_core.data.records.Rejection`, with
    the step's own kinds and reasons) explains some; any other clip left out is
    recorded with kind ``step``. The manifest names the parent dataset and ``details``.
    """
    from omg_core.data.records import Rejection

    store = dataset if isinstance(dataset, DatasetStore) else DatasetStore.open(dataset)
    keep_set = set(keep)
    unknown = sorted(keep_set - set(store.clip_ids))
    if unknown:
        raise DatasetError(f"{store.root}: no such clips: {unknown[:5]}{' ...' if len(unknown) > 5 else ''}")
    explained = {r.clip for r in rejected}
    report = store.report()
    report.rejected.extend(rejected)
    for clip_id in store.clip_ids:
        if clip_id not in keep_set and clip_id not in explained:
            source = store.clips[store.clip_index[clip_id]]["source"]
            report.rejected.append(Rejection(clip_id, source, str(store.root), step, f"removed by {step}"))
    kept = [n for n, clip_id in enumerate(store.clip_ids) if clip_id in keep_set]
    renumber = {old: new for new, old in enumerate(kept)}

    def arrays(number: int) -> ClipArrays:
        def load(kind: str) -> np.ndarray | None:
            return store.clip_array(kind, number) if kind in store.shard_kinds else None

        signals = {kind: load(kind) for kind in store.shard_kinds if kind not in SHARD_KINDS}
        return ClipArrays(
            qpos=load("qpos"),
            world=load("world"),
            signals={kind: value for kind, value in signals.items() if value is not None},
        )

    staged = [
        StagedClip({k: v for k, v in store.clips[n].items() if k not in ("shard", "row")}, lambda n=n: arrays(n))
        for n in kept
    ]
    rows = store.segments[np.isin(store.segments[:, 0], kept)].copy()
    rows[:, 0] = [renumber[int(c)] for c in rows[:, 0]]
    parent = store.manifest
    options = parent.get("build_options", {})
    manifest = {
        key: parent[key]
        for key in ("build_options", "sources", "robot", "fps", "window", "split", "signals")
        if key in parent
    }
    manifest["derived_from"] = {
        "path": str(store.root.resolve()),
        "manifest_sha256": hashlib.sha256((store.root / MANIFEST_FILE).read_bytes()).hexdigest(),
        "step": step,
        "details": details or {},
        "kept_clips": len(kept),
        "removed_clips": len(store.clips) - len(kept),
    }
    manifest["build_key"] = hashlib.sha256(json.dumps(manifest, sort_keys=True).encode("utf-8")).hexdigest()
    return write_dataset(
        Path(out),
        clips=staged,
        segments=rows,
        caption_sets=store.caption_sets,
        report=report,
        manifest=manifest,
        shard_frames=int(options.get("shard_frames", 1 << 22)),
        stats_max_windows=options.get("stats_max_windows", 100_000),
        overwrite=overwrite,
        inputs=[store.root],
    )
