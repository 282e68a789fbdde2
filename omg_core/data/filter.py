"""``omg data filter``: a dataset through the sim-in-the-loop filter, the clips the robot can perform kept.

    from omg_core.data.filter import FilterConfig, filter_dataset, ExecutedTrajectories
    result = filter_dataset("data/g1", "data/g1-sim", FilterConfig(root_assist=0.3, workers=8))
    result.kept, result.total, result.reason_counts()
    ExecutedTrajectories.open("data/g1-sim").qpos("g1-moves/B_HandsUp")     # (T, 36) executed

This module composes the two halves: the clip store (:mod:`omg_core.data.store`)
hands every clip's reference to the simulator's filter (:mod:`omg_core.sim.filter`:
execution, verdicts, the ``executed/`` folder), and the clips that pass are
written as a new dataset with :func:`~omg_core.data.store.subset_dataset`, its
report listing every rejected clip. The simulator never imports the data
package; see :mod:`omg_core.sim.filter` for the filter itself.
"""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from omg_core.data.errors import DatasetOverwriteError
from omg_core.data.records import Rejection
from omg_core.data.store import DatasetStore, is_dataset_dir, partial_dir, subset_dataset
from omg_core.fileio import check_replaceable
from omg_core.sim.filter import (
    EXECUTED_DIR,
    REJECTION_KINDS,
    ClipVerdict,
    ExecutedTrajectories,
    FilterConfig,
    FilterError,
    FilterResult,
    check_filter_setup,
    clip_verdict,
    execute_references,
    write_executed,
)

__all__ = [
    "REJECTION_KINDS",
    "DatasetReferences",
    "ExecutedTrajectories",
    "FilterConfig",
    "FilterError",
    "FilterResult",
    "filter_dataset",
]


class DatasetReferences:
    """The reference source of :func:`~omg_core.sim.filter.execute_references` over a built dataset.

    Picklable by its root only: each worker process opens the dataset itself, memory-mapped,
    once (the parent verified it).
    """

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = str(root)
        self._store: DatasetStore | None = None

    def __getstate__(self) -> dict[str, Any]:
        return {"root": self.root}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.root, self._store = state["root"], None

    def __call__(self, number: int) -> tuple[str, np.ndarray, float]:
        if self._store is None:
            self._store = DatasetStore.open(self.root, verify="none")
        store = self._store
        fps = float(store.clips[number].get("fps", store.fps))
        return store.clip_ids[number], np.asarray(store.clip_array("qpos", number), dtype=np.float64), fps


def filter_dataset(
    dataset: str | os.PathLike[str],
    out: str | os.PathLike[str],
    config: FilterConfig | None = None,
    *,
    overwrite: bool = False,
    progress: Callable[[int, int, str], None] | None = None,
) -> FilterResult:
    """Execute every clip of ``dataset`` and write those kept as a new dataset at ``out``.

    progress(done, total, clip_id) is called in this process after each clip.
    When no clip is kept, nothing is written and ``result.out`` is None (the
    verdicts still say why each clip was rejected).
    """
    config = config or FilterConfig()
    dataset, out = Path(dataset), Path(out)
    if out.resolve() == dataset.resolve():
        raise FilterError(f"{out}: the output must differ from the input dataset")
    # before any clip runs: --overwrite replaces only a dataset omg built, never the input
    check_replaceable(
        out, overwrite=overwrite, is_ours=is_dataset_dir, inputs=[dataset], what="dataset", error=DatasetOverwriteError
    )
    store = DatasetStore.open(dataset)
    robot = check_filter_setup(config)
    numbers = list(range(len(store.clip_ids)))
    if config.max_clips is not None:
        numbers = numbers[: config.max_clips]
    outcomes, wall, workers = execute_references(
        DatasetReferences(store.root), numbers, config, frames=[int(n) for n in store.clip_frames], progress=progress
    )

    verdicts: list[ClipVerdict] = []
    for number, clip_id in enumerate(store.clip_ids):
        source = str(store.clips[number]["source"])
        if number in outcomes:
            verdicts.append(clip_verdict(outcomes[number], source, config))
        else:
            message = f"not executed: beyond max_clips={config.max_clips}"
            verdicts.append(ClipVerdict(clip_id, source, False, "not_simulated", message, None, None, None))
    result = FilterResult(store.root, None, config, robot, verdicts, wall, workers)
    if result.kept == 0:
        return result

    rejected = [_rejection(v, _clip_path(store, number)) for number, v in enumerate(verdicts) if not v.kept]
    details = {
        "tracker": config.tracker,
        "robot": robot,
        "root_assist": config.root_assist,
        "root_assist_note": None if config.root_assist is None else "an aid, not physics (docs/physics.md)",
        "reject_joint_limits": config.reject_joint_limits,
        "feasibility_threshold_pct": config.feasibility_threshold_pct,
        "max_clips": config.max_clips,
        "stop_on_reject": config.stop_on_reject,
        "reasons": result.reason_counts(),
        "executed": EXECUTED_DIR,
    }
    staging = out.with_name(f".{out.name}.{EXECUTED_DIR}-{uuid.uuid4().hex[:8]}")
    try:
        write_executed(staging, numbers, outcomes, verdicts, config, robot, store.fps)
        subset_dataset(
            store, out, result.kept_clips, rejected=rejected, step="sim_filter", details=details, overwrite=overwrite
        )
        os.replace(staging, out / EXECUTED_DIR)
    except BaseException:
        # A failed write leaves no half dataset behind (a filter run has nothing worth resuming).
        shutil.rmtree(partial_dir(out), ignore_errors=True)
        raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    result.out = out
    return result


def _rejection(verdict: ClipVerdict, path: str) -> Rejection:
    assert verdict.kind is not None and verdict.message is not None
    return Rejection(verdict.clip, verdict.source, path, verdict.kind, verdict.message, verdict.frame)


def _clip_path(store: DatasetStore, number: int) -> str:
    files = store.clips[number].get("files") or []
    return str(files[0]) if files else str(store.root)
