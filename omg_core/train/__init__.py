"""Training and fine-tuning: single process or ``torchrun`` DDP, resumable bit-for-bit.

::

    from omg_core.train import TrainConfig, Trainer

    config = TrainConfig.load("configs/s.yaml", sets=["steps=2000", "data.path=data/g1"])
    result = Trainer(config, "runs/s").fit()        # runs/s/final: load_pretrained("runs/s")

See ``docs/training.md`` for the run directory, checkpoints and distributed launch.
"""

from __future__ import annotations

from omg_core.train.batching import ConditionBuilder, FeatureRenormalizer
from omg_core.train.checkpointing import (
    latest_checkpoint,
    list_checkpoints,
    load_training_checkpoint,
)
from omg_core.train.config import (
    CheckpointingConfig,
    DataConfig,
    EMAConfig,
    FinetuneConfig,
    LoggingConfig,
    LRScheduleConfig,
    OptimizerConfig,
    TrainConfig,
    ValidationConfig,
)
from omg_core.train.distributed import DistributedContext
from omg_core.train.ema import EMA
from omg_core.train.finetune import FinetuneSetup, prepare_finetune
from omg_core.train.schedule import WarmupCosineSchedule
from omg_core.train.trainer import Trainer, TrainingError, TrainResult, open_datasets

__all__ = [
    "EMA",
    "CheckpointingConfig",
    "ConditionBuilder",
    "DataConfig",
    "DistributedContext",
    "EMAConfig",
    "FeatureRenormalizer",
    "FinetuneConfig",
    "FinetuneSetup",
    "LRScheduleConfig",
    "LoggingConfig",
    "OptimizerConfig",
    "TrainConfig",
    "TrainResult",
    "Trainer",
    "TrainingError",
    "ValidationConfig",
    "WarmupCosineSchedule",
    "latest_checkpoint",
    "list_checkpoints",
    "load_training_checkpoint",
    "open_datasets",
    "prepare_finetune",
]
