"""The data pipeline: ingest and validate sources, segment, store, and serve training windows.

::

    from omg_core.data import BuildOptions, WindowDataset, build_dataset, fraction_subset

    build_dataset(["../shared/data/g1-moves"], "data/g1", BuildOptions(format="g1-csv"))
    train = WindowDataset("data/g1", split="train")
    loader = train.loader(batch_size=256, shuffle=True, num_workers=2)

See ``docs/data.md`` for the dataset format and the OMG-Data (LeRobot v3) schema read.
"""

from __future__ import annotations

from omg_core.data.errors import ClipRejected, DatasetError, DatasetIncompleteError, SourceError
from omg_core.data.fractions import fraction_slices, fraction_subset
from omg_core.data.ingest import BuildResult, build_dataset, split_of
from omg_core.data.options import BuildOptions, SegmentOptions, ValidationOptions, WindowOptions
from omg_core.data.records import AudioRef, Rejection, SourceClip, SourceItem, TextSpan
from omg_core.data.sampler import SourceBalancedSampler
from omg_core.data.segment import Segment, segment_clip
from omg_core.data.store import DatasetStore, subset_dataset
from omg_core.data.validate import BuildReport
from omg_core.data.windows import WindowDataset, WindowIndex, collate_windows

__all__ = [
    "AudioRef",
    "BuildOptions",
    "BuildReport",
    "BuildResult",
    "ClipRejected",
    "DatasetError",
    "DatasetIncompleteError",
    "DatasetStore",
    "Rejection",
    "Segment",
    "SegmentOptions",
    "SourceBalancedSampler",
    "SourceClip",
    "SourceError",
    "SourceItem",
    "TextSpan",
    "ValidationOptions",
    "WindowDataset",
    "WindowIndex",
    "WindowOptions",
    "build_dataset",
    "collate_windows",
    "fraction_slices",
    "fraction_subset",
    "segment_clip",
    "split_of",
    "subset_dataset",
]
