"""Clip-level validation for the build, and the build report of everything rejected or dropped.

The per-file checks (columns, NaN/Inf, quaternion norms, frame counts) live in
:mod:`omg_core.motion.validation` and run while a file is read; this module
adds what needs the whole clip or the robot: jumps between frames (missing
frames in sources without timestamps), joint limits under the build's policy,
and the frame-aligned modality arrays. Nothing is dropped silently: every
rejected clip and every dropped segment lands in :class:`BuildReport`.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from omg_core.data.errors import ClipRejected
from omg_core.data.options import ValidationOptions
from omg_core.data.records import Rejection, SourceItem
from omg_core.errors import MotionFormatError
from omg_core.motion.g1 import G1, JOINT_NAMES
from omg_core.motion.validation import (
    IssueKind,
    MotionValidationError,
    ValidationReport,
    check_joint_limits,
)

__all__ = [
    "BuildReport",
    "DroppedSegment",
    "apply_joint_limits",
    "check_frame_array",
    "check_jumps",
    "rejection_from_error",
]


def check_jumps(qpos: np.ndarray, fps: float, g1: G1, options: ValidationOptions, *, source: str) -> None:
    """Reject a clip whose root or a joint moves impossibly fast between two frames.

    Sources without timestamps (CSV, npz) show missing frames or spliced
    captures only this way. Thresholds: ``options.max_root_speed`` (m/s) and
    ``options.max_joint_speed_factor`` times each joint's velocity limit.
    """
    if qpos.shape[0] < 2:
        return
    root_speed = np.linalg.norm(np.diff(qpos[:, 0:3], axis=0), axis=1) * fps  # (T-1,) m/s
    bad = np.flatnonzero(root_speed > options.max_root_speed)
    if bad.size:
        frame = int(bad[0]) + 1
        raise ClipRejected(
            "discontinuity",
            f"{source}: frame {frame}: root moves {root_speed[bad[0]]:.3g} m/s from the previous frame "
            f"(limit {options.max_root_speed:g} m/s; {bad.size} such jumps): missing frames or a broken capture",
            frame=frame,
            column="root_pos",
        )
    joint_speed = np.abs(np.diff(qpos[:, 7:], axis=0)) * fps  # (T-1, 29) rad/s
    limit = np.asarray(g1.velocity_limits, dtype=np.float64) * options.max_joint_speed_factor
    bad_frames, bad_joints = np.nonzero(joint_speed > limit)
    if bad_frames.size:
        frame, joint = int(bad_frames[0]) + 1, int(bad_joints[0])
        raise ClipRejected(
            "discontinuity",
            f"{source}: frame {frame}, {JOINT_NAMES[joint]}: {joint_speed[frame - 1, joint]:.3g} rad/s from the "
            f"previous frame (limit {limit[joint]:.3g} = {options.max_joint_speed_factor:g} x velocity limit; "
            f"{bad_frames.size} such jumps): missing frames or a broken capture",
            frame=frame,
            column=JOINT_NAMES[joint],
        )


def apply_joint_limits(
    qpos: np.ndarray, g1: G1, options: ValidationOptions, report: ValidationReport, *, source: str
) -> np.ndarray:
    """Check joint limits; reject, clamp or keep per ``options.joint_limits``. Findings go to ``report``."""
    clamp = options.joint_limits == "clamp"
    checked, violations = check_joint_limits(
        qpos, g1, tolerance=options.joint_limit_tolerance, clamp=clamp, report=report, source=source
    )
    if violations and options.joint_limits == "reject":
        worst = max(violations, key=lambda v: v.max_excess)
        joints = ", ".join(f"{v.joint} ({v.num_frames} frames)" for v in violations[:4])
        more = f" and {len(violations) - 4} more joints" if len(violations) > 4 else ""
        raise ClipRejected(
            "joint_limit",
            f"{source}: joints outside the G1 limits by more than {options.joint_limit_tolerance:g} rad: "
            f"{joints}{more}; worst {worst.joint} by {worst.max_excess:.4g} rad at frame {worst.worst_frame} "
            f"(limits [{worst.lower:.4f}, {worst.upper:.4f}])",
            frame=worst.worst_frame,
            column=worst.joint,
        )
    return checked


def check_frame_array(
    values: np.ndarray, mask: np.ndarray, *, name: str, dim: int, frames: int, source: str
) -> tuple[np.ndarray, np.ndarray]:
    """A frame-aligned modality array (T, dim) with mask (T,): shapes must match, values finite where valid."""
    values = np.asarray(values)
    mask = np.asarray(mask)
    if values.shape != (frames, dim):
        raise ClipRejected(
            "bad_array", f"{source}: {name} has shape {tuple(values.shape)}, expected ({frames}, {dim})", column=name
        )
    if mask.shape != (frames,):
        raise ClipRejected(
            "bad_array", f"{source}: {name} mask has shape {tuple(mask.shape)}, expected ({frames},)", column=name
        )
    if not np.issubdtype(values.dtype, np.floating):
        raise ClipRejected("bad_array", f"{source}: {name} must be floating point, got {values.dtype}", column=name)
    mask = mask.astype(bool)
    bad = ~np.isfinite(values).all(axis=1) & mask
    if bad.any():
        frame = int(np.flatnonzero(bad)[0])
        raise ClipRejected(
            IssueKind.NON_FINITE.value,
            f"{source}: {name}: non-finite value at frame {frame} ({int(bad.sum())} such frames)",
            frame=frame,
            column=name,
        )
    values = np.where(mask[:, None], values, 0.0).astype(np.float32)  # invalid frames hold zeros
    return values, mask


def rejection_from_error(item: SourceItem, exc: Exception) -> Rejection:
    """The report entry for a clip that failed to load or validate."""
    if isinstance(exc, ClipRejected):
        return Rejection(item.clip_id, item.source, item.label, exc.kind, exc.message, exc.frame, exc.line, exc.column)
    if isinstance(exc, MotionValidationError):
        issue = exc.issue
        return Rejection(
            item.clip_id,
            item.source,
            item.label,
            issue.kind.value,
            issue.message,
            issue.frame,
            issue.line,
            issue.column,
        )
    if isinstance(exc, MotionFormatError):
        return Rejection(item.clip_id, item.source, item.label, "bad_file", str(exc))
    from omg_core.errors import InputFileError, LimitExceededError

    if isinstance(exc, LimitExceededError):
        return Rejection(item.clip_id, item.source, item.label, "over_limit", str(exc))
    if isinstance(exc, InputFileError):
        return Rejection(item.clip_id, item.source, item.label, "unreadable", str(exc))
    raise TypeError(f"not a rejection: {type(exc).__name__}: {exc}")


@dataclass(frozen=True)
class DroppedSegment:
    """A stretch of an accepted clip that yields no training window (shorter than one window)."""

    clip: str
    start: int
    end: int
    reason: str

    def to_dict(self) -> dict[str, Any]:
        return {"clip": self.clip, "start": self.start, "end": self.end, "reason": self.reason}


@dataclass
class BuildReport:
    """Every clip rejected (with its reason), every non-fatal finding and every dropped segment."""

    rejected: list[Rejection] = field(default_factory=list)
    issues: list[dict[str, Any]] = field(default_factory=list)  # {"clip": id, **ValidationIssue.to_dict()}
    dropped_segments: list[DroppedSegment] = field(default_factory=list)

    def rejection_counts(self) -> dict[str, int]:
        return dict(sorted(Counter(r.kind for r in self.rejected).items()))

    def to_dict(self) -> dict[str, Any]:
        return {
            "num_rejected": len(self.rejected),
            "rejection_counts": self.rejection_counts(),
            "rejected": [r.to_dict() for r in self.rejected],
            "num_issues": len(self.issues),
            "issues": list(self.issues),
            "num_dropped_segments": len(self.dropped_segments),
            "dropped_frames": int(sum(d.end - d.start for d in self.dropped_segments)),
            "dropped_segments": [d.to_dict() for d in self.dropped_segments],
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> BuildReport:
        return cls(
            rejected=[Rejection.from_dict(r) for r in data.get("rejected", [])],
            issues=list(data.get("issues", [])),
            dropped_segments=[
                DroppedSegment(str(d["clip"]), int(d["start"]), int(d["end"]), str(d["reason"]))
                for d in data.get("dropped_segments", [])
            ],
        )

    def rejection_table(self, title: str = "Rejected clips") -> Any:
        """A rich Table with one row per rejected clip (clip, kind, where, reason)."""
        from rich.table import Table

        table = Table(title=title, title_justify="left")
        for column in ("Clip", "Kind", "Where", "Reason"):
            table.add_column(column, overflow="fold")
        for rejection in self.rejected:
            where = []
            if rejection.frame is not None:
                where.append(f"frame {rejection.frame}")
            if rejection.line is not None:
                where.append(f"line {rejection.line}")
            if rejection.column is not None:
                where.append(str(rejection.column))
            table.add_row(rejection.clip, rejection.kind, ", ".join(where) or "-", rejection.message, style="red")
        return table
