"""Reader for the OMG-Data release layout: a LeRobotDataset v3 root, read with pyarrow.

Layout read (LeRobot v3, "file-based" chunks)::

    ROOT/meta/info.json                         fps, features, codebase_version (v3.x)
    ROOT/meta/tasks.parquet                     task_index -> task string (column "task" or the pandas index)
    ROOT/meta/episodes/chunk-*/file-*.parquet   one row per episode: episode_index, length,
                                                dataset_from_index, dataset_to_index, [tasks], [omg/*]
    ROOT/data/chunk-*/file-*.parquet            one row per frame, ordered by the global "index"

Frame columns used: ``observation.state`` (qpos36: root xyz, quaternion wxyz,
29 joints), ``index``, ``episode_index``, ``frame_index``, ``timestamp``,
``task_index``; optional ``omg.condition.has_text``, and the column of every
recorded signal an installed modality declares (:attr:`SignalSpec.lerobot_column
<omg_core.plugins.SignalSpec.lerobot_column>`, with its bool
``lerobot_mask_column``): the OMG-Data release's ``omg.audio.feature`` (35-D,
with ``omg.condition.has_audio``) and ``omg.humanref.motion`` (66-D = 22
world-frame joints, with ``omg.condition.has_humanref``) come in through the
audio and human_ref plugins that declare them. Episode columns
used when present: ``tasks``, ``omg/dataset`` (the source, for balancing),
``omg/source_id`` (episodes of one source sequence share a split),
``omg/split``, ``omg/segment_index``, ``omg/source_start_frame``,
``omg/source_end_frame``. Everything else (``action``, videos, stats) is ignored.

Each episode becomes one clip. An episode is rejected, with the reason in the
report, if its rows disagree with the episodes table, its ``frame_index``
skips, its timestamps step by more than the tolerance from ``1/fps`` (time
gaps), or its state fails the qpos checks.
"""

from __future__ import annotations

import json
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from omg_core.data.errors import ClipRejected, SourceError
from omg_core.data.options import BuildOptions
from omg_core.data.records import SourceClip, SourceItem, TextSpan
from omg_core.data.signals import StoredSignal, build_signals
from omg_core.data.sidecars import CaptionEntry, resample_frames
from omg_core.data.sources import FileHasher, _tree_hash
from omg_core.data.validate import check_frame_array
from omg_core.motion.g1 import QPOS_DIM
from omg_core.motion.io import Motion, resample_qpos
from omg_core.motion.validation import ValidationReport, validate_qpos

__all__ = [
    "STATE_COLUMN",
    "TEXT_MASK_COLUMN",
    "LeRobotSource",
]

STATE_COLUMN = "observation.state"
TEXT_MASK_COLUMN = "omg.condition.has_text"
_FRAME_COLUMNS = ("index", "episode_index", "frame_index", "timestamp", "task_index", STATE_COLUMN)
_EPISODE_COLUMNS = ("episode_index", "length", "dataset_from_index", "dataset_to_index")


def _pq() -> Any:
    import pyarrow.parquet as pq

    return pq


def _read_parquet(path: Path, columns: list[str] | None = None) -> Any:
    import pyarrow as pa

    try:
        return _pq().read_table(path, columns=columns)
    except (pa.ArrowException, OSError) as exc:
        raise ClipRejected("unreadable", f"{path}: not a readable parquet file ({exc})") from exc


def _fixed_width(column: Any, width: int, name: str, path: Path) -> np.ndarray:
    """A list-valued arrow column of ``width`` floats per row -> (N, width) numpy; null rows are an error."""
    import pyarrow as pa
    import pyarrow.compute as pc

    array = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if array.null_count:
        row = int(np.flatnonzero(array.is_null().to_numpy(zero_copy_only=False))[0])
        raise ClipRejected("missing_value", f"{path}: column {name!r}: row {row} is null", frame=row, column=name)
    if pa.types.is_fixed_size_list(array.type):
        if array.type.list_size != width:
            raise ClipRejected(
                "column_count",
                f"{path}: column {name!r} holds {array.type.list_size} values per row, expected {width}",
                column=name,
            )
    elif pa.types.is_list(array.type) or pa.types.is_large_list(array.type):
        lengths = pc.list_value_length(array).to_numpy(zero_copy_only=False)
        bad = np.flatnonzero(lengths != width)
        if bad.size:
            raise ClipRejected(
                "column_count",
                f"{path}: column {name!r}: row {int(bad[0])} holds {int(lengths[bad[0]])} values, expected {width}",
                frame=int(bad[0]),
                column=name,
            )
    else:
        raise ClipRejected("bad_array", f"{path}: column {name!r} has type {array.type}, expected a list", column=name)
    values = array.flatten().to_numpy(zero_copy_only=False)
    return values.reshape(len(array), width)  # (N * width,) -> (N, width)


def _scalar(column: Any) -> np.ndarray:
    return column.to_numpy() if hasattr(column, "to_numpy") else np.asarray(column)


class LeRobotSource:
    """An OMG-Data / LeRobotDataset v3 root; one clip per episode."""

    format = "lerobot"

    def __init__(self, root: Path, options: BuildOptions, captions: dict[str, CaptionEntry] | None = None) -> None:
        self.root = Path(root).resolve()
        self.options = options
        self.captions = captions or {}
        self.name = self.root.name
        info_path = self.root / "meta" / "info.json"
        try:
            self.info = json.loads(info_path.read_text(encoding="utf-8"))
        except FileNotFoundError as exc:
            raise SourceError(f"{self.root}: not a LeRobot dataset (no meta/info.json)") from exc
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise SourceError(f"{info_path}: cannot read LeRobot metadata ({exc})") from exc
        self.info_path = info_path
        self._check_info()
        self.fps = float(self.info["fps"])
        features = self.info["features"]
        registered, _ = build_signals({})
        # the recorded signals this root carries: those whose column an installed modality declares
        self.signals = {
            name: spec for name, spec in registered.items() if spec.lerobot_column is not None and spec.lerobot_column in features
        }
        for name, spec in self.signals.items():
            shape = list(features[spec.lerobot_column].get("shape", []))
            if shape != [spec.channels]:
                raise SourceError(
                    f"{info_path}: features.{spec.lerobot_column}.shape is {features[spec.lerobot_column].get('shape')}, "
                    f"expected [{spec.channels}] (signal {name!r})"
                )
            if not spec.resample and abs(self.fps - options.fps) > 1e-6:
                raise SourceError(
                    f"{info_path}: data is at {self.fps:g} fps with frame-aligned {spec.lerobot_column} (signal "
                    f"{name!r}, which is not resampled); build with --fps {self.fps:g}"
                )
        self.tasks_path = self.root / "meta" / "tasks.parquet"
        self.tasks = self._read_tasks()
        self.episode_files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        self.data_files = sorted((self.root / "data").glob("chunk-*/file-*.parquet"))
        if not self.episode_files:
            raise SourceError(f"{self.root}: no meta/episodes/chunk-*/file-*.parquet")
        if not self.data_files:
            raise SourceError(f"{self.root}: no data/chunk-*/file-*.parquet")
        self.episodes = self._read_episodes()
        self._file_ranges = [self._index_range(path) for path in self.data_files]
        self._cached_table: tuple[Path, Any, np.ndarray] | None = None

    # ----------------------------------------------------------------- metadata

    def _check_info(self) -> None:
        info, path = self.info, self.info_path
        if not isinstance(info, dict):
            raise SourceError(f"{path}: expected a JSON object")
        version = str(info.get("codebase_version", ""))
        if not version.startswith("v3"):
            raise SourceError(
                f"{path}: codebase_version is {version or 'missing'!r}; only the LeRobotDataset v3 layout "
                "(data/chunk-*/file-*.parquet) is supported"
            )
        fps = info.get("fps")
        if not isinstance(fps, (int, float)) or not fps > 0:
            raise SourceError(f"{path}: field 'fps' must be a positive number, got {fps!r}")
        features = info.get("features")
        if not isinstance(features, dict) or STATE_COLUMN not in features:
            raise SourceError(f"{path}: field 'features' has no {STATE_COLUMN!r} (the G1 qpos36)")
        shape = list(features[STATE_COLUMN].get("shape", []))
        if shape != [QPOS_DIM]:
            raise SourceError(f"{path}: features.{STATE_COLUMN}.shape is {shape}, expected [{QPOS_DIM}] (qpos36)")

    def _read_tasks(self) -> dict[int, str]:
        if not self.tasks_path.is_file():
            raise SourceError(f"{self.root}: no meta/tasks.parquet (the text task table)")
        try:
            table = _read_parquet(self.tasks_path)
        except ClipRejected as exc:
            raise SourceError(exc.message) from exc
        names = table.column_names
        text_column = next((c for c in ("task", "__index_level_0__") if c in names), None)
        if "task_index" not in names or text_column is None:
            raise SourceError(f"{self.tasks_path}: expected columns 'task_index' and 'task', found {names}")
        indices = _scalar(table.column("task_index")).astype(np.int64)
        texts = table.column(text_column).to_pylist()
        return {int(i): str(t) if t is not None else "" for i, t in zip(indices, texts)}

    def _read_episodes(self) -> list[dict[str, Any]]:
        rows: list[dict[str, Any]] = []
        for path in self.episode_files:
            try:
                table = _read_parquet(path)
            except ClipRejected as exc:
                raise SourceError(exc.message) from exc
            missing = [c for c in _EPISODE_COLUMNS if c not in table.column_names]
            if missing:
                raise SourceError(f"{path}: episodes table lacks columns {missing}")
            for row in table.to_pylist():
                row["_file"] = path
                rows.append(row)
        rows.sort(key=lambda r: int(r["episode_index"]))
        seen: set[int] = set()
        for row in rows:
            index = int(row["episode_index"])
            if index in seen:
                raise SourceError(f"{self.root}: episode_index {index} appears twice in meta/episodes")
            seen.add(index)
            if int(row["dataset_to_index"]) - int(row["dataset_from_index"]) != int(row["length"]):
                row["_inconsistent"] = True
        return rows

    def _index_range(self, path: Path) -> tuple[int, int] | None:
        """[min, max] of the global frame index in a data file, from parquet statistics when stored."""
        import pyarrow as pa

        try:
            parquet = _pq().ParquetFile(path)
        except (pa.ArrowException, OSError):
            return None  # a corrupt file: load() reports it for each episode that needs it
        position = parquet.schema_arrow.get_field_index("index")
        if position < 0:
            return None
        low, high = None, None
        for group in range(parquet.metadata.num_row_groups):
            stats = parquet.metadata.row_group(group).column(position).statistics
            if stats is None or not stats.has_min_max:
                column = _read_parquet(path, ["index"]).column("index")
                values = _scalar(column)
                return (int(values.min()), int(values.max())) if values.size else None
            low = int(stats.min) if low is None else min(low, int(stats.min))
            high = int(stats.max) if high is None else max(high, int(stats.max))
        return (low, high) if low is not None and high is not None else None

    def _files_for(self, episode: dict[str, Any]) -> list[Path]:
        """Data files holding the episode's rows; files of unknown range only if the known ones fall short."""
        start, stop = int(episode["dataset_from_index"]), int(episode["dataset_to_index"])
        known, unknown, covered = [], [], 0
        for path, span in zip(self.data_files, self._file_ranges):
            if span is None:
                unknown.append(path)  # unreadable metadata: a corrupt file, load() reports it if needed
            elif span[0] < stop and span[1] >= start:
                known.append(path)
                covered += min(stop, span[1] + 1) - max(start, span[0])
        return known if covered >= stop - start else known + unknown

    # ----------------------------------------------------------------- reader API

    def _episode_name(self, episode: dict[str, Any]) -> str:
        return f"episode_{int(episode['episode_index']):06d}"

    @cached_property
    def _by_clip(self) -> dict[str, dict[str, Any]]:
        return {f"{self.name}/{self._episode_name(e)}": e for e in self.episodes}

    def items(self) -> list[SourceItem]:
        meta_files = (self.info_path, self.tasks_path)
        items = []
        for clip_id, episode in self._by_clip.items():
            source = str(episode.get("omg/dataset") or self.name)
            entry = self.captions.get(self._episode_name(episode)) or self.captions.get(
                str(episode.get("omg/source_id", ""))
            )
            extra: dict[str, Any] = {"format": "lerobot", "episode_index": int(episode["episode_index"])}
            if entry is not None:
                extra["captions"] = list(entry.captions)
                extra["category"] = entry.category
            files = (*meta_files, episode["_file"], *self._files_for(episode))
            label = f"{self.root}#episode_index={int(episode['episode_index'])}"
            items.append(SourceItem(clip_id, source, label, files, extra))
        return items

    def _table(self, path: Path) -> tuple[Any, np.ndarray]:
        if self._cached_table is not None and self._cached_table[0] == path:
            return self._cached_table[1], self._cached_table[2]
        import pyarrow as pa

        try:
            schema_names = set(_pq().read_schema(path).names)
        except (pa.ArrowException, OSError) as exc:
            raise ClipRejected("unreadable", f"{path}: not a readable parquet file ({exc})") from exc
        optional = [TEXT_MASK_COLUMN]
        for spec in self.signals.values():
            optional += [c for c in (spec.lerobot_column, spec.lerobot_mask_column) if c is not None]
        columns = [c for c in (*_FRAME_COLUMNS, *optional) if c in schema_names]
        missing = [c for c in _FRAME_COLUMNS if c not in schema_names]
        if missing:
            raise ClipRejected("column_count", f"{path}: frame table lacks columns {missing}")
        table = _read_parquet(path, columns)
        index = _scalar(table.column("index")).astype(np.int64)
        self._cached_table = (path, table, index)
        return table, index

    def _episode_rows(self, episode: dict[str, Any]) -> dict[str, np.ndarray]:
        start, stop = int(episode["dataset_from_index"]), int(episode["dataset_to_index"])
        pieces: list[dict[str, np.ndarray]] = []
        for path in self._files_for(episode):
            table, index = self._table(path)
            rows = np.flatnonzero((index >= start) & (index < stop))
            if not rows.size:
                continue
            part = table.take(rows)
            piece = {
                "index": index[rows],
                "episode_index": _scalar(part.column("episode_index")).astype(np.int64),
                "frame_index": _scalar(part.column("frame_index")).astype(np.int64),
                "timestamp": _scalar(part.column("timestamp")).astype(np.float64),
                "task_index": _scalar(part.column("task_index")).astype(np.int64),
                "state": _fixed_width(part.column(STATE_COLUMN), QPOS_DIM, STATE_COLUMN, path).astype(np.float64),
            }
            names = part.column_names
            if TEXT_MASK_COLUMN in names:
                piece["has_text"] = _scalar(part.column(TEXT_MASK_COLUMN)).astype(bool)
            for name, spec in self.signals.items():
                if spec.lerobot_column in names:
                    piece[name] = _fixed_width(part.column(spec.lerobot_column), spec.channels, spec.lerobot_column, path)
                if spec.lerobot_mask_column is not None and spec.lerobot_mask_column in names:
                    piece[f"{name}_mask"] = _scalar(part.column(spec.lerobot_mask_column)).astype(bool)
            pieces.append(piece)
        if not pieces:
            raise ClipRejected(
                "missing_frames", f"episode {int(episode['episode_index'])}: no rows with index in [{start}, {stop})"
            )
        keys = set.intersection(*(set(p) for p in pieces))
        rows_by_key = {key: np.concatenate([p[key] for p in pieces]) for key in keys}
        order = np.argsort(rows_by_key["index"], kind="stable")
        return {key: value[order] for key, value in rows_by_key.items()}

    def load(self, item: SourceItem) -> SourceClip:
        episode = self._by_clip[item.clip_id]
        label = item.label
        number = int(episode["episode_index"])
        length = int(episode["length"])
        if episode.get("_inconsistent"):
            raise ClipRejected(
                "missing_frames",
                f"{label}: episodes table says length {length} but dataset_from_index..dataset_to_index spans "
                f"{int(episode['dataset_to_index']) - int(episode['dataset_from_index'])} frames",
            )
        rows = self._episode_rows(episode)
        count = rows["index"].shape[0]
        if count != length:
            raise ClipRejected("missing_frames", f"{label}: {count} frame rows, the episodes table says {length}")
        wrong_episode = np.flatnonzero(rows["episode_index"] != number)
        if wrong_episode.size:
            frame = int(wrong_episode[0])
            raise ClipRejected(
                "bad_array",
                f"{label}: row {frame} (index {int(rows['index'][frame])}) belongs to episode "
                f"{int(rows['episode_index'][frame])}",
                frame=frame,
                column="episode_index",
            )
        skipped = np.flatnonzero(rows["frame_index"] != np.arange(count))
        if skipped.size:
            frame = int(skipped[0])
            raise ClipRejected(
                "missing_frames",
                f"{label}: frame_index is {int(rows['frame_index'][frame])} at row {frame}, expected {frame} "
                "(frames missing or out of order)",
                frame=frame,
                column="frame_index",
            )
        self._check_timestamps(rows["timestamp"], label)

        report = ValidationReport(source=label)
        qpos, _ = validate_qpos(
            rows["state"],
            source=f"{label}: {STATE_COLUMN}",
            min_frames=self.options.window.length,
            fps=self.fps,
            quat_tolerance=self.options.validation.quat_tolerance,
            report=report,
        )
        target_fps = self.options.fps
        num_native = qpos.shape[0]
        if abs(target_fps - self.fps) > 1e-9:
            qpos = resample_qpos(qpos, self.fps, target_fps)
            if qpos.shape[0] < self.options.window.length:
                raise ClipRejected(
                    "too_few_frames",
                    f"{label}: {qpos.shape[0]} frames at {target_fps:g} fps, at least "
                    f"{self.options.window.length} required",
                )
        motion = Motion(qpos=qpos, fps=target_fps, source=None)
        frames = motion.num_frames

        clip = SourceClip(
            clip_id=item.clip_id,
            source=item.source,
            group=self._group(episode, item.clip_id),
            motion=motion,
            captions=self._episode_captions(episode, item),
            category=item.extra.get("category"),
            files=tuple(item.files),
            meta=self._episode_meta(episode, num_native),
            issues=list(report.issues),
        )
        clip.text_spans = self._text_spans(rows, frames, num_native)
        for name, spec in self.signals.items():
            if name not in rows:
                continue
            mask = rows.get(f"{name}_mask", np.ones(count, dtype=bool))
            if not mask.any():
                continue
            values, mask = check_frame_array(
                rows[name], mask, name=str(spec.lerobot_column), dim=spec.channels, frames=count, source=label
            )
            if frames != count:  # only resampled signals get here (the others need the source's fps)
                resampled, inside = resample_frames(values, self.fps, target_fps, frames)
                # a resampled frame is valid only if both neighbours were
                valid, _ = resample_frames(mask[:, None].astype(np.float64), self.fps, target_fps, frames)
                mask = inside & (valid[:, 0] > 1.0 - 1e-9)
                values = np.where(mask[:, None], resampled, 0.0).astype(np.float32)
            clip.signals[name] = StoredSignal(np.asarray(values, dtype=np.float32), np.asarray(mask, dtype=bool))
        return clip

    def _check_timestamps(self, timestamps: np.ndarray, label: str) -> None:
        if timestamps.shape[0] < 2:
            return
        step = np.diff(timestamps)
        period = 1.0 / self.fps
        tolerance = self.options.validation.timestamp_tolerance_s
        bad = np.flatnonzero(np.abs(step - period) > tolerance)
        if bad.size:
            frame = int(bad[0]) + 1
            raise ClipRejected(
                "timestamp_gap",
                f"{label}: timestamp steps {step[bad[0]]:.6g} s into frame {frame} "
                f"({timestamps[frame - 1]:.6g} -> {timestamps[frame]:.6g}), expected {period:.6g} s "
                f"± {tolerance:g} ({bad.size} such gaps): frames are missing",
                frame=frame,
                column="timestamp",
            )

    def _group(self, episode: dict[str, Any], clip_id: str) -> str:
        source_id = episode.get("omg/source_id")
        if source_id:
            return f"{episode.get('omg/dataset') or self.name}/{source_id}"
        return clip_id

    def _episode_captions(self, episode: dict[str, Any], item: SourceItem) -> tuple[str, ...]:
        captions = list(item.extra.get("captions") or [])
        for task in episode.get("tasks") or []:
            if isinstance(task, str) and task.strip() and task.strip() not in captions:
                captions.append(task.strip())
        return tuple(captions)

    def _episode_meta(self, episode: dict[str, Any], native_frames: int) -> dict[str, Any]:
        meta: dict[str, Any] = {
            "format": "lerobot",
            "episode_index": int(episode["episode_index"]),
            "source_fps": self.fps,
            "source_frames": native_frames,
        }
        for key in ("omg/dataset", "omg/source_id", "omg/split", "omg/segment_index"):
            if episode.get(key) is not None:
                meta[key.split("/", 1)[1] if key != "omg/split" else "source_split"] = episode[key]
        for key in ("omg/source_start_frame", "omg/source_end_frame"):
            if episode.get(key) is not None:
                meta[key.split("/", 1)[1]] = int(episode[key])
        return meta

    def _text_spans(self, rows: dict[str, np.ndarray], frames: int, native_frames: int) -> tuple[TextSpan, ...]:
        """Runs of one task with has_text set, at the dataset rate."""
        tasks = rows["task_index"]
        has_text = rows.get("has_text", np.ones(native_frames, dtype=bool))
        change = np.flatnonzero((np.diff(tasks) != 0) | (np.diff(has_text.astype(np.int8)) != 0)) + 1
        bounds = [0, *change.tolist(), native_frames]
        scale = frames / native_frames  # native -> dataset frames when resampled
        spans = []
        for start, stop in zip(bounds[:-1], bounds[1:]):
            text = self.tasks.get(int(tasks[start]), "").strip()
            if not has_text[start] or not text:
                continue
            first, last = int(round(start * scale)), min(int(round(stop * scale)), frames)
            if last > first:
                spans.append(TextSpan(first, last, (text,)))
        return tuple(spans)

    def identity(self, hasher: FileHasher) -> dict[str, Any]:
        files = {
            p.relative_to(self.root).as_posix(): hasher(p)
            for p in (self.info_path, self.tasks_path, *self.episode_files, *self.data_files)
        }
        identity: dict[str, Any] = {
            "name": self.name,
            "format": "lerobot",
            "path": str(self.root),
            "codebase_version": self.info.get("codebase_version"),
            "fps": self.fps,
            "total_episodes": self.info.get("total_episodes"),
            "total_frames": self.info.get("total_frames"),
            "num_files": len(files),
            "files": files,
            "tree_sha256": _tree_hash(files),
        }
        release = self.root / "meta" / "omg_manifest.json"
        if release.is_file():
            identity["release_manifest_sha256"] = hasher(release)
        return identity
