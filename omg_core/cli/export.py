"""``omg export``: a checkpoint as ONNX or as an official OMG ``.ckpt``; motion for trackers (HoloMotion clip, qpos CSV)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from omg_core.cli.options import JsonOption, RobotOption

export_app = typer.Typer(
    name="export",
    help="Export a checkpoint for deployment (ONNX) or for the official OMG code (.ckpt), or motion for trackers (HoloMotion clip, CSV).",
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
    abi: Annotated[
        str,
        typer.Option(
            "--abi",
            help="omg: our step on a cached context (dynamic batch, used by omg's ONNX Runtime backend). official: "
            "the official release's step graph and omg_export_metadata (+ .onnx.meta.json), for its TensorRT "
            "planner; official-architecture models only.",
        ),
    ] = "omg",
    batch_size: Annotated[
        int, typer.Option("--batch-size", min=1, help="With --abi official: the graph's fixed batch (the release's: 2).")
    ] = 2,
    json_output: JsonOption = False,
) -> None:
    """Export MODEL's denoising step to OUT with its metadata and normalizer stats.

    --abi omg (default): the graph takes x_t, t, the per-layer cross-attention keys/values, the attention bias, the
    anchor frame and the frame modulations, and returns x0_hat; batch and token count are dynamic. --abi official:
    the release's inputs (x, timesteps, valid_mask, history_features, text_context, ...) and output pred. Needs the
    onnx extra.
    """
    from omg_core.errors import ConfigError
    from omg_core.fileio import check_output_file
    from omg_core.runtime.export import export_pretrained_onnx

    check_output_file(out, what="--out", suffixes=(".onnx",))
    if abi == "official":
        from omg_core.model.pretrained import load_pretrained
        from omg_core.official.onnx import export_official_onnx

        denoiser, normalizer, config = load_pretrained(model)
        if normalizer is None:
            raise ConfigError(f"{model}: no normalizer.safetensors; the official graph normalizes the history itself")
        stats = (config.metadata.get("official") or {}).get("stats")
        official = export_official_onnx(
            denoiser, normalizer, out, opset=opset or 18, batch_size=batch_size, source=stats, verify=verify
        )
        if json_output:
            typer.echo(json.dumps(official, indent=2))
            return
        typer.echo(f"wrote {official['path']} and {official['metadata']} ({official['size_bytes'] / 2**20:.1f} MiB)")
        typer.echo(f"inputs: {', '.join(official['inputs'])} -> pred")
        if "max_abs_diff_vs_torch" in official:
            typer.echo(f"ONNX Runtime vs PyTorch: max |Δ| = {official['max_abs_diff_vs_torch']:.2e}")
        return
    if abi != "omg":
        raise ConfigError(f"--abi must be omg or official, got {abi!r}")
    report = export_pretrained_onnx(model, out, opset=opset, verify=verify)
    if json_output:
        typer.echo(json.dumps(report.to_dict(), indent=2))
        return
    size_mb = report.size_bytes / 2**20
    typer.echo(f"wrote {report.path} ({size_mb:.1f} MiB, opset {report.opset}) in {report.seconds:.1f} s")
    typer.echo(f"inputs: {', '.join(report.inputs)} -> {', '.join(report.outputs)}")
    if report.max_abs_diff is not None:
        typer.echo(f"ONNX Runtime vs PyTorch: max |Δ| = {report.max_abs_diff:.2e}")


@export_app.command("official")
def official(
    model: Annotated[str, typer.Argument(help="Checkpoint directory (an imported official model, or one built like it).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="The .ckpt file to write.")],
    global_step: Annotated[int, typer.Option("--global-step", min=0, help="global_step recorded in the file.")] = 0,
    json_output: JsonOption = False,
) -> None:
    """Write MODEL as an official OMG release checkpoint: its state dict and architecture contract.

    The official code loads it strictly (configs/generation with the same exp, model.text_encoder as usual). It
    holds no optimizer state: training continues from the weights, not from a resumable run.
    """
    from omg_core.model.pretrained import load_pretrained
    from omg_core.official import export_official

    denoiser, _, config = load_pretrained(model)
    step = global_step or int((config.metadata.get("official") or {}).get("global_step") or 0)
    path = export_official(denoiser, out, global_step=step)
    report = {"path": str(path), "size_bytes": path.stat().st_size, "global_step": step, "modalities": denoiser.modality_names}
    if json_output:
        typer.echo(json.dumps(report, indent=2))
        return
    typer.echo(f"wrote {path} ({path.stat().st_size / 2**20:.1f} MiB): modalities {', '.join(denoiser.modality_names)}")


ReferenceArgument = Annotated[
    Path, typer.Argument(help="MOTION.npz, a qpos .npz (qpos_36 / pred_qpos_36 / qpos, fps), .npy, or a g1-moves .csv.")
]
ReferenceFpsOption = Annotated[
    float | None,
    typer.Option("--reference-fps", min=1e-3, help="Frame rate of the input when it records none (.npy, .csv: 60)."),
]


@export_app.command("holomotion")
def holomotion(
    motion: ReferenceArgument,
    out: Annotated[Path, typer.Option("--out", "-o", help="The HoloMotion deployment clip (.npz) to write.")],
    fps: Annotated[float, typer.Option("--fps", min=1e-3, help="Clip frame rate (HoloMotion runs at 50 Hz).")] = 50.0,
    reference_fps: ReferenceFpsOption = None,
    metadata: Annotated[
        str | None, typer.Option("--metadata", help="Extra JSON object merged into the clip's metadata.")
    ] = None,
    robot: RobotOption = None,
    json_output: JsonOption = False,
) -> None:
    """Write MOTION as the official HoloMotion deployment clip: resampled to --fps (slerp), MuJoCo body poses (xyzw)
    and velocities, joint / body names and metadata, exactly as the official exporter does."""
    from omg_core.errors import ConfigError
    from omg_core.motion.g1 import G1
    from omg_core.motion.tracker_formats import export_holomotion

    extra = None
    if metadata is not None:
        try:
            extra = json.loads(metadata)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"--metadata is not JSON: {exc}") from None
        if not isinstance(extra, dict):
            raise ConfigError("--metadata must be a JSON object")
    report = export_holomotion(
        motion, out, target_fps=fps, reference_fps=reference_fps, robot=G1.load(robot), metadata=extra
    )
    if json_output:
        typer.echo(json.dumps(report, indent=2))
        return
    typer.echo(f"wrote {report['out']}: {report['frames']} frames at {report['fps']:g} FPS, {report['bodies']} bodies")


@export_app.command("csv")
def csv(
    motion: ReferenceArgument,
    out: Annotated[Path, typer.Option("--out", "-o", help="The .csv to write.")],
    layout: Annotated[
        str,
        typer.Option(
            "--layout",
            help="g1-moves (60 FPS) or beyondmimic (30 FPS, the LAFAN1 G1 CSVs); both: no header, root xyz, "
            "root quaternion x y z w, 29 joints (G1 order).",
        ),
    ] = "g1-moves",
    fps: Annotated[float | None, typer.Option("--fps", min=1e-3, help="Frame rate (default: the layout's).")] = None,
    reference_fps: ReferenceFpsOption = None,
    json_output: JsonOption = False,
) -> None:
    """Write MOTION as a qpos CSV a tracker training pipeline reads (g1-moves / BeyondMimic layout)."""
    from omg_core.motion.tracker_formats import export_csv

    report = export_csv(motion, out, layout=layout, fps=fps, reference_fps=reference_fps)
    if json_output:
        typer.echo(json.dumps(report, indent=2))
        return
    typer.echo(f"wrote {report['out']}: {report['frames']} frames at {report['fps']:g} FPS ({report['layout']} layout)")
