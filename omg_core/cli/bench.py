"""``omg bench``: the paper's runtime acceleration table, measured on this machine."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from omg_core.cli.options import JsonOption


def register(app: typer.Typer) -> None:
    app.command("bench")(bench)


def bench(
    preset: Annotated[str, typer.Option("--preset", help="Backbone preset (tiny, S, B, L, XL, official-50m ... official-1b); random init.")] = "B",
    steps: Annotated[int, typer.Option("--steps", min=1, max=1000, help="DDIM steps per chunk.")] = 50,
    batch: Annotated[int, typer.Option("--batch", min=1, help="Chunks sampled together.")] = 1,
    repeats: Annotated[int, typer.Option("--repeats", min=1, help="Timed runs per row (the median is shown).")] = 3,
    warmup: Annotated[int, typer.Option("--warmup", min=0, help="Untimed runs per row before timing.")] = 1,
    rows: Annotated[
        str | None,
        typer.Option(
            "--rows",
            help="Comma-separated rows to run (eager, batched_cfg, context_cache, bf16, dit_cache, compile, int8, "
            "onnxruntime, onnxruntime_dit_cache, onnxruntime_int8, auto; eager always runs as the reference). "
            "Default: all.",
        ),
    ] = None,
    guidance: Annotated[float, typer.Option("--guidance", help="Global CFG scale (2 branches).")] = 2.5,
    dit_cache: Annotated[
        float | None, typer.Option("--dit-cache", min=0.0, help="DiT cache threshold (default: the library's).")
    ] = None,
    threads: Annotated[
        int | None, typer.Option("--threads", min=1, help="torch intra-op threads (default: torch's choice).")
    ] = None,
    device: Annotated[str, typer.Option("--device", help="torch device (cpu, cuda).")] = "cpu",
    auto: Annotated[
        bool,
        typer.Option(
            "--auto", help="Only the naive and the auto rows, and the auto-tuner's candidate table (tunes if needed)."
        ),
    ] = False,
    samplers: Annotated[
        str | None,
        typer.Option(
            "--samplers",
            help="Comma-separated few-step sampler rows, NAME[-STEPS][:SPACING][@LOW-HIGH] (e.g. "
            "dpmpp_2m-10:official,ddim-10:official,dpmpp_2m-8@0-700), run with the auto backend.",
        ),
    ] = None,
    model: Annotated[
        str | None,
        typer.Option("--model", help="Time this trained checkpoint instead of a random preset ('default': the shipped one)."),
    ] = None,
    data: Annotated[
        Path | None,
        typer.Option("--data", help="With --model: add held-out quality columns from this dataset's val split."),
    ] = None,
    windows: Annotated[int, typer.Option("--windows", min=1, max=4096, help="Held-out windows for --data.")] = 16,
    json_output: JsonOption = False,
) -> None:
    """Time one 2 s chunk (60 frames, 2-branch CFG) per acceleration row and print the speedup table.

    The model is randomly initialized unless --model is given (timing does not depend on the weights);
    deviations are measured against the naive row's output from the same noise. The auto column marks
    the backend AccelerationConfig.auto() chose on this machine; --data adds GT MPJPE, jerk against real
    motion, foot sliding and the distance to the naive row's motions on held-out windows.
    """
    import torch

    from omg_core.runtime.bench import format_report, run_bench

    if threads is not None:
        torch.set_num_threads(threads)
    selected = None if rows is None else [name.strip() for name in rows.split(",") if name.strip()]
    if auto and selected is None:
        selected = ["auto"]
    sampler_rows = [] if samplers is None else [text.strip() for text in samplers.split(",") if text.strip()]

    def progress(message: str) -> None:
        if not json_output:
            typer.echo(message, err=True)

    report = run_bench(
        preset,
        steps=steps,
        batch=batch,
        repeats=repeats,
        warmup=warmup,
        rows=selected,
        guidance_scale=guidance,
        dit_cache_threshold=dit_cache,
        device=device,
        samplers=sampler_rows,
        model=model,
        data=data,
        windows=windows,
        progress=progress,
    )
    if json_output:
        typer.echo(json.dumps(report.model_dump(mode="json"), indent=2))
    else:
        typer.echo(format_report(report))
