"""How ``omg eval`` shows its results: the paper's columns per task, a rich table, JSON and a PNG plot.

Columns follow the paper's tables (sections/exp: text, audio and
human-reference benchmarks; the Pico table). Values are raw: distances in
mm, speeds in m/s, jerk in m/s³; R@K, Fall and J-Limit are shown in percent
as the paper does (the JSON keeps fractions). Tracker-executed columns
compare the executed motion with the generated target; "real" is the same
column computed on the ground-truth windows (a reference point, where it is
defined).
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    from rich.console import Console

    from omg_core.eval.runner import EvalResult

__all__ = ["PLOT_NAME", "TASK_COLUMNS", "Column", "columns_payload", "print_table", "render_plot", "write_outputs"]

PLOT_NAME = "eval.png"


@dataclass(frozen=True)
class Column:
    """One column of a task's table."""

    key: str  # key in EvalResult.metrics / .reference
    label: str
    better: Literal["lower", "higher"]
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
        if ascii_only:
            arrow = "(lower is better)" if self.better == "lower" else "(higher is better)"
        else:
            arrow = "↓" if self.better == "lower" else "↑"
        return f"{self.label} {arrow}" + (f" ({unit})" if unit else "")


_PHYSICAL = [Column("c_slide", "C-Slide", "lower", unit="m/s"), Column("jerk", "Jerk", "lower", unit="m/s^3")]
_FAILURES = [
    Column("fall_rate", "Fall", "lower", percent=True),
    Column("j_limit_rate", "J-Limit", "lower", percent=True),
]


def _tracker(prefix: str = "") -> list[Column]:
    return [
        Column("track_mpjpe_mm", f"{prefix}MPJPE", "lower", unit="mm"),
        Column("track_g_mpjpe_mm", f"{prefix}g-MPJPE", "lower", unit="mm"),
        Column("track_e_vel_mm", f"{prefix}E_vel", "lower", unit="mm/frame"),
        Column("track_e_acc_mm", f"{prefix}E_acc", "lower", unit="mm/frame^2"),
    ]


TASK_COLUMNS: dict[str, list[Column]] = {
    "text": [
        Column("fid", "FID", "lower"),
        Column("matching", "Matching", "lower"),
        Column("r1", "R@1", "higher", percent=True),
        Column("r2", "R@2", "higher", percent=True),
        Column("r3", "R@3", "higher", percent=True),
        Column("diversity", "Diversity", "higher"),
        *_PHYSICAL,
        *_tracker(),
        *_FAILURES,
    ],
    "audio": [
        Column("beat_align", "BeatAlign", "higher"),
        Column("fid_k", "FID_k", "lower"),
        Column("fid_g", "FID_g", "lower"),
        Column("pfc", "PFC", "lower"),
        *_PHYSICAL,
        *_tracker(),
        *_FAILURES,
    ],
    "human_ref": [
        Column("mpjpe_mm", "MPJPE", "lower", unit="mm"),
        Column("g_mpjpe_mm", "g-MPJPE", "lower", unit="mm"),
        Column("ee_error_mm", "EE Error", "lower", unit="mm"),
        Column("e_vel_mm", "E_vel", "lower", unit="mm/frame"),
        Column("e_acc_mm", "E_acc", "lower", unit="mm/frame^2"),
        *_PHYSICAL,
        *_tracker("Target "),
        *_FAILURES,
    ],
    "pico": [
        Column("mpjpe_mm", "MPJPE", "lower", unit="mm"),
        Column("g_mpjpe_mm", "g-MPJPE", "lower", unit="mm"),
        Column("e_vel_mm", "E_vel", "lower", unit="mm/frame"),
        Column("e_acc_mm", "E_acc", "lower", unit="mm/frame^2"),
        Column("kp_error_mm", "KP Error", "lower", unit="mm"),
        Column("ee_error_mm", "EE Error", "lower", unit="mm"),
        *_PHYSICAL,
        *_tracker("Target "),
        *_FAILURES,
    ],
}
"""The columns of each task's table, in the paper's order (Pico adds the keypoint and EE errors)."""


def columns_payload(result: EvalResult) -> list[dict[str, Any]]:
    """The task's columns with the model's and the real windows' values (raw) and their display strings."""
    rows = []
    for column in TASK_COLUMNS[result.task]:
        model, real = result.metrics.get(column.key), result.reference.get(column.key)
        rows.append(
            {
                "key": column.key,
                "label": column.label,
                "better": column.better,
                "unit": "%" if column.percent else column.unit,
                "model": model,
                "real": real,
                "model_display": column.display(model),
                "real_display": column.display(real),
            }
        )
    return rows


def print_table(result: EvalResult, console: Console | None = None) -> None:
    """The task's table (one row per column of the paper's table: model vs real windows)."""
    from rich.console import Console
    from rich.table import Table

    console = console or Console()
    source = result.model or result.motions_dir or "?"
    table = Table(
        title=f"omg eval — {result.task} — {len(result.samples)} samples of {result.data} ({result.config.split})",
        caption=f"{source}; tracker {result.config.tracker if result.config.simulate else 'off'}; "
        f"{result.timings.get('total_s', float('nan')):.1f} s",
    )
    table.add_column("metric")
    table.add_column("model", justify="right")
    table.add_column("real (GT)", justify="right", style="dim")
    for column in TASK_COLUMNS[result.task]:
        table.add_row(
            column.header(),
            column.display(result.metrics.get(column.key)),
            column.display(result.reference.get(column.key)),
        )
    console.print(table)


def _atomic_bytes(path: Path, write: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(handle)
    try:
        write(temp)
        os.replace(temp, path)
    except BaseException:
        Path(temp).unlink(missing_ok=True)
        raise


def render_plot(result: EvalResult, path: str | os.PathLike) -> Path:
    """A PNG of every column: the model's bar next to the real windows', each pair scaled to its larger value.

    Uses matplotlib when it is installed, else Pillow.
    """
    path = Path(path)
    rows = [
        (column, result.metrics.get(column.key), result.reference.get(column.key))
        for column in TASK_COLUMNS[result.task]
    ]
    title = f"omg eval: {result.task}, {len(result.samples)} samples"
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        _atomic_bytes(path, lambda temp: _pillow_plot(rows, title).save(temp, format="PNG"))
        return path

    figure, axis = plt.subplots(figsize=(9, 0.45 * len(rows) + 1.2))
    for position, (column, model, real) in enumerate(rows):
        scale = max((abs(v) for v in (model, real) if v is not None and math.isfinite(v)), default=0.0) or 1.0
        for offset, value, color in ((-0.18, model, "#3b6fb6"), (0.18, real, "#9a9a9a")):
            if value is not None and math.isfinite(value):
                axis.barh(position + offset, abs(value) / scale, height=0.34, color=color)
                axis.text(abs(value) / scale + 0.01, position + offset, column.display(value), va="center", fontsize=7)
    axis.set_yticks(range(len(rows)), [column.header() for column, _, _ in rows], fontsize=8)
    axis.invert_yaxis()
    axis.set_xlim(0, 1.3)
    axis.set_xticks([])
    axis.set_title(title + "  (blue: model, grey: real)")
    figure.tight_layout()
    _atomic_bytes(path, lambda temp: figure.savefig(temp, format="png", dpi=120))
    plt.close(figure)
    return path


def _pillow_plot(rows: list[tuple[Column, float | None, float | None]], title: str) -> Any:
    from PIL import Image, ImageDraw

    label_width, bar_width, row_height, top = 300, 480, 30, 44
    image = Image.new("RGB", (label_width + bar_width + 120, top + row_height * len(rows) + 16), "white")
    draw = ImageDraw.Draw(image)
    draw.text((10, 12), title + "  (blue: model, grey: real)", fill="black")
    for position, (column, model, real) in enumerate(rows):
        y = top + position * row_height
        draw.text((10, y + 8), column.header(ascii_only=True), fill="black")
        scale = max((abs(v) for v in (model, real) if v is not None and math.isfinite(v)), default=0.0) or 1.0
        for offset, value, color in ((2, model, (59, 111, 182)), (15, real, (154, 154, 154))):
            if value is None or not math.isfinite(value):
                continue
            length = max(1, int(bar_width * abs(value) / scale))
            draw.rectangle([label_width, y + offset, label_width + length, y + offset + 10], fill=color)
            draw.text((label_width + length + 6, y + offset - 1), column.display(value), fill="black")
    return image


def write_outputs(result: EvalResult, out_dir: Path) -> dict[str, Path]:
    """``results.json`` (metrics, reference, columns, timings), ``manifest.json`` and ``eval.png`` in ``out_dir``."""
    from omg_core.eval.runner import MANIFEST_NAME, RESULTS_NAME, write_json_atomic

    out_dir.mkdir(parents=True, exist_ok=True)
    payload = result.to_dict()
    payload["columns"] = columns_payload(result)
    paths = {"results": out_dir / RESULTS_NAME, "manifest": out_dir / MANIFEST_NAME, "plot": out_dir / PLOT_NAME}
    write_json_atomic(paths["results"], payload)
    write_json_atomic(paths["manifest"], result.manifest())
    render_plot(result, paths["plot"])
    return paths
