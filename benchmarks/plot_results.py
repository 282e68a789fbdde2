"""Draw the measured results in ``benchmarks/results/*.json`` as PNGs (for docs/benchmarks.md).

Each JSON holds one measured table — ``columns``, ``rows``, the ``command`` that
produced it, the ``machine`` and ``date`` — and a ``plot`` spec:

- ``{"kind": "barh", "label": COLUMN, "values": [COLUMN, ...], "unit": STR}``:
  one group of horizontal bars per row (one bar per value column);
- ``{"kind": "line", "x": COLUMN, "values": [COLUMN, ...], "unit": STR}``:
  one line per value column over x;
- optional ``"reference_line": {"value": V, "label": STR}`` (a target or a baseline).

Like ``omg eval``'s plot (``omg_core.eval.report.render_plot``) it uses
matplotlib when it is installed and Pillow otherwise; files are written
atomically.

    python benchmarks/plot_results.py                       # every JSON -> docs/assets/bench_<name>.png
    python benchmarks/plot_results.py --out /tmp/plots benchmarks/results/fk.json
"""

from __future__ import annotations

import argparse
import io
import json
import math
import sys
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parents[1]
RESULTS_DIR = REPO_ROOT / "benchmarks" / "results"
ASSETS_DIR = REPO_ROOT / "docs" / "assets"
PALETTE = [(59, 111, 182), (154, 154, 154), (214, 124, 48), (76, 150, 90)]
REQUIRED = ("benchmark", "title", "command", "date", "machine", "columns", "rows", "plot")


class ResultError(ValueError):
    """A results file that does not follow the schema above (the message names file and field)."""


def load_result(path: Path) -> dict[str, Any]:
    try:
        result = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ResultError(f"{path}: unreadable JSON ({exc})") from exc
    missing = [key for key in REQUIRED if key not in result]
    if missing:
        raise ResultError(f"{path}: missing field(s) {missing}; expected {list(REQUIRED)}")
    columns = result["columns"]
    for index, row in enumerate(result["rows"]):
        if len(row) != len(columns):
            raise ResultError(f"{path}: rows[{index}] has {len(row)} values, expected {len(columns)} ({columns})")
    plot = result["plot"]
    if plot.get("kind") not in ("barh", "line"):
        raise ResultError(f"{path}: plot.kind is {plot.get('kind')!r}, expected 'barh' or 'line'")
    for key in [plot.get("label") or plot.get("x"), *plot.get("values", [])]:
        if key not in columns:
            raise ResultError(f"{path}: plot refers to column {key!r}, not one of {columns}")
    if not plot.get("values"):
        raise ResultError(f"{path}: plot.values must name at least one column")
    return result


def _series(result: dict[str, Any]) -> tuple[list[Any], list[tuple[str, list[float | None]]]]:
    columns, rows, plot = result["columns"], result["rows"], result["plot"]
    axis = columns.index(plot.get("label") or plot["x"])
    labels = [row[axis] for row in rows]
    series = []
    for name in plot["values"]:
        column = columns.index(name)
        values = [row[column] if isinstance(row[column], (int, float)) else None for row in rows]
        series.append((name, values))
    return labels, series


def _fmt(value: float) -> str:
    if value == 0:
        return "0"
    if abs(value) >= 100:
        return f"{value:.0f}"
    if abs(value) >= 1:
        return f"{value:.2f}".rstrip("0").rstrip(".")
    return f"{value:.3g}"


def _subtitle(result: dict[str, Any]) -> str:
    machine = result["machine"]
    cpu = machine.get("cpu", "?")
    cores = machine.get("cores")
    return f"{result['date']} · {cpu}{f', {cores} cores' if cores else ''} · {result['command']}"


def render_matplotlib(result: dict[str, Any], plt: Any) -> bytes:
    labels, series = _series(result)
    plot = result["plot"]
    if plot["kind"] == "barh":
        figure, axis = plt.subplots(figsize=(9, 0.42 * len(labels) * max(1, len(series)) + 1.6))
        height = 0.8 / len(series)
        for index, (name, values) in enumerate(series):
            positions = [row + (index - (len(series) - 1) / 2) * height for row in range(len(labels))]
            shown = [v if v is not None else 0 for v in values]
            axis.barh(positions, shown, height=height * 0.9, label=name, color=[c / 255 for c in PALETTE[index % 4]])
            for position, value in zip(positions, values):
                if value is not None:
                    axis.text(value, position, " " + _fmt(value), va="center", fontsize=7)
        axis.set_yticks(range(len(labels)), [str(label) for label in labels], fontsize=8)
        axis.invert_yaxis()
        axis.set_xlabel(plot.get("unit", ""))
    else:
        figure, axis = plt.subplots(figsize=(8, 4))
        for index, (name, values) in enumerate(series):
            points = [(x, y) for x, y in zip(labels, values) if y is not None]
            axis.plot([p[0] for p in points], [p[1] for p in points], marker="o", label=name,
                      color=[c / 255 for c in PALETTE[index % 4]])
        axis.set_xlabel(plot["x"])
        axis.set_ylabel(plot.get("unit", ""))
    reference = plot.get("reference_line")
    if reference:
        draw = axis.axvline if plot["kind"] == "barh" else axis.axhline
        draw(reference["value"], color="#b33", linestyle="--", linewidth=1, label=reference.get("label"))
    if len(series) > 1 or reference:
        axis.legend(fontsize=7)
    axis.set_title(result["title"] + "\n" + _subtitle(result), fontsize=8)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110)
    plt.close(figure)
    return buffer.getvalue()


def render_pillow(result: dict[str, Any]) -> bytes:
    from PIL import Image, ImageDraw, ImageFont

    labels, series = _series(result)
    plot = result["plot"]
    font = ImageFont.load_default(size=13)
    small = ImageFont.load_default(size=11)
    finite = [v for _, values in series for v in values if v is not None and math.isfinite(v)]
    reference = plot.get("reference_line")
    top_value = max([*finite, reference["value"] if reference else 0.0, 1e-12])
    margin_top, margin_bottom = 64, 44
    if plot["kind"] == "barh":
        label_width = max(int(font.getlength(str(label))) for label in labels) + 20
        bar_area, bar_height, gap = 520, 14, 10
        group = bar_height * len(series) + gap
        width, height = label_width + bar_area + 90, margin_top + group * len(labels) + margin_bottom
    else:
        label_width, bar_area = 70, 600
        width, height = label_width + bar_area + 40, 380
    image = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(image)
    draw.text((10, 8), result["title"], fill="black", font=font)
    draw.text((10, 28), _subtitle(result)[:140], fill=(90, 90, 90), font=small)
    legend_x = 10
    for index, (name, _) in enumerate(series):
        color = PALETTE[index % 4]
        draw.rectangle([legend_x, 46, legend_x + 10, 56], fill=color)
        draw.text((legend_x + 14, 44), name, fill="black", font=small)
        legend_x += int(small.getlength(name)) + 34
    if reference:
        draw.text((legend_x, 44), f"- - {reference.get('label', '')} ({_fmt(reference['value'])})", fill=(179, 51, 51), font=small)

    if plot["kind"] == "barh":
        scale = bar_area / top_value
        for row, label in enumerate(labels):
            y = margin_top + row * group
            draw.text((10, y + (group - gap) / 2 - 7), str(label), fill="black", font=font)
            for index, (_, values) in enumerate(series):
                value = values[row]
                if value is None or not math.isfinite(value):
                    continue
                y0 = y + index * bar_height
                x1 = label_width + max(1, int(value * scale))
                draw.rectangle([label_width, y0, x1, y0 + bar_height - 2], fill=PALETTE[index % 4])
                draw.text((x1 + 4, y0), _fmt(value), fill="black", font=small)
        axis_y = margin_top + group * len(labels)
        draw.line([label_width, margin_top - 4, label_width, axis_y], fill="black")
        draw.text((label_width, axis_y + 6), f"0 to {_fmt(top_value)} {plot.get('unit', '')}", fill="black", font=small)
        if reference:
            x = label_width + int(reference["value"] * scale)
            for y in range(margin_top - 4, axis_y, 8):
                draw.line([x, y, x, y + 4], fill=(179, 51, 51), width=2)
    else:
        xs = [float(x) for x in labels]
        x_min, x_max = min(xs), max(xs) if max(xs) > min(xs) else min(xs) + 1
        plot_top, plot_bottom = margin_top + 10, height - margin_bottom
        bottom_value = min(0.0, *finite)

        def to_px(x: float, y: float) -> tuple[float, float]:
            px = label_width + (x - x_min) / (x_max - x_min) * bar_area
            py = plot_bottom - (y - bottom_value) / (top_value - bottom_value) * (plot_bottom - plot_top)
            return px, py

        draw.line([label_width, plot_top, label_width, plot_bottom, label_width + bar_area, plot_bottom], fill="black")
        for tick in range(5):
            value = bottom_value + (top_value - bottom_value) * tick / 4
            _, py = to_px(x_min, value)
            draw.line([label_width - 4, py, label_width, py], fill="black")
            draw.text((6, py - 7), _fmt(value), fill="black", font=small)
        for x in xs:
            px, _ = to_px(x, bottom_value)
            draw.text((px - 10, plot_bottom + 6), _fmt(x), fill="black", font=small)
        draw.text((label_width + bar_area - 160, height - 18), f"x: {plot['x']}, y: {plot.get('unit', '')}", fill="black", font=small)
        for index, (_, values) in enumerate(series):
            points = [to_px(x, y) for x, y in zip(xs, values) if y is not None]
            if len(points) > 1:
                draw.line(points, fill=PALETTE[index % 4], width=2)
            for px, py in points:
                draw.ellipse([px - 3, py - 3, px + 3, py + 3], fill=PALETTE[index % 4])
        if reference:
            _, py = to_px(x_min, reference["value"])
            for x in range(label_width, label_width + bar_area, 10):
                draw.line([x, py, x + 5, py], fill=(179, 51, 51), width=2)
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return buffer.getvalue()


def render(result: dict[str, Any]) -> bytes:
    """PNG bytes of one result: matplotlib when installed, else Pillow."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return render_pillow(result)
    return render_matplotlib(result, plt)


def plot_all(paths: list[Path], out_dir: Path) -> list[Path]:
    from omg_core.motion.io import atomic_write

    written = []
    for path in paths:
        result = load_result(path)
        target = out_dir / f"bench_{path.stem}.png"
        with atomic_write(target) as handle:
            handle.write(render(result))
        target.chmod(0o644)  # atomic_write's temporary file is private; these are published assets
        written.append(target)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("results", nargs="*", type=Path, help="Result JSON files (default: benchmarks/results/*.json).")
    parser.add_argument("--out", type=Path, default=ASSETS_DIR, help="Folder for the PNGs (default: docs/assets).")
    args = parser.parse_args(argv)
    paths = args.results or sorted(RESULTS_DIR.glob("*.json"))
    if not paths:
        print(f"error: no result files in {RESULTS_DIR}", file=sys.stderr)
        return 2
    try:
        written = plot_all(paths, args.out)
    except ResultError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for path in written:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
