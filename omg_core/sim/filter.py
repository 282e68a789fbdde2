"""Sim-in-the-loop filtering: execute reference clips in MuJoCo, keep those the robot can perform.

    from omg_core.data.filter import FilterConfig, filter_dataset, ExecutedTrajectories
    result = filter_dataset("data/g1", "data/g1-sim", FilterConfig(root_assist=0.3, workers=8))
    result.kept, result.total, result.reason_counts()
    ExecutedTrajectories.open("data/g1-sim").qpos("g1-moves/B_HandsUp")     # (T, 36) executed

This module is the simulator's half and knows nothing of datasets: it executes
references handed to it by number (:func:`execute_references`), judges each one
(:func:`clip_verdict`) and writes / reads the ``executed/`` folder. The dataset
step that composes it with the clip store, ``filter_dataset``, is in
:mod:`omg_core.data.filter` (``omg data filter``).

This is the paper's filter (sections/data "Simulation-In-The-Loop Filtering",
app/data_details): every clip's reference is tracked by a tracker over the PD
executor of :mod:`omg_core.sim.executor` and rejected when the executed
trajectory falls (root height / tilt rule held for >= 10 frames), becomes
non-finite, optionally leaves a joint range (``reject_joint_limits``), or
when the reference's tracker-free feasibility residual
(:func:`omg_core.sim.feasibility.feasibility`) exceeds a threshold. The clips
that pass are written as a new dataset with
:func:`omg_core.data.subset_dataset` (same splits, segments, captions; the
normalizer recomputed), whose report lists every rejected clip with its kind
(:data:`REJECTION_KINDS`), message and frame.

The executed trajectories of every simulated clip, kept or not, are stored
next to the dataset in ``OUT/executed/`` (the dataset format has no slot for
extra per-clip arrays)::

    executed/index.json          format, tracker, assist, fps, per clip: id, kept, kind, row, frames,
                                 simulated_frames, stopped_frame; size + SHA-256 of the arrays
    executed/qpos.npy            float32 (N, 36)  executed qpos at the reference's frame times
    executed/assist_wrench.npy   float32 (N, 6)   root-assist force (N) and torque (N·m) [only with assist]

The folder is assembled beside ``OUT`` and moved in with one ``os.replace``
after the dataset is complete, so ``executed/index.json`` exists only when
everything is there.

Clips run in parallel in a pool of processes started with ``spawn`` (forking
after torch has started its threads can deadlock the children); each worker
receives the picklable reference source (the dataset step's source opens the
dataset memory-mapped, once per process) and compiles the MuJoCo scene once. Trackers
from plugins (``omg_register_trackers``) are available in the workers; a
tracker registered in-process with :func:`~omg_core.sim.register_tracker`
is only seen with ``workers=1`` (which runs in the calling process).

**The plain PD tracker keeps almost no real clip** (0 of the 52 g1-moves
clips; docs/physics.md): a joint PD has no balance. ``root_assist`` adds a
bounded virtual wrench on the pelvis (an aid, not physics); a dataset
filtered with it records the cap in its manifest and every clip's assist in
``executed/``, and is *not* a set of motions a real G1 can perform unaided.
"""

from __future__ import annotations

import concurrent.futures
import json
import multiprocessing
import os
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from omg_core.errors import ConfigError, OMGError
from omg_core.fileio import preallocate, write_json_atomic
from omg_core.integrity import file_record
from omg_core.motion.g1 import G1
from omg_core.sim.executor import Executor, ExecutorConfig
from omg_core.sim.falls import FallCriteria
from omg_core.sim.feasibility import feasibility
from omg_core.sim.trackers import available_trackers

__all__ = [
    "EXECUTED_DIR",
    "EXECUTED_FORMAT",
    "REJECTION_KINDS",
    "ClipVerdict",
    "ExecutedTrajectories",
    "FilterConfig",
    "FilterError",
    "FilterResult",
    "ReferenceSource",
    "check_filter_setup",
    "clip_verdict",
    "execute_references",
    "write_executed",
]

EXECUTED_DIR = "executed"
EXECUTED_FORMAT = "omg-executed"
EXECUTED_VERSION = 1
_INDEX_FILE = "index.json"
_QPOS_FILE = "qpos.npy"
_WRENCH_FILE = "assist_wrench.npy"

REJECTION_KINDS: dict[str, str] = {
    "sim_fall": "the executed trajectory fell (root height / tilt rule for >= persist_frames frames)",
    "sim_non_finite": "the simulation diverged or the tracker returned a non-finite command",
    "sim_joint_limit": "an executed joint left its range by more than eps (only with reject_joint_limits)",
    "infeasible": "the reference's feasibility residual (mean, % body weight) is above the threshold",
    "sim_error": "the clip could not be executed (invalid reference for the simulator)",
    "not_simulated": "beyond max_clips: not executed, so not kept",
}
"""Kinds of the :class:`~omg_core.data.records.Rejection` records the filter writes (prefixed so they
never mix with ``omg data build``'s own ``non_finite`` / ``joint_limit`` kinds of the reference)."""

_SCREEN_KINDS = {"fall": "sim_fall", "non_finite": "sim_non_finite", "joint_limit": "sim_joint_limit"}
# Fresh interpreters for the workers: forking after torch has started its thread pool can deadlock them.
_SPAWN = multiprocessing.get_context("spawn")


class FilterError(OMGError, ValueError):
    """The filter cannot run (bad dataset, existing output) or kept no clip."""


class FilterConfig(BaseModel):
    """What the filter executes and what it rejects. Defaults: the paper's rule, plain PD, no assist."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    tracker: str = Field("wbc", description="tracker name (built-in: wbc, pd; more from plugins)")
    tracker_options: dict[str, Any] = Field(default_factory=dict)
    root_assist: float | None = Field(
        None, gt=0.0, le=1.0, description="aid, not physics: root wrench cap as a fraction of body weight"
    )
    reject_joint_limits: bool = Field(False, description="also reject executed joints outside their range")
    feasibility_threshold_pct: float | None = Field(
        None, gt=0.0, description="reject references whose mean feasibility residual exceeds this % of body weight"
    )
    max_clips: int | None = Field(None, ge=1, description="execute only the first N clips (the rest is left out)")
    workers: int | None = Field(None, ge=1, description="processes (default: os.cpu_count(); 1 = in-process)")
    stop_on_reject: bool = Field(
        True, description="stop a rollout once its fall is certain (its executed trajectory is then held)"
    )
    robot: str | None = Field(None, description="MJCF of the G1 (default: $OMG_G1_MJCF, else the shipped one)")


@dataclass(frozen=True)
class ClipVerdict:
    """The filter's outcome for one clip: kept, or the rejection's kind, message and frame."""

    clip: str
    source: str
    kept: bool
    kind: str | None
    message: str | None
    frame: int | None
    execution: dict[str, Any] | None  # ExecutionResult.summary(), None when not executed
    feasibility: dict[str, Any] | None  # FeasibilityReport.summary() when a threshold is set

    def to_dict(self) -> dict[str, Any]:
        return {
            "clip": self.clip,
            "source": self.source,
            "kept": self.kept,
            "kind": self.kind,
            "message": self.message,
            "frame": self.frame,
            "execution": self.execution,
            "feasibility": self.feasibility,
        }


@dataclass
class FilterResult:
    """Everything one filter run produced; ``out`` is None when no clip was kept (nothing written)."""

    dataset: Path
    out: Path | None
    config: FilterConfig
    robot: str
    verdicts: list[ClipVerdict]
    wall_time_s: float
    workers: int
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def total(self) -> int:
        return len(self.verdicts)

    @property
    def kept(self) -> int:
        return sum(v.kept for v in self.verdicts)

    @property
    def kept_clips(self) -> list[str]:
        return [v.clip for v in self.verdicts if v.kept]

    @property
    def executed(self) -> list[ClipVerdict]:
        return [v for v in self.verdicts if v.execution is not None]

    def reason_counts(self) -> dict[str, int]:
        """Rejections by kind (see :data:`REJECTION_KINDS`), sorted by kind."""
        return dict(sorted(Counter(v.kind for v in self.verdicts if v.kind is not None).items()))

    def speed(self) -> dict[str, float]:
        """Reference seconds screened and seconds actually simulated, per wall-clock second."""
        executed = self.executed
        motion = float(sum(v.execution["duration_s"] for v in executed))  # type: ignore[index]
        simulated = float(sum(v.execution["sim_time_s"] for v in executed))  # type: ignore[index]
        wall = max(self.wall_time_s, 1e-9)
        return {
            "motion_seconds": motion,
            "simulated_seconds": simulated,
            "motion_seconds_per_wall_second": motion / wall,
            "simulated_seconds_per_wall_second": simulated / wall,
        }

    def assist(self) -> dict[str, Any]:
        """The assist cap and the force it actually applied (mean over executed clips, % body weight)."""
        forces = [v.execution["assist_force_mean_bw"] for v in self.executed]  # type: ignore[index]
        peaks = [v.execution["assist_force_max_bw"] for v in self.executed]  # type: ignore[index]
        return {
            "cap_fraction_bw": self.config.root_assist,
            "force_mean_pct_bw": float(100.0 * np.mean(forces)) if forces else 0.0,
            "force_max_pct_bw": float(100.0 * np.max(peaks)) if peaks else 0.0,
        }

    def to_dict(self) -> dict[str, Any]:
        return {
            "dataset": str(self.dataset),
            "out": None if self.out is None else str(self.out),
            "executed": None if self.out is None else str(self.out / EXECUTED_DIR),
            "written": self.out is not None,
            "kept": self.kept,
            "total": self.total,
            "executed_clips": len(self.executed),
            "reasons": self.reason_counts(),
            "tracker": self.config.tracker,
            "robot": self.robot,
            "assist": self.assist(),
            "assist_note": None
            if self.config.root_assist is None
            else "root assist is an aid, not physics: kept clips needed an external pelvis wrench",
            "workers": self.workers,
            "wall_time_s": self.wall_time_s,
            **self.speed(),
            "config": self.config.model_dump(mode="json"),
            "clips": [v.to_dict() for v in self.verdicts],
        }


# --------------------------------------------------------------------------- workers


ReferenceSource = Callable[[int], tuple[str, np.ndarray, float]]
"""``number -> (clip id, reference qpos (T, 36), fps)``; picklable (it travels to the worker processes)."""


class _Worker:
    """One process's reference source and executor (scene compiled once)."""

    def __init__(self, references: ReferenceSource, config: dict[str, Any]) -> None:
        self.config = FilterConfig.model_validate(config)
        self.references = references
        executor_config = ExecutorConfig(
            criteria=FallCriteria(reject_joint_limits=self.config.reject_joint_limits),
            stop_on_reject=self.config.stop_on_reject,
        )
        self.executor = Executor(G1.load(self.config.robot), executor_config)

    def run(self, number: int) -> dict[str, Any]:
        config = self.config
        clip_id, reference, fps = self.references(number)
        reference = np.asarray(reference, dtype=np.float64)  # (T, 36)
        outcome: dict[str, Any] = {"number": number, "clip": clip_id, "frames": int(reference.shape[0])}
        try:
            result = self.executor.run(
                reference,
                fps,
                config.tracker,
                root_assist=config.root_assist,
                tracker_options=config.tracker_options or None,
            )
            report = None
            if config.feasibility_threshold_pct is not None:
                report = feasibility(reference, fps, scene=self.executor.scene).summary()
        except ConfigError:
            raise  # a bad tracker / assist setting is the run's error, not the clip's
        except OMGError as exc:
            outcome["error"] = f"{clip_id}: {exc}"
            return outcome
        outcome["execution"] = result.summary()
        outcome["feasibility"] = report
        outcome["qpos"] = result.qpos  # (T, 36) float32
        outcome["assist_wrench"] = result.assist_wrench  # (T, 6) float32
        outcome["weight_n"] = result.weight_n
        return outcome


_WORKER: _Worker | None = None


def _init_worker(references: ReferenceSource, config: dict[str, Any]) -> None:
    global _WORKER
    import torch

    torch.set_num_threads(1)  # the screen's quaternion ops are tiny; one thread per process avoids oversubscription
    _WORKER = _Worker(references, config)


def _run_in_worker(number: int) -> dict[str, Any]:
    assert _WORKER is not None, "worker not initialized"
    return _WORKER.run(number)


# --------------------------------------------------------------------------- verdicts


def clip_verdict(outcome: dict[str, Any], source: str, config: FilterConfig) -> ClipVerdict:
    """The verdict on one executed clip (an outcome of :func:`execute_references`); ``source`` is its input file."""
    clip = outcome["clip"]
    if "error" in outcome:
        return ClipVerdict(clip, source, False, "sim_error", outcome["error"], None, None, None)
    execution, report = outcome["execution"], outcome["feasibility"]
    fps = execution["fps"]
    reason = execution["reject_reason"]
    kind: str | None = None
    message: str | None = None
    frame: int | None = None
    if reason is not None:
        kind = _SCREEN_KINDS[reason]
        frame = execution["reject_frame"]
        if reason == "fall":
            start = execution["fall_frame"]
            message = (
                f"fell at frame {start} ({start / fps:.2f} s) and stayed down >= 10 frames "
                f"(min root height {execution['min_root_height_m']:.2f} m, "
                f"max tilt {execution['max_root_tilt_deg']:.0f}°)"
            )
        elif reason == "non_finite":
            message = f"non-finite state from frame {execution['nonfinite_frame']} (simulation diverged)"
        else:
            message = (
                f"joint outside its range from frame {execution['joint_limit_frame']} "
                f"(max {execution['joint_limit_max_excess_rad']:.4f} rad beyond the limit)"
            )
    threshold = config.feasibility_threshold_pct
    if report is not None and threshold is not None and report["score_pct_bw"] > threshold:
        residual = (
            f"feasibility residual {report['score_pct_bw']:.1f} % body weight (mean; p95 "
            f"{report['residual_pct_bw_p95']:.1f} %) > threshold {threshold:g} %"
        )
        if kind is None:
            kind, message = "infeasible", residual
        else:
            message = f"{message}; also {residual}"
    if kind is not None and config.root_assist is not None:
        message = f"{message} [with root assist {config.root_assist:g} bw]"
    return ClipVerdict(clip, source, kind is None, kind, message, frame, execution, report)


# --------------------------------------------------------------------------- executing references


def check_filter_setup(config: FilterConfig) -> str:
    """Fail before any clip runs on a bad ``--robot`` or tracker; returns the robot's MJCF path."""
    robot = str(G1.load(config.robot).mjcf_path)  # here, not in every worker
    if config.tracker not in available_trackers():
        raise ConfigError(f"unknown tracker {config.tracker!r}; available: {', '.join(available_trackers())}")
    return robot


def execute_references(
    references: ReferenceSource,
    numbers: Sequence[int],
    config: FilterConfig,
    *,
    frames: Sequence[int] | None = None,
    progress: Callable[[int, int, str], None] | None = None,
) -> tuple[dict[int, dict[str, Any]], float, int]:
    """Execute the references ``numbers``: ``(outcome by number, wall time s, workers used)``.

    frames: each reference's length by number (longest run first in the pool, so one long
    clip does not finish alone at the end). progress(done, total, clip_id) is called in
    this process after each clip.
    """
    numbers = list(numbers)
    workers = max(1, min(config.workers or os.cpu_count() or 1, len(numbers)))
    outcomes: dict[int, dict[str, Any]] = {}
    start = time.perf_counter()
    config_dict = config.model_dump(mode="json")
    if workers == 1:
        worker = _Worker(references, config_dict)
        for done, number in enumerate(numbers, start=1):
            outcomes[number] = worker.run(number)
            if progress is not None:
                progress(done, len(numbers), outcomes[number]["clip"])
    else:
        with concurrent.futures.ProcessPoolExecutor(
            workers, mp_context=_SPAWN, initializer=_init_worker, initargs=(references, config_dict)
        ) as pool:
            order = sorted(numbers, key=lambda n: -int(frames[n])) if frames is not None else numbers
            futures = {pool.submit(_run_in_worker, n): n for n in order}
            try:
                for done, future in enumerate(concurrent.futures.as_completed(futures), start=1):
                    number = futures[future]
                    outcomes[number] = future.result()
                    if progress is not None:
                        progress(done, len(numbers), outcomes[number]["clip"])
            except BaseException:
                pool.shutdown(wait=True, cancel_futures=True)  # do not run the queue out after an error or Ctrl-C
                raise
    return outcomes, time.perf_counter() - start, workers


# --------------------------------------------------------------------------- writing executed/


def write_executed(
    folder: Path,
    numbers: Sequence[int],
    outcomes: dict[int, dict[str, Any]],
    verdicts: Sequence[ClipVerdict],
    config: FilterConfig,
    robot: str,
    fps: float,
) -> None:
    """``executed/`` for every executed clip (kept or not), in dataset order; see the module docstring.

    verdicts: by clip number; fps: the dataset's frame rate.
    """
    folder.mkdir(parents=True)
    executed = [n for n in numbers if "qpos" in outcomes[n]]
    weight_n = float(outcomes[executed[0]]["weight_n"])
    total = int(sum(outcomes[n]["qpos"].shape[0] for n in executed))

    def mapped(name: str, channels: int) -> np.ndarray:
        array = np.lib.format.open_memmap(folder / name, mode="w+", dtype=np.float32, shape=(total, channels))
        with open(folder / name, "r+b") as handle:  # a full disk fails here, not as SIGBUS on a mapped page
            preallocate(handle.fileno(), array.offset + array.nbytes, folder / name)
        return array

    qpos = mapped(_QPOS_FILE, 36)
    wrench = mapped(_WRENCH_FILE, 6) if config.root_assist is not None else None
    entries, row = [], 0
    for number in executed:
        outcome, verdict = outcomes[number], verdicts[number]
        frames = int(outcome["qpos"].shape[0])
        qpos[row : row + frames] = outcome["qpos"]
        if wrench is not None:
            wrench[row : row + frames] = outcome["assist_wrench"]
        execution = outcome["execution"]
        entries.append(
            {
                "clip": verdict.clip,
                "kept": verdict.kept,
                "kind": verdict.kind,
                "row": row,
                "frames": frames,
                "simulated_frames": execution["simulated_frames"],
                "stopped_frame": execution["stopped_frame"],
                "fall_frame": execution["fall_frame"],
                "assist_force_mean_bw": execution["assist_force_mean_bw"],
            }
        )
        row += frames
    names = [_QPOS_FILE]
    for array in (qpos, wrench):
        if array is not None:
            array.flush()
    del qpos, wrench  # close the memory maps before hashing
    if config.root_assist is not None:
        names.append(_WRENCH_FILE)
    index = {
        "format": EXECUTED_FORMAT,
        "format_version": EXECUTED_VERSION,
        "fps": fps,
        "tracker": config.tracker,
        "robot": robot,
        "root_assist": config.root_assist,
        "weight_n": weight_n,
        "stop_on_reject": config.stop_on_reject,
        "note": "held after stopped_frame (rollout stopped once the fall was certain)"
        if config.stop_on_reject
        else None,
        "clips": entries,
        "files": {name: file_record(folder / name) for name in names},
    }
    write_json_atomic(folder / _INDEX_FILE, index)
    umask = os.umask(0)
    os.umask(umask)
    for path in folder.iterdir():  # temp files are created 0600; shared like the dataset's own files
        path.chmod(0o666 & ~umask)


# --------------------------------------------------------------------------- reading executed/


class ExecutedTrajectories:
    """The ``executed/`` folder of a filtered dataset: executed qpos (and assist) per clip, memory-mapped."""

    def __init__(self, folder: Path, index: dict[str, Any]) -> None:
        self.folder = folder
        self.index = index
        self.entries: dict[str, dict[str, Any]] = {e["clip"]: e for e in index["clips"]}
        self._qpos = np.load(folder / _QPOS_FILE, mmap_mode="r", allow_pickle=False)
        self._wrench = (
            np.load(folder / _WRENCH_FILE, mmap_mode="r", allow_pickle=False)
            if (folder / _WRENCH_FILE).is_file()
            else None
        )

    @classmethod
    def open(cls, dataset_root: str | os.PathLike[str]) -> ExecutedTrajectories:
        """Open ``DATASET/executed``; checks the format and every array's size against the index."""
        folder = Path(dataset_root) / EXECUTED_DIR
        index_path = folder / _INDEX_FILE
        if not index_path.is_file():
            raise FilterError(f"{index_path}: missing (not a dataset written by `omg data filter`)")
        try:
            index = json.loads(index_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise FilterError(f"{index_path}: unreadable ({exc})") from exc
        if not isinstance(index, dict) or index.get("format") != EXECUTED_FORMAT:
            raise FilterError(f"{index_path}: field 'format' is not {EXECUTED_FORMAT!r}")
        if index.get("format_version") != EXECUTED_VERSION:
            raise FilterError(
                f"{index_path}: format_version {index.get('format_version')!r}, expected {EXECUTED_VERSION}"
            )
        for name, record in index.get("files", {}).items():
            path = folder / name
            if not path.is_file() or path.stat().st_size != record["size"]:
                raise FilterError(f"{path}: missing or not {record['size']} bytes as {index_path} says")
        return cls(folder, index)

    @property
    def clip_ids(self) -> list[str]:
        return list(self.entries)

    def _rows(self, clip: str) -> slice:
        entry = self.entries.get(clip)
        if entry is None:
            raise FilterError(f"{self.folder}: no executed trajectory for clip {clip!r}")
        return slice(entry["row"], entry["row"] + entry["frames"])

    def qpos(self, clip: str) -> np.ndarray:
        """(T, 36) float32 executed qpos of ``clip`` (read-only view)."""
        return self._qpos[self._rows(clip)]

    def assist_wrench(self, clip: str) -> np.ndarray:
        """(T, 6) float32 root-assist force and torque of ``clip``; zeros when the filter ran without assist."""
        rows = self._rows(clip)
        if self._wrench is None:
            return np.zeros((rows.stop - rows.start, 6), dtype=np.float32)
        return self._wrench[rows]
