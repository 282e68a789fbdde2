"""What a training run ends with: its :class:`TrainResult`, or the :class:`TrainingError` that stops it."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from omg_core.errors import OMGError

__all__ = ["TrainResult", "TrainingError"]


class TrainingError(OMGError):
    """Training cannot go on (non-finite loss, empty data, inconsistent resume)."""


@dataclass
class TrainResult:
    """What a finished :meth:`Trainer.fit` reports (also ``omg train --json``)."""

    run_dir: str
    export_dir: str
    steps: int
    epochs: float
    samples: int
    seconds: float
    samples_per_second: float
    final_loss: float | None
    val_loss: float | None = None
    val_loss_null: float | None = None
    resumed_from: int | None = None
    world_size: int = 1
    trainable_parameters: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
