"""``omg bench``: the paper's runtime acceleration table, measured on this machine."""

from __future__ import annotations

import json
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
            help="Comma-separated rows to run (eager, batched_cfg, context_cache, bf16, dit_cache, compile, "
            "onnxruntime; eager always runs as the reference). Default: all.",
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
    json_output: JsonOption = False,
) -> None:
    """Time one 2 s chunk (60 frames, 2-branch CFG) per acceleration row and print the speedup table.

    The model is randomly initialized (timing does not depend on the weights); deviations are measured
    against the naive row's output from the same noise.
    """
    import torch

    from omg_core.runtime.bench import format_report, run_bench

    if threads is not None:
        torch.set_num_threads(threads)
    selected = None if rows is None else [name.strip() for name in rows.split(",") if name.strip()]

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
        progress=progress,
    )
    if json_output:
        typer.echo(json.dumps(report.model_dump(mode="json"), indent=2))
    else:
        typer.echo(format_report(report))
