"""Source-balanced sampling and the paper's data-fraction slicing, on a dataset of two real sources."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from torch.utils.data import DataLoader, Subset

from omg_core.data import (
    BuildOptions,
    SourceBalancedSampler,
    WindowDataset,
    build_dataset,
    collate_windows,
    fraction_slices,
    fraction_subset,
)
from omg_core.errors import ConfigError

SOURCES = {"karate": ("M_ShortMove14",), "mixed": ("M_ShortMove15", "B_HandsUp", "J_ShortDance16_JazzWalk", "B_Fence2")}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory, g1_moves_dir: Path) -> WindowDataset:
    root = tmp_path_factory.mktemp("sources")
    folders = []
    for name, clips in SOURCES.items():
        folder = root / name
        folder.mkdir()
        for clip in clips:
            (folder / f"{clip}.csv").symlink_to(g1_moves_dir / f"{clip}.csv")
        folders.append(folder)
    out = tmp_path_factory.mktemp("built") / "dataset"
    build_dataset(
        folders, out, BuildOptions(format="g1-csv", captions=g1_moves_dir / "captions.json", val_fraction=0.0)
    )
    return WindowDataset(out)


def _sources(dataset: WindowDataset, indices: np.ndarray) -> np.ndarray:
    clip, _, _ = dataset.locate(indices)
    return np.array(dataset.store.source_names)[dataset.store.clip_source[clip]]


def test_sources_are_drawn_by_weight_not_size(dataset: WindowDataset) -> None:
    share = Counter(_sources(dataset, np.arange(len(dataset))).tolist())
    assert share["mixed"] > 4 * share["karate"]  # uniform windows would nearly ignore the small source
    balanced = SourceBalancedSampler(dataset, num_samples=20000, seed=0)
    counts = Counter(_sources(dataset, balanced.draw()).tolist())
    assert abs(counts["karate"] / 20000 - 0.5) < 0.02
    weighted = SourceBalancedSampler(dataset, {"mixed": 3.0}, num_samples=20000, seed=0)
    assert weighted.source_probabilities == {"karate": 0.25, "mixed": 0.75}
    assert abs(Counter(_sources(dataset, weighted.draw()).tolist())["mixed"] / 20000 - 0.75) < 0.02
    only = SourceBalancedSampler(dataset, {"mixed": 0.0}, num_samples=500)
    assert set(_sources(dataset, only.draw()).tolist()) == {"karate"}


def test_windows_within_a_source_are_uniform_and_valid(dataset: WindowDataset) -> None:
    sampler = SourceBalancedSampler(dataset, {"mixed": 0.0}, num_samples=60000, seed=1)
    drawn = sampler.draw()
    karate = np.flatnonzero(_sources(dataset, np.arange(len(dataset))) == "karate")
    assert set(drawn.tolist()) <= set(karate.tolist())
    hits = np.bincount(drawn, minlength=len(dataset))[karate]
    assert hits.min() > 0 and hits.max() < 3 * hits.mean()
    assert drawn.min() >= 0 and drawn.max() < len(dataset)


def test_epochs_seeds_and_ranks(dataset: WindowDataset) -> None:
    sampler = SourceBalancedSampler(dataset, num_samples=1001, seed=5)
    first = list(sampler)
    assert list(sampler) == first and len(first) == len(sampler) == 1001
    sampler.set_epoch(1)
    assert list(sampler) != first
    ranks = [SourceBalancedSampler(dataset, num_samples=1001, seed=5, num_replicas=2, rank=r) for r in (0, 1)]
    parts = [list(r) for r in ranks]
    assert len(parts[0]) == len(parts[1]) == 501
    whole = SourceBalancedSampler(dataset, num_samples=1002, seed=5).draw()
    assert parts[0] == whole[0::2].tolist() and parts[1] == whole[1::2].tolist()
    loader = DataLoader(dataset, batch_size=64, sampler=sampler, collate_fn=collate_windows)
    assert next(iter(loader))["future"].shape == (64, 60, 125)
    with pytest.raises(ConfigError, match="unknown sources"):
        SourceBalancedSampler(dataset, {"nope": 1.0})
    with pytest.raises(ConfigError, match="positive weight"):
        SourceBalancedSampler(dataset, {"mixed": 0.0, "karate": 0.0})


def test_fraction_slices_are_non_overlapping_two_second_futures(dataset: WindowDataset) -> None:
    pool = fraction_slices(dataset)
    clip, start, segment = dataset.locate(pool)
    segments = dataset.store.segments
    offsets = start + 10 - segments[segment, 1]
    assert (offsets % 60 == 0).all()  # the future of slice k starts 60 k frames into its segment
    assert (start + 70 <= segments[segment, 2]).all()
    for row in np.unique(segment):
        length = segments[row, 2] - segments[row, 1]
        assert (segment == row).sum() == length // 60
    futures = set()
    for c, s in zip(clip.tolist(), start.tolist()):
        frames = {(c, f) for f in range(s + 10, s + 70)}
        assert futures.isdisjoint(frames)
        futures |= frames


def test_fraction_subset_keeps_a_seeded_prefix(dataset: WindowDataset) -> None:
    pool = fraction_slices(dataset)
    ten = fraction_subset(dataset, 0.1, seed=0)
    half = fraction_subset(dataset, 0.5, seed=0)
    assert len(ten) == round(0.1 * len(pool)) and len(half) == round(0.5 * len(pool))
    assert set(ten) <= set(half) <= set(pool.tolist())
    assert (np.diff(half) > 0).all()
    np.testing.assert_array_equal(fraction_subset(dataset, 0.5, seed=0), half)
    assert not np.array_equal(fraction_subset(dataset, 0.5, seed=1), half)
    np.testing.assert_array_equal(np.sort(fraction_subset(dataset, 1.0, seed=3)), np.sort(pool))
    assert len(fraction_subset(dataset, 1e-6, seed=0)) == 1
    batch = next(iter(DataLoader(Subset(dataset, ten), batch_size=len(ten), collate_fn=collate_windows)))
    assert batch["future"].shape == (len(ten), 60, 125)
    for p in (0.0, 1.5, 10):
        with pytest.raises(ConfigError, match=r"\(0, 1\]"):
            fraction_subset(dataset, p)
    shorter = fraction_slices(dataset, slice_frames=30)
    assert len(shorter) > len(pool)
