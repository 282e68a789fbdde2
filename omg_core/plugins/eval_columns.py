"""The columns of ``omg eval`` tables: :class:`Column` and the shared groups every task composes.

Every window task reports the shared motion and physics columns (ground-truth
reconstruction, C-Slide / jerk, tracker-executed errors, falls and joint limits);
a task adds its own in front (:attr:`omg_core.eval.tasks.EvalTask.columns`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

__all__ = [
    "FAILURE_COLUMNS",
    "GROUND_TRUTH_COLUMNS",
    "PHYSICAL_COLUMNS",
    "RECONSTRUCTION_COLUMNS",
    "Column",
    "tracker_columns",
]


@dataclass(frozen=True)
class Column:
    """One column of a task's table."""

    key: str  # key in EvalResult.metrics / .reference
    label: str
    better: Literal["lower", "higher", "one"]  # "one": closest to 1 is best (a ratio to the real motion)
    percent: bool = False
    unit: str = ""

    def display(self, value: float | None) -> str:
        if value is None or not math.isfinite(value):
            return "–"
        if self.percent:
            return f"{100.0 * value:.2f}"
        magnitude = abs(value)
        if magnitude >= 100:
            return f"{value:.1f}"
        if magnitude >= 1:
            return f"{value:.2f}"
        return f"{value:.4f}"

    def header(self, ascii_only: bool = False) -> str:
        """``"E_acc ↓ (mm/frame^2)"``; ``ascii_only`` spells the arrow out (for fonts without it)."""
        unit = "%" if self.percent else self.unit
        words = {"lower": "(lower is better)", "higher": "(higher is better)", "one": "(1 is best)"}
        arrow = words[self.better] if ascii_only else {"lower": "↓", "higher": "↑", "one": "→1"}[self.better]
        return f"{self.label} {arrow}" + (f" ({unit})" if unit else "")


PHYSICAL_COLUMNS = [
    Column("c_slide", "C-Slide", "lower", unit="m/s"),
    Column("jerk", "Jerk", "lower", unit="m/s^3"),
    Column("jerk_ratio", "Jerk / real", "one"),
]
GROUND_TRUTH_COLUMNS = [
    Column("mpjpe_mm", "GT MPJPE", "lower", unit="mm"),
    Column("g_mpjpe_mm", "GT g-MPJPE", "lower", unit="mm"),
]
FAILURE_COLUMNS = [
    Column("fall_rate", "Fall", "lower", percent=True),
    Column("j_limit_rate", "J-Limit", "lower", percent=True),
]


def tracker_columns(prefix: str = "") -> list[Column]:
    """The tracker-executed errors (executed vs target motion; the paper's "Target" columns with a prefix)."""
    return [
        Column("track_mpjpe_mm", f"{prefix}MPJPE", "lower", unit="mm"),
        Column("track_g_mpjpe_mm", f"{prefix}g-MPJPE", "lower", unit="mm"),
        Column("track_e_vel_mm", f"{prefix}E_vel", "lower", unit="mm/frame"),
        Column("track_e_acc_mm", f"{prefix}E_acc", "lower", unit="mm/frame^2"),
    ]


RECONSTRUCTION_COLUMNS = [
    Column("mpjpe_mm", "MPJPE", "lower", unit="mm"),
    Column("g_mpjpe_mm", "g-MPJPE", "lower", unit="mm"),
    Column("e_vel_mm", "E_vel", "lower", unit="mm/frame"),
    Column("e_acc_mm", "E_acc", "lower", unit="mm/frame^2"),
]
"""The generated motion against the window's real future (FK bodies, whole horizon), as a reference task shows it."""
