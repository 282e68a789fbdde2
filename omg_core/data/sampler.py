"""Sampling windows so that sources (datasets) contribute by weight, not by size.

OMG-Data mixes sources from minutes (ChoreoMaster, 1.1 h) to hundreds of
hours (MotionGV, 637 h); uniform sampling over windows would all but ignore
the small ones. :class:`SourceBalancedSampler` first draws a source with
probability ``w_s / Σ w``, then a window uniformly within that source (with
replacement), from a generator seeded by ``(seed, epoch)`` — so every
DataLoader worker and every DDP rank agrees, and ranks take disjoint
interleaved shares of one draw.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping

import numpy as np
from torch.utils.data import Sampler

from omg_core.data.windows import WindowDataset
from omg_core.errors import ConfigError

__all__ = ["SourceBalancedSampler"]


class SourceBalancedSampler(Sampler[int]):
    """Window indices of ``dataset``, drawn source-first by weight.

    Args:
        dataset: the windows (a :class:`WindowDataset`).
        weights: weight per source name; sources not named get ``default_weight``.
        default_weight: weight of unnamed sources (1.0: all sources equally likely).
        num_samples: indices per epoch over all replicas (default: ``len(dataset)``).
        seed: seed of the draw; the epoch is mixed in (:meth:`set_epoch`).
        num_replicas, rank: DDP: each rank yields every ``num_replicas``-th index of the same draw.
    """

    def __init__(
        self,
        dataset: WindowDataset,
        weights: Mapping[str, float] | None = None,
        *,
        default_weight: float = 1.0,
        num_samples: int | None = None,
        seed: int = 0,
        num_replicas: int = 1,
        rank: int = 0,
    ) -> None:
        if num_replicas < 1 or not 0 <= rank < num_replicas:
            raise ConfigError(f"need 0 <= rank < num_replicas, got rank {rank}, num_replicas {num_replicas}")
        store, index = dataset.store, dataset.index
        weights = dict(weights or {})
        unknown = sorted(set(weights) - set(store.source_names))
        if unknown:
            raise ConfigError(f"unknown sources in weights: {unknown}; the dataset has {store.source_names}")
        segment_source = store.clip_source[store.segments[index.segment_ids, 0]]  # (K,) source of each segment
        self._tables: list[tuple[np.ndarray, np.ndarray]] = []  # per source: segment positions, cumulative windows
        names, probabilities = [], []
        for number, name in enumerate(store.source_names):
            positions = np.flatnonzero(segment_source == number)
            weight = float(weights.get(name, default_weight))
            if not (math.isfinite(weight) and weight >= 0):
                raise ConfigError(f"weight of source {name!r} must be finite and >= 0, got {weight}")
            if positions.size == 0 or weight == 0:
                continue
            self._tables.append((positions, np.cumsum(index.counts[positions])))
            names.append(name)
            probabilities.append(weight)
        if not names:
            raise ConfigError(f"no source with windows in the {dataset.split} split has a positive weight")
        total = sum(probabilities)
        self.source_names: list[str] = names
        self.probabilities = np.array([w / total for w in probabilities])
        self._offsets = index.offsets
        self._counts = index.counts
        self.num_samples = len(dataset) if num_samples is None else int(num_samples)
        if self.num_samples < 1:
            raise ConfigError(f"num_samples must be >= 1, got {self.num_samples}")
        self.per_replica = math.ceil(self.num_samples / num_replicas)
        self.seed, self.num_replicas, self.rank = int(seed), num_replicas, rank
        self.epoch = 0

    @property
    def source_probabilities(self) -> dict[str, float]:
        return dict(zip(self.source_names, self.probabilities.tolist()))

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.per_replica

    def draw(self) -> np.ndarray:
        """This epoch's window indices for all replicas (``per_replica * num_replicas``,)."""
        rng = np.random.default_rng((self.seed, self.epoch))
        total = self.per_replica * self.num_replicas
        chosen = rng.choice(len(self.source_names), size=total, p=self.probabilities)
        out = np.empty(total, dtype=np.int64)
        for number, (positions, cumulative) in enumerate(self._tables):
            members = np.flatnonzero(chosen == number)
            if not members.size:
                continue
            within = rng.integers(0, int(cumulative[-1]), size=members.size)  # uniform over the source's windows
            slot = np.searchsorted(cumulative, within, side="right")  # which of the source's segments
            before = cumulative[slot] - self._counts[positions[slot]]  # the source's windows before that segment
            out[members] = self._offsets[positions[slot]] + (within - before)
        return out

    def __iter__(self) -> Iterator[int]:
        return iter(self.draw()[self.rank :: self.num_replicas].tolist())
