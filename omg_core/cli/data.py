"""``omg data``: build datasets from motion sources and inspect them.

Further ``omg data`` commands live in their own modules, listed in
:data:`DATA_COMMAND_MODULES`; each exposes ``register_data(data_app)`` and is
imported lazily (a missing module is skipped), so e.g. the simulation filter
(``omg data filter``) plugs in without touching this file's commands. Library
helpers for such commands: :func:`omg_core.data.subset_dataset` (write the
clips that pass as a new dataset) and :func:`print_summary` /
:func:`print_rejections` (the tables shown here).
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from omg_core.cli.options import JsonOption, RobotOption

if TYPE_CHECKING:
    from rich.console import Console

    from omg_core.data.validate import BuildReport

__all__ = ["DATA_COMMAND_MODULES", "data_app", "print_rejections", "print_summary", "register"]

data_app = typer.Typer(
    name="data",
    help="Build OMG datasets (ingest, validate, segment, store) and inspect them.",
    no_args_is_help=True,
)

DATA_COMMAND_MODULES: list[str] = ["omg_core.cli.data_filter", "omg_core.cli.data_tasks"]
"""Modules adding ``omg data`` commands through ``register_data(data_app)``."""


def register(app: typer.Typer) -> None:
    for module_name in DATA_COMMAND_MODULES:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name == module_name:
                continue  # command not part of this build
            raise
        module.register_data(data_app)
    app.add_typer(data_app, name="data")


# --------------------------------------------------------------------------- tables


def _hours(hours: float) -> str:
    return f"{hours:.3f} h ({hours * 60:.1f} min)"


def print_summary(summary: dict[str, Any], console: Console, title: str | None = None) -> None:
    """The dataset overview: clips, hours, windows, splits, sources and modalities."""
    from rich.table import Table

    overview = Table(title=title or f"Dataset {summary['path']}", title_justify="left", show_header=False)
    overview.add_column("Field", style="bold")
    overview.add_column("Value")
    overview.add_row("format", f"{summary['format']} (omg {summary['omg_version']})")
    overview.add_row("clips", str(summary["clips"]))
    overview.add_row("duration", f"{_hours(summary['hours'])}, {summary['frames']} frames at {summary['fps']:g} fps")
    window = summary["window"]
    overview.add_row("windows", f"{summary['windows']} ({window['history']} history + {window['future']} future)")
    overview.add_row("segments", str(summary["segments"]))
    rejected = summary["rejected"]
    counts = ", ".join(f"{kind} {n}" for kind, n in summary["rejection_counts"].items())
    overview.add_row("rejected clips", f"{rejected} ({counts})" if rejected else "0")
    overview.add_row("dropped segments", str(summary["dropped_segments"]))
    overview.add_row("storage", f"{summary['shards']} shard(s), {summary['bytes'] / 2**20:.1f} MiB")
    console.print(overview)

    splits = Table(title="Splits", title_justify="left")
    for column in ("Split", "Clips", "Hours", "Segments", "Windows"):
        splits.add_column(column, justify="left" if column == "Split" else "right")
    for name, split in summary["splits"].items():
        splits.add_row(
            name, str(split["clips"]), f"{split['hours']:.3f}", str(split["segments"]), str(split["windows"])
        )
    console.print(splits)

    sources = Table(title="Sources", title_justify="left")
    for column in ("Source", "Clips", "Hours", "Windows"):
        sources.add_column(column, justify="left" if column == "Source" else "right")
    for name, source in summary["sources"].items():
        sources.add_row(name, str(source["clips"]), f"{source['hours']:.3f}", str(source["windows"]))
    console.print(sources)

    modalities = summary["modalities"]
    table = Table(title="Modalities and recorded signals", title_justify="left")
    for column in ("Data", "Clips", "Detail"):
        table.add_column(column, justify="left" if column != "Clips" else "right")
    captions = modalities["text"]
    table.add_row(
        "captions", str(captions["clips"]), f"{captions['segments']} captioned segments, {captions['windows']} windows"
    )
    for name, signal in summary.get("signals", {}).items():
        table.add_row(f"signal {name}", str(signal["clips"]), f"{signal['frames']} frames x {signal['channels']} channels")
    console.print(table)


def print_rejections(report: BuildReport, console: Console, limit: int = 50) -> None:
    """One row per rejected clip with its reason (the first ``limit``)."""
    if not report.rejected:
        console.print("No clip was rejected.")
        return
    shown = report.rejected[:limit]
    from omg_core.data.validate import BuildReport as _Report

    console.print(_Report(rejected=shown).rejection_table(title=f"Rejected clips ({len(report.rejected)})"))
    if len(report.rejected) > limit:
        console.print(f"... and {len(report.rejected) - limit} more (see report.json or --json)")


# --------------------------------------------------------------------------- commands


@data_app.command("build")
def build(
    sources: Annotated[
        list[Path],
        typer.Argument(
            help="Source folders or files: g1-moves CSV folders, qpos36 .npz folders, LeRobot v3 roots.",
            show_default=False,
        ),
    ],
    out: Annotated[Path, typer.Option("--out", help="The dataset directory to create.", show_default=False)],
    source_format: Annotated[
        str | None,
        typer.Option(
            "--format", help="Source format: g1-csv, qpos-npz or lerobot (default: detect).", show_default=False
        ),
    ] = None,
    fps: Annotated[float, typer.Option("--fps", help="Frame rate of the dataset (sources are resampled).")] = 30.0,
    captions: Annotated[
        Path | None,
        typer.Option(
            "--captions",
            help="captions.json {clip: {captions: [...], category}} (default: the folder's own).",
            show_default=False,
        ),
    ] = None,
    val_fraction: Annotated[float, typer.Option("--val-fraction", help="Expected share of clips in val.")] = 0.1,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the train/val split.")] = 0,
    segment: Annotated[
        str, typer.Option("--segment", help="Segmentation: auto, clip, text, audio or uniform.")
    ] = "auto",
    segment_seconds: Annotated[
        float | None, typer.Option("--segment-seconds", help="Length of uniform segments.", show_default=False)
    ] = None,
    max_segment_seconds: Annotated[
        float | None,
        typer.Option("--max-segment-seconds", help="Cut longer segments into sliding sub-clips.", show_default=False),
    ] = None,
    joint_limits: Annotated[
        str, typer.Option("--joint-limits", help="Joints outside the G1 limits: reject, clamp or keep.")
    ] = "reject",
    source_fps: Annotated[
        float | None,
        typer.Option("--source-fps", help="Rate of sources that record none (g1-csv: 60).", show_default=False),
    ] = None,
    modality_data: Annotated[
        list[str] | None,
        typer.Option(
            "--modality-data",
            help="NAME=DIR: recorded signals of a plugin modality (or one signal) NAME, as DIR/<clip name>.<signal>.npy "
            "or DIR/<clip name>.npy (clip name: the motion file's path in its source folder, without suffix); "
            "repeatable. Without it, <clip>.<signal>.npy next to each motion file is used.",
            show_default=False,
        ),
    ] = None,
    overwrite: Annotated[
        bool,
        typer.Option(
            "--overwrite",
            help="Replace an existing dataset at --out (only a directory omg built as a dataset, never a source).",
        ),
    ] = False,
    robot: RobotOption = None,
    json_output: JsonOption = False,
) -> None:
    """Ingest, validate, segment and store SOURCES as a dataset; resumes an interrupted build of the same --out."""
    from pydantic import ValidationError
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from omg_core.data.ingest import build_dataset
    from omg_core.data.options import BuildOptions
    from omg_core.errors import ConfigError

    folders: dict[str, Path] = {}
    for pair in modality_data or []:
        name, sep, folder = pair.partition("=")
        if not sep or not name.strip() or not folder.strip():
            raise ConfigError(f"--modality-data {pair!r}: expected NAME=DIR, e.g. --modality-data imu=recordings/imu")
        if name.strip() in folders:
            raise ConfigError(f"--modality-data: {name.strip()!r} is given twice")
        folders[name.strip()] = Path(folder.strip())
    try:
        options = BuildOptions(
            modality_data=folders,
            format=source_format,
            fps=fps,
            source_fps=source_fps,
            captions=captions,
            val_fraction=val_fraction,
            seed=seed,
            robot=robot,
            validation={"joint_limits": joint_limits},
            segment={"mode": segment, "segment_seconds": segment_seconds, "max_segment_seconds": max_segment_seconds},
        )
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(part) for part in first["loc"])
        raise ConfigError(f"invalid option {where}: {first['msg']}") from None

    err = Console(stderr=True)
    out_console = Console()
    with Progress(
        TextColumn("[bold]{task.fields[stage]:<10}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[label]}"),
        console=err,
        disable=json_output and not err.is_terminal,
        transient=False,
    ) as progress:
        task = progress.add_task("build", total=None, stage="sources", label="")

        def report(stage: str, done: int, total: int, label: str) -> None:
            progress.update(task, completed=done, total=total, stage=stage, label=label)

        result = build_dataset(sources, out, options, overwrite=overwrite, progress=report)
        progress.update(task, completed=1, total=1, stage="done", label=str(result.path))
    if json_output:
        typer.echo(json.dumps(result.to_dict(), indent=2))
        return
    print_summary(result.summary, out_console, title=f"Built {result.path}")
    out_console.print(f"{result.processed} clips processed, {result.cached} taken from an interrupted build's cache.")
    print_rejections(result.report, out_console)


@data_app.command("info")
def info(
    dataset: Annotated[Path, typer.Argument(help="A dataset directory built by `omg data build`.", show_default=False)],
    verify: Annotated[
        bool, typer.Option("--verify", help="Re-hash every file against the manifest (default: once per process).")
    ] = False,
    json_output: JsonOption = False,
) -> None:
    """Clips, hours, windows, modalities, split sizes and rejections of DATASET."""
    from rich.console import Console

    from omg_core.data.store import DatasetStore

    store = DatasetStore.open(dataset, verify="full" if verify else "once")
    summary = store.summary()
    report = store.report()
    if json_output:
        typer.echo(json.dumps({**summary, "report": report.to_dict()}, indent=2))
        return
    console = Console()
    print_summary(summary, console)
    print_rejections(report, console)


@data_app.command("verify")
def verify(
    dataset: Annotated[Path, typer.Argument(help="A dataset directory built by `omg data build`.", show_default=False)],
    json_output: JsonOption = False,
) -> None:
    """Check DATASET completely: manifest schema and digest, every file's size and SHA-256, clip and segment bounds.

    Exit status 2 when anything is wrong (each problem is listed); use it after copying a dataset.
    """
    from omg_core.data.errors import DatasetError
    from omg_core.data.verify import verify_dataset

    report = verify_dataset(dataset)
    if json_output:
        typer.echo(json.dumps(report.to_dict(), indent=2))
    else:
        for check in report.checks:
            typer.echo(f"ok  {check}")
        for problem in report.problems:
            typer.echo(f"BAD {problem}")
        typer.echo(
            f"{dataset}: {report.files} files, {report.bytes / 2**20:.1f} MiB hashed in {report.seconds:.1f} s"
            + (f"; fingerprint {report.fingerprint}" if report.fingerprint else "")
        )
    if not report.ok:
        raise DatasetError(f"{dataset}: {len(report.problems)} problem(s); the first: {report.problems[0]}")
