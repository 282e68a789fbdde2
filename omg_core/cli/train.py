"""``omg train`` and ``omg finetune``: pretraining and modality fine-tuning (single process or torchrun DDP).

Settings come from, in increasing precedence: the TrainConfig defaults (the
paper's), ``--config FILE`` (YAML / JSON / TOML), the explicit options, and
``--set KEY=VALUE`` (dotted keys, e.g. ``--set optimizer.lr=1e-4``). Launch on
several processes with ``torchrun --nproc-per-node N -m omg_core.cli.main train ...``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated, Any

import typer

from omg_core.cli.options import JsonOption

__all__ = ["register"]

ConfigFileOption = Annotated[
    Path | None,
    typer.Option("--config", help="TrainConfig file (.yaml, .yml, .json or .toml).", show_default=False),
]
SetOption = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override a config field: KEY=VALUE with a dotted key (repeatable).", show_default=False),
]
DataOption = Annotated[
    Path | None, typer.Option("--data", help="Dataset directory (omg data build).", show_default=False)
]
OutOption = Annotated[Path, typer.Option("--out", help="Run directory to write (see docs/training.md).")]
StepsOption = Annotated[int | None, typer.Option("--steps", min=1, help="Optimizer steps.", show_default=False)]
BatchOption = Annotated[
    int | None, typer.Option("--batch-size", min=1, help="Per-process batch size.", show_default=False)
]
LrOption = Annotated[float | None, typer.Option("--lr", min=0.0, help="Peak learning rate.", show_default=False)]
ResumeOption = Annotated[
    bool,
    typer.Option(
        "--resume",
        help="Continue from the latest checkpoint in --out (fresh if there is none), with the run's saved config "
        "unless options change it.",
    ),
]
ForceResumeOption = Annotated[
    bool,
    typer.Option(
        "--force-resume",
        help="Resume (implies --resume) even if the dataset or the modalities differ from the run's; the override "
        "is logged to RUN/metrics.jsonl.",
    ),
]
DeviceOption = Annotated[
    str | None, typer.Option("--device", help="auto, cpu, cuda or cuda:N.", show_default=False)
]
SeedOption = Annotated[
    int | None, typer.Option("--seed", min=0, max=2**64 - 1, help="Seed of the run (0 .. 2**64-1).", show_default=False)
]


def register(app: typer.Typer) -> None:
    app.command("train")(train)
    app.command("finetune")(finetune)


def _merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    """``update``'s fields over ``base``'s, table by table."""
    merged = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def _build_config(
    config_file: Path | None,
    options: dict[str, Any],
    sets: list[str] | None,
    modalities: str | None,
    resume_from: Path | None = None,
) -> Any:
    """Defaults (or, when resuming, the run's saved config) < file < options < --set."""
    from omg_core.train.config import (
        TrainConfig,
        apply_overrides,
        load_config_file,
        parse_override,
    )

    data: dict[str, Any] = {}
    saved = None if resume_from is None else resume_from / "train_config.json"
    if saved is not None and saved.is_file():
        from omg_core.limits import read_json

        data = read_json(saved, "the run's training config")
        from pydantic import ValidationError

        from omg_core.data.manifest import validation_message
        from omg_core.errors import ConfigError

        try:  # omg wrote this file: it must validate strictly (types exact, no unknown fields)
            TrainConfig.model_validate_json(json.dumps(data), strict=True)
        except ValidationError as exc:
            raise ConfigError(f"{saved}: invalid run config: {validation_message(exc)}") from None
    if config_file is not None:
        data = _merge(data, load_config_file(config_file))
    if modalities is not None:
        names = [name.strip() for name in modalities.split(",") if name.strip()]
        configured = data.get("modalities") or {}
        if isinstance(configured, (list, tuple)):
            configured = {str(name): {} for name in configured}
        data["modalities"] = {name: dict(configured.get(name) or {}) for name in names}
    data = apply_overrides(data, {key: value for key, value in options.items() if value is not None})
    parsed = dict(parse_override(text) for text in sets or [])
    if parsed:
        data = apply_overrides(data, parsed)
    return TrainConfig.from_dict(data, source=str(config_file) if config_file is not None else None)


def _run(config: Any, out: Path, resume: bool, json_output: bool, force_resume: bool = False) -> None:
    from omg_core.train.trainer import Trainer

    result = Trainer(config, out, resume=resume or force_resume, force_resume=force_resume).fit()
    if int(os.environ.get("RANK", "0")) != 0:
        return
    summary = result.to_dict()
    if json_output:
        typer.echo(json.dumps(summary, indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"Run {result.run_dir}", title_justify="left", show_header=False)
    table.add_column("Field", style="bold")
    table.add_column("Value")

    def number(value: float | None) -> str:
        return "-" if value is None else f"{value:.5g}"

    rows = [
        ("model", f"{result.export_dir} (load_pretrained({result.run_dir!r}))"),
        ("steps", f"{result.steps}" + (f" (resumed from {result.resumed_from})" if result.resumed_from else "")),
        ("samples", f"{result.samples} ({result.epochs:.2f} epochs)"),
        ("processes", str(result.world_size)),
        ("trainable parameters", f"{result.trainable_parameters:,}"),
        ("train loss", number(result.final_loss)),
        ("val loss", number(result.val_loss)),
        ("val loss, modalities dropped", number(result.val_loss_null)),
        ("time", f"{result.seconds:.1f} s ({result.samples_per_second:.1f} samples/s)"),
    ]
    finetune_info = result.extra.get("finetune")
    if finetune_info:
        change = finetune_info.get("step0_max_abs_change")
        rows.append(
            (
                "fine-tuned",
                f"{finetune_info['modality']} ({'added' if finetune_info['added'] else 'continued'}"
                + (", backbone frozen" if finetune_info["freeze_backbone"] else "")
                + (f", step-0 output change {change:.3g}" if change is not None else "")
                + ")",
            )
        )
    for field, value in rows:
        table.add_row(field, value)
    Console().print(table)


def train(
    out: OutOption,
    data: DataOption = None,
    preset: Annotated[
        str | None, typer.Option("--preset", help="Backbone size: tiny, S, B, L or XL.", show_default=False)
    ] = None,
    steps: StepsOption = None,
    modalities: Annotated[
        str | None,
        typer.Option("--modalities", help="Comma-separated modalities to train with, e.g. text,audio.", show_default=False),
    ] = None,
    batch_size: BatchOption = None,
    lr: LrOption = None,
    config_file: ConfigFileOption = None,
    sets: SetOption = None,
    resume: ResumeOption = False,
    force_resume: ForceResumeOption = False,
    device: DeviceOption = None,
    seed: SeedOption = None,
    json_output: JsonOption = False,
) -> None:
    """Pretrain a model on DATASET with any set of modalities; writes RUN (load_pretrained(RUN) loads the result).

    Defaults are the paper's: AdamW lr 6e-5, weight decay 0.01, 2000 warm-up steps, cosine decay to 1e-6,
    grad-norm clip 1.0, bf16 autocast. Distributed: torchrun --nproc-per-node N -m omg_core.cli.main train ...
    """
    options = {
        "data.path": str(data) if data is not None else None,
        "preset": preset,
        "steps": steps,
        "batch_size": batch_size,
        "optimizer.lr": lr,
        "device": device,
        "seed": seed,
    }
    config = _build_config(config_file, options, sets, modalities, out if resume or force_resume else None)
    if config.finetune is not None:
        from omg_core.errors import ConfigError

        raise ConfigError("the config has a 'finetune' section: use `omg finetune` (or remove the section)")
    _run(config, out, resume, json_output, force_resume)


def finetune(
    modality: Annotated[str, typer.Option("--modality", help="Modality to add (or continue) by fine-tuning.")],
    base: Annotated[
        str, typer.Option("--from", help="Pretrained run directory, checkpoint directory or hub id.")
    ],
    out: OutOption,
    data: DataOption = None,
    fraction: Annotated[
        float | None,
        typer.Option(
            "--fraction", min=0.0, max=1.0, help="Train on this fraction of the data slices (paper's slicing).",
            show_default=False,
        ),
    ] = None,
    freeze_backbone: Annotated[
        bool, typer.Option("--freeze-backbone", help="Train only the modality's encoder and adapter.")
    ] = False,
    steps: StepsOption = None,
    batch_size: BatchOption = None,
    lr: LrOption = None,
    config_file: ConfigFileOption = None,
    sets: SetOption = None,
    resume: ResumeOption = False,
    force_resume: ForceResumeOption = False,
    device: DeviceOption = None,
    seed: SeedOption = None,
    json_output: JsonOption = False,
) -> None:
    """Fine-tune the model of --from for MODALITY on DATASET: its zero-init adapter leaves the output unchanged at step 0.

    Trains all weights (the paper's default) or, with --freeze-backbone, only the modality's own modules.
    """
    options = {
        "data.path": str(data) if data is not None else None,
        "data.fraction": fraction,
        "finetune.base": base,
        "finetune.modality": modality,
        "finetune.freeze_backbone": True if freeze_backbone else None,
        "steps": steps,
        "batch_size": batch_size,
        "optimizer.lr": lr,
        "device": device,
        "seed": seed,
    }
    config = _build_config(config_file, options, sets, None, out if resume or force_resume else None)
    _run(config, out, resume, json_output, force_resume)
