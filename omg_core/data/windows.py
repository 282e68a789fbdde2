"""Training windows: exhaustive stride-1 enumeration and batched, vectorized assembly.

A window is ``history + future`` frames (10 + 60 by default) of one segment:
its H future frames lie inside the segment, and its history frames are the L
frames before them, **clamped at the segment's first frame** — the official
dataset's rule ``prev[i] = max(first, s − L + i)``, so a window whose future
starts at the segment's first frame has that frame repeated as its whole
history (a robot starting from rest). Window ``i`` of a split is
``(segment, start)`` found by binary search over cumulative per-segment
counts — nothing is materialized, and a window is only a few row indices into
memory-mapped shards (:func:`window_rows`).

Batches are built in one vectorized step (:meth:`WindowDataset.get_batch`):
gather the rows of all windows from the shards, canonicalize them by their
anchors (the last history frame) and normalize, all with a few fused tensor
passes (:mod:`omg_core.data.canonical`). A ``DataLoader`` gets that path
through ``__getitems__``; pass ``collate_fn=dataset.collate`` (or use
:meth:`WindowDataset.loader`)::

    dataset = WindowDataset("data/g1", split="train")
    loader = dataset.loader(batch_size=256, shuffle=True, num_workers=2)
    batch = next(iter(loader))   # batch["future"]: [256, 60, 125] normalized canonical features

Batch keys (the trainer's contract): ``history`` [B,10,125], ``future`` [B,60,125]
(float32, normalized, canonical in the anchor frame), ``qpos`` [B,70,36]
(world frame), ``anchor_qpos`` [B,36], ``text`` list[str] ("" if none),
``text_mask`` bool [B], every recorded signal ``NAME`` the dataset stores
(:mod:`omg_core.plugins.signals`; e.g. the audio plugin's ``audio`` [B,60,35],
the human_ref plugin's world-frame ``human`` joints [B,60,66]) as ``NAME``
[B,60,C] float32 + ``NAME_mask`` bool [B,60] over the future frames, as stored
(the modality's ``from_signals`` makes its Condition of them), ``clip`` list[str], ``start`` int64 [B] (clip frame of
the window's first history frame before clamping: ``s − L`` for future start
``s``, so it can precede the segment), ``source`` list[str].

Captions: a segment may have several. By default sample ``i`` of epoch ``e``
uses caption ``splitmix64(seed, e, i) mod n`` — deterministic, identical in
every DataLoader worker, different per epoch (call :meth:`WindowDataset.set_epoch`).
Given a ``torch.Generator``, captions are drawn uniformly from it instead.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset, get_worker_info

from omg_core.data.canonical import motion_canonicalizer
from omg_core.data.errors import DatasetError
from omg_core.data.store import SPLITS, DatasetStore, window_counts
from omg_core.errors import ConfigError
from omg_core.motion.features import FEATURE_DIM
from omg_core.motion.normalizer import FeatureStatsAccumulator, Normalizer
from omg_core.plugins.signals import mask_kind

__all__ = [
    "WindowDataset",
    "WindowIndex",
    "collate_windows",
    "feature_statistics",
    "gather_rows",
    "window_frames",
    "window_rows",
    "normalizer_with_data_range",
]

Split = Literal["train", "val", "all"]
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


class WindowIndex:
    """All windows of one split: window ``i`` -> (segment, start frame in its clip).

    Windows of a segment are consecutive indices; ``offsets[k]`` is the first
    window of the k-th segment in ``segment_ids``.
    """

    def __init__(self, store: DatasetStore, split: Split = "train", stride: int = 1) -> None:
        if split not in (*SPLITS, "all"):
            raise ConfigError(f"split must be one of {', '.join((*SPLITS, 'all'))}, got {split!r}")
        if stride < 1:
            raise ConfigError(f"stride must be >= 1, got {stride}")
        self.store, self.split, self.stride = store, split, stride
        segments = store.segments
        counts = window_counts(segments[:, 2] - segments[:, 1], store.future, stride)
        keep = counts > 0
        if split != "all" and len(segments):
            keep &= store.clip_split[segments[:, 0]] == SPLITS.index(split)
        self.segment_ids = np.flatnonzero(keep)  # (K,) rows of store.segments
        self.counts = counts[self.segment_ids]  # (K,)
        self.offsets = np.concatenate([[0], np.cumsum(self.counts)]).astype(np.int64)  # (K + 1,)

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def locate(self, indices: np.ndarray | Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """Window indices (B,) -> (segment row (B,), clip-relative first history frame before clamping (B,))."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)  # any shape -> (B,)
        total = len(self)
        if idx.size and (idx.min() < -total or idx.max() >= total):
            bad = int(idx[(idx < -total) | (idx >= total)][0])
            raise IndexError(f"window index {bad} out of range for {total} windows ({self.split} split)")
        idx = np.where(idx < 0, idx + total, idx)
        position = np.searchsorted(self.offsets, idx, side="right") - 1
        segment = self.segment_ids[position]
        future_start = self.store.segments[segment, 1] + (idx - self.offsets[position]) * self.stride
        return segment, future_start - self.store.history

    def segment_windows(self, position: int) -> range:
        """Window indices of the ``position``-th segment of this split."""
        return range(int(self.offsets[position]), int(self.offsets[position + 1]))


def window_frames(start: np.ndarray, first: np.ndarray | int, length: int) -> np.ndarray:
    """Clip frames (B, length) of windows whose unclamped first history frame is ``start`` (B,).

    Frame ``max(first, start + k)``: history frames before ``first`` (the segment's, or the clip's, first
    frame) repeat it — the official dataset's ``prev[i] = clamp(s − L + i, 0, T − 1)`` for future start ``s``.
    """
    start = np.asarray(start, dtype=np.int64).reshape(-1)
    first = np.broadcast_to(np.asarray(first, dtype=np.int64), start.shape)
    return np.maximum(start[:, None] + np.arange(length, dtype=np.int64), first[:, None])  # (B, length)


def window_rows(store: DatasetStore, segment: np.ndarray, start: np.ndarray, length: int | None = None) -> np.ndarray:
    """Shard rows (B, length) of windows ``(segment, start)`` (as :meth:`WindowIndex.locate` gives them).

    The first ``length`` frames (default: the whole window, L + H) of :func:`window_frames`, clamped at
    the segment's first frame.
    """
    length = store.window_length if length is None else length
    frames = window_frames(start, store.segments[segment, 1], length)
    return store.clip_row[store.segments[segment, 0]][:, None] + frames  # (B, length)


def gather_rows(
    store: DatasetStore,
    kind: str,
    shards: np.ndarray,
    rows: np.ndarray,
    length: int | None = None,
    out: Tensor | None = None,
) -> Tensor:
    """Rows of shard ``shards[b]`` of ``kind`` -> tensor (B, W, ...).

    ``rows`` is (B, W) explicit row indices (e.g. :func:`window_rows`), or (B,) first rows of ``length``
    consecutive rows each. Written into ``out`` (contiguous, the right shape and dtype) when given.
    """
    rows = np.asarray(rows, dtype=np.int64)
    if rows.ndim == 1:
        if length is None:
            raise ValueError("gather_rows: give (B, W) rows, or (B,) first rows and a length")
        rows = rows[:, None] + np.arange(length, dtype=np.int64)  # (B,) -> (B, length)
    batch, width = rows.shape
    first = store.shard(kind, int(shards[0]) if shards.size else 0)
    shape = (batch, width) + first.shape[1:]
    if out is None:
        out = torch.from_numpy(np.empty(shape, dtype=first.dtype))
    target = out.numpy()
    if shards.size and (shards == shards[0]).all():
        _check_rows(store, first, int(shards[0]), rows, kind)
        flat = target.reshape((batch * width,) + first.shape[1:])  # (B, W, ...) -> (B * W, ...)
        # every index was checked above, so "clip" never clips: it is only the mode that writes straight into
        # ``out`` (mode="raise" buffers the result first)
        np.take(first, rows.reshape(-1), axis=0, out=flat, mode="clip")
        return out
    for shard in np.unique(shards):
        members = np.flatnonzero(shards == shard)
        array = store.shard(kind, int(shard))
        _check_rows(store, array, int(shard), rows[members], kind)
        target[members] = np.take(array, rows[members], axis=0)
    return out


def _check_rows(store: DatasetStore, shard: np.ndarray, index: int, rows: np.ndarray, kind: str) -> None:
    """Every row index (B, W) must lie inside the shard: never read (or clip to) rows that are not there."""
    if rows.size and (int(rows.max()) >= shard.shape[0] or int(rows.min()) < 0):
        raise DatasetError(
            f"{store.root}: a window reads rows {int(rows.min())}..{int(rows.max())} of {kind} shard {index}, which has "
            f"{shard.shape[0]} rows (rows must be >= 0 and < {shard.shape[0]}; damaged dataset: run `omg data verify`)"
        )


def _empty(shape: tuple[int, ...], dtype: torch.dtype) -> Tensor:
    """An output tensor; in a DataLoader worker it is allocated in shared memory, so sending it costs no copy.

    Uses the storage constructor ``default_collate`` uses for the same purpose
    (half the cost of ``share_memory_()``, which copies), falling back to it.
    """
    if get_worker_info() is None:
        return torch.empty(shape, dtype=dtype)
    numel = math.prod(shape)
    new_shared = getattr(torch.UntypedStorage, "_new_shared", None)
    if new_shared is None:
        return torch.empty(shape, dtype=dtype).share_memory_()
    storage = new_shared(numel * dtype.itemsize)
    return torch.empty(0, dtype=dtype).set_(storage, 0, shape)


def _splitmix64(*parts: np.ndarray | int) -> np.ndarray:
    """A well-mixed uint64 per element of the broadcast ``parts`` (wrapping arithmetic)."""
    with np.errstate(over="ignore"):
        x = np.zeros(np.broadcast(*[np.asarray(p) for p in parts]).shape, dtype=np.uint64)
        for part in parts:
            value = np.asarray(part, dtype=np.int64).astype(np.uint64)
            x = (x ^ value) * _GOLDEN + np.uint64(0x632BE59BD9B4E019)
            x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
            x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
            x = x ^ (x >> np.uint64(31))
    return x


def collate_windows(batch: Mapping[str, Any] | Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Collate for :class:`WindowDataset`: a batch from ``__getitems__`` passes through; single windows are stacked."""
    if isinstance(batch, Mapping):
        return dict(batch)
    if not batch:
        raise ValueError("cannot collate an empty batch")
    keys = list(batch[0])
    out: dict[str, Any] = {}
    for key in keys:
        values = [item[key] for item in batch]
        if isinstance(values[0], Tensor):
            out[key] = torch.stack(values)
        else:
            out[key] = list(values)
    for item in batch[1:]:
        if list(item) != keys:
            raise ValueError(f"windows with different keys in one batch: {keys} vs {list(item)}")
    return out


class WindowDataset(Dataset):
    """The windows of one split of a built dataset (see the module docstring for the batch layout).

    Args:
        dataset: a dataset directory (opened with :meth:`DatasetStore.open`) or an open store.
        split: ``train``, ``val`` or ``all``.
        normalize: normalize ``history``/``future`` with the dataset's normalizer (``self.normalizer``).
        caption_seed: seed of the deterministic caption choice.
        generator: draw captions from this generator instead (not reproducible across worker counts).
        stride: enumerate every ``stride``-th window (1: exhaustive).
        verify: how :meth:`DatasetStore.open` checks the files.
    """

    def __init__(
        self,
        dataset: str | os.PathLike[str] | DatasetStore,
        split: Split = "train",
        *,
        normalize: bool = True,
        caption_seed: int = 0,
        generator: torch.Generator | None = None,
        stride: int = 1,
        verify: Literal["none", "quick", "once", "full"] = "once",
    ) -> None:
        self.store = dataset if isinstance(dataset, DatasetStore) else DatasetStore.open(dataset, verify=verify)
        self.split = split
        self.index = WindowIndex(self.store, split, stride)
        self.normalizer = self.store.normalizer
        self.normalize = normalize
        self.caption_seed = int(caption_seed)
        self.generator = generator
        self.epoch = 0
        self.history, self.future = self.store.history, self.store.future
        if normalize:
            self._motion = motion_canonicalizer(self.normalizer.mean, self.normalizer.std)
        else:
            self._motion = motion_canonicalizer()

    # ----------------------------------------------------------------- Dataset API

    def __len__(self) -> int:
        return len(self.index)

    def set_epoch(self, epoch: int) -> None:
        """Choose the epoch whose captions the deterministic choice gives."""
        self.epoch = int(epoch)

    @property
    def signals(self) -> dict[str, int]:
        """The recorded signals the batches carry: ``{name: channels}``."""
        return dict(self.store.signals)

    @property
    def sources(self) -> list[str]:
        return list(self.store.source_names)

    def __getitem__(self, index: int) -> dict[str, Any]:
        """One window, without the batch dimension (``text`` a str, ``text_mask`` / ``start`` 0-d tensors)."""
        batch = self.get_batch([int(index)])
        return {key: (value[0] if isinstance(value, (Tensor, list)) else value) for key, value in batch.items()}

    def __getitems__(self, indices: Sequence[int]) -> dict[str, Any]:
        """A whole batch at once: ``DataLoader`` calls this when it exists (``collate_fn`` then passes it on)."""
        return self.get_batch(indices)

    collate = staticmethod(collate_windows)

    def loader(self, batch_size: int, *, shuffle: bool = False, **kwargs: Any) -> DataLoader:
        """A ``DataLoader`` over this dataset with the batched path and :func:`collate_windows`."""
        kwargs.setdefault("persistent_workers", bool(kwargs.get("num_workers", 0)))
        return DataLoader(self, batch_size=batch_size, shuffle=shuffle, collate_fn=collate_windows, **kwargs)

    # ----------------------------------------------------------------- batching

    def locate(self, indices: np.ndarray | Sequence[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Window indices -> (clip numbers, start frames, segment rows), each (B,)."""
        segment, start = self.index.locate(indices)
        return self.store.segments[segment, 0], start, segment

    def get_batch(self, indices: np.ndarray | Sequence[int]) -> dict[str, Any]:
        """The batch dict for ``indices`` (B,), assembled with vectorized gathers and one canonicalization."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)  # any shape -> (B,)
        if idx.size == 0:
            raise IndexError("an empty batch of window indices")
        store = self.store
        clip, start, segment = self.locate(idx)
        idx = np.where(idx < 0, idx + len(self), idx)
        shard = store.clip_shard[clip]
        rows = window_rows(store, segment, start)  # (B, L + H): history clamped at the segment's start
        length, history, future = self.history + self.future, self.history, self.future
        size = idx.size
        world = gather_rows(store, "world", shard, rows)  # (B, L + H, 125) float32, scratch
        qpos = gather_rows(store, "qpos", shard, rows, out=_empty((size, length, 36), torch.float32))
        anchor = qpos[:, history - 1].clone()  # (B, 36): the last history frame
        motion = self._motion(world, anchor, out=_empty((size, length, FEATURE_DIM), torch.float32))
        del world
        text, text_mask = self._captions(segment, idx)
        batch: dict[str, Any] = {
            "history": motion[:, :history],
            "future": motion[:, history:],
            "qpos": qpos,
            "anchor_qpos": anchor,
            "text": text,
            "text_mask": text_mask,
        }
        future_row = rows[:, history]  # (B,) first future row; the future is never clamped
        for name, channels in store.signals.items():  # plugin signals, as stored (the spec's from_signals maps them)
            batch[name] = gather_rows(store, name, shard, future_row, future, _empty((size, future, channels), torch.float32))
            batch[mask_kind(name)] = gather_rows(
                store, mask_kind(name), shard, future_row, future, _empty((size, future), torch.bool)
            )
        batch["clip"] = [store.clip_ids[c] for c in clip.tolist()]
        batch["start"] = torch.from_numpy(start.astype(np.int64))
        batch["source"] = [store.source_names[s] for s in store.clip_source[clip].tolist()]
        return batch

    def _captions(self, segment: np.ndarray, idx: np.ndarray) -> tuple[list[str], Tensor]:
        sets = self.store.segments[segment, 3]  # (B,) caption set, -1: none
        sizes = np.array([len(self.store.caption_sets[s]) if s >= 0 else 0 for s in sets.tolist()], dtype=np.int64)
        if self.generator is not None:
            draw = torch.rand(len(sets), generator=self.generator, dtype=torch.float64).numpy()
            choice = np.minimum((draw * sizes).astype(np.int64), np.maximum(sizes - 1, 0))
        else:
            choice = (_splitmix64(self.caption_seed, self.epoch, idx) % np.maximum(sizes, 1).astype(np.uint64)).astype(
                np.int64
            )
        texts = [self.store.caption_sets[s][k] if s >= 0 and n else "" for s, k, n in zip(sets, choice, sizes)]
        return texts, torch.from_numpy(sizes > 0)


def feature_statistics(
    store: DatasetStore, *, split: Split = "train", max_windows: int | None = None, batch_size: int = 512
) -> tuple[FeatureStatsAccumulator, int]:
    """μ/σ accumulator of the 125-D canonical features of every frame of the split's windows, and how many windows.

    With more than ``max_windows`` windows, that many evenly spaced ones are used.
    """
    index = WindowIndex(store, split)
    total = len(index)
    if total == 0:
        raise DatasetError(
            f"{store.root}: the {split} split has no {store.window_length}-frame window; "
            "normalization statistics need at least one (more clips, or a smaller val fraction)"
        )
    if max_windows is not None and total > max_windows:
        chosen = np.unique(np.linspace(0, total - 1, max_windows).round().astype(np.int64))
    else:
        chosen = np.arange(total, dtype=np.int64)
    canonicalize = motion_canonicalizer()
    accumulator = FeatureStatsAccumulator(FEATURE_DIM)
    history = store.history
    for begin in range(0, chosen.size, batch_size):
        segment, start = index.locate(chosen[begin : begin + batch_size])
        shard = store.clip_shard[store.segments[segment, 0]]
        rows = window_rows(store, segment, start)  # (b, L + H)
        world = gather_rows(store, "world", shard, rows)  # (b, L + H, 125)
        anchor = gather_rows(store, "qpos", shard, rows[:, history - 1 : history])[:, 0]  # (b, 36)
        accumulator.update(canonicalize(world, anchor))
    return accumulator, int(chosen.size)


def normalizer_with_data_range(normalizer: Normalizer, store: DatasetStore) -> Normalizer:
    """``normalizer`` with the per-channel range of ``store``'s training frames, for one that has none.

    For a checkpoint or dataset from before normalizers recorded their range: the statistics are recomputed
    from the same windows ``omg data build`` uses (its ``normalizer`` manifest entry), and they must give the
    normalizer's own μ and σ, so the range belongs to the data the model was trained on.
    """
    recorded = store.manifest.get("normalizer", {})
    max_windows = recorded.get("windows")
    accumulator, _ = feature_statistics(store, split="train", max_windows=max_windows)
    mean, std = normalizer.mean.double().cpu().numpy(), normalizer.raw_std.double().cpu().numpy()
    mean_gap = float(np.abs(accumulator.mean - mean).max())
    std_gap = float(np.abs(accumulator.std - std).max())
    if mean_gap > 1e-4 or std_gap > 1e-4:
        raise DatasetError(
            f"{store.root}: its training frames give μ/σ {mean_gap:.2g}/{std_gap:.2g} away from the normalizer's: "
            "it is not the data this normalizer was computed from, so its range would not be the model's"
        )
    return normalizer.with_range(accumulator.low, accumulator.high)
