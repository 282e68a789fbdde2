"""How ``omg eval`` shows its results: the paper's columns per task, a rich table, JSON and a PNG plot.

Columns follow the paper's tables (sections/exp: text, audio and
human-reference benchmarks; the Pico table). Values are raw: distances in
mm, speeds in m/s, jerk in m/s³; R@K, Fall and J-Limit are shown in percent
as the paper does (the JSON keeps fractions). Tracker-executed columns
compare the executed motion with the generated target; "real" is the same
column computed on the ground-truth windows (a reference point, where it is
defined); the baseline column (``repeat-last`` by default) is computed by the
same code as the model's. "GT" columns compare a motion with the window's
real future over the whole horizon; "Jerk / real" is the motion's jerk over
the real windows' (1 is the real motion's smoothness).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from omg_core.eval.columns import PHYSICAL_COLUMNS, Column
from omg_core.eval.tasks import ROLLOUT_TASK, eval_task_names, get_eval_task

if TYPE_CHECKING:
    from rich.console import Console

    from omg_core.eval.runner import EvalResult

__all__ = [
    "MULTI_DRAW_COLUMNS",
    "PLOT_NAME",
    "ROLLOUT_COLUMNS",
    "TASK_COLUMNS",
    "Column",
    "columns_payload",
    "print_table",
    "render_plot",
    "result_columns",
    "write_outputs",
]

PLOT_NAME = "eval.png"


ROLLOUT_COLUMNS: list[Column] = [
    Column("finite_rate", "Finite", "higher", percent=True),
    Column("upright_rate", "Upright", "higher", percent=True),
    Column("min_pelvis_height_m", "Min pelvis height", "higher", unit="m"),
    Column("max_pelvis_height_m", "Max pelvis height", "lower", unit="m"),
    Column("max_torso_tilt_deg", "Max torso tilt", "lower", unit="deg"),
    *PHYSICAL_COLUMNS,
    Column("target_j_limit_rate", "J-Limit (kinematic)", "lower", percent=True),
    Column("fall_rate", "Fall (tracker)", "lower", percent=True),
]
"""The rollout task's columns (ours: see :mod:`omg_core.eval.rollout`)."""


class _TaskColumns(Mapping[str, list[Column]]):
    """``{task: columns}`` of every task ``omg eval`` knows: the registered tasks' own lists, and rollout's."""

    def __getitem__(self, task: str) -> list[Column]:
        if task == ROLLOUT_TASK:
            return list(ROLLOUT_COLUMNS)
        return list(get_eval_task(task).columns)

    def __iter__(self) -> Iterator[str]:
        return iter(eval_task_names())

    def __len__(self) -> int:
        return len(eval_task_names())


TASK_COLUMNS: Mapping[str, list[Column]] = _TaskColumns()
"""The columns of each task's table, in the paper's order: each registered task's
:attr:`~omg_core.eval.tasks.EvalTask.columns` (its own, then the shared ones), and rollout's."""

MULTI_DRAW_COLUMNS: list[Column] = [
    Column("draws_mpjpe_mm", "GT MPJPE, all K draws", "lower", unit="mm"),
    Column("best_of_k_mpjpe_mm", "GT MPJPE, best of K (minADE)", "lower", unit="mm"),
    Column("best_of_k_final_mm", "GT final error, best of K (minFDE)", "lower", unit="mm"),
    Column("mean_of_k_mpjpe_mm", "GT MPJPE of the K draws' mean", "lower", unit="mm"),
    Column("apd_mm", "APD (spread of the K draws)", "higher", unit="mm"),
]
"""Columns a window task adds with ``samples_per_window`` K > 1 (:func:`omg_core.eval.metrics.multi_draw_metrics`)."""


def result_columns(result: EvalResult) -> list[Column]:
    """The columns ``result`` shows: its task's, without those skipped on purpose, plus the K-draw ones."""
    skipped = _skipped_columns(result)
    return [column for column in TASK_COLUMNS[result.task] if column.key not in skipped] + _draw_columns(result)


def _draw_columns(result: EvalResult) -> list[Column]:
    return MULTI_DRAW_COLUMNS if result.details.get("samples_per_window", 1) > 1 else []


def _skipped_columns(result: EvalResult) -> set[str]:
    """Columns the run did not compute on purpose (e.g. the text task without an evaluator)."""
    if result.task == ROLLOUT_TASK:
        return set()
    return set(get_eval_task(result.task).skipped_columns(result.details))


def _notes(result: EvalResult) -> list[str]:
    if result.task == ROLLOUT_TASK:
        return []
    return list(get_eval_task(result.task).notes(result.details))


def _baseline_value(result: EvalResult, key: str) -> float | None:
    return None if result.baseline is None else result.baseline.get(key)


def columns_payload(result: EvalResult) -> list[dict[str, Any]]:
    """The task's columns with the model's and the real windows' values (raw) and their display strings."""
    rows = []
    skipped = _skipped_columns(result)
    for column in TASK_COLUMNS[result.task] + _draw_columns(result):
        model, real = result.metrics.get(column.key), result.reference.get(column.key)
        baseline = _baseline_value(result, column.key)
        rows.append(
            {
                "key": column.key,
                "label": column.label,
                "better": column.better,
                "unit": "%" if column.percent else column.unit,
                "model": model,
                "baseline": baseline,
                "real": real,
                "model_display": column.display(model),
                "baseline_display": column.display(baseline),
                "real_display": column.display(real),
                "skipped": column.key in skipped,
            }
        )
    return rows


def print_table(result: EvalResult, console: Console | None = None) -> None:
    """The task's table (one row per column of the paper's table: model, baseline and real windows)."""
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
    if result.baseline is not None:
        table.add_column(result.config.baseline, justify="right")
    table.add_column("real (GT)", justify="right", style="dim")
    for column in result_columns(result):
        cells = [column.header(), column.display(result.metrics.get(column.key))]
        if result.baseline is not None:
            cells.append(column.display(result.baseline.get(column.key)))
        cells.append(column.display(result.reference.get(column.key)))
        table.add_row(*cells)
    console.print(table)
    for note in _notes(result):
        console.print(f"note: {note}")


def _atomic_bytes(path: Path, write: Any) -> None:
    from omg_core.fileio import atomic_path

    with atomic_path(path) as staging:
        write(str(staging))


def render_plot(result: EvalResult, path: str | os.PathLike) -> Path:
    """A PNG of every column: the model's bar next to the real windows', each pair scaled to its larger value.

    Uses matplotlib when it is installed, else Pillow.
    """
    path = Path(path)
    rows = [
        (column, result.metrics.get(column.key), _baseline_value(result, column.key), result.reference.get(column.key))
        for column in result_columns(result)
    ]
    title = f"omg eval: {result.task}, {len(result.samples)} samples"
    legend = "blue: model, orange: " + (result.config.baseline if result.baseline is not None else "-") + ", grey: real"
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        _atomic_bytes(path, lambda temp: _pillow_plot(rows, f"{title}  ({legend})").save(temp, format="PNG"))
        return path

    figure, axis = plt.subplots(figsize=(9, 0.6 * len(rows) + 1.2))
    for position, (column, model, baseline, real) in enumerate(rows):
        values = (model, baseline, real)
        scale = max((abs(v) for v in values if v is not None and math.isfinite(v)), default=0.0) or 1.0
        for offset, value, color in ((-0.26, model, "#3b6fb6"), (0.0, baseline, "#e08a2c"), (0.26, real, "#9a9a9a")):
            if value is not None and math.isfinite(value):
                axis.barh(position + offset, abs(value) / scale, height=0.24, color=color)
                axis.text(abs(value) / scale + 0.01, position + offset, column.display(value), va="center", fontsize=7)
    axis.set_yticks(range(len(rows)), [row[0].header() for row in rows], fontsize=8)
    axis.invert_yaxis()
    axis.set_xlim(0, 1.3)
    axis.set_xticks([])
    axis.set_title(f"{title}  ({legend})", fontsize=9)
    figure.tight_layout()
    _atomic_bytes(path, lambda temp: figure.savefig(temp, format="png", dpi=120))
    plt.close(figure)
    return path


def _pillow_plot(rows: list[tuple[Column, float | None, float | None, float | None]], title: str) -> Any:
    from PIL import Image, ImageDraw

    label_width, bar_width, row_height, top = 300, 480, 42, 44
    image = Image.new("RGB", (label_width + bar_width + 120, top + row_height * len(rows) + 16), "white")
    draw = ImageDraw.Draw(image)
    draw.text((10, 12), title, fill="black")
    for position, (column, model, baseline, real) in enumerate(rows):
        y = top + position * row_height
        draw.text((10, y + 14), column.header(ascii_only=True), fill="black")
        values = (model, baseline, real)
        scale = max((abs(v) for v in values if v is not None and math.isfinite(v)), default=0.0) or 1.0
        for offset, value, color in ((2, model, (59, 111, 182)), (15, baseline, (224, 138, 44)), (28, real, (154, 154, 154))):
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
