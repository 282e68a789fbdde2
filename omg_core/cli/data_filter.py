"""``omg data filter``: the sim-in-the-loop filter over a built dataset (see :mod:`omg_core.data.filter`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from omg_core.cli.options import JsonOption, RobotOption

if TYPE_CHECKING:
    from rich.console import Console

    from omg_core.sim.filter import FilterResult

__all__ = ["filter_command", "print_filter_result", "register_data"]


def register_data(data_app: typer.Typer) -> None:
    data_app.command("filter")(filter_command)


def filter_command(
    dataset: Annotated[Path, typer.Argument(help="A dataset directory built by `omg data build`.", show_default=False)],
    out: Annotated[Path, typer.Option("--out", help="The filtered dataset directory to create.", show_default=False)],
    root_assist: Annotated[
        float | None,
        typer.Option(
            "--root-assist",
            min=0.0,
            max=1.0,
            help="Aid, not physics: pull the pelvis toward the reference with a wrench capped at this fraction "
            "of body weight (default off; plain PD keeps ~0 real clips).",
            show_default=False,
        ),
    ] = None,
    workers: Annotated[
        int | None,
        typer.Option(
            "--workers", min=1, help="Processes (default: all CPUs; 1 = in this process).", show_default=False
        ),
    ] = None,
    reject_joint_limits: Annotated[
        bool, typer.Option("--reject-joint-limits", help="Also reject clips whose executed joints leave their range.")
    ] = False,
    feasibility_threshold: Annotated[
        float | None,
        typer.Option(
            "--feasibility-threshold",
            help="Also reject references whose mean feasibility residual exceeds PCT % of body weight "
            "(real g1-moves: 0.2-14 %).",
            metavar="PCT",
            show_default=False,
        ),
    ] = None,
    max_clips: Annotated[
        int | None,
        typer.Option("--max-clips", min=1, help="Execute only the first N clips (the rest is left out).", metavar="N"),
    ] = None,
    tracker: Annotated[
        str, typer.Option("--tracker", help="Tracker name (built-in: wbc, pd = the paper's PD executor; more from plugins).")
    ] = "wbc",
    full_rollout: Annotated[
        bool,
        typer.Option(
            "--full-rollout", help="Keep simulating a clip after its fall is certain (slower; default stops)."
        ),
    ] = False,
    overwrite: Annotated[
        bool,
        typer.Option(
            "--overwrite", help="Replace an existing dataset at --out (only a dataset omg built, never DATASET itself)."
        ),
    ] = False,
    robot: RobotOption = None,
    json_output: JsonOption = False,
) -> None:
    """Execute every clip of DATASET in MuJoCo and write the clips the robot keeps as a new dataset at --out.

    Rejects falls (root height / tilt for >= 10 frames), non-finite states and, with the flags, joint-limit
    violations and infeasible references; the report of --out lists each rejected clip with its reason, and
    --out/executed/ holds every executed trajectory. When no clip is kept nothing is written (exit status 2).
    """
    from pydantic import ValidationError
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
    )

    from omg_core.errors import ConfigError
    from omg_core.data.filter import FilterConfig, FilterError, filter_dataset

    try:
        config = FilterConfig(
            tracker=tracker,
            root_assist=root_assist or None,  # 0 means off, as in `omg track`
            reject_joint_limits=reject_joint_limits,
            feasibility_threshold_pct=feasibility_threshold,
            max_clips=max_clips,
            workers=workers,
            stop_on_reject=not full_rollout,
            robot=robot,
        )
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(part) for part in first["loc"])
        raise ConfigError(f"invalid option {where}: {first['msg']}") from None

    err = Console(stderr=True)
    with Progress(
        TextColumn("[bold]filter"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[label]}"),
        console=err,
        disable=json_output and not err.is_terminal,
    ) as progress:
        task = progress.add_task("filter", total=None, label="starting workers")

        def report(done: int, total: int, clip: str) -> None:
            progress.update(task, completed=done, total=total, label=clip)

        result = filter_dataset(dataset, out, config, overwrite=overwrite, progress=report)
    if json_output:
        typer.echo(json.dumps(result.to_dict(), indent=2, allow_nan=False))
    else:
        print_filter_result(result, Console())
    if result.out is None:
        hint = "" if root_assist else " (plain PD keeps ~0 real clips: see docs/physics.md, or try --root-assist)"
        raise FilterError(f"no clip of {result.total} passed the filter; nothing written to {out}{hint}")


def print_filter_result(result: FilterResult, console: Console, limit: int = 50) -> None:
    """The run overview, the rejection histogram and the first ``limit`` rejected clips."""
    from rich.table import Table

    from omg_core.data.validate import BuildReport
    from omg_core.sim.filter import REJECTION_KINDS

    data = result.to_dict()
    overview = Table(title=f"omg data filter {result.dataset}", title_justify="left", show_header=False)
    overview.add_column("Field", style="bold")
    overview.add_column("Value")
    share = 100.0 * result.kept / result.total if result.total else 0.0
    overview.add_row("kept", f"{result.kept} / {result.total} clips ({share:.0f} %)")
    overview.add_row("written", str(result.out) if result.out is not None else "nothing (no clip kept)")
    overview.add_row("tracker", result.config.tracker)
    assist = data["assist"]
    if result.config.root_assist is None:
        overview.add_row("root assist", "off")
    else:
        overview.add_row(
            "root assist",
            f"[yellow]cap {100 * result.config.root_assist:g} % body weight, used {assist['force_mean_pct_bw']:.1f} % "
            f"mean / {assist['force_max_pct_bw']:.1f} % max (an aid, not physics)",
        )
    rules = ["fall", "non-finite"]
    if result.config.reject_joint_limits:
        rules.append("joint limits")
    if result.config.feasibility_threshold_pct is not None:
        rules.append(f"feasibility > {result.config.feasibility_threshold_pct:g} % bw")
    overview.add_row("rejects", ", ".join(rules))
    overview.add_row("workers", str(result.workers))
    overview.add_row(
        "wall time",
        f"{result.wall_time_s:.1f} s: {data['motion_seconds']:.0f} s of motion screened "
        f"({data['motion_seconds_per_wall_second']:.1f} s per wall second), "
        f"{data['simulated_seconds']:.0f} s simulated "
        f"({data['simulated_seconds_per_wall_second']:.1f} s per wall second)",
    )
    console.print(overview)

    reasons = result.reason_counts()
    if reasons:
        histogram = Table(title="Rejections by reason", title_justify="left")
        for column in ("Kind", "Clips", "Meaning"):
            histogram.add_column(column, justify="right" if column == "Clips" else "left")
        for kind, count in reasons.items():
            histogram.add_row(kind, str(count), REJECTION_KINDS.get(kind, ""))
        console.print(histogram)
        from omg_core.data.records import Rejection

        rejected = [
            Rejection(v.clip, v.source, "", v.kind, v.message or "", v.frame)
            for v in result.verdicts
            if v.kind is not None
        ]
        title = f"Rejected clips ({len(rejected)})"
        console.print(BuildReport(rejected=rejected[:limit]).rejection_table(title=title))
        if len(rejected) > limit:
            console.print(f"... and {len(rejected) - limit} more (see --json or the report of --out)")
