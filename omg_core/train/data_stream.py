"""The training data side of :class:`~omg_core.train.trainer.Trainer`: datasets, rank-aware batch streams, seeds.

The per-step generators are seeded by ``(seed, stream, step, micro-step)`` and the data order by
``DistributedSampler(seed, epoch)``, so a resumed run replays the steps of an uninterrupted one
(see :mod:`omg_core.train.trainer`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Subset

from omg_core.errors import ConfigError
from omg_core.train.config import TrainConfig
from omg_core.train.distributed import DistributedContext
from omg_core.train.result import TrainingError

__all__ = ["open_datasets", "step_generators"]

logger = logging.getLogger("omg.train")


# --------------------------------------------------------------------------- randomness


def _mixed_seed(*parts: int) -> int:
    words = np.random.SeedSequence([int(part) & 0xFFFFFFFFFFFFFFFF for part in parts]).generate_state(2, np.uint32)
    return (int(words[0]) << 31) ^ int(words[1])  # < 2**63, a valid manual_seed


def step_generators(seed: int, stream: int, step: int, micro: int, device: torch.device) -> tuple[torch.Generator, torch.Generator]:
    """(CPU generator, device generator) for one micro-step; the same pair on every rank and after resume."""
    value = _mixed_seed(seed, stream, step, micro)
    cpu = torch.Generator().manual_seed(value)
    if device.type == "cpu":
        return cpu, cpu
    return cpu, torch.Generator(device=device).manual_seed(value)


# --------------------------------------------------------------------------- data


def _base_dataset(dataset: Dataset) -> Dataset:
    while isinstance(dataset, Subset):
        dataset = dataset.dataset
    return dataset


def open_datasets(config: TrainConfig) -> tuple[Dataset, Dataset | None]:
    """The train (fraction applied) and val WindowDatasets of ``config.data``."""
    from omg_core.data import WindowDataset, fraction_subset

    if config.data.path is None:
        raise ConfigError("no training data: set data.path (omg train --data DATASET)")
    train = WindowDataset(config.data.path, split=config.data.train_split, caption_seed=config.data.caption_seed)
    if config.data.fraction < 1.0:
        indices = fraction_subset(train, config.data.fraction, config.data.fraction_seed)
        if len(indices) == 0:
            raise ConfigError(f"{config.data.path}: data.fraction {config.data.fraction} keeps no training slice")
        train = Subset(train, indices.tolist())
    val = None
    if config.data.val_split is not None:
        val = WindowDataset(config.data.path, split=config.data.val_split, caption_seed=config.data.caption_seed)
        if len(val) == 0:
            logger.warning("%s: the %s split has no windows; validation is off", config.data.path, config.data.val_split)
            val = None
    return train, val


class _BatchStream:
    """Micro-batches of one rank, epoch after epoch, from a given (epoch, micro-batch) position."""

    def __init__(
        self,
        dataset: Dataset,
        *,
        batch_size: int,
        ctx: DistributedContext,
        seed: int,
        collate: Callable[[Any], Any],
        num_workers: int,
        epoch: int = 0,
        position: int = 0,
    ) -> None:
        self.dataset = dataset
        self.batch_size = batch_size
        self.ctx = ctx
        self.seed = seed
        self.collate = collate
        self.num_workers = num_workers
        self.epoch = epoch
        self.position = position
        self.sampler = DistributedSampler(
            dataset, num_replicas=ctx.world_size, rank=ctx.rank, shuffle=True, seed=seed, drop_last=True
        )
        self.batches_per_epoch = len(self.sampler) // batch_size
        if self.batches_per_epoch == 0:
            raise TrainingError(
                f"the training data has {len(dataset)} windows, fewer than one global micro-batch "
                f"({batch_size} x {ctx.world_size} processes); lower batch_size or add data"
            )
        if position > self.batches_per_epoch:
            raise TrainingError(f"data position {position} is past the epoch's {self.batches_per_epoch} batches")

    def __iter__(self) -> Iterator[dict[str, Any]]:
        base = _base_dataset(self.dataset)
        while True:
            self.sampler.set_epoch(self.epoch)
            if hasattr(base, "set_epoch"):
                base.set_epoch(self.epoch)
            indices = list(self.sampler)
            batches = [
                indices[k * self.batch_size : (k + 1) * self.batch_size] for k in range(self.position, self.batches_per_epoch)
            ]
            if batches:
                loader = DataLoader(
                    self.dataset,
                    batch_sampler=batches,
                    collate_fn=self.collate,
                    num_workers=self.num_workers,
                    generator=torch.Generator().manual_seed(_mixed_seed(self.seed, self.epoch)),
                    pin_memory=self.ctx.device.type == "cuda",
                )
                for batch in loader:
                    self.position += 1
                    yield batch
            self.epoch += 1
            self.position = 0


def _default_collate(dataset: Dataset) -> Callable[[Any], Any]:
    collate = getattr(_base_dataset(dataset), "collate", None)
    if callable(collate):
        return collate
    from torch.utils.data import default_collate

    return default_collate
