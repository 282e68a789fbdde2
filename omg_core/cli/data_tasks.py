"""``omg data perceptive-demos``: a task's training data made by the plugin that provides the task.

The demonstrations of the ``perceptive-locomotion`` task (walk to the square
of the commanded colour) are generated in physics by the task's provider
(:mod:`omg_core.eval.experiment_tasks`); this command only parses options, shows
progress and prints the report.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from omg_core.cli.options import JsonOption

__all__ = ["perceptive_demos_command", "register_data"]


def register_data(data_app: typer.Typer) -> None:
    data_app.command("perceptive-demos")(perceptive_demos_command)


def perceptive_demos_command(
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder of the demonstrations (created; rerun to resume).")],
    episodes_per_color: Annotated[
        int,
        typer.Option("--episodes-per-color", min=1, max=100_000, help="Episodes attempted per colour (paper: 300)."),
    ] = 300,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Base seed of the episode layouts.")] = 0,
    frames: Annotated[
        int, typer.Option("--frames", min=2, max=3000, help="Frames per episode at 30 Hz (paper: 210 = 7 s).")
    ] = 210,
    policy: Annotated[
        str, typer.Option("--policy", help="Walking policy of holosoma-inference: ppo | fastsac | path to .onnx.")
    ] = "ppo",
    json_output: JsonOption = False,
) -> None:
    """Demonstrations for perceptive locomotion, executed in MuJoCo: qpos at 30 Hz, egocentric frames, command."""
    from omg_core.eval.experiment_tasks import find_task

    provider = find_task("perceptive-locomotion", needs="generate_data")
    options = {"episodes_per_color": episodes_per_color, "seed": seed, "episode": {"frames": frames, "policy": policy}}
    bar = None
    if not json_output:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        bar = Progress(TextColumn("episodes"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(), transient=True)
        bar.start()
    handle = bar.add_task("episodes", total=None) if bar is not None else None

    def progress(done: int, total: int) -> None:
        if bar is not None:
            bar.update(handle, completed=done, total=total)

    try:
        report = provider.generate_data(out, options, progress)
    finally:
        if bar is not None:
            bar.stop()
    if json_output:
        typer.echo(json.dumps(report, indent=2))
        return
    rate = report.get("episodes_per_minute")
    typer.echo(
        f"kept {report['kept']}/{report['attempted']} episodes (discard rate {report['discard_rate']:.1%}); "
        + (f"{rate:.1f} episodes/min this run; " if rate else "")
        + f"dataset: {report['dataset']}"
    )
