"""Source readers: g1-moves CSV folders, qpos36 ``.npz`` folders and OMG-Data LeRobot v3 roots.

A reader lists its clips as :class:`~omg_core.data.records.SourceItem` before
reading any of them (so a resumed build can skip cached clips) and loads one
clip at a time as a :class:`~omg_core.data.records.SourceClip`. Per-clip
problems raise :class:`~omg_core.data.errors.ClipRejected` or
:class:`~omg_core.errors.MotionFormatError` (the build records them and goes
on); problems with the whole source raise :class:`~omg_core.data.errors.SourceError`.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

from omg_core.data.errors import ClipRejected, SourceError
from omg_core.data.options import BuildOptions, SourceFormat
from omg_core.data.records import SourceClip, SourceItem
from omg_core.data.sidecars import (
    CaptionEntry,
    ClipSidecar,
    load_sidecar,
    read_captions_file,
    sidecar_path,
)
from omg_core.data.signals import build_signals, find_signal_files, read_signal
from omg_core.motion.io import DEFAULT_FPS, G1_MOVES_FPS, load_motion
from omg_core.motion.validation import ValidationReport

__all__ = [
    "CAPTIONS_FILENAME",
    "FileHasher",
    "MotionFileSource",
    "SourceReader",
    "detect_source_format",
    "open_source",
]

CAPTIONS_FILENAME = "captions.json"

FileHasher = Callable[[Path], str]


class SourceReader(Protocol):
    """What the build needs from a source."""

    name: str
    format: str
    root: Path

    def items(self) -> list[SourceItem]: ...

    def load(self, item: SourceItem) -> SourceClip: ...

    def identity(self, hasher: FileHasher) -> dict[str, Any]: ...


def _motion_files(root: Path, suffix: str) -> list[Path]:
    return sorted(
        p for p in root.rglob(f"*{suffix}") if p.is_file() and not any(part.startswith(".") for part in p.parts)
    )


def detect_source_format(path: Path) -> SourceFormat:
    """``lerobot`` for a root with ``meta/info.json``; otherwise by the motion files' suffix."""
    path = Path(path)
    if not path.exists():
        raise SourceError(
            f"source {path}: no such file or folder (it does not exist); give a folder of g1-moves CSVs or qpos .npz "
            "files, one such file, or a LeRobot v3 root"
        )
    if path.is_file():
        suffix = path.suffix.lower()
        if suffix == ".csv":
            return "g1-csv"
        if suffix == ".npz":
            return "qpos-npz"
        raise SourceError(f"{path}: cannot tell the format from suffix {suffix!r}; pass --format")
    if (path / "meta" / "info.json").is_file():
        return "lerobot"
    has_csv = bool(_motion_files(path, ".csv"))
    has_npz = bool(_motion_files(path, ".npz"))
    if has_csv and has_npz:
        raise SourceError(f"{path}: holds both .csv and .npz motion files; pass --format g1-csv or qpos-npz")
    if has_csv:
        return "g1-csv"
    if has_npz:
        return "qpos-npz"
    raise SourceError(f"{path}: no motion files (.csv, .npz) and no LeRobot meta/info.json")


class MotionFileSource:
    """A folder (or one file) of g1-moves CSVs or qpos36 ``.npz`` files, with optional captions and sidecars.

    Clip ids are ``<folder name>/<path relative to the folder, without suffix>``;
    captions are looked up by that relative name (or the file stem).
    """

    def __init__(
        self,
        root: Path,
        format: SourceFormat,
        options: BuildOptions,
        captions: dict[str, CaptionEntry] | None = None,
        captions_path: Path | None = None,
    ) -> None:
        if format not in ("g1-csv", "qpos-npz"):
            raise SourceError(f"MotionFileSource reads g1-csv or qpos-npz, not {format!r}")
        self.root = Path(root).resolve()
        self.format = format
        self.options = options
        suffix = ".csv" if format == "g1-csv" else ".npz"
        if self.root.is_file():
            self._base = self.root.parent
            self._files = [self.root]
        elif self.root.is_dir():
            self._base = self.root
            self._files = _motion_files(self.root, suffix)
        else:
            raise SourceError(f"source {root}: no such file or folder (it does not exist)")
        if not self._files:
            raise SourceError(f"{root}: no {suffix} files for format {format}")
        self.name = self._base.name
        if captions is None and captions_path is None and (self._base / CAPTIONS_FILENAME).is_file():
            captions_path = self._base / CAPTIONS_FILENAME  # the folder's own captions table
        if captions is None and captions_path is not None:
            captions = read_captions_file(captions_path)
        self.captions = captions or {}
        self.captions_path = Path(captions_path).resolve() if captions_path is not None else None
        self.signals, self.signal_folders = build_signals(options.modality_data)

    def _clip_name(self, path: Path) -> str:
        return path.relative_to(self._base).with_suffix("").as_posix()

    def _signal_files(self, path: Path, sidecar_entries: dict[str, Any] | None) -> dict[str, Any]:
        return find_signal_files(path, self._clip_name(path), self.signals, self.signal_folders, sidecar_entries)

    def _caption_entry(self, path: Path) -> CaptionEntry | None:
        return self.captions.get(self._clip_name(path)) or self.captions.get(path.stem)

    def items(self) -> list[SourceItem]:
        items = []
        for path in self._files:
            files = [path]
            sidecar = sidecar_path(path)
            if sidecar.is_file():
                files.append(sidecar)
                files.extend(_sidecar_references(sidecar))
            found = self._signal_files(path, None)
            files.extend(where.path for name, where in sorted(found.items()) if where.path not in files)
            entry = self._caption_entry(path)
            extra: dict[str, Any] = {"format": self.format}
            if self.signals:  # what a clip's stored signals become depends on the installed signal specs
                extra["signals"] = {name: spec.describe() for name, spec in sorted(self.signals.items())}
            if entry is not None:
                extra["captions"] = list(entry.captions)
                extra["category"] = entry.category
            items.append(SourceItem(f"{self.name}/{self._clip_name(path)}", self.name, str(path), tuple(files), extra))
        return items

    def load(self, item: SourceItem) -> SourceClip:
        path = Path(item.label)
        report = ValidationReport(source=str(path))
        options = self.options
        if self.format == "g1-csv":
            source_fps = options.source_fps or G1_MOVES_FPS
        else:
            source_fps = options.source_fps  # None: the file's fps key, else 30
        motion = load_motion(
            path,
            format=self.format,
            fps=options.fps,
            source_fps=source_fps,
            min_frames=options.window.length,
            quat_tolerance=options.validation.quat_tolerance,
            report=report,
        )
        native_fps = float(motion.meta.get("source", {}).get("fps", source_fps or DEFAULT_FPS))
        captions = tuple(item.extra.get("captions") or ())
        clip = SourceClip(
            clip_id=item.clip_id,
            source=item.source,
            group=item.clip_id,
            motion=motion,
            captions=captions,
            category=item.extra.get("category"),
            files=(path,),
            meta={"format": self.format, "source_fps": native_fps, "source_frames": motion.meta["source"]["frames"]},
            issues=list(report.issues),
        )
        sidecar = sidecar_path(path)
        if sidecar.is_file():
            loaded = load_sidecar(sidecar, num_frames=motion.num_frames, fps=motion.fps, motion_source_fps=native_fps)
            if loaded.group is not None:  # a derived copy shares its take's split
                clip.group = f"{item.source}/{loaded.group}"
            clip.text_spans = loaded.text_spans
            clip.phrase_cuts = loaded.phrase_cuts
            clip.audio = loaded.audio
            clip.files = (path, *loaded.files)
            clip.sidecars = {"path": str(sidecar), **(loaded.description or {})}
            unknown = sorted(set(loaded.signal_files) - set(self.signals))
            if unknown:
                raise ClipRejected(
                    "sidecar",
                    f"{sidecar}: field signals.{unknown[0]}: no installed modality stores a signal {unknown[0]!r} "
                    f"(installed signals: {', '.join(sorted(self.signals)) or 'none'}; see omg plugins list)",
                    column=f"signals.{unknown[0]}",
                )
            signal_files = self._signal_files(path, loaded.signal_files)
        else:
            signal_files = self._signal_files(path, None)
        for name, where in sorted(signal_files.items()):
            clip.signals[name] = read_signal(
                self.signals[name], where, num_frames=motion.num_frames, fps=motion.fps, motion_source_fps=native_fps
            )
            if where.path not in clip.files:
                clip.files = (*clip.files, where.path)
            clip.sidecars.setdefault("signals", {})[name] = {"path": str(where.path), "fps": where.fps or native_fps}
        return clip

    def identity(self, hasher: FileHasher) -> dict[str, Any]:
        files = {p.relative_to(self._base).as_posix(): hasher(p) for p in self._files}
        for path in self._files:
            sidecar = sidecar_path(path)
            if sidecar.is_file():
                for extra in (sidecar, *_sidecar_references(sidecar)):
                    files[_relative_or_absolute(extra, self._base)] = hasher(extra)
        identity: dict[str, Any] = {
            "name": self.name,
            "format": self.format,
            "path": str(self.root),
            "num_files": len(self._files),
            "files": files,
            "tree_sha256": _tree_hash(files),
        }
        if self.captions_path is not None:
            identity["captions"] = {"path": str(self.captions_path), "sha256": hasher(self.captions_path)}
        return identity


def _relative_or_absolute(path: Path, base: Path) -> str:
    try:
        return path.resolve().relative_to(base).as_posix()
    except ValueError:
        return str(path.resolve())


def _sidecar_references(sidecar: Path) -> list[Path]:
    """Files a sidecar points at (for hashing); a malformed sidecar yields none (loading rejects the clip)."""
    try:
        spec = ClipSidecar.model_validate_json(sidecar.read_bytes())
    except (OSError, ValueError):
        return []
    names = []
    if spec.audio is not None:
        names += [n for n in (spec.audio.path, spec.audio.features) if n is not None]
    if spec.human_ref is not None:
        names.append(spec.human_ref.path)
    names += [ref.path for _, ref in sorted(spec.signals.items())]
    paths = [(sidecar.parent / n).resolve() for n in names]
    return [p for p in paths if p.is_file()]


def _tree_hash(files: dict[str, str]) -> str:
    """One hash over (relative path, content hash) pairs: the identity of a source folder."""
    return hashlib.sha256(json.dumps(sorted(files.items())).encode("utf-8")).hexdigest()


def open_source(path: Path, options: BuildOptions) -> SourceReader:
    """The reader for ``path`` (format from ``options.format`` or detected)."""
    path = Path(path)
    fmt = options.format or detect_source_format(path)
    captions = read_captions_file(options.captions) if options.captions is not None else None
    if fmt == "lerobot":
        from omg_core.data.lerobot import LeRobotSource

        return LeRobotSource(path, options, captions=captions)
    return MotionFileSource(path, fmt, options, captions=captions, captions_path=options.captions)
