"""``build_dataset``: ingest -> validate -> segment -> store, resumably.

Per clip, the expensive part (read, resample, validate, forward kinematics)
runs once and is cached in ``<out>.partial/cache/<key>.{npz,json}``, keyed by
the SHA-256 of every file that defines the clip, its captions entry, the
options that shape it and the robot model. A killed build rerun with the same
command reuses every finished clip; rejected clips are cached too. When all
clips are done the dataset is assembled in ``<out>.partial`` and moved to
``<out>`` in one rename (see :mod:`omg_core.data.store`).

Splits are by *group* (the clip, or for LeRobot the source sequence its
episode came from): a group is in ``val`` when
``sha256("<seed>:<group>")`` read as a number in [0, 1) is below
``val_fraction``. A clip's split never depends on which other clips exist.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from omg_core.data.canonical import world_features
from omg_core.data.errors import ClipRejected, DatasetError, DatasetOverwriteError, SourceError
from omg_core.data.options import BuildOptions
from omg_core.data.records import Rejection, SourceClip, SourceItem, TextSpan
from omg_core.data.segment import segment_clip
from omg_core.data.signals import signal_arrays
from omg_core.data.sidecars import file_sha256
from omg_core.data.sources import SourceReader, open_source
from omg_core.data.store import (
    MANIFEST_FILE,
    SPLITS,
    ClipArrays,
    DatasetStore,
    StagedClip,
    finish_partial,
    is_dataset_dir,
    partial_dir,
    write_dataset,
    write_json_atomic,
)
from omg_core.data.validate import BuildReport, DroppedSegment, apply_joint_limits, check_jumps, rejection_from_error
from omg_core.errors import InputFileError, LimitExceededError, MotionFormatError
from omg_core.fileio import atomic_write, check_replaceable
from omg_core.locking import DirectoryLock
from omg_core.motion.features import FEATURE_CODEC, FEATURE_DIM
from omg_core.motion.g1 import G1
from omg_core.motion.validation import ValidationReport

__all__ = ["CACHE_VERSION", "BuildResult", "Progress", "build_dataset", "prepare_clip", "split_of"]

CACHE_VERSION = 1
_FK_CHUNK = 1 << 15  # frames per forward-kinematics call (bounds memory on hour-long clips)

Progress = Callable[[str, int, int, str], None]
"""``progress(stage, done, total, label)``; stages: ``clips``, ``shards``, ``statistics``, ``manifest``."""


@dataclass
class BuildResult:
    """What a build produced: the dataset path, its summary, the report and how much work was reused."""

    path: Path
    summary: dict[str, Any]
    report: BuildReport
    processed: int  # clips read and validated in this run
    cached: int  # clips taken from the cache of an interrupted run

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "processed": self.processed,
            "cached": self.cached,
            "summary": self.summary,
            "report": self.report.to_dict(),
        }


def split_of(group: str, seed: int, val_fraction: float) -> str:
    """``val`` if the seeded hash of ``group`` falls below ``val_fraction``, else ``train``."""
    digest = hashlib.sha256(f"{seed}:{group}".encode()).digest()
    return "val" if int.from_bytes(digest[:8], "big") / 2.0**64 < val_fraction else "train"


class _Hashes:
    """File SHA-256s, each file hashed once per build."""

    def __init__(self) -> None:
        self._known: dict[Path, str] = {}

    def __call__(self, path: Path) -> str:
        path = Path(path).resolve()
        if path not in self._known:
            self._known[path] = file_sha256(path)
        return self._known[path]


def prepare_clip(clip: SourceClip, g1: G1, options: BuildOptions) -> tuple[ClipArrays, dict[str, Any]]:
    """Robot-level validation and the stored arrays of one clip: qpos and world features (FK), modalities.

    Raises :class:`ClipRejected` for jumps and (policy ``reject``) joint-limit violations.
    """
    qpos = clip.motion.qpos.astype(np.float64)
    label = clip.clip_id
    report = ValidationReport(source=label)
    qpos = apply_joint_limits(qpos, g1, options.validation, report, source=label)
    check_jumps(qpos, clip.motion.fps, g1, options.validation, source=label)
    world = np.empty((qpos.shape[0], FEATURE_DIM), dtype=np.float32)
    for begin in range(0, qpos.shape[0], _FK_CHUNK):
        chunk = torch.from_numpy(qpos[begin : begin + _FK_CHUNK])
        world[begin : begin + chunk.shape[0]] = world_features(chunk, g1).to(torch.float32).numpy()
    arrays = ClipArrays(
        qpos=qpos.astype(np.float32),
        world=world,
        signals=signal_arrays(clip.signals),
    )
    issues = [issue.to_dict() for issue in (*clip.issues, *report.issues)]
    meta: dict[str, Any] = {
        "id": clip.clip_id,
        "source": clip.source,
        "group": clip.group,
        "fps": clip.motion.fps,
        "frames": clip.num_frames,
        "captions": list(clip.captions),
        "category": clip.category,
        "text_spans": [span.to_dict() for span in clip.text_spans],
        "phrase_cuts": list(clip.phrase_cuts),
        "audio_ref": clip.audio.to_dict() if clip.audio is not None else None,
        "sidecars": clip.sidecars,
        "files": [str(path) for path in clip.files],
        "meta": clip.meta,
        "issues": issues,
        "modalities": {
            "text": bool(clip.captions or clip.text_spans),
            "signals": {
                name: {"frames": int(stored.mask.sum()), "channels": int(stored.values.shape[1])}
                for name, stored in sorted(clip.signals.items())
            },
        },
    }
    return arrays, meta


# --------------------------------------------------------------------------- cache


_SIGNAL_PREFIX = "signal."  # cache .npz member names of plugin signals (never a ClipArrays field name)


class _ClipCache:
    """``<key>.json`` (metadata or a rejection) marks an entry complete; ``<key>.npz`` holds its arrays."""

    def __init__(self, root: Path) -> None:
        self.root = root
        root.mkdir(parents=True, exist_ok=True)

    def get(self, key: str) -> dict[str, Any] | None:
        path = self.root / f"{key}.json"
        if not path.is_file():
            return None
        try:
            entry = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            return None  # damaged entry: redo the clip
        if "rejected" not in entry and not (self.root / f"{key}.npz").is_file():
            return None
        return entry

    def arrays(self, key: str) -> ClipArrays:
        with np.load(self.root / f"{key}.npz", allow_pickle=False) as data:
            found = {name: data[name] for name in data.files}
        signals = {name[len(_SIGNAL_PREFIX) :]: found.pop(name) for name in list(found) if name.startswith(_SIGNAL_PREFIX)}
        return ClipArrays(**found, signals=signals)

    def put(self, key: str, arrays: ClipArrays | None, entry: dict[str, Any]) -> None:
        if arrays is not None:
            payload = {k: v for k, v in vars(arrays).items() if v is not None and k != "signals"}
            payload.update({_SIGNAL_PREFIX + name: value for name, value in arrays.signals.items()})
            with atomic_write(self.root / f"{key}.npz") as handle:
                np.savez(handle, **payload)
        write_json_atomic(self.root / f"{key}.json", entry)


def _item_key(item: SourceItem, hashes: _Hashes, options: BuildOptions, robot_sha: str) -> str:
    key = {
        "version": CACHE_VERSION,
        "clip": item.clip_id,
        "source": item.source,
        "files": [hashes(path) for path in item.files],
        "extra": item.extra,
        "options": options.clip_key(),
        "robot": robot_sha,
        "feature_codec": FEATURE_CODEC,  # staged world features hold the root 6D in this convention
    }
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode("utf-8")).hexdigest()[:32]


# --------------------------------------------------------------------------- build


def build_dataset(
    sources: Sequence[str | Path],
    out: str | Path,
    options: BuildOptions | None = None,
    *,
    overwrite: bool = False,
    progress: Progress | None = None,
) -> BuildResult:
    """Build a dataset at ``out`` from ``sources`` (folders, files or LeRobot roots).

    Every clip that fails validation is left out and listed, with its reason,
    in the returned report (also ``report.json`` in the dataset). Raises
    :class:`SourceError` for an unreadable source as a whole and
    :class:`DatasetError` if ``out`` exists (without ``overwrite``) or no
    clip survives.
    """
    options = options or BuildOptions()
    out = Path(out)
    if not sources:
        raise SourceError("no sources given")
    inputs = [Path(s) for s in sources] + ([Path(options.captions)] if options.captions is not None else [])
    check_replaceable(
        out, overwrite=overwrite, is_ours=is_dataset_dir, inputs=inputs, what="dataset", error=DatasetOverwriteError
    )
    work = partial_dir(out)
    work.mkdir(parents=True, exist_ok=True)
    with DirectoryLock(work, what="dataset build"):  # one builder per --out; released however the process ends
        return _build_locked(sources, out, work, options, inputs=inputs, overwrite=overwrite, progress=progress)


def _build_locked(
    sources: Sequence[str | Path],
    out: Path,
    work: Path,
    options: BuildOptions,
    *,
    inputs: list[Path],
    overwrite: bool,
    progress: Progress | None,
) -> BuildResult:
    report_progress = progress or (lambda stage, done, total, label: None)
    g1 = G1.load(options.robot)
    hashes = _Hashes()
    robot_sha = hashes(g1.mjcf_path)
    readers: list[SourceReader] = [open_source(Path(s), options) for s in sources]

    build_key = hashlib.sha256(
        json.dumps(
            {"options": options.model_dump(mode="json"), "sources": [str(r.root) for r in readers], "robot": robot_sha},
            sort_keys=True,
        ).encode("utf-8")
    ).hexdigest()
    finished = _finished_partial(work, build_key)
    if finished:
        finish_partial(work, out, overwrite=overwrite)
        store = DatasetStore.open(out)
        return BuildResult(out, store.summary(), store.report(), processed=0, cached=len(store.clips))

    cache = _ClipCache(work / "cache")
    report = BuildReport()
    staged_meta: list[tuple[str, dict[str, Any]]] = []
    seen: dict[str, str] = {}
    work_items = [(reader, item) for reader in readers for item in reader.items()]
    processed = cached = 0
    for done, (reader, item) in enumerate(work_items):
        report_progress("clips", done, len(work_items), item.clip_id)
        if item.clip_id in seen:
            report.rejected.append(
                Rejection(
                    item.clip_id,
                    item.source,
                    item.label,
                    "duplicate_clip",
                    f"{item.label}: clip id {item.clip_id!r} is already taken by {seen[item.clip_id]}",
                )
            )
            continue
        seen[item.clip_id] = item.label
        try:
            key = _item_key(item, hashes, options, robot_sha)
        except OSError as exc:
            report.rejected.append(
                Rejection(item.clip_id, item.source, item.label, "unreadable", f"{item.label}: {exc}")
            )
            continue
        entry = cache.get(key)
        if entry is not None:
            cached += 1
        else:
            processed += 1
            try:
                clip = reader.load(item)
                arrays, meta = prepare_clip(clip, g1, options)
                entry = {"meta": meta}
                cache.put(key, arrays, entry)
            except (ClipRejected, MotionFormatError, LimitExceededError, InputFileError) as exc:
                entry = {"rejected": rejection_from_error(item, exc).to_dict()}
                cache.put(key, None, entry)
        if "rejected" in entry:
            report.rejected.append(Rejection.from_dict(entry["rejected"]))
        else:
            staged_meta.append((key, entry["meta"]))
            report.issues.extend({"clip": item.clip_id, **issue} for issue in entry["meta"]["issues"])
    report_progress("clips", len(work_items), len(work_items), "")

    staged, segments, caption_sets = _segment_all(staged_meta, cache, options, report)
    manifest = {
        "build_key": build_key,
        "build_options": options.model_dump(mode="json"),
        "sources": [reader.identity(hashes) for reader in readers],
        "robot": {"mjcf": str(g1.mjcf_path), "sha256": robot_sha},
        "fps": options.fps,
        "window": {"history": options.window.history, "future": options.window.future},
        "split": {
            "method": "sha256('<seed>:<group>') as a fraction of 2**64 < val_fraction -> val",
            "seed": options.seed,
            "val_fraction": options.val_fraction,
        },
        "world_features": "[root pos, root rot6d (rows 0, 1), 29 joints, 29 FK link positions] in the world frame, "
        "125 channels in the canonical feature layout; canonicalized per window at load time",
        "feature_codec": FEATURE_CODEC,
        # every installed signal; write_dataset keeps those some clip has
        "signals": {
            name: spec.describe() for reader in readers for name, spec in sorted(getattr(reader, "signals", {}).items())
        },
    }
    write_dataset(
        out,
        clips=staged,
        segments=segments,
        caption_sets=caption_sets,
        report=report,
        manifest=manifest,
        shard_frames=options.shard_frames,
        stats_max_windows=options.stats_max_windows,
        overwrite=overwrite,
        on_stage=lambda stage: report_progress(stage, 0, 1, stage),
        inputs=inputs,
    )
    store = DatasetStore.open(out)
    return BuildResult(out, store.summary(), report, processed=processed, cached=cached)


def _finished_partial(work: Path, build_key: str) -> bool:
    """A previous run wrote the manifest but was killed before the final rename."""
    if not (work / MANIFEST_FILE).is_file():
        return False
    try:
        store = DatasetStore.open(work)
    except DatasetError:
        return False
    return store.manifest.get("build_key") == build_key


def _segment_all(
    staged_meta: list[tuple[str, dict[str, Any]]], cache: _ClipCache, options: BuildOptions, report: BuildReport
) -> tuple[list[StagedClip], np.ndarray, list[list[str]]]:
    """Split assignment, segmentation and caption sets of every accepted clip."""
    staged: list[StagedClip] = []
    rows: list[tuple[int, int, int, int]] = []
    caption_sets: list[list[str]] = []
    set_number: dict[tuple[str, ...], int] = {}
    for number, (key, meta) in enumerate(staged_meta):
        meta = {**meta, "split": split_of(meta["group"], options.seed, options.val_fraction)}
        spans = tuple(TextSpan(s["start"], s["end"], tuple(s["captions"])) for s in meta["text_spans"])
        kept, dropped = segment_clip(
            meta["frames"],
            meta["fps"],
            captions=tuple(meta["captions"]),
            text_spans=spans,
            phrase_cuts=tuple(meta["phrase_cuts"]),
            options=options.segment,
            min_frames=options.window.future,  # the history is clamped at the segment's start
        )
        for segment in kept:
            caption_set = -1
            if segment.captions:
                caption_set = set_number.setdefault(segment.captions, len(caption_sets))
                if caption_set == len(caption_sets):
                    caption_sets.append(list(segment.captions))
            rows.append((number, segment.start, segment.end, caption_set))
        report.dropped_segments.extend(DroppedSegment(meta["id"], s.start, s.end, why) for s, why in dropped)
        meta["segments"] = len(kept)
        staged.append(StagedClip(meta, lambda key=key: cache.arrays(key)))
    segments = np.array(rows, dtype=np.int64).reshape(-1, 4)  # (S, 4)
    if not any(meta["split"] == SPLITS[0] for meta in (c.meta for c in staged)) and staged:
        raise DatasetError(
            f"every clip landed in the val split (val_fraction {options.val_fraction}); lower it or change the seed"
        )
    return staged, segments, caption_sets
