"""Reading and writing G1 motion: g1-moves CSV, qpos36 ``.npz`` and OMG ``MOTION.npz``.

Formats (see docs and DESIGN.md):

- ``g1-csv``: the g1-moves release — no header, one row per frame (60 FPS),
  36 comma-separated columns: root xyz (m), root quaternion **x y z w**,
  29 joint angles (rad) in the G1 joint order.
- ``qpos-npz``: an ``.npz`` with ``qpos`` (T, 36) (quaternion wxyz) and
  optionally ``fps`` (scalar; 30 when absent).
- ``motion-npz``: what OMG writes — ``qpos`` (T, 36) float32 wxyz, ``fps``
  scalar, optional ``body_pos`` (T, 30, 3), and ``meta``, a JSON object
  stored as a string (conditions, guidance, seed, model, omg version).

Everything is loaded without unpickling. Loaders resample to a target frame
rate at exact target times: linear interpolation for positions and joint
angles, slerp for the root quaternion.
"""

from __future__ import annotations

import json
import logging
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
import torch

from omg_core._version import __version__
from omg_core import limits
from omg_core.errors import ConfigError, InputFileError, MotionFormatError, UntrustedFileError
from omg_core.fileio import atomic_write  # re-exported: the one atomic-write helper lives in omg_core.fileio
from omg_core.motion.g1 import NUM_BODIES, QPOS_DIM
from omg_core.motion.rotations import quat_slerp
from omg_core.motion.validation import (
    QUAT_TOLERANCE,
    IssueKind,
    MotionValidationError,
    Severity,
    ValidationIssue,
    ValidationReport,
    check_finite,
    check_min_frames,
    check_num_columns,
    normalize_root_quaternions,
    qpos_column_names,
)

__all__ = [
    "MotionFormat",
    "MOTION_FORMATS",
    "DEFAULT_FPS",
    "G1_MOVES_FPS",
    "Motion",
    "atomic_write",
    "resample_qpos",
    "detect_format",
    "read_g1_csv",
    "read_qpos_npz",
    "read_motion_npz",
    "load_motion",
    "save_motion",
]

logger = logging.getLogger(__name__)

MotionFormat = Literal["g1-csv", "qpos-npz", "motion-npz"]
MOTION_FORMATS: tuple[str, ...] = get_args(MotionFormat)
DEFAULT_FPS = 30.0  # the rate OMG models run at
G1_MOVES_FPS = 60.0  # the g1-moves CSVs record no rate; the release is 60 FPS
# xyzw (file) -> wxyz (qpos36) for columns 3..6.
_CSV_TO_QPOS = np.array([0, 1, 2, 6, 3, 4, 5, *range(7, QPOS_DIM)])


# --------------------------------------------------------------------------- Motion


@dataclass
class Motion:
    """A G1 motion clip.

    Attributes:
        qpos: (T, 36) float32 — root xyz (m), root quaternion wxyz, 29 joint angles (rad).
        fps: frames per second.
        body_pos: optional (T, 30, 3) float32 world positions of the FK bodies.
        meta: JSON-serializable metadata (conditions, guidance, provenance, ...).
        source: the file the motion was read from, if any.
    """

    qpos: np.ndarray
    fps: float = DEFAULT_FPS
    body_pos: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    source: Path | None = None

    def __post_init__(self) -> None:
        label = str(self.source) if self.source is not None else "<motion>"
        qpos = np.asarray(self.qpos)
        if qpos.ndim != 2 or qpos.shape[1] != QPOS_DIM:
            raise MotionFormatError(f"{label}: qpos must have shape (T, {QPOS_DIM}), got {tuple(qpos.shape)}")
        if not np.issubdtype(qpos.dtype, np.floating):
            raise MotionFormatError(f"{label}: qpos must be floating point, got dtype {qpos.dtype}")
        self.qpos = np.ascontiguousarray(qpos, dtype=np.float32)
        fps = float(self.fps)
        if not np.isfinite(fps) or fps <= 0:
            raise MotionFormatError(f"{label}: fps must be a positive number, got {self.fps!r}")
        self.fps = fps
        if self.body_pos is not None:
            body_pos = np.asarray(self.body_pos)
            expected = (qpos.shape[0], NUM_BODIES, 3)
            if body_pos.shape != expected:
                raise MotionFormatError(f"{label}: body_pos must have shape {expected}, got {tuple(body_pos.shape)}")
            self.body_pos = np.ascontiguousarray(body_pos, dtype=np.float32)
        if not isinstance(self.meta, dict):
            raise MotionFormatError(f"{label}: meta must be a dict, got {type(self.meta).__name__}")
        if self.source is not None:
            self.source = Path(self.source)

    @property
    def num_frames(self) -> int:
        return int(self.qpos.shape[0])

    @property
    def duration(self) -> float:
        """Seconds covered: ``num_frames / fps`` (each frame lasts one period)."""
        return self.num_frames / self.fps

    @property
    def root_pos(self) -> np.ndarray:
        return self.qpos[:, 0:3]

    @property
    def root_quat(self) -> np.ndarray:
        """(T, 4) wxyz."""
        return self.qpos[:, 3:7]

    @property
    def joint_pos(self) -> np.ndarray:
        return self.qpos[:, 7:QPOS_DIM]

    def resample(self, fps: float) -> Motion:
        """This motion at ``fps`` (exact target times; ``body_pos`` is dropped — recompute it with FK).

        Returns ``self`` when the motion is already at ``fps``.
        """
        if float(fps) == self.fps:
            return self
        qpos = resample_qpos(self.qpos.astype(np.float64), self.fps, fps)
        return Motion(qpos=qpos, fps=fps, body_pos=None, meta=dict(self.meta), source=self.source)


# --------------------------------------------------------------------------- helpers


def resample_qpos(qpos: np.ndarray, source_fps: float, target_fps: float) -> np.ndarray:
    """Resample (T, 36) wxyz qpos from ``source_fps`` to ``target_fps``.

    Output frame k is the motion at time ``k / target_fps``, for every such time
    within the clip (``0 .. (T-1)/source_fps``). Root position and joints are
    interpolated linearly, the root quaternion by slerp. Target times that
    land on a source frame return that frame exactly, so 60 → 30 FPS equals
    taking every second frame.
    """
    if source_fps <= 0 or target_fps <= 0 or not np.isfinite(source_fps) or not np.isfinite(target_fps):
        raise ConfigError(f"frame rates must be positive, got source {source_fps!r} and target {target_fps!r}")
    values = np.asarray(qpos, dtype=np.float64)
    num_frames = values.shape[0]
    if source_fps == target_fps or num_frames <= 1:
        return values.copy()
    step = source_fps / target_fps  # source frames per target frame
    # Slack keeps a last frame whose time is an exact multiple from being lost to rounding.
    num_out = int(np.floor((num_frames - 1) / step + 1e-9)) + 1
    limits.check_frames(num_out, f"resampling {num_frames} frames from {source_fps:g} to {target_fps:g} fps")
    position = np.arange(num_out, dtype=np.float64) * step  # fractional source index of each output frame
    lower = np.floor(position + 1e-9).astype(np.int64)
    lower = np.minimum(lower, num_frames - 1)
    frac = np.clip(position - lower, 0.0, 1.0)
    frac[frac < 1e-9] = 0.0
    upper = np.minimum(lower + 1, num_frames - 1)
    a, b = values[lower], values[upper]
    out = a + frac[:, None] * (b - a)  # linear for root xyz and joints
    quat = quat_slerp(torch.from_numpy(a[:, 3:7]), torch.from_numpy(b[:, 3:7]), torch.from_numpy(frac)).numpy()
    on_frame = frac == 0.0  # keep source quaternions bit-exact where no interpolation happens
    out[:, 3:7] = np.where(on_frame[:, None], a[:, 3:7], quat)
    return out


def _unreadable(path: Path, exc: BaseException) -> MotionValidationError:
    reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
    return MotionValidationError(ValidationIssue(IssueKind.UNREADABLE, f"{path}: cannot read file: {reason}"))


def _read_bytes(path: Path) -> bytes:
    """The whole file, bounded (``file_bytes``); devices, FIFOs and directories are refused before reading."""
    try:
        return limits.read_bytes(path, "motion file")
    except InputFileError as exc:
        raise MotionValidationError(ValidationIssue(IssueKind.UNREADABLE, str(exc))) from None


def _parse_csv(path: Path, data: bytes, expected_columns: int = QPOS_DIM) -> tuple[np.ndarray, np.ndarray]:
    """Parse a headerless numeric CSV into (T, C) float64 and the 1-based line of each row."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise MotionValidationError(
            ValidationIssue(
                IssueKind.UNREADABLE,
                f"{path}: line {line}: not a text CSV (undecodable byte at offset {exc.start})",
                line=line,
            )
        ) from exc
    raw_lines = text.splitlines()
    limits.check_frames(len(raw_lines), f"{path} (lines of CSV)")
    rows: list[str] = []
    line_numbers: list[int] = []
    for number, raw in enumerate(raw_lines, start=1):
        stripped = raw.strip()
        if not stripped:
            continue  # blank lines (e.g. a trailing newline) carry no frame
        fields = stripped.count(",") + 1
        if fields != expected_columns:
            raise MotionValidationError(
                ValidationIssue(
                    IssueKind.COLUMN_COUNT,
                    f"{path}: line {number}: {fields} fields, expected {expected_columns} "
                    "(root xyz, root quaternion xyzw, 29 joint angles)",
                    frame=len(rows),
                    line=number,
                    count=fields,
                )
            )
        rows.append(stripped)
        line_numbers.append(number)
    if not rows:
        raise MotionValidationError(ValidationIssue(IssueKind.EMPTY_FILE, f"{path}: empty file (no data rows)"))
    lines = np.asarray(line_numbers, dtype=np.int64)
    try:
        flat = np.array(",".join(rows).split(","), dtype=np.float64)  # fast path: one parse
    except ValueError:
        flat = _parse_fields_one_by_one(path, rows, lines)
    return flat.reshape(len(rows), expected_columns), lines  # (T*C,) -> (T, C)


def _parse_fields_one_by_one(path: Path, rows: list[str], lines: np.ndarray) -> np.ndarray:
    """Slow path that names the first field which is not a number."""
    names = qpos_column_names(quat_order="xyzw")
    values: list[float] = []
    for frame, row in enumerate(rows):
        for column, item in enumerate(row.split(",")):
            try:
                values.append(float(item))
            except ValueError:
                raise MotionValidationError(
                    ValidationIssue(
                        IssueKind.NOT_A_NUMBER,
                        f"{path}: line {lines[frame]}, column {column + 1} ({names[column]}): "
                        f"{item.strip()!r} is not a number",
                        frame=frame,
                        line=int(lines[frame]),
                        column=names[column],
                    )
                ) from None
    return np.asarray(values, dtype=np.float64)


def _finish(
    qpos: np.ndarray,
    *,
    path: Path,
    source_fps: float,
    fps: float | None,
    min_frames: int,
    quat_tolerance: float,
    report: ValidationReport,
    lines: np.ndarray | None,
    meta: dict[str, Any],
    body_pos: np.ndarray | None = None,
) -> Motion:
    """Shared tail of every reader: unit quaternions, resampling, frame count."""
    qpos = normalize_root_quaternions(qpos, source=path, tolerance=quat_tolerance, report=report, lines=lines)
    target_fps = source_fps if fps is None else float(fps)
    if target_fps != source_fps:
        qpos = resample_qpos(qpos, source_fps, target_fps)
        if body_pos is not None:
            body_pos = None
            report.add(
                ValidationIssue(
                    IssueKind.DROPPED_FIELD,
                    f"body_pos dropped: resampled from {source_fps:g} to {target_fps:g} fps (recompute with FK)",
                    severity=Severity.INFO,
                    column="body_pos",
                )
            )
    check_min_frames(qpos.shape[0], min_frames=min_frames, source=path, fps=target_fps)
    return Motion(qpos=qpos, fps=target_fps, body_pos=body_pos, meta=meta, source=path)


def _log_issues(report: ValidationReport) -> None:
    for issue in report:
        level = logging.WARNING if issue.severity == Severity.WARNING else logging.INFO
        logger.log(level, "%s: %s", report.source, issue.message)


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    """All arrays of an ``.npz`` without unpickling, sizes bounded before inflating; errors name the file and key."""
    try:
        return limits.load_npz(path, "motion .npz")
    except (InputFileError, UntrustedFileError) as exc:
        raise MotionValidationError(ValidationIssue(IssueKind.UNREADABLE, str(exc))) from None


def _float_array(arrays: dict[str, np.ndarray], key: str, path: Path) -> np.ndarray:
    value = arrays[key]
    if not (np.issubdtype(value.dtype, np.floating) or np.issubdtype(value.dtype, np.integer)):
        raise MotionValidationError(
            ValidationIssue(
                IssueKind.BAD_ARRAY, f"{path}: {key!r} must be numeric, got dtype {value.dtype}", column=key
            )
        )
    return value.astype(np.float64)


def _scalar_fps(arrays: dict[str, np.ndarray], path: Path) -> float:
    value = _float_array(arrays, "fps", path)
    flat = value.reshape(-1)  # () or (1,) -> (1,); anything else is rejected below
    if flat.size != 1 or not np.isfinite(flat).all() or float(flat[0]) <= 0:
        raise MotionValidationError(
            ValidationIssue(
                IssueKind.BAD_ARRAY,
                f"{path}: 'fps' must be one positive number, got {flat[:4].tolist()} (shape {tuple(value.shape)})",
                column="fps",
            )
        )
    return float(flat[0])


def _qpos_array(arrays: dict[str, np.ndarray], path: Path) -> np.ndarray:
    if "qpos" not in arrays:
        raise MotionValidationError(
            ValidationIssue(
                IssueKind.BAD_ARRAY, f"{path}: no 'qpos' array (found keys: {sorted(arrays) or 'none'})", column="qpos"
            )
        )
    if arrays["qpos"].ndim >= 1:
        limits.check_frames(arrays["qpos"].shape[0], f"{path}: 'qpos'")
    qpos = _float_array(arrays, "qpos", path)
    check_num_columns(qpos, source=f"{path}: 'qpos'")
    check_min_frames(qpos.shape[0], min_frames=1, source=f"{path}: 'qpos'")
    check_finite(qpos, source=f"{path}: 'qpos'", column_names=qpos_column_names())
    return qpos


# --------------------------------------------------------------------------- readers


def detect_format(path: str | Path) -> MotionFormat:
    """The format of ``path`` from its suffix and, for ``.npz``, its keys."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return "g1-csv"
    if suffix == ".npz":
        try:
            limits.regular_file(path, "motion .npz")
        except InputFileError as exc:
            raise MotionValidationError(ValidationIssue(IssueKind.UNREADABLE, str(exc))) from None
        try:
            with zipfile.ZipFile(path) as archive:
                names = {Path(name).stem for name in archive.namelist()}
        except FileNotFoundError as exc:
            raise _unreadable(path, exc) from exc
        except (zipfile.BadZipFile, OSError) as exc:
            raise MotionValidationError(
                ValidationIssue(IssueKind.UNREADABLE, f"{path}: not a readable .npz archive ({exc})")
            ) from exc
        return "motion-npz" if "meta" in names else "qpos-npz"
    raise MotionFormatError(
        f"{path}: cannot tell the motion format from the suffix {suffix or '(none)'!r}; "
        f"use .csv (g1-csv) or .npz (qpos-npz, motion-npz), or pass format= one of {', '.join(MOTION_FORMATS)}"
    )


def read_g1_csv(
    path: str | Path,
    *,
    fps: float | None = DEFAULT_FPS,
    source_fps: float = G1_MOVES_FPS,
    min_frames: int = 1,
    quat_tolerance: float = QUAT_TOLERANCE,
    report: ValidationReport | None = None,
) -> Motion:
    """Read a g1-moves CSV (quaternion xyzw) into a wxyz :class:`Motion` at ``fps`` (None: keep the file's rate)."""
    path = Path(path)
    own_report = report is None
    report = ValidationReport(source=str(path)) if report is None else report
    table, lines = _parse_csv(path, _read_bytes(path))
    check_finite(table, source=path, column_names=qpos_column_names(quat_order="xyzw"), lines=lines)
    qpos = table[:, _CSV_TO_QPOS]  # (T, 36) xyzw -> wxyz
    meta = {"source": {"format": "g1-csv", "path": str(path), "fps": source_fps, "frames": int(table.shape[0])}}
    motion = _finish(
        qpos,
        path=path,
        source_fps=source_fps,
        fps=fps,
        min_frames=min_frames,
        quat_tolerance=quat_tolerance,
        report=report,
        lines=lines,
        meta=meta,
    )
    if own_report:
        _log_issues(report)
    return motion


def read_qpos_npz(
    path: str | Path,
    *,
    fps: float | None = DEFAULT_FPS,
    source_fps: float | None = None,
    min_frames: int = 1,
    quat_tolerance: float = QUAT_TOLERANCE,
    report: ValidationReport | None = None,
) -> Motion:
    """Read an ``.npz`` with ``qpos`` (T, 36) wxyz and optional ``fps``.

    ``source_fps`` overrides the file's ``fps``; with neither, 30 FPS is assumed.
    """
    path = Path(path)
    own_report = report is None
    report = ValidationReport(source=str(path)) if report is None else report
    arrays = _load_npz(path)
    qpos = _qpos_array(arrays, path)
    if source_fps is None:
        source_fps = _scalar_fps(arrays, path) if "fps" in arrays else DEFAULT_FPS
    meta = {"source": {"format": "qpos-npz", "path": str(path), "fps": source_fps, "frames": int(qpos.shape[0])}}
    motion = _finish(
        qpos,
        path=path,
        source_fps=source_fps,
        fps=fps,
        min_frames=min_frames,
        quat_tolerance=quat_tolerance,
        report=report,
        lines=None,
        meta=meta,
    )
    if own_report:
        _log_issues(report)
    return motion


def read_motion_npz(
    path: str | Path,
    *,
    fps: float | None = DEFAULT_FPS,
    min_frames: int = 1,
    quat_tolerance: float = QUAT_TOLERANCE,
    report: ValidationReport | None = None,
) -> Motion:
    """Read an OMG ``MOTION.npz`` (``qpos``, ``fps``, optional ``body_pos``, ``meta`` JSON)."""
    path = Path(path)
    own_report = report is None
    report = ValidationReport(source=str(path)) if report is None else report
    arrays = _load_npz(path)
    qpos = _qpos_array(arrays, path)
    if "fps" not in arrays:
        raise MotionValidationError(
            ValidationIssue(IssueKind.BAD_ARRAY, f"{path}: MOTION.npz without 'fps'", column="fps")
        )
    source_fps = _scalar_fps(arrays, path)
    body_pos = None
    if "body_pos" in arrays:
        body_pos = _float_array(arrays, "body_pos", path)
        expected = (qpos.shape[0], NUM_BODIES, 3)
        if body_pos.shape != expected:
            raise MotionValidationError(
                ValidationIssue(
                    IssueKind.BAD_ARRAY,
                    f"{path}: 'body_pos' must have shape {expected} to match qpos, got {tuple(body_pos.shape)}",
                    column="body_pos",
                )
            )
        body_pos_frames = body_pos.reshape(body_pos.shape[0], -1)  # (T, 30, 3) -> (T, 90)
        check_finite(body_pos_frames, source=f"{path}: 'body_pos'")
    meta: dict[str, Any] = {}
    if "meta" in arrays:
        raw = arrays["meta"]
        if raw.dtype.kind not in "US" or raw.size != 1:
            raise MotionValidationError(
                ValidationIssue(
                    IssueKind.BAD_ARRAY,
                    f"{path}: 'meta' must be one JSON string, got dtype {raw.dtype} shape {tuple(raw.shape)}",
                    column="meta",
                )
            )
        text = raw.reshape(-1)[0]  # () or (1,) -> the one string
        text = text.decode("utf-8") if isinstance(text, bytes) else str(text)
        try:
            meta = json.loads(text)
        except json.JSONDecodeError as exc:
            raise MotionValidationError(
                ValidationIssue(IssueKind.BAD_ARRAY, f"{path}: 'meta' is not valid JSON ({exc})", column="meta")
            ) from exc
        if not isinstance(meta, dict):
            raise MotionValidationError(
                ValidationIssue(
                    IssueKind.BAD_ARRAY,
                    f"{path}: 'meta' must be a JSON object, got {type(meta).__name__}",
                    column="meta",
                )
            )
    motion = _finish(
        qpos,
        path=path,
        source_fps=source_fps,
        fps=fps,
        min_frames=min_frames,
        quat_tolerance=quat_tolerance,
        report=report,
        lines=None,
        meta=meta,
        body_pos=body_pos,
    )
    if own_report:
        _log_issues(report)
    return motion


def load_motion(
    path: str | Path,
    format: MotionFormat | None = None,
    *,
    fps: float | None = DEFAULT_FPS,
    source_fps: float | None = None,
    min_frames: int = 1,
    quat_tolerance: float = QUAT_TOLERANCE,
    report: ValidationReport | None = None,
) -> Motion:
    """Load a motion file as wxyz qpos at ``fps`` (None: keep the file's rate).

    Args:
        path: a ``.csv`` (g1-csv) or ``.npz`` (qpos-npz / motion-npz) file.
        format: force a format instead of detecting it.
        fps: target frame rate; the motion is resampled at exact target times.
        source_fps: the file's frame rate when it records none (g1-csv: 60,
            qpos-npz: its ``fps`` key, else 30). Ignored for motion-npz, which
            always records its rate.
        min_frames: fewer frames (after resampling) is an error.
        quat_tolerance: root quaternions with |‖q‖−1| below this are renormalized; above is an error.
        report: receives non-fatal findings; without one they are logged.

    Raises:
        MotionFormatError: the file is missing, unreadable, empty or malformed;
            the message names the file, line/frame and column.
    """
    path = Path(path)
    if format is None:
        format = detect_format(path)
    if format not in MOTION_FORMATS:
        raise ConfigError(f"unknown motion format {format!r}; expected one of {', '.join(MOTION_FORMATS)}")
    if format == "g1-csv":
        return read_g1_csv(
            path,
            fps=fps,
            source_fps=G1_MOVES_FPS if source_fps is None else source_fps,
            min_frames=min_frames,
            quat_tolerance=quat_tolerance,
            report=report,
        )
    if format == "qpos-npz":
        return read_qpos_npz(
            path, fps=fps, source_fps=source_fps, min_frames=min_frames, quat_tolerance=quat_tolerance, report=report
        )
    return read_motion_npz(path, fps=fps, min_frames=min_frames, quat_tolerance=quat_tolerance, report=report)


# --------------------------------------------------------------------------- writer


def save_motion(path: str | Path, motion: Motion) -> Path:
    """Write ``motion`` as an OMG ``MOTION.npz`` atomically; ``meta`` gains ``omg_version``.

    Returns the path written. The suffix must be ``.npz`` so the file is
    recognised when loaded back.
    """
    path = Path(path)
    if path.suffix.lower() != ".npz":
        raise ConfigError(f"{path}: motion files are written as .npz (MOTION.npz); got suffix {path.suffix!r}")
    meta = {**motion.meta, "omg_version": __version__}
    try:
        meta_text = json.dumps(meta, sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise MotionFormatError(f"{path}: meta is not JSON-serializable ({exc})") from exc
    arrays: dict[str, np.ndarray] = {
        "qpos": np.ascontiguousarray(motion.qpos, dtype=np.float32),
        "fps": np.asarray(motion.fps, dtype=np.float64),
        "meta": np.asarray(meta_text),  # 0-d unicode array: loads without pickle
    }
    if motion.body_pos is not None:
        arrays["body_pos"] = np.ascontiguousarray(motion.body_pos, dtype=np.float32)
    with atomic_write(path) as handle:
        np.savez(handle, **arrays)
    return path
