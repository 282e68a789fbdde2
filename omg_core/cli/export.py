"""``omg export``: deployable artifacts of a checkpoint (``omg export onnx``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from omg_core.cli.options import JsonOption

export_app = typer.Typer(
    name="export",
    help="Export a checkpoint for deployment (ONNX).",
    no_args_is_help=True,
)


def register(app: typer.Typer) -> None:
    app.add_typer(export_app, name="export")


@export_app.command("onnx")
def onnx(
    model: Annotated[str, typer.Option("--model", "-m", help="Checkpoint directory or hub id.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="The .onnx file to write.")],
    opset: Annotated[int | None, typer.Option("--opset", min=7, help="ONNX opset (default: the exporter's).")] = None,
    verify: Annotated[
        bool, typer.Option("--verify/--no-verify", help="Run the file in ONNX Runtime and compare with PyTorch.")
    ] = True,
    json_output: JsonOption = False,
) -> None:
    """Export MODEL's denoising step (on cached context K/V) to OUT with its metadata and normalizer stats.

    The graph takes x_t, t, the per-layer cross-attention keys/values, the attention bias, the anchor frame and
    the frame modulations, and returns x0_hat; batch and token count are dynamic. Needs the onnx extra.
    """
    from omg_core.fileio import check_output_file
    from omg_core.runtime.export import export_pretrained_onnx

    check_output_file(out, what="--out", suffixes=(".onnx",))
    report = export_pretrained_onnx(model, out, opset=opset, verify=verify)
    if json_output:
        typer.echo(json.dumps(report.to_dict(), indent=2))
        return
    size_mb = report.size_bytes / 2**20
    typer.echo(f"wrote {report.path} ({size_mb:.1f} MiB, opset {report.opset}) in {report.seconds:.1f} s")
    typer.echo(f"inputs: {', '.join(report.inputs)} -> {', '.join(report.outputs)}")
    if report.max_abs_diff is not None:
        typer.echo(f"ONNX Runtime vs PyTorch: max |Δ| = {report.max_abs_diff:.2e}")
