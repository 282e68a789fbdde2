"""The paper's data-fraction slicing for sample-efficiency experiments (app. "Details on Finetuning and Scaling").

"Each annotated motion segment is exhaustively sliced with a 2-second window
at 30 FPS, so each slice has 60 frames and the full candidate slice pool is
materialized. We shuffle this pool with a fixed random seed and keep the first
specified percentage as the training set."

Here a slice is the future of one training window: segment ``s`` yields the
non-overlapping slices ``[s.start + k·n, s.start + (k+1)·n)`` (``n`` =
``slice_frames``, default the future horizon = 2 s), each the future of a
window whose history precedes it (clamped at the segment's start, as every
window's is). The pool is
ordered by (segment, k), permuted with ``numpy.random.default_rng(seed)``, and
the first ``round(p · N)`` slices are kept. Subsets with one seed are nested:
a smaller ``p`` keeps a prefix of a larger one's slices.
"""

from __future__ import annotations

import math

import numpy as np

from omg_core.data.windows import WindowDataset
from omg_core.errors import ConfigError

__all__ = ["fraction_slices", "fraction_subset"]


def fraction_slices(
    dataset: WindowDataset, slice_frames: int | None = None, *, require_text: bool = False
) -> np.ndarray:
    """The candidate pool: window indices (N,) of every slice, in (segment, slice) order."""
    index = dataset.index
    step = dataset.future if slice_frames is None else int(slice_frames)
    if step < 1:
        raise ConfigError(f"slice_frames must be >= 1, got {step}")
    if step % index.stride:
        raise ConfigError(f"slice_frames ({step}) must be a multiple of the dataset's window stride ({index.stride})")
    per_window = step // index.stride  # window indices between consecutive slices
    counts = index.counts  # windows per segment (all >= 1)
    slices = (counts - 1) // per_window + 1  # slices per segment
    if require_text:
        slices = np.where(dataset.store.segments[index.segment_ids, 3] >= 0, slices, 0)
    first = np.repeat(index.offsets[:-1], slices)  # (N,) first window of each slice's segment
    within = np.arange(int(slices.sum())) - np.repeat(np.cumsum(slices) - slices, slices)  # k per slice
    return first + within * per_window


def fraction_subset(
    dataset: WindowDataset,
    p: float,
    seed: int = 0,
    *,
    slice_frames: int | None = None,
    require_text: bool = False,
) -> np.ndarray:
    """Window indices (sorted int64) of the kept slices: the first ``p`` of the seeded shuffle of all slices.

    Args:
        dataset: the windows to draw from (normally the train split).
        p: fraction in (0, 1] (0.1 keeps 10 %).
        seed: the shuffle's seed.
        slice_frames: slice length (default: the future horizon, 60 frames = 2 s at 30 FPS).
        require_text: only slices of captioned segments ("annotated motion segments").

    Use with ``torch.utils.data.Subset(dataset, indices)``, which keeps the batched path.
    """
    if not (isinstance(p, (int, float)) and 0.0 < p <= 1.0):
        raise ConfigError(f"fraction p must be in (0, 1] (e.g. 0.1 for 10 %), got {p!r}")
    pool = fraction_slices(dataset, slice_frames, require_text=require_text)
    if pool.size == 0:
        return pool
    keep = max(1, math.floor(p * pool.size + 0.5))
    order = np.random.default_rng(seed).permutation(pool.size)
    return np.sort(pool[order[:keep]])
