"""Training on the perceptive-locomotion demonstrations: from scratch, or fine-tuning a pretrained backbone.

Both settings use the same architecture for the task — the backbone, an RGB
patch encoder, the gated visual cross-attention (gate 0.05) and a learned
embedding for each colour command — with text disabled (the batches carry no
caption: a text modality of the base model gets its null condition), equal
steps and hyper-parameters (the paper: batch 16, lr 6e-5). The scratch model
copies the base's backbone *configuration* and has the vision modality only;
the fine-tuned one starts from the base's weights plus a fresh vision module
(``finetune.modality = vision``: its zero-effect start is checked by the trainer).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

__all__ = ["base_backbone", "train_perceptive"]


def base_backbone(base: str | Path) -> dict[str, Any]:
    """The ``backbone`` fields of a checkpoint's config.json (for a scratch model of the same architecture)."""
    from omg_core.errors import ConfigError

    path = Path(base) / "config.json"
    try:
        backbone = json.loads(path.read_text())["backbone"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"{path}: cannot read the checkpoint's backbone config ({exc})") from exc
    if not isinstance(backbone, dict):
        raise ConfigError(f"{path}: 'backbone' must be an object")
    return dict(backbone)


def train_perceptive(
    demos: str | Path,
    run: str | Path,
    *,
    steps: int,
    base: str | Path | None = None,
    preset: str = "tiny",
    backbone: dict[str, Any] | None = None,
    batch_size: int = 16,
    lr: float = 6e-5,
    seed: int = 0,
    vision: dict[str, Any] | None = None,
    checkpoint_every: int | None = None,
    validate: bool = True,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Train on ``demos`` (an ``omg data perceptive-demos`` folder) into ``run``; returns the TrainResult dict.

    base: fine-tune this checkpoint with a new vision modality; None trains from scratch
    (``preset`` / ``backbone`` fields give the architecture). Resumes an interrupted run.
    """
    from omg_core.train import TrainConfig, Trainer
    from omg_modalities.vision.perceptive.demos import DATASET_DIR, DemoVision

    demos, run = Path(demos), Path(run)
    overrides: dict[str, Any] = {
        "steps": steps,
        "batch_size": batch_size,
        "seed": seed,
        "data.path": str(demos / DATASET_DIR),
        "optimizer.lr": lr,
        "lr_schedule.warmup_steps": max(1, steps // 20),
        "lr_schedule.min_lr": lr / 50,
        "checkpoint.every": checkpoint_every or max(1, steps),
        "checkpoint.keep_last": 1,
        "logging.every": max(1, min(10, steps)),
        "logging.progress": False,
        "validation.every": max(1, steps),
        "validation.max_batches": 4,
        "precision": "fp32",
    }
    if not validate:
        overrides["data.val_split"] = None
    if base is not None:
        overrides["finetune"] = {"base": str(base), "modality": "vision"}
        if vision:
            overrides["modalities"] = {"vision": dict(vision)}
    else:
        overrides["preset"] = preset
        if backbone:
            overrides["backbone_overrides"] = dict(backbone)
        overrides["modalities"] = {"vision": dict(vision or {})}
    overrides.update(extra or {})
    config = TrainConfig.load(None, overrides=overrides)
    resume = (run / "checkpoints").is_dir()
    history_len = 10
    transform = DemoVision(demos, history_len=history_len)
    result = Trainer(config, run, resume=resume, batch_transform=transform).fit().to_dict()
    (run / "result.json").write_text(json.dumps(result, indent=2))
    return result
