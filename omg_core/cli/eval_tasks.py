"""``omg eval --task NAME`` for the closed-loop tasks that plugins provide (see :mod:`omg_core.eval.experiment_tasks`)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import typer

__all__ = ["print_task_rows", "run_plugin_task"]


def _json_ready(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if hasattr(value, "tolist"):
        return _json_ready(value.tolist())
    return value


def print_task_rows(report: dict[str, Any]) -> None:
    """The report's ``rows`` as a table: successes / rollouts, rate and its 95 % interval."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"omg eval --task {report.get('task', '?')}")
    for column in ("row", "successes", "rate", "95 % interval"):
        table.add_column(column, justify="left" if column == "row" else "right")
    for name, row in report.get("rows", {}).items():
        low, high = row.get("wilson95", (math.nan, math.nan))
        table.add_row(name, f"{row['successes']}/{row['rollouts']}", f"{row['success_rate']:.1%}", f"{low:.0%}–{high:.0%}")
    Console().print(table)


def run_plugin_task(
    task: str,
    *,
    model: str | None,
    seed: int,
    steps: int | None,
    guidance: str | None,
    simulate: bool,
    tracker: str,
    device: str,
    options: list[str] | None,
    out: Path | None,
    json_output: bool,
) -> None:
    from omg_core.errors import ConfigError
    from omg_core.eval.experiment_tasks import TaskRequest, find_task, parse_task_options
    from omg_core.fileio import write_json_atomic

    provider = find_task(task)
    if model is None:
        raise ConfigError(f"omg eval --task {task}: --model RUN is required")
    scale: float | None = None
    if guidance is not None:
        try:
            scale = float(guidance)
        except ValueError:
            raise ConfigError(f"omg eval --task {task}: --guidance must be one number, got {guidance!r}") from None
    request = TaskRequest(
        seed=seed, steps=steps, guidance=scale, simulate=simulate, tracker=tracker, device=device,
        options=parse_task_options(options),
    )
    progress_bar = None
    if not json_output:
        from rich.progress import Progress

        progress_bar = Progress(transient=True)
        progress_bar.start()
    bars: dict[str, Any] = {}

    def progress(stage: str, done: int, total: int) -> None:
        if progress_bar is None:
            return
        if "all" not in bars:
            bars["all"] = progress_bar.add_task(task, total=total)
        progress_bar.update(bars["all"], completed=done, description=f"{task}: {stage}")

    try:
        report = _json_ready(provider.evaluate(model, request, progress))
    finally:
        if progress_bar is not None:
            progress_bar.stop()
    report["model"] = str(model)
    if out is not None:
        write_json_atomic(Path(out) / "results.json", report)
    if json_output:
        typer.echo(json.dumps(report, indent=2))
        return
    print_task_rows(report)
    if out is not None:
        typer.echo(f"wrote {Path(out) / 'results.json'}")
