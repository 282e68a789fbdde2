"""Checks for G1 motion data (qpos36 and raw g1-moves rows).

Two kinds of outcome:

- **fatal** problems (wrong column count, non-finite values, quaternions that
  are not close to unit norm, too few frames) raise
  :class:`MotionValidationError` — a :class:`~omg_core.errors.MotionFormatError`
  whose message names the file, the frame (or the file's line) and the column,
  and whose ``issue`` attribute carries the same facts as data;
- **non-fatal** findings (quaternions renormalized, joints outside their
  limits, values clamped) become :class:`ValidationIssue` entries in a
  :class:`ValidationReport`, which serializes to JSON with :meth:`~ValidationReport.to_dict`.

All checks work on numpy arrays in float64; qpos is ``(T, 36)`` = root xyz,
root quaternion (**wxyz** unless a check is told otherwise), 29 joint angles.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any, Literal

import numpy as np

from omg_core.errors import MotionFormatError
from omg_core.motion.g1 import JOINT_NAMES, NUM_JOINTS, QPOS_DIM

__all__ = [
    "QUAT_TOLERANCE",
    "QUAT_NOTE_THRESHOLD",
    "QUAT_UNIT_EPS",
    "LIMIT_TOLERANCE",
    "IssueKind",
    "Severity",
    "ValidationIssue",
    "ValidationReport",
    "MotionValidationError",
    "JointLimitViolation",
    "qpos_column_names",
    "resolve_joint_limits",
    "check_num_columns",
    "check_finite",
    "check_min_frames",
    "normalize_root_quaternions",
    "check_joint_limits",
    "validate_qpos",
]

ROOT_QUAT = slice(3, 7)
JOINTS = slice(7, QPOS_DIM)

# |‖q‖ − 1| above this is not a rounding artefact but a broken file: fatal.
QUAT_TOLERANCE = 1e-2
# Below this, renormalizing is silent: 6-decimal CSVs are off by ~1e-6 everywhere.
QUAT_NOTE_THRESHOLD = 1e-4
# At or below this a quaternion is already unit to float32 precision (rounding of a
# float32 unit quaternion moves its norm by ≲ 3e-7) and is kept bit for bit, so a
# saved motion loads back unchanged.
QUAT_UNIT_EPS = 1e-6
# Joint-limit slack (rad). Retargeters clamp to limits printed with 4–6 decimals,
# so real clips sit up to ~1e-5 rad outside; 1e-4 rad (0.006°) separates that
# rounding from real violations.
LIMIT_TOLERANCE = 1e-4


class Severity(str, Enum):
    """How much a non-fatal finding matters (fatal ones are exceptions, not issues)."""

    INFO = "info"  # data was repaired losslessly enough to use as is
    WARNING = "warning"  # data is usable but physically questionable


class IssueKind(str, Enum):
    EMPTY_FILE = "empty_file"
    UNREADABLE = "unreadable"
    COLUMN_COUNT = "column_count"
    NOT_A_NUMBER = "not_a_number"
    NON_FINITE = "non_finite"
    NON_UNIT_QUATERNION = "non_unit_quaternion"
    QUATERNION_RENORMALIZED = "quaternion_renormalized"
    JOINT_LIMIT = "joint_limit"
    JOINT_CLAMPED = "joint_clamped"
    TOO_FEW_FRAMES = "too_few_frames"
    BAD_ARRAY = "bad_array"
    DROPPED_FIELD = "dropped_field"


@dataclass(frozen=True)
class ValidationIssue:
    """One finding. Frames are 0-based indices; ``line`` is the 1-based line of a text file."""

    kind: IssueKind
    message: str
    severity: Severity = Severity.WARNING
    frame: int | None = None  # first frame concerned
    frame_end: int | None = None  # last frame concerned (inclusive)
    line: int | None = None
    column: str | None = None  # column name, e.g. "left_knee_joint" or "root_quat_w"
    value: float | None = None  # the size of the problem (max excess, max |‖q‖−1|, ...)
    count: int | None = None  # how many frames/values are concerned

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"kind": self.kind.value, "severity": self.severity.value, "message": self.message}
        for name in ("frame", "frame_end", "line", "column", "value", "count"):
            item = getattr(self, name)
            if item is not None:
                out[name] = item
        return out


@dataclass
class ValidationReport:
    """Non-fatal findings about one motion, in the order they were found."""

    source: str | None = None
    issues: list[ValidationIssue] = field(default_factory=list)

    def add(self, issue: ValidationIssue) -> None:
        self.issues.append(issue)

    def extend(self, issues: Sequence[ValidationIssue]) -> None:
        self.issues.extend(issues)

    def of_kind(self, kind: IssueKind) -> list[ValidationIssue]:
        return [issue for issue in self.issues if issue.kind == kind]

    @property
    def warnings(self) -> list[ValidationIssue]:
        return [issue for issue in self.issues if issue.severity == Severity.WARNING]

    @property
    def clean(self) -> bool:
        """True when nothing worth a warning was found (infos allowed)."""
        return not self.warnings

    def __len__(self) -> int:
        return len(self.issues)

    def __iter__(self) -> Iterator[ValidationIssue]:
        return iter(self.issues)

    def to_dict(self) -> dict[str, Any]:
        return {
            "source": self.source,
            "clean": self.clean,
            "num_warnings": len(self.warnings),
            "issues": [issue.to_dict() for issue in self.issues],
        }


class MotionValidationError(MotionFormatError):
    """A fatal validation failure; ``issue`` holds the structured finding."""

    def __init__(self, issue: ValidationIssue) -> None:
        super().__init__(issue.message)
        self.issue = issue


@dataclass(frozen=True)
class JointLimitViolation:
    """Frames where one joint leaves ``[lower, upper]`` by more than the tolerance."""

    joint: str
    joint_index: int  # 0..28, qpos column 7 + joint_index
    lower: float
    upper: float
    num_frames: int
    first_frame: int
    last_frame: int
    max_excess: float  # rad beyond the nearer limit, at worst_frame
    worst_frame: int

    def to_dict(self) -> dict[str, Any]:
        return {
            "joint": self.joint,
            "joint_index": self.joint_index,
            "lower": self.lower,
            "upper": self.upper,
            "num_frames": self.num_frames,
            "first_frame": self.first_frame,
            "last_frame": self.last_frame,
            "max_excess": self.max_excess,
            "worst_frame": self.worst_frame,
        }


# --------------------------------------------------------------------------- helpers


def qpos_column_names(
    joint_names: Sequence[str] | None = None, quat_order: Literal["wxyz", "xyzw"] = "wxyz"
) -> tuple[str, ...]:
    """Names of the 36 columns: root_pos_x..z, root_quat_* in ``quat_order``, then the joints."""
    joints = tuple(joint_names) if joint_names is not None else JOINT_NAMES
    if len(joints) != NUM_JOINTS:
        raise ValueError(f"expected {NUM_JOINTS} joint names, got {len(joints)}")
    quat = tuple(f"root_quat_{axis}" for axis in quat_order)
    return ("root_pos_x", "root_pos_y", "root_pos_z", *quat, *joints)


def _source_label(source: str | Path | None) -> str:
    return str(source) if source is not None else "<motion>"


def _where(
    source: str | Path | None,
    frame: int | None,
    lines: np.ndarray | None,
    column: int | None = None,
    column_names: Sequence[str] | None = None,
) -> tuple[str, int | None, str | None]:
    """Human location text, the file line (if known) and the column name."""
    parts = [_source_label(source)]
    line = None
    if frame is not None:
        if lines is not None:
            line = int(lines[frame])
            parts.append(f"line {line} (frame {frame})")
        else:
            parts.append(f"frame {frame}")
    name = None
    if column is not None:
        name = column_names[column] if column_names is not None else None
        parts.append(f"column {column + 1}" + (f" ({name})" if name else ""))
    return ", ".join(parts), line, name


def _frames_text(frames: np.ndarray, lines: np.ndarray | None) -> str:
    first, last = int(frames[0]), int(frames[-1])
    text = f"frames {first}-{last}" if last != first else f"frame {first}"
    if lines is not None:
        text += f" (lines {int(lines[first])}-{int(lines[last])})" if last != first else f" (line {int(lines[first])})"
    return text


def resolve_joint_limits(joint_limits: Any) -> tuple[np.ndarray, tuple[str, ...]]:
    """Joint limits ``(29, 2)`` [lower, upper] in rad, and joint names, from an array or a robot.

    ``joint_limits`` is an array-like of shape (29, 2), or an object with a
    ``joint_limits`` attribute (e.g. :class:`omg_core.motion.g1.G1`) and
    optionally ``joint_names``.
    """
    names: tuple[str, ...] = JOINT_NAMES
    if hasattr(joint_limits, "joint_limits"):
        robot_names = getattr(joint_limits, "joint_names", None)
        if robot_names is not None:
            names = tuple(robot_names)
        joint_limits = joint_limits.joint_limits
    if hasattr(joint_limits, "detach"):  # torch tensor
        joint_limits = joint_limits.detach().cpu().numpy()
    limits = np.asarray(joint_limits, dtype=np.float64)
    if limits.shape != (NUM_JOINTS, 2):
        raise ValueError(f"joint limits must have shape ({NUM_JOINTS}, 2), got {limits.shape}")
    if len(names) != NUM_JOINTS:
        raise ValueError(f"expected {NUM_JOINTS} joint names, got {len(names)}")
    if not np.isfinite(limits).all() or (limits[:, 0] > limits[:, 1]).any():
        bad = int(np.flatnonzero(~np.isfinite(limits).all(1) | (limits[:, 0] > limits[:, 1]))[0])
        raise ValueError(f"joint limits of {names[bad]} are not a finite [lower, upper] pair: {limits[bad].tolist()}")
    return limits, names


# --------------------------------------------------------------------------- fatal checks


def check_num_columns(array: np.ndarray, *, source: str | Path | None = None, expected: int = QPOS_DIM) -> None:
    """Raise unless ``array`` is 2-D with ``expected`` columns."""
    if array.ndim != 2 or array.shape[1] != expected:
        message = f"{_source_label(source)}: expected an array of shape (T, {expected}), got {tuple(array.shape)}"
        raise MotionValidationError(ValidationIssue(IssueKind.COLUMN_COUNT, message))


def check_finite(
    values: np.ndarray,
    *,
    source: str | Path | None = None,
    column_names: Sequence[str] | None = None,
    lines: np.ndarray | None = None,
) -> None:
    """Raise naming the first NaN/Inf (frame or line, and column) and how many there are."""
    bad = ~np.isfinite(values)
    if not bad.any():
        return
    frames, columns = np.nonzero(bad.reshape(values.shape[0], -1))  # (T, ...) -> (T, C)
    frame, column = int(frames[0]), int(columns[0])
    where, line, name = _where(source, frame, lines, column, column_names)
    value = values.reshape(values.shape[0], -1)[frame, column]  # (T, ...) -> (T, C)
    total = int(bad.sum())
    num_frames = len(np.unique(frames))
    message = f"{where}: non-finite value {value}" + (
        f" ({total} non-finite values in {num_frames} frames)" if total > 1 else ""
    )
    raise MotionValidationError(
        ValidationIssue(
            IssueKind.NON_FINITE,
            message,
            frame=frame,
            line=line,
            column=name,
            count=total,
        )
    )


def check_min_frames(
    num_frames: int,
    *,
    min_frames: int,
    source: str | Path | None = None,
    fps: float | None = None,
) -> None:
    """Raise when a motion has fewer than ``min_frames`` frames."""
    if num_frames >= min_frames:
        return
    rate = f" at {fps:g} fps" if fps is not None else ""
    kind = IssueKind.EMPTY_FILE if num_frames == 0 else IssueKind.TOO_FEW_FRAMES
    message = f"{_source_label(source)}: {num_frames} frames{rate}, at least {min_frames} required"
    raise MotionValidationError(ValidationIssue(kind, message, count=num_frames))


def normalize_root_quaternions(
    qpos: np.ndarray,
    *,
    source: str | Path | None = None,
    tolerance: float = QUAT_TOLERANCE,
    note_above: float = QUAT_NOTE_THRESHOLD,
    report: ValidationReport | None = None,
    lines: np.ndarray | None = None,
    quat_columns: slice = ROOT_QUAT,
    column_names: Sequence[str] | None = None,
) -> np.ndarray:
    """Return ``qpos`` with unit root quaternions.

    Quaternions within ``tolerance`` of unit norm are renormalized (noted in
    ``report`` when some are off by more than ``note_above``); any further off
    raises, naming the first such frame. Those within :data:`QUAT_UNIT_EPS`
    are already unit and are returned unchanged.
    """
    quats = qpos[:, quat_columns]
    norms = np.linalg.norm(quats, axis=1)
    deviation = np.abs(norms - 1.0)
    names = column_names if column_names is not None else qpos_column_names()
    start = quat_columns.start
    bad = np.flatnonzero(deviation >= tolerance)
    if bad.size:
        frame = int(bad[0])
        where, line, _ = _where(source, frame, lines)
        quat_names = ",".join(names[start : quat_columns.stop])
        message = (
            f"{where}, columns {start + 1}-{quat_columns.stop} ({quat_names}): root quaternion has norm "
            f"{norms[frame]:.6g}, expected 1 ± {tolerance:g} ({bad.size} such frames)"
        )
        raise MotionValidationError(
            ValidationIssue(
                IssueKind.NON_UNIT_QUATERNION,
                message,
                frame=frame,
                frame_end=int(bad[-1]),
                line=line,
                column=quat_names,
                value=float(deviation[frame]),
                count=int(bad.size),
            )
        )
    out = qpos.copy()
    fix = deviation > QUAT_UNIT_EPS
    out[fix, quat_columns] = quats[fix] / norms[fix, None]
    noted = np.flatnonzero(deviation > note_above)
    if report is not None and noted.size:
        worst = int(noted[np.argmax(deviation[noted])])
        report.add(
            ValidationIssue(
                IssueKind.QUATERNION_RENORMALIZED,
                f"renormalized {noted.size} root quaternions in {_frames_text(noted, lines)}; "
                f"largest |‖q‖−1| = {deviation[worst]:.3g} at frame {worst}",
                severity=Severity.INFO,
                frame=int(noted[0]),
                frame_end=int(noted[-1]),
                line=int(lines[noted[0]]) if lines is not None else None,
                value=float(deviation[worst]),
                count=int(noted.size),
            )
        )
    return out


# --------------------------------------------------------------------------- non-fatal checks


def check_joint_limits(
    qpos: np.ndarray,
    joint_limits: Any,
    *,
    tolerance: float = LIMIT_TOLERANCE,
    clamp: bool = False,
    report: ValidationReport | None = None,
    source: str | Path | None = None,
    lines: np.ndarray | None = None,
) -> tuple[np.ndarray, list[JointLimitViolation]]:
    """Find joints outside their limits; optionally clamp them.

    Args:
        qpos: (T, 36) qpos, or (T, 29) joint angles.
        joint_limits: (29, 2) limits or an object with ``joint_limits`` / ``joint_names`` (a G1).
        tolerance: slack in rad before a value counts as a violation.
        clamp: return a copy with every joint clamped into its limits.
        report: receives one warning per violating joint (and one info if clamped).

    Returns:
        (qpos, clamped if asked, else the input), violations ordered by joint.
    """
    limits, names = resolve_joint_limits(joint_limits)
    if qpos.ndim != 2 or qpos.shape[1] not in (QPOS_DIM, NUM_JOINTS):
        raise MotionValidationError(
            ValidationIssue(
                IssueKind.BAD_ARRAY,
                f"{_source_label(source)}: expected (T, {QPOS_DIM}) qpos or (T, {NUM_JOINTS}) joint angles, "
                f"got {tuple(qpos.shape)}",
            )
        )
    joints = qpos[:, JOINTS] if qpos.shape[1] == QPOS_DIM else qpos
    lower, upper = limits[:, 0], limits[:, 1]
    excess = np.maximum(lower - joints, joints - upper)  # (T, 29); > 0 outside the range
    violations: list[JointLimitViolation] = []
    for index in np.flatnonzero((excess > tolerance).any(axis=0)):
        joint = int(index)
        frames = np.flatnonzero(excess[:, joint] > tolerance)
        worst = int(frames[np.argmax(excess[frames, joint])])
        violation = JointLimitViolation(
            joint=names[joint],
            joint_index=joint,
            lower=float(lower[joint]),
            upper=float(upper[joint]),
            num_frames=int(frames.size),
            first_frame=int(frames[0]),
            last_frame=int(frames[-1]),
            max_excess=float(excess[worst, joint]),
            worst_frame=worst,
        )
        violations.append(violation)
        if report is not None:
            side = "below" if joints[worst, joint] < lower[joint] else "above"
            report.add(
                ValidationIssue(
                    IssueKind.JOINT_LIMIT,
                    f"{names[joint]} outside [{lower[joint]:.4f}, {upper[joint]:.4f}] in {frames.size} frames "
                    f"({_frames_text(frames, lines)}); worst {violation.max_excess:.4g} rad {side} the limit "
                    f"at frame {worst}",
                    severity=Severity.WARNING,
                    frame=violation.first_frame,
                    frame_end=violation.last_frame,
                    line=int(lines[frames[0]]) if lines is not None else None,
                    column=names[joint],
                    value=violation.max_excess,
                    count=violation.num_frames,
                )
            )
    if not clamp:
        return qpos, violations
    out = qpos.copy()
    target = out[:, JOINTS] if out.shape[1] == QPOS_DIM else out
    outside = int((excess > 0).sum())
    np.clip(target, lower, upper, out=target)
    if report is not None and outside:
        report.add(
            ValidationIssue(
                IssueKind.JOINT_CLAMPED,
                f"clamped {outside} joint values into their limits",
                severity=Severity.INFO,
                count=outside,
            )
        )
    return out, violations


def validate_qpos(
    qpos: np.ndarray,
    *,
    source: str | Path | None = None,
    joint_limits: Any = None,
    min_frames: int = 1,
    fps: float | None = None,
    quat_tolerance: float = QUAT_TOLERANCE,
    limit_tolerance: float = LIMIT_TOLERANCE,
    clamp: bool = False,
    report: ValidationReport | None = None,
    lines: np.ndarray | None = None,
) -> tuple[np.ndarray, ValidationReport]:
    """Run every qpos check; return the repaired float64 qpos (T, 36) and the report.

    Fatal problems raise :class:`MotionValidationError`. Joint limits are only
    checked when ``joint_limits`` is given (an array or a G1).
    """
    report = report if report is not None else ValidationReport(source=str(source) if source else None)
    values = np.asarray(qpos, dtype=np.float64)
    check_num_columns(values, source=source)
    check_min_frames(values.shape[0], min_frames=min_frames, source=source, fps=fps)
    names = qpos_column_names(resolve_joint_limits(joint_limits)[1] if joint_limits is not None else None)
    check_finite(values, source=source, column_names=names, lines=lines)
    values = normalize_root_quaternions(
        values, source=source, tolerance=quat_tolerance, report=report, lines=lines, column_names=names
    )
    if joint_limits is not None:
        values, _ = check_joint_limits(
            values, joint_limits, tolerance=limit_tolerance, clamp=clamp, report=report, source=source, lines=lines
        )
    return values, report

