"""``omg eval``: sample validation windows, generate (or load) motions, and compute the paper's table.

One run evaluates one task: a task a plugin registered through the
``omg_register_eval_tasks`` hook (:mod:`omg_core.eval.tasks`; the built-in
modalities register the paper's app/exp_details "Evaluation Protocols" tasks
the same way), or, with ``task="rollout"``, long-horizon stability
(:mod:`omg_core.eval.rollout`):

1. **Samples.** ``num_samples`` windows (history + future, 10 + 60 frames at
   30 FPS) of the dataset's ``split`` that carry the task's condition
   (:meth:`EvalTask.eligible <omg_core.eval.tasks.EvalTask.eligible>`), drawn
   without replacement from a permutation seeded by ``seed`` (default: the
   task's ``num_samples``, the paper's counts for the built-ins). Their identity —
   clip, start frame, caption — is the *manifest*, saved with the results.
2. **Motions.** The model continues each window's 10-frame history for the
   window's future length with :meth:`omg_core.runtime.OMG.generate`, seeded
   ``seed + i`` for sample i, conditioned on what the task takes from the window
   (:meth:`EvalTask.inputs <omg_core.eval.tasks.EvalTask.inputs>`: by default the
   modality's stored signals). The rollout task continues it for
   ``rollout_seconds`` (30 s) with the pipeline's replanning (a new 2 s plan
   every ``execute_seconds``), conditioned on what the registered tasks of the
   model's modalities offer for a rollout (e.g. the window's caption). Or, with
   ``motions_dir``, the motions are read
   from a folder of ``MOTION.npz`` files named by a manifest (a baseline's
   output), and evaluated by exactly the same code. With ``baseline`` (default
   ``repeat-last``: the window's last history frame held for the whole
   future), a baseline's motions are made from each window's history and
   evaluated by the same code as the model's: the "baseline" row.
3. **Execution.** Each generated motion is executed by the tracker in MuJoCo
   (:class:`omg_core.sim.Executor`, PD by default) — the paper's
   tracker-executed metrics compare the executed motion with the generated
   target; Fall and J-Limit are measured on the executed motion.
4. **Metrics.** The task's columns (see
   :data:`omg_core.eval.report.TASK_COLUMNS`): its own metrics
   (:meth:`EvalTask.metrics <omg_core.eval.tasks.EvalTask.metrics>`) and the shared ones, and the same columns for the
   ground-truth windows where they are defined (the "real" reference row).
   Every task also compares the motions with the window's real future over
   the whole horizon (``mpjpe_mm``, ``g_mpjpe_mm``, ``ee_error_mm``,
   ``e_vel_mm``, ``e_acc_mm`` on FK bodies: "GT MPJPE" / "GT g-MPJPE" in most
   tables) and reports ``jerk_ratio`` (jerk / the real
   windows' jerk). With ``samples_per_window`` K > 1 the model draws K motions
   per window (draw k of sample i seeded ``seed + i + k·N``) and the table adds
   best-of-K, mean-of-K and pooled MPJPE and the draws' spread (APD,
   :func:`omg_core.eval.metrics.multi_draw_metrics`), for the baseline too; the
   other columns, the quality bar and the written motions are the first draw's.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from omg_core._version import __version__
from omg_core.diffusion.samplers import parse_sampler
from omg_core.errors import ConfigError, MotionFormatError
from omg_core.eval import metrics as shared
from omg_core.eval.rollout import UprightCriteria, rollout_metrics
from omg_core.eval.tasks import ROLLOUT_TASK, TaskContext, get_eval_task
from omg_core.plugins import list_eval_tasks

__all__ = [
    "BASELINES",
    "MANIFEST_NAME",
    "ROLLOUT_NUM_SAMPLES",
    "EvalConfig",
    "EvalResult",
    "EvalSample",
    "load_motions_dir",
    "read_motions_manifest",
    "repeat_last_baseline",
    "run_eval",
    "select_samples",
    "write_json_atomic",
    "write_manifest_only",
]

ROLLOUT_NUM_SAMPLES = 16  # rollout: ours, 30 s each; window tasks: their EvalTask.num_samples (the paper's)
MANIFEST_NAME = "manifest.json"
RESULTS_NAME = "results.json"
MOTIONS_DIR = "motions"

Baseline = Literal["none", "repeat-last"]
BASELINES: tuple[str, ...] = ("none", "repeat-last")


def repeat_last_baseline(history_qpos: np.ndarray, frames: int) -> np.ndarray:
    """The ``repeat-last`` baseline ``(N, frames, 36)``: each window's last history frame ``(N, L, 36)`` held."""
    history_qpos = np.asarray(history_qpos, dtype=np.float64)
    if history_qpos.ndim != 3 or history_qpos.shape[-1] != 36 or history_qpos.shape[1] < 1:
        raise MotionFormatError(f"repeat-last baseline: expected histories (N, L, 36), got {history_qpos.shape}")
    return np.repeat(history_qpos[:, -1:], int(frames), axis=1)


class EvalConfig(BaseModel):
    """What one ``omg eval`` run does."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    task: str = Field(description="a registered eval task (omg_core.eval.tasks) or 'rollout'")
    num_samples: int | None = Field(None, ge=2, description="windows to evaluate (None: the paper's count)")
    seed: int = Field(0, description="seeds the window sample and, as seed + i, the generation of sample i")
    split: Literal["val", "train", "all"] = "val"
    steps: int | None = Field(None, ge=1, le=1000, description="Denoising steps per generation (None: the sampler's)")
    sampler: str | None = Field(
        None, description="Sampler, NAME[-STEPS][:SPACING][@LOW-HIGH] (e.g. ddim-10:official; None: the model's default)"
    )
    samples_per_window: int = Field(
        1, ge=1, le=64, description="window tasks: draws per window; K > 1 adds the best-of-K, mean-of-K and APD "
        "columns (every other column stays on the first draw)"
    )
    guidance: float | dict[str, float] | str | None = Field(
        None, description="None: the model's per-modality defaults; a scale, {modality: scale} or \"text=3,audio=1.5\""
    )
    clip_x0: bool | None = Field(
        None, description="clamp each step's x0 to the training data's range (None: the model's default)"
    )
    simulate: bool = Field(True, description="execute motions with the tracker (tracker-executed columns)")
    tracker: str = "wbc"
    root_assist: float | None = Field(None, gt=0.0, le=1.0, description="executor root assist (aid, not physics)")
    r_precision_batch: int = Field(32, ge=2)
    diversity_pairs: int = Field(300, ge=1)
    music_beats: Literal["beats", "onsets"] = "beats"
    fid_std_floor: float | None = Field(
        None,
        gt=0.0,
        description="audio task: None for the literature's FID_k / FID_g (Bailando, EDGE: std + 1e-10); a number "
        "floors each feature's std at that fraction of the median std (0.3 was our former default)",
    )
    pairing: Literal["matched", "shuffled"] = Field(
        "matched",
        description="matched: each window is generated from its own condition; shuffled: from another window's "
        "(a seeded derangement), scored against its own: the control for whether the model follows the condition",
    )
    baseline: Baseline = Field(
        "repeat-last", description="baseline row evaluated next to the model: repeat-last (the last history frame "
        "held) or none"
    )
    rollout_seconds: float = Field(30.0, gt=0.0, description="rollout task: seconds of motion per window")
    execute_seconds: float = Field(
        0.5, gt=0.0, description="rollout task: seconds kept of each 2 s plan before replanning"
    )
    upright: UprightCriteria = Field(default_factory=UprightCriteria, description="rollout task: upright thresholds")
    closed_loop: bool = Field(
        False,
        description="rollout task: the tracker executes every plan in one continuous simulation and the stream "
        "replans from the executed state (the upright columns are then the physics'; real clips are executed "
        "by the same tracker)",
    )

    @field_validator("task")
    @classmethod
    def _check_task(cls, value: str) -> str:
        if value != ROLLOUT_TASK:
            get_eval_task(value)  # unknown names: ConfigError listing the registered tasks
        return value

    @field_validator("sampler")
    @classmethod
    def _check_sampler(cls, value: str | None) -> str | None:
        if value is not None:
            try:
                parse_sampler(value)
            except ConfigError as exc:
                raise ValueError(str(exc)) from None
        return value

    @property
    def samples_wanted(self) -> int:
        if self.num_samples is not None:
            return self.num_samples
        return ROLLOUT_NUM_SAMPLES if self.task == ROLLOUT_TASK else get_eval_task(self.task).num_samples

    def frames(self, fps: float, horizon: int) -> int:
        """Frames per evaluated motion: the window's future, or the rollout's length."""
        return max(1, round(self.rollout_seconds * fps)) if self.task == "rollout" else horizon


@dataclass
class EvalSample:
    """One evaluated window: where it is in the dataset and what it was conditioned on."""

    index: int  # position in the evaluation (seed of its generation is seed + index)
    window: int  # window index in the split
    clip: str
    start: int  # clip frame of the first history frame
    source: str
    text: str = ""
    file: str | None = None  # the motion file, relative to the manifest's folder

    def to_dict(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "window": self.window,
            "clip": self.clip,
            "start": self.start,
            "source": self.source,
            "text": self.text,
            "file": self.file,
        }


@dataclass
class EvalResult:
    """Everything one evaluation produced (JSON-ready through :meth:`to_dict`)."""

    task: str
    config: EvalConfig
    metrics: dict[str, float | None]
    reference: dict[str, float | None]
    samples: list[EvalSample]
    details: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    baseline: dict[str, float | None] | None = None  # the baseline row (config.baseline), None for "none"
    model: str | None = None
    data: str | None = None
    motions_dir: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "omg_version": __version__,
            "model": self.model,
            "data": self.data,
            "motions_dir": self.motions_dir,
            "config": self.config.model_dump(mode="json"),
            "num_samples": len(self.samples),
            "metrics": self.metrics,
            "baseline": None if self.baseline is None else {"name": self.config.baseline, "metrics": self.baseline},
            "reference": self.reference,
            "details": self.details,
            "timings": self.timings,
        }

    def manifest(self) -> dict[str, Any]:
        return manifest_payload(self.task, self.config, self.data, self.samples)


def manifest_payload(task: str, config: EvalConfig, data: str | None, samples: Sequence[EvalSample]) -> dict[str, Any]:
    return {
        "format": "omg-eval-manifest",
        "format_version": 1,
        "omg_version": __version__,
        "task": task,
        "data": data,
        "split": config.split,
        "seed": config.seed,
        "samples": [sample.to_dict() for sample in samples],
    }


def _clean(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


# ----------------------------------------------------------------------------- samples


def _eligible(task: str, batch: Mapping[str, Any]) -> np.ndarray:
    """(B,) bool: windows that carry the task's condition (the task's :meth:`~omg_core.eval.tasks.EvalTask.eligible`)."""
    if task == ROLLOUT_TASK:
        return np.ones(len(batch["clip"]), dtype=bool)
    return np.asarray(get_eval_task(task).eligible(batch), dtype=bool)


def select_samples(dataset: Any, task: str, count: int, seed: int, chunk: int = 256) -> list[EvalSample]:
    """``count`` eligible windows, the first ones of a permutation of the split seeded by ``seed``."""
    total = len(dataset)
    if total == 0:
        raise ConfigError(f"the {dataset.split} split of {dataset.store.root} has no window; choose another --split")
    order = np.random.default_rng(seed).permutation(total)
    chosen: list[EvalSample] = []
    for begin in range(0, total, chunk):
        indices = order[begin : begin + chunk]
        batch = dataset.get_batch(indices)
        keep = np.flatnonzero(_eligible(task, batch))
        for position in keep:
            chosen.append(
                EvalSample(
                    index=len(chosen),
                    window=int(indices[position]),
                    clip=batch["clip"][position],
                    start=int(batch["start"][position]),
                    source=batch["source"][position],
                    text=batch["text"][position],
                )
            )
            if len(chosen) == count:
                return chosen
    if len(chosen) < 2:
        raise ConfigError(
            f"task {task!r}: the {dataset.split} split of {dataset.store.root} has {len(chosen)} window(s) with the "
            f"task's condition ({_condition_name(task)}); at least 2 are needed"
        )
    return chosen


def _condition_name(task: str) -> str:
    return "any window" if task == ROLLOUT_TASK else get_eval_task(task).condition


def _window_lookup(dataset: Any) -> dict[tuple[str, int], int]:
    """(clip id, start frame) -> window index, for every window of the split."""
    clips, starts, _ = dataset.locate(np.arange(len(dataset)))
    ids = dataset.store.clip_ids
    return {(ids[int(c)], int(s)): i for i, (c, s) in enumerate(zip(clips.tolist(), starts.tolist()))}


# ----------------------------------------------------------------------------- motion folders


class _MotionSample(BaseModel):
    model_config = ConfigDict(extra="allow", strict=True)

    clip: str = Field(min_length=1)
    # the window's first history frame before clamping: negative for windows at a clip's start (history = frame 0)
    start: int = Field(ge=-10_000)
    file: str = Field(min_length=1)


class _MotionsManifest(BaseModel):
    """``manifest.json`` of a motions folder (``omg-eval-manifest`` v1), as ``omg eval --out`` writes it."""

    model_config = ConfigDict(extra="forbid", strict=True)

    format: Literal["omg-eval-manifest"]
    format_version: Literal[1]
    omg_version: str | None = None
    task: str | None = None
    data: str | None = None
    split: str | None = None
    seed: int | None = Field(None, ge=0)
    samples: list[_MotionSample] = Field(min_length=1)


def read_motions_manifest(directory: str | os.PathLike) -> dict[str, Any]:
    """The ``manifest.json`` of a motions folder, validated strictly; every ``file`` must lie in the folder."""
    from omg_core.data.manifest import validation_message
    from omg_core.errors import OMGError, UntrustedFileError
    from omg_core.limits import path_confined, read_json

    root = Path(directory)
    manifest_path = root / MANIFEST_NAME
    if not manifest_path.is_file():
        raise ConfigError(
            f"{root}: no {MANIFEST_NAME}; a motions folder lists its MOTION.npz files and the windows they answer "
            f"(clip, start) in a manifest, as `omg eval --out DIR` writes it (see docs/evaluation.md)"
        )
    try:
        manifest = read_json(manifest_path, "an omg-eval-manifest")
    except OMGError as exc:
        raise ConfigError(f"unreadable manifest: {exc}") from None
    if isinstance(manifest, dict) and "format" not in manifest:
        raise ConfigError(
            f"{manifest_path}: no field 'format'; a motions manifest starts with \"format\": \"omg-eval-manifest\", "
            '"format_version": 1 (write one with `omg eval --manifest-only --out DIR`)'
        )
    try:
        _MotionsManifest.model_validate_json(json.dumps(manifest))
    except ValidationError as exc:
        raise ConfigError(f"{manifest_path}: invalid motions manifest: {validation_message(exc)}") from None
    for position, sample in enumerate(manifest["samples"]):
        try:
            path_confined(sample["file"], root, f"samples[{position}].file")
        except UntrustedFileError as exc:
            raise ConfigError(f"{manifest_path}: {exc}") from None
    return manifest


def load_motions_dir(
    directory: str | os.PathLike, fps: float, frames: int, *, allow_short: bool = False
) -> tuple[dict[str, Any], np.ndarray]:
    """A folder's manifest and its motions ``(N, frames, 36)`` (each file's first ``frames`` frames at ``fps``).

    allow_short: a shorter file is a rollout that stopped (went non-finite): NaN after its last frame.
    """
    from omg_core.motion.io import load_motion

    root = Path(directory)
    manifest = read_motions_manifest(root)
    motions = np.full((len(manifest["samples"]), frames, 36), np.nan, dtype=np.float64)
    for position, sample in enumerate(manifest["samples"]):
        path = root / sample["file"]
        motion = load_motion(path, fps=fps)
        if motion.num_frames < frames and not allow_short:
            raise MotionFormatError(
                f"{path}: {motion.num_frames} frames at {fps:g} FPS, the evaluation needs {frames} "
                f"(the window's future)"
            )
        motions[position, : min(frames, motion.num_frames)] = motion.qpos[:frames]
    return manifest, motions


def _write_motions(root: Path, qpos: np.ndarray, fps: float, samples: Sequence[EvalSample], meta: dict) -> None:
    from omg_core.motion.io import Motion, save_motion

    (root / MOTIONS_DIR).mkdir(parents=True, exist_ok=True)
    for sample, motion in zip(samples, qpos):
        bad = np.flatnonzero(~np.isfinite(motion).all(axis=-1))
        motion = motion[: int(bad[0])] if bad.size else motion  # a diverged rollout: the frames before it
        sample.file = f"{MOTIONS_DIR}/sample_{sample.index:05d}.npz"
        save_motion(
            root / sample.file,
            Motion(qpos=motion.astype(np.float32), fps=fps, meta={**meta, "eval_sample": sample.to_dict()}),
        )


def write_json_atomic(path: Path, payload: Any) -> None:
    from omg_core.fileio import write_json_atomic as write

    write(path, payload, indent=2)


# ----------------------------------------------------------------------------- inputs


def _rollout_inputs(pipe: Any, sample: EvalSample, context: TaskContext) -> dict[str, Any]:
    """A rollout follows what the window carries for every task of a modality the model has (e.g. its caption)."""
    inputs: dict[str, Any] = {}
    for task in list_eval_tasks().values():
        if task.modality in pipe.modalities:
            inputs.update(task.rollout_inputs(sample, context))
    return inputs


# ----------------------------------------------------------------------------- execution


@dataclass
class _Executed:
    executed: np.ndarray  # (N, T, 36), NaN after a divergence
    tracked: np.ndarray  # (N, T, 36): the references after the executor's ground shift
    fallen: np.ndarray  # (N,) bool
    wall_s: float


def _execute(qpos: np.ndarray, fps: float, g1: Any, config: EvalConfig) -> _Executed:
    from omg_core.sim.executor import Executor

    executor = Executor(g1)
    executed = np.empty_like(qpos)
    tracked = np.empty_like(qpos)
    fallen = np.zeros(qpos.shape[0], dtype=bool)
    begin = time.perf_counter()
    for index, reference in enumerate(qpos):
        result = executor.run(reference, fps, config.tracker, root_assist=config.root_assist)
        executed[index] = result.qpos
        tracked[index] = result.reference_qpos
        fallen[index] = shared.sequence_fallen(result.qpos, result.config.criteria)
    return _Executed(executed, tracked, fallen, time.perf_counter() - begin)


def _bodies(g1: Any, qpos: np.ndarray) -> np.ndarray:
    """(N, T, 30, 3) FK of (N, T, 36); non-finite frames stay NaN."""
    out = np.full(qpos.shape[:-1] + (30, 3), np.nan)
    finite = np.isfinite(qpos).all(axis=-1)
    if finite.any():
        out[finite] = g1.fk(qpos[finite])
    return out


def _soles(g1: Any, qpos: np.ndarray) -> np.ndarray:
    """(N, T, 2, 4, 3) sole corners of (N, T, 36)."""
    return g1.sole_points(torch.as_tensor(qpos, dtype=torch.float64)).numpy()


def _physical(g1: Any, qpos: np.ndarray, fps: float) -> dict[str, float | None]:
    bodies = _bodies(g1, qpos)
    return {
        "c_slide": _clean(shared.contact_sliding(_soles(g1, qpos), fps)),
        "jerk": _clean(shared.jerk(bodies, fps)),
    }


def _tracking(g1: Any, run: _Executed, fps: float) -> dict[str, float | None]:
    executed, target = _bodies(g1, run.executed), _bodies(g1, run.tracked)
    return {
        "track_mpjpe_mm": _clean(shared.mpjpe(executed, target)),
        "track_g_mpjpe_mm": _clean(shared.g_mpjpe(executed, target)),
        "track_e_vel_mm": _clean(shared.e_vel(executed, target)),
        "track_e_acc_mm": _clean(shared.e_acc(executed, target)),
        "fall_rate": float(run.fallen.mean()),
        "j_limit_rate": shared.joint_limit_rate(run.executed, g1.joint_limits),  # NaN frames never violate
    }


def _reconstruction(g1: Any, generated: np.ndarray, truth: np.ndarray) -> dict[str, float | None]:
    pred, ref = _bodies(g1, generated), _bodies(g1, truth)
    return {
        "mpjpe_mm": _clean(shared.mpjpe(pred, ref)),
        "g_mpjpe_mm": _clean(shared.g_mpjpe(pred, ref)),
        "ee_error_mm": _clean(shared.ee_error(pred, ref)),
        "e_vel_mm": _clean(shared.e_vel(pred, ref)),
        "e_acc_mm": _clean(shared.e_acc(pred, ref)),
    }


def _ratio(value: float | None, reference: float | None) -> float | None:
    if value is None or reference is None or not reference > 0:
        return None
    return _clean(value / reference)


@dataclass
class _RowContext:
    """What every row (model, baseline, real) of one evaluation is computed against."""

    g1: Any
    config: EvalConfig
    fps: float
    truth: np.ndarray  # (N, H, 36) the windows' real futures
    samples: Sequence[EvalSample]
    report: Callable[[str, int, int], None]
    simulate_s: float = 0.0

    def context(self, dataset: Any, options: Mapping[str, Any]) -> TaskContext:
        return TaskContext(
            dataset=dataset, samples=self.samples, truth=self.truth, g1=self.g1, fps=self.fps, config=self.config,
            options=options,
        )

    def execute(self, qpos: np.ndarray, stage: str) -> _Executed:
        self.report(stage, 0, len(qpos))
        run = _execute(qpos, self.fps, self.g1, self.config)
        self.simulate_s += run.wall_s
        self.report(stage, len(qpos), len(qpos))
        return run


def _window_rows(
    rows: _RowContext,
    generated: np.ndarray,
    baseline: np.ndarray | None,
    dataset: Any,
    options: Mapping[str, Any],
    draws: np.ndarray | None = None,
) -> tuple[dict[str, float | None], dict[str, float | None] | None, dict[str, float | None], dict[str, Any]]:
    """The model's, the baseline's and the real windows' columns of a window task (shared ones + the task's own).

    draws: the model's K > 1 draws per window ``(N, K, H, 36)`` (the first is ``generated``), or None.
    """
    g1, config, fps, truth = rows.g1, rows.config, rows.fps, rows.truth
    details: dict[str, Any] = {}
    reference: dict[str, float | None] = {**_physical(g1, truth, fps)}
    reference["target_j_limit_rate"] = shared.joint_limit_rate(truth, g1.joint_limits)
    reference["jerk_ratio"] = _ratio(reference["jerk"], reference["jerk"])  # 1: the scale's anchor
    if config.simulate:
        run_truth = rows.execute(truth, "simulate real")
        reference.update(_tracking(g1, run_truth, fps))
        details["real_fallen"] = run_truth.fallen.tolist()

    task = get_eval_task(config.task)
    context = rows.context(dataset, options)
    state = task.prepare(context)
    reference.update(task.reference_metrics(context, state))

    truth_bodies = _bodies(g1, truth) if draws is not None else None

    def row(motions: np.ndarray, name: str, motion_draws: np.ndarray | None = None) -> dict[str, float | None]:
        values: dict[str, float | None] = {**_physical(g1, motions, fps)}
        values["target_j_limit_rate"] = shared.joint_limit_rate(motions, g1.joint_limits)
        values["jerk_ratio"] = _ratio(values["jerk"], reference["jerk"])
        if config.simulate:
            run = rows.execute(motions, f"simulate {name}")
            values.update(_tracking(g1, run, fps))
            details["fallen" if name == "model" else f"{name}_fallen"] = run.fallen.tolist()  # manifest order
        values.update(_reconstruction(g1, motions, truth))  # vs the real future, over the whole horizon
        if motion_draws is not None:
            bodies = _bodies(g1, motion_draws.reshape((-1,) + motion_draws.shape[2:]))  # (N*K, H, 30, 3)
            bodies = bodies.reshape(motion_draws.shape[:2] + bodies.shape[1:])  # (N, K, H, 30, 3)
            values.update({k: _clean(v) for k, v in shared.multi_draw_metrics(bodies, truth_bodies).items()})
        own = task.metrics(motions, context, state)
        values.update({key: None if value is None else _clean(value) for key, value in own.values.items()})
        reference.update({key: None if value is None else _clean(value) for key, value in own.reference.items()})
        details.update(own.details)
        return values

    metrics = row(generated, "model", draws)
    if baseline is None:
        baseline_metrics = None
    else:  # a deterministic baseline's K draws are K copies: best-of-K = mean-of-K = its MPJPE, APD 0
        copies = None if draws is None else np.repeat(baseline[:, None], draws.shape[1], axis=1)
        baseline_metrics = row(baseline, "baseline", copies)
    if draws is not None:
        details["samples_per_window"] = int(draws.shape[1])
    return metrics, baseline_metrics, reference, details


def _real_continuations(dataset: Any, samples: Sequence[EvalSample], frames: int) -> list[np.ndarray]:
    """Each window's real motion after its history, up to ``frames`` frames or the end of its segment."""
    store = dataset.store
    _, _, segments = dataset.locate([sample.window for sample in samples])
    real = []
    for sample, segment in zip(samples, segments.tolist()):
        first = sample.start + store.history
        end = min(int(store.segments[segment, 2]), first + frames)
        real.append(np.asarray(store.clip_array("qpos", sample.clip)[first:end], dtype=np.float64))
    return real


def _rollout_rows(
    rows: _RowContext,
    generated: np.ndarray,
    baseline: np.ndarray | None,
    real: list[np.ndarray],
) -> tuple[dict[str, float | None], dict[str, float | None] | None, dict[str, float | None], dict[str, Any]]:
    """The rollout task's columns (:mod:`omg_core.eval.rollout`) for the model, the baseline and the real clips."""
    g1, config, fps = rows.g1, rows.config, rows.fps
    frames = generated.shape[1]
    if config.closed_loop:
        # The rollouts were executed in physics: compare with real clips executed by the same tracker.
        real = _executed_sequences(real, rows, "execute real")
    reference, real_details = rollout_metrics(real, g1, fps, config.upright)
    reference["jerk_ratio"] = _ratio(reference["jerk"], reference["jerk"])
    details: dict[str, Any] = {
        "rollout": {
            "seconds": frames / fps,
            "execute_seconds": config.execute_seconds,
            "upright_criteria": config.upright.model_dump(),
            "real_frames": real_details["frames"],
        }
    }

    def row(motions: np.ndarray, name: str, expected: int | None, extra: dict[str, Any]) -> dict[str, float | None]:
        sequences = [np.asarray(q, dtype=np.float64) for q in motions]
        values, per_sequence = rollout_metrics(sequences, g1, fps, config.upright, expected_frames=expected)
        values["jerk_ratio"] = _ratio(values["jerk"], reference["jerk"])
        if config.closed_loop and name == "model":
            # Already executed: the fall rule on what the tracker did.
            fallen = [bool(q.shape[0] < 2 or shared.sequence_fallen(q)) for q in sequences]
            values["fall_rate"] = float(np.mean(fallen))
            per_sequence["fallen"] = fallen
        elif config.simulate:
            fallen = _fallen_sequences(sequences, rows, f"simulate {name}")
            values["fall_rate"] = float(np.mean(fallen))
            per_sequence["fallen"] = fallen
        extra[name] = per_sequence
        return values

    per: dict[str, Any] = {}
    metrics = row(generated, "model", frames, per)
    baseline_metrics = None if baseline is None else row(baseline, "baseline", frames, per)
    if config.closed_loop:
        real_fallen = [bool(q.shape[0] < 2 or shared.sequence_fallen(q)) for q in real]
        reference["fall_rate"] = float(np.mean(real_fallen))
        real_details["fallen"] = real_fallen
    elif config.simulate:
        real_fallen = _fallen_sequences(real, rows, "simulate real")
        reference["fall_rate"] = float(np.mean(real_fallen))
        real_details["fallen"] = real_fallen
    per["real"] = real_details
    details["rollout"]["per_sample"] = per
    return metrics, baseline_metrics, reference, details


def _executed_sequences(sequences: Sequence[np.ndarray], rows: _RowContext, stage: str) -> list[np.ndarray]:
    """Each sequence as the tracker executes it (one continuous simulation from its first frame)."""
    from omg_core.sim.executor import Executor

    executor = Executor(rows.g1)
    out = []
    rows.report(stage, 0, len(sequences))
    begin = time.perf_counter()
    for position, qpos in enumerate(sequences):
        if qpos.shape[0] < 2 or not np.isfinite(qpos).all():
            out.append(np.asarray(qpos, dtype=np.float64))
        else:
            result = executor.run(qpos, rows.fps, rows.config.tracker, root_assist=rows.config.root_assist)
            out.append(result.qpos.astype(np.float64))
        rows.report(stage, position + 1, len(sequences))
    rows.simulate_s += time.perf_counter() - begin
    return out


def _fallen_sequences(sequences: Sequence[np.ndarray], rows: _RowContext, stage: str) -> list[bool]:
    """Executes each sequence with the tracker; a non-finite one counts as fallen without running."""
    from omg_core.sim.executor import Executor

    executor = Executor(rows.g1)
    fallen = []
    rows.report(stage, 0, len(sequences))
    begin = time.perf_counter()
    for position, qpos in enumerate(sequences):
        if qpos.shape[0] < 2 or not np.isfinite(qpos).all():
            fallen.append(True)
        else:
            result = executor.run(qpos, rows.fps, rows.config.tracker, root_assist=rows.config.root_assist)
            fallen.append(bool(shared.sequence_fallen(result.qpos, result.config.criteria)))
        rows.report(stage, position + 1, len(sequences))
    rows.simulate_s += time.perf_counter() - begin
    return fallen


def _quality_bar(
    task: str, metrics: dict[str, float | None], baseline: dict[str, float | None] | None
) -> dict[str, Any]:
    """The shipped model's quality bar (docs/evaluation.md): beats repeat-last on GT MPJPE, jerk within 2x, stable."""
    if task == "rollout":
        return {
            "all_finite": metrics.get("finite_rate") == 1.0,
            "all_upright": metrics.get("upright_rate") == 1.0,
            "jerk_ratio": metrics.get("jerk_ratio"),
            "jerk_within_2x": _within(metrics.get("jerk_ratio"), 2.0),
        }
    model_mpjpe = metrics.get("mpjpe_mm")
    baseline_mpjpe = None if baseline is None else baseline.get("mpjpe_mm")
    beats = None if model_mpjpe is None or baseline_mpjpe is None else bool(model_mpjpe < baseline_mpjpe)
    return {
        "gt_mpjpe_mm": model_mpjpe,
        "baseline_gt_mpjpe_mm": baseline_mpjpe,
        "beats_baseline_gt_mpjpe": beats,
        "jerk_ratio": metrics.get("jerk_ratio"),
        "jerk_within_2x": _within(metrics.get("jerk_ratio"), 2.0),
    }


def _within(ratio: float | None, factor: float) -> bool | None:
    if ratio is None:
        return None
    return bool(1.0 / factor <= ratio <= factor)


# ----------------------------------------------------------------------------- the run


def run_eval(
    config: EvalConfig,
    data: str | os.PathLike,
    *,
    model: str | os.PathLike | Any | None = None,
    motions_dir: str | os.PathLike | None = None,
    evaluator: str | os.PathLike | Any | None = None,
    out_dir: str | os.PathLike | None = None,
    robot: Any = None,
    device: str = "cpu",
    progress: Callable[[str, int, int], None] | None = None,
) -> EvalResult:
    """Evaluate ``model`` (a run directory / hub id or an :class:`~omg_core.runtime.OMG`) or ``motions_dir`` on ``data``.

    evaluator: the text-motion evaluator (directory or instance); required for the text task.
    out_dir: where ``results.json``, ``manifest.json``, ``motions/`` and the plot go (None: nothing is written).
    progress: called as ``progress(stage, done, total)``.
    """
    from omg_core.data import WindowDataset
    from omg_core.motion.g1 import G1

    if (model is None) == (motions_dir is None):
        raise ConfigError("omg eval: give exactly one of a model (--model RUN) or a motions folder (--motions DIR)")
    if config.samples_per_window > 1 and (config.task == "rollout" or motions_dir is not None):
        what = "the rollout task (use --num-samples for more rollouts)" if config.task == "rollout" else "--motions"
        raise ConfigError(f"omg eval: --samples-per-window {config.samples_per_window} does not apply to {what}")
    report = progress or (lambda stage, done, total: None)
    timings: dict[str, float] = {}
    begin = time.perf_counter()
    g1 = robot if robot is not None else G1.load()
    if motions_dir is not None:
        # A folder answers the windows of its manifest: their split, and the seed of the metrics' own draws
        # (diversity pairs, retrieval batches), so it evaluates to the numbers of the run that wrote it.
        recorded = read_motions_manifest(motions_dir)
        updates = {key: recorded[key] for key in ("split", "seed") if key in recorded and recorded[key] is not None}
        config = EvalConfig.model_validate({**config.model_dump(), **updates})
    dataset = WindowDataset(data, split=config.split, normalize=False)
    store = dataset.store
    fps, history, horizon = store.fps, store.history, store.future
    frames = config.frames(fps, horizon)

    options: dict[str, Any] = {"evaluator": evaluator, "device": device}  # what tasks may use (e.g. text's)

    # 1. samples and their ground truth
    if motions_dir is not None:
        manifest, generated = load_motions_dir(motions_dir, fps, frames, allow_short=config.task == "rollout")
        lookup = _window_lookup(dataset)
        samples = []
        for position, entry in enumerate(manifest["samples"]):
            key = (str(entry["clip"]), int(entry["start"]))
            if key not in lookup:
                raise ConfigError(
                    f"{Path(motions_dir) / MANIFEST_NAME}: samples[{position}] names window {key[0]} @ {key[1]}, "
                    f"which is not a window of the {config.split} split of {store.root}"
                )
            samples.append(
                EvalSample(
                    index=position,
                    window=lookup[key],
                    clip=key[0],
                    start=key[1],
                    source=str(entry.get("source", "")),
                    text=str(entry.get("text", "")),
                    file=str(entry["file"]),
                )
            )
        windows = dataset.get_batch([s.window for s in samples])
        if config.task != ROLLOUT_TASK:
            get_eval_task(config.task).check_samples(samples, where=str(Path(motions_dir) / MANIFEST_NAME))
    else:
        samples = select_samples(dataset, config.task, config.samples_wanted, config.seed)
        windows = dataset.get_batch([s.window for s in samples])
        for sample, text in zip(samples, windows["text"]):
            sample.text = text
    truth_all = windows["qpos"].numpy().astype(np.float64)  # (N, L + H, 36)
    truth = truth_all[:, history:]  # (N, H, 36) ground-truth futures
    timings["setup_s"] = time.perf_counter() - begin  # dataset, evaluator, samples

    # 2. motions: the model's (or the folder's) and the baseline's
    draws = None
    if motions_dir is None:
        every_draw = _generate(
            model, config, dataset, samples, truth_all, g1, device, report, timings, frames, options
        )
        generated = every_draw[0]  # (N, frames, 36) the first draw: the main columns and the written motions
        draws = np.swapaxes(every_draw, 0, 1) if config.samples_per_window > 1 else None  # (N, K, frames, 36)
    if out_dir is not None and motions_dir is None:
        _write_motions(
            Path(out_dir), generated, fps, samples, {"omg_eval": {"task": config.task, "model": str(_describe(model))}}
        )
    baseline = None if config.baseline == "none" else repeat_last_baseline(truth_all[:, :history], frames)

    # 3. execution and 4. metrics, by one code path for every set of motions
    start_metrics = time.perf_counter()
    rows = _RowContext(g1=g1, config=config, fps=fps, truth=truth, samples=samples, report=report)
    if config.task == "rollout":
        real = _real_continuations(dataset, samples, frames)
        metrics, baseline_metrics, reference, details = _rollout_rows(rows, generated, baseline, real)
    else:
        metrics, baseline_metrics, reference, details = _window_rows(rows, generated, baseline, dataset, options, draws)
    details = {"num_samples": len(samples), "fps": fps, "horizon": horizon, "frames": frames, **details}
    if config.pairing == "shuffled" and motions_dir is None:
        pairing = shuffled_pairing(len(samples), config.seed)
        details["pairing"] = {
            "mode": "shuffled",
            "conditions_from": [samples[int(i)].index for i in pairing],  # sample i was generated from this one's
        }
    details["quality_bar"] = _quality_bar(config.task, metrics, baseline_metrics)
    timings["simulate_s"] = rows.simulate_s
    timings["metrics_s"] = time.perf_counter() - start_metrics - rows.simulate_s
    timings["total_s"] = time.perf_counter() - begin

    result = EvalResult(
        task=config.task,
        config=config,
        metrics=metrics,
        reference=reference,
        samples=samples,
        details=details,
        timings=timings,
        baseline=baseline_metrics,
        model=None if model is None else str(_describe(model)),
        data=str(data),
        motions_dir=None if motions_dir is None else str(motions_dir),
    )
    if out_dir is not None:
        from omg_core.eval.report import write_outputs

        write_outputs(result, Path(out_dir))
    return result


def write_manifest_only(config: EvalConfig, data: str | os.PathLike, out_dir: str | os.PathLike) -> list[EvalSample]:
    """Select the samples of ``config`` and write only ``manifest.json`` (for a baseline to answer)."""
    from omg_core.data import WindowDataset

    dataset = WindowDataset(data, split=config.split, normalize=False)
    samples = select_samples(dataset, config.task, config.samples_wanted, config.seed)
    write_json_atomic(Path(out_dir) / MANIFEST_NAME, manifest_payload(config.task, config, str(data), samples))
    return samples


def _describe(model: Any) -> str:
    return str(getattr(model, "source", None) or model)


def _load_evaluator(evaluator: Any, device: str) -> Any:
    from omg_core.eval.evaluator import TextMotionEvaluator

    if isinstance(evaluator, TextMotionEvaluator):
        return evaluator
    return TextMotionEvaluator.from_pretrained(evaluator, device=device)


def _generate(
    model: Any,
    config: EvalConfig,
    dataset: Any,
    samples: Sequence[EvalSample],
    truth_all: np.ndarray,
    g1: Any,
    device: str,
    report: Callable[[str, int, int], None],
    timings: dict[str, float],
    frames: int,
    options: Mapping[str, Any],
) -> np.ndarray:
    """The model's motions ``(K, N, frames, 36)``, K = ``samples_per_window`` (draw k of sample i is seeded
    ``seed + i + k·N``); a rollout that went non-finite is NaN after its last plan."""
    from omg_core.runtime import OMG

    begin = time.perf_counter()
    pipe = model if isinstance(model, OMG) else OMG.from_pretrained(model, device=device, robot=g1)
    timings["load_model_s"] = time.perf_counter() - begin
    store = dataset.store
    history, fps = store.history, store.fps
    if pipe.history_len != history or abs(pipe.fps - fps) > 1e-6:
        raise ConfigError(
            f"the model plans from {pipe.history_len} history frames at {pipe.fps:g} FPS, the dataset's windows have "
            f"{history} at {fps:g} FPS"
        )
    rollout = config.task == ROLLOUT_TASK
    task = None if rollout else get_eval_task(config.task)
    if task is not None and task.modality not in pipe.modalities:
        raise ConfigError(
            f"task {config.task!r}: the model has no {task.modality!r} modality (it has: {pipe.modalities})"
        )
    context = TaskContext(
        dataset=dataset, samples=samples, truth=truth_all[:, history:], g1=g1, fps=fps, config=config, options=options
    )
    num_draws, count = config.samples_per_window, len(samples)
    source = shuffled_pairing(count, config.seed) if config.pairing == "shuffled" else np.arange(count)
    generated = np.full((num_draws, count, frames, 36), np.nan, dtype=np.float64)
    begin = time.perf_counter()
    for position, sample in enumerate(samples):
        other = int(source[position])  # the window whose condition this one is generated from
        if task is None:
            inputs = _rollout_inputs(pipe, samples[other], context)
        else:
            inputs = task.inputs(samples[other], context, truth_all[other, history:])
        for draw in range(num_draws):
            report("generate", position * num_draws + draw, count * num_draws)
            motion = pipe.generate(
                history=truth_all[position, :history],
                seconds=frames / fps,
                seed=config.seed + sample.index + draw * count,
                steps=config.steps,
                sampler=None if config.sampler is None else parse_sampler(config.sampler),
                guidance=config.guidance if inputs else None,
                execute_seconds=config.execute_seconds if rollout else None,
                clip_x0=config.clip_x0,
                closed_loop=rollout and config.closed_loop,
                tracker=config.tracker,
                **inputs,
            )
            if motion.num_frames < frames and not rollout:
                raise MotionFormatError(
                    f"sample {sample.index}: the model returned {motion.num_frames} < {frames} frames"
                )
            generated[draw, position, : motion.num_frames] = motion.qpos[:frames]  # diverged rollout: NaN after
    report("generate", count * num_draws, count * num_draws)
    timings["generate_s"] = time.perf_counter() - begin
    if rollout:
        timings["plans"] = float(len(samples) * math.ceil(frames / max(1, round(config.execute_seconds * fps))))
    return generated


def shuffled_pairing(count: int, seed: int) -> np.ndarray:
    """A seeded derangement of ``range(count)``: window i takes the condition of window ``out[i] != i``."""
    if count < 2:
        raise ConfigError(f"shuffled pairing needs at least 2 windows, got {count}")
    order = np.random.default_rng([seed, 0x5EED]).permutation(count)
    out = np.empty(count, dtype=np.int64)
    out[order] = np.roll(order, -1)  # each window in the cycle takes the next one's condition
    return out
