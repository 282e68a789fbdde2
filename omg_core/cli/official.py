"""``omg import official``: an official OMG release checkpoint (``.ckpt``) as an omg checkpoint directory."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from omg_core.cli.options import JsonOption
from omg_core.errors import ConfigError

import_app = typer.Typer(
    name="import",
    help="Import checkpoints from other implementations (the official OMG release).",
    no_args_is_help=True,
)


def register(app: typer.Typer) -> None:
    app.add_typer(import_app, name="import")


def _modality_options(extra: list[str]) -> dict[str, str]:
    """``--name VALUE`` pairs after the known options, checked against what the installed modalities read."""
    from omg_core.official import official_import_options

    known = official_import_options()
    options: dict[str, str] = {}
    items = list(extra)
    while items:
        flag = items.pop(0)
        name, sep, value = flag.partition("=")
        if not name.startswith("--") or name[2:] not in known:
            raise ConfigError(
                f"unknown option {name!r}; besides its own, `omg import official` takes the installed modalities' "
                f"options: {', '.join('--' + option for option in known) or 'none'}"
            )
        if not sep:
            if not items:
                raise ConfigError(f"option {name} needs a value")
            value = items.pop(0)
        options[name[2:]] = value
    return options


@import_app.command(
    "official",
    context_settings={"allow_extra_args": True, "ignore_unknown_options": True},
)
def official(
    ctx: typer.Context,
    checkpoint: Annotated[Path, typer.Argument(help="The official checkpoint, e.g. checkpoints/50m/sstep=090000.ckpt.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Checkpoint directory to write (replaced atomically).")],
    exp: Annotated[
        str | None,
        typer.Option(
            "--exp",
            help="The release's experiment: 50m, 100m, 100m_omnimodal, 300m, 500m, 1b (default: the checkpoint's "
            "folder name if it is one; else width and depth are read from the weights, heads = width / 64).",
        ),
    ] = None,
    stats: Annotated[
        Path | None,
        typer.Option(
            "--stats",
            help="The official feature statistics g1_125d_stats.json (the release's assets/stats/); default: "
            "$OMG_OFFICIAL_STATS, or one found next to the checkpoint or in a parent folder.",
        ),
    ] = None,
    num_heads: Annotated[
        int | None, typer.Option("--num-heads", min=1, help="Attention heads, for a checkpoint of no released size.")
    ] = None,
    legacy_attention: Annotated[
        str | None,
        typer.Option(
            "--legacy-attention",
            help="For checkpoints without an architecture contract: none, cross-only, self-only or self-and-cross "
            "(which attentions were trained with QK norm).",
        ),
    ] = None,
    json_output: JsonOption = False,
) -> None:
    """Convert an official OMG checkpoint into an omg checkpoint directory (config.json + safetensors).

    Reads CHECKPOINT with torch.load(weights_only=True) only, maps every tensor to our backbone and to the
    plugins that own the release's modalities, and checks names and shapes; optimizer state is ignored.
    Installed modalities add options of their own (see docs/official.md), e.g. the text plugin's
    --text-encoder DIR: a local t5-base (encoder + tokenizer).
    """
    from omg_core.model.pretrained import save_pretrained
    from omg_core.official import OFFICIAL_EXPERIMENTS, find_official_stats, import_official

    options = _modality_options(ctx.args)
    if exp is None and checkpoint.parent.name in OFFICIAL_EXPERIMENTS:
        exp = checkpoint.parent.name
    stats = stats if stats is not None else find_official_stats(checkpoint)
    if stats is None:
        raise ConfigError(
            f"{checkpoint}: give --stats PATH to the official g1_125d_stats.json (assets/stats/ of the official "
            "repository), or set OMG_OFFICIAL_STATS; none was found next to the checkpoint"
        )
    result = import_official(
        checkpoint, stats=stats, exp=exp, num_heads=num_heads, options=options, legacy_attention=legacy_attention
    )
    config = result.config
    save_pretrained(
        result.model,
        out,
        normalizer=result.normalizer,
        fps=config.fps,
        metadata=config.metadata,
        sampling_profile=config.sampling_profile,
        preset=config.preset,
    )
    report = {**result.report, "out": str(out), "exp": exp, "stats": str(stats)}
    if json_output:
        typer.echo(json.dumps(report, indent=2))
        return
    detected = report["detected"]
    typer.echo(
        f"imported {checkpoint} -> {out}: {detected['hidden_dim']} wide, {detected['num_layers']} layers, "
        f"{detected['num_heads']} heads, {report['parameters']:,} parameters; modalities: {', '.join(report['modalities'])}"
    )
    if report["dropped_frozen_encoder_tensors"]:
        typer.echo(f"dropped {report['dropped_frozen_encoder_tensors']} frozen text-encoder tensors (loaded from its own files)")
    if report["ignored_unused_tensors"]:
        typer.echo(f"ignored {len(report['ignored_unused_tensors'])} unused tensors of modalities the model was built without")
