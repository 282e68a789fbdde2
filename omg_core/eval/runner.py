"""``omg eval``: sample validation windows, generate (or load) motions, and compute the paper's table.

One run evaluates one task (paper app/exp_details, "Evaluation Protocols"):

1. **Samples.** ``num_samples`` windows (history + future, 10 + 60 frames at
   30 FPS) of the dataset's ``split`` that carry the task's condition, drawn
   without replacement from a permutation seeded by ``seed`` (defaults: the
   paper's 1024 for text, 512 otherwise). Their identity — clip, start frame,
   caption — is the *manifest*, saved with the results.
2. **Motions.** The model continues each window's 10-frame history for the
   window's future length with :meth:`omg_core.runtime.OMG.generate`, seeded
   ``seed + i`` for sample i, conditioned on the window's caption (text), its
   35-D audio features (audio), its world-frame human joints (human_ref), or
   G1-proxy Pico devices of its ground-truth future (pico, see
   :data:`PICO_PROXY_DEVICES`). Or, with ``motions_dir``, the motions are read
   from a folder of ``MOTION.npz`` files named by a manifest (a baseline's
   output), and evaluated by exactly the same code.
3. **Execution.** Each generated motion is executed by the tracker in MuJoCo
   (:class:`omg_core.sim.Executor`, PD by default) — the paper's
   tracker-executed metrics compare the executed motion with the generated
   target; Fall and J-Limit are measured on the executed motion.
4. **Metrics.** The task's columns of the paper's table (see
   :data:`omg_core.eval.report.TASK_COLUMNS`), and the same columns for the
   ground-truth windows where they are defined (the "real" reference row).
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
from pydantic import BaseModel, ConfigDict, Field

from omg_core._version import __version__
from omg_core.errors import ConfigError, MotionFormatError
from omg_core.eval import metrics as shared

__all__ = [
    "MANIFEST_NAME",
    "PAPER_NUM_SAMPLES",
    "PICO_PROXY_DEVICES",
    "TASKS",
    "EvalConfig",
    "EvalResult",
    "EvalSample",
    "load_motions_dir",
    "pico_proxy_keypoints",
    "read_motions_manifest",
    "run_eval",
    "select_samples",
    "write_json_atomic",
    "write_manifest_only",
]

Task = Literal["text", "audio", "human_ref", "pico"]
TASKS: tuple[str, ...] = ("text", "audio", "human_ref", "pico")
PAPER_NUM_SAMPLES: dict[str, int] = {"text": 1024, "audio": 512, "human_ref": 512, "pico": 512}
MANIFEST_NAME = "manifest.json"
RESULTS_NAME = "results.json"
MOTIONS_DIR = "motions"

PICO_PROXY_DEVICES: dict[str, tuple[str, tuple[float, float, float]]] = {
    "head": ("torso_link", (0.008, 0.0, 0.375)),
    "left_hand": ("left_wrist_yaw_link", (0.10, 0.0, 0.0)),
    "right_hand": ("right_wrist_yaw_link", (0.10, 0.0, 0.0)),
}
"""Where the Pico headset and controllers sit on the G1 (link, offset in its frame, m): the definition of
``docs/modalities/pico.md`` (G1 proxy devices), used both for the pico task's inputs and its keypoint error."""


class EvalConfig(BaseModel):
    """What one ``omg eval`` run does."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    task: Task
    num_samples: int | None = Field(None, ge=2, description="windows to evaluate (None: the paper's count)")
    seed: int = Field(0, description="seeds the window sample and, as seed + i, the generation of sample i")
    split: Literal["val", "train", "all"] = "val"
    steps: int = Field(50, ge=1, description="DDIM steps per generation")
    guidance: float | dict[str, float] | str | None = Field(
        None, description="None: the model's per-modality defaults; a scale, {modality: scale} or \"text=3,audio=1.5\""
    )
    simulate: bool = Field(True, description="execute motions with the tracker (tracker-executed columns)")
    tracker: str = "pd"
    root_assist: float | None = Field(None, gt=0.0, le=1.0, description="executor root assist (aid, not physics)")
    r_precision_batch: int = Field(32, ge=2)
    diversity_pairs: int = Field(300, ge=1)
    music_beats: Literal["beats", "onsets"] = "beats"

    @property
    def samples_wanted(self) -> int:
        return self.num_samples if self.num_samples is not None else PAPER_NUM_SAMPLES[self.task]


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
    """(B,) bool: windows that carry the task's condition over the whole future."""
    size = len(batch["clip"])
    if task == "text":
        return batch["text_mask"].numpy().astype(bool)
    if task == "audio":
        if "audio_mask" not in batch:
            return np.zeros(size, dtype=bool)
        return batch["audio_mask"].numpy().all(axis=1)
    if task == "human_ref":
        if "human_ref_mask" not in batch:
            return np.zeros(size, dtype=bool)
        return batch["human_ref_mask"].numpy().all(axis=1)
    return np.ones(size, dtype=bool)  # pico: inputs come from the motion itself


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
    return {
        "text": "a caption",
        "audio": "audio features over the whole future",
        "human_ref": "a human reference over the whole future",
        "pico": "any window",
    }[task]


def _window_lookup(dataset: Any) -> dict[tuple[str, int], int]:
    """(clip id, start frame) -> window index, for every window of the split."""
    clips, starts, _ = dataset.locate(np.arange(len(dataset)))
    ids = dataset.store.clip_ids
    return {(ids[int(c)], int(s)): i for i, (c, s) in enumerate(zip(clips.tolist(), starts.tolist()))}


# ----------------------------------------------------------------------------- motion folders


def read_motions_manifest(directory: str | os.PathLike) -> dict[str, Any]:
    """The ``manifest.json`` of a motions folder, checked: ``samples`` with ``clip``, ``start`` and ``file`` each."""
    root = Path(directory)
    manifest_path = root / MANIFEST_NAME
    if not manifest_path.is_file():
        raise ConfigError(
            f"{root}: no {MANIFEST_NAME}; a motions folder lists its MOTION.npz files and the windows they answer "
            f"(clip, start) in a manifest, as `omg eval --out DIR` writes it (see docs/evaluation.md)"
        )
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{manifest_path}: unreadable JSON ({exc})") from exc
    samples = manifest.get("samples") if isinstance(manifest, dict) else None
    if not isinstance(samples, list) or not samples:
        raise ConfigError(f"{manifest_path}: field 'samples' must be a non-empty list")
    for position, sample in enumerate(samples):
        if not isinstance(sample, dict) or not {"clip", "start", "file"} <= set(sample):
            raise ConfigError(f"{manifest_path}: samples[{position}] needs 'clip', 'start' and 'file'")
        if not sample["file"]:
            raise ConfigError(f"{manifest_path}: samples[{position}] has no motion file")
    return manifest


def load_motions_dir(directory: str | os.PathLike, fps: float, frames: int) -> tuple[dict[str, Any], np.ndarray]:
    """A folder's manifest and its motions ``(N, frames, 36)`` (each file's first ``frames`` frames at ``fps``)."""
    from omg_core.motion.io import load_motion

    root = Path(directory)
    manifest = read_motions_manifest(root)
    motions = np.empty((len(manifest["samples"]), frames, 36), dtype=np.float64)
    for position, sample in enumerate(manifest["samples"]):
        path = root / sample["file"]
        motion = load_motion(path, fps=fps)
        if motion.num_frames < frames:
            raise MotionFormatError(
                f"{path}: {motion.num_frames} frames at {fps:g} FPS, the evaluation needs {frames} "
                f"(the window's future)"
            )
        motions[position] = motion.qpos[:frames]
    return manifest, motions


def _write_motions(root: Path, qpos: np.ndarray, fps: float, samples: Sequence[EvalSample], meta: dict) -> None:
    from omg_core.motion.io import Motion, save_motion

    (root / MOTIONS_DIR).mkdir(parents=True, exist_ok=True)
    for sample, motion in zip(samples, qpos):
        sample.file = f"{MOTIONS_DIR}/sample_{sample.index:05d}.npz"
        save_motion(
            root / sample.file,
            Motion(qpos=motion.astype(np.float32), fps=fps, meta={**meta, "eval_sample": sample.to_dict()}),
        )


def write_json_atomic(path: Path, payload: Any) -> None:
    import tempfile

    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "w", encoding="utf-8") as stream:
            json.dump(payload, stream, indent=2, allow_nan=False)
            stream.write("\n")
        os.replace(temp, path)
    except BaseException:
        Path(temp).unlink(missing_ok=True)
        raise


# ----------------------------------------------------------------------------- inputs


def pico_proxy_keypoints(qpos: np.ndarray, g1: Any) -> np.ndarray:
    """G1-proxy Pico devices ``(T, 3, 7)`` [x, y, z, qw, qx, qy, qz] (head, left, right hand) of qpos ``(T, 36)``."""
    from omg_core.motion.rotations import quat_rotate

    positions, orientations = g1.fk_full(torch.as_tensor(np.asarray(qpos, dtype=np.float64)))  # (T,30,3), (T,30,4)
    links = [g1.body_index(link) for link, _ in PICO_PROXY_DEVICES.values()]
    offsets = torch.tensor([offset for _, offset in PICO_PROXY_DEVICES.values()], dtype=positions.dtype)  # (3, 3)
    link_pos, link_quat = positions[:, links], orientations[:, links]  # (T, 3, 3), (T, 3, 4)
    device_pos = link_pos + quat_rotate(link_quat, offsets.expand_as(link_pos))
    return torch.cat([device_pos, link_quat], dim=-1).numpy()  # (T, 3, 7)


def _condition_inputs(task: str, dataset: Any, sample: EvalSample, future_qpos: np.ndarray, g1: Any) -> dict[str, Any]:
    """The ``generate`` keyword inputs of one sample (raw formats of the built-in plugins)."""
    store = dataset.store
    first = sample.start + store.history
    horizon = store.future
    fps = store.fps
    if task == "text":
        return {"text": sample.text}
    if task == "audio":
        features = np.asarray(store.clip_array("audio", sample.clip)[first : first + horizon], dtype=np.float32)
        return {"audio": features}  # (H, 35) precomputed features
    if task == "human_ref":
        joints = np.asarray(store.clip_array("human", sample.clip)[first : first + horizon], dtype=np.float64)
        return {"human_ref": {"joints": joints.reshape(horizon, -1, 3), "fps": fps}}  # (H, 66) -> (H, 22, 3)
    return {"pico": {"keypoints": pico_proxy_keypoints(future_qpos, g1), "fps": fps}}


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

    text_evaluator = None
    if config.task == "text":
        text_evaluator = _load_evaluator(evaluator, device)

    # 1. samples and their ground truth
    if motions_dir is not None:
        manifest, generated = load_motions_dir(motions_dir, fps, horizon)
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
        if config.task == "text":
            missing = [s.index for s in samples if not s.text]
            if missing:
                raise ConfigError(f"{Path(motions_dir) / MANIFEST_NAME}: samples {missing[:5]} have no 'text'")
    else:
        samples = select_samples(dataset, config.task, config.samples_wanted, config.seed)
        windows = dataset.get_batch([s.window for s in samples])
        for sample, text in zip(samples, windows["text"]):
            sample.text = text
    truth_all = windows["qpos"].numpy().astype(np.float64)  # (N, L + H, 36)
    truth = truth_all[:, history:]  # (N, H, 36) ground-truth futures
    timings["setup_s"] = time.perf_counter() - begin  # dataset, evaluator, samples

    # 2. motions
    if motions_dir is None:
        generated = _generate(model, config, dataset, samples, truth_all, g1, device, report, timings)
    if out_dir is not None and motions_dir is None:
        _write_motions(
            Path(out_dir), generated, fps, samples, {"omg_eval": {"task": config.task, "model": str(_describe(model))}}
        )

    # 3. execution
    if config.simulate:
        report("simulate", 0, len(samples))
        run_generated = _execute(generated, fps, g1, config)
        run_truth = _execute(truth, fps, g1, config)
        timings["simulate_s"] = run_generated.wall_s + run_truth.wall_s
        report("simulate", len(samples), len(samples))

    # 4. metrics
    start_metrics = time.perf_counter()
    metrics: dict[str, float | None] = {}
    reference: dict[str, float | None] = {}
    details: dict[str, Any] = {"num_samples": len(samples), "fps": fps, "horizon": horizon}
    metrics.update(_physical(g1, generated, fps))
    reference.update(_physical(g1, truth, fps))
    metrics["target_j_limit_rate"] = shared.joint_limit_rate(generated, g1.joint_limits)
    reference["target_j_limit_rate"] = shared.joint_limit_rate(truth, g1.joint_limits)
    if config.simulate:
        metrics.update(_tracking(g1, run_generated, fps))
        reference.update(_tracking(g1, run_truth, fps))
        details["fallen"] = run_generated.fallen.tolist()  # per sample, in manifest order
        details["real_fallen"] = run_truth.fallen.tolist()
    if config.task in ("human_ref", "pico"):
        metrics.update(_reconstruction(g1, generated, truth))
    if config.task == "pico":
        devices_gen = np.stack([pico_proxy_keypoints(q, g1)[..., :3] for q in generated])  # (N, H, 3, 3)
        devices_true = np.stack([pico_proxy_keypoints(q, g1)[..., :3] for q in truth])
        metrics["kp_error_mm"] = _clean(shared.g_mpjpe(devices_gen, devices_true))
    if config.task == "text":
        metrics_text, reference_text, text_details = _text_columns(text_evaluator, generated, truth, samples, config, g1)
        metrics.update(metrics_text)
        reference.update(reference_text)
        details["text"] = text_details
    if config.task == "audio":
        metrics_audio, reference_audio, audio_details = _audio_columns(dataset, generated, truth, samples, config, g1)
        metrics.update(metrics_audio)
        reference.update(reference_audio)
        details["audio"] = audio_details
    timings["metrics_s"] = time.perf_counter() - start_metrics
    timings["total_s"] = time.perf_counter() - begin

    result = EvalResult(
        task=config.task,
        config=config,
        metrics=metrics,
        reference=reference,
        samples=samples,
        details=details,
        timings=timings,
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

    if evaluator is None:
        raise ConfigError(
            "task 'text' needs a text-motion evaluator (--evaluator DIR); train one with "
            "`omg eval train-evaluator --data DATASET --text-encoder ID --out DIR`"
        )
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
) -> np.ndarray:
    from omg_core.runtime import OMG

    begin = time.perf_counter()
    pipe = model if isinstance(model, OMG) else OMG.from_pretrained(model, device=device, robot=g1)
    timings["load_model_s"] = time.perf_counter() - begin
    store = dataset.store
    history, horizon, fps = store.history, store.future, store.fps
    if pipe.history_len != history or abs(pipe.fps - fps) > 1e-6:
        raise ConfigError(
            f"the model plans from {pipe.history_len} history frames at {pipe.fps:g} FPS, the dataset's windows have "
            f"{history} at {fps:g} FPS"
        )
    if config.task not in pipe.modalities:
        raise ConfigError(f"task {config.task!r}: the model has no {config.task!r} modality (it has: {pipe.modalities})")
    generated = np.empty((len(samples), horizon, 36), dtype=np.float64)
    begin = time.perf_counter()
    for position, sample in enumerate(samples):
        report("generate", position, len(samples))
        inputs = _condition_inputs(config.task, dataset, sample, truth_all[position, history:], g1)
        motion = pipe.generate(
            history=truth_all[position, :history],
            seconds=horizon / fps,
            seed=config.seed + sample.index,
            steps=config.steps,
            guidance=config.guidance,
            **inputs,
        )
        if motion.num_frames < horizon:
            raise MotionFormatError(f"sample {sample.index}: the model returned {motion.num_frames} < {horizon} frames")
        generated[position] = motion.qpos[:horizon]
    report("generate", len(samples), len(samples))
    timings["generate_s"] = time.perf_counter() - begin
    return generated


def _text_columns(
    evaluator: Any,
    generated: np.ndarray,
    truth: np.ndarray,
    samples: Sequence[EvalSample],
    config: EvalConfig,
    g1: Any,
) -> tuple[dict[str, float | None], dict[str, float | None], dict[str, Any]]:
    from omg_core.eval.text_metrics import text_metrics

    captions = [sample.text for sample in samples]
    gen_emb = evaluator.encode_motion(generated, g1=g1)
    real_emb = evaluator.encode_motion(truth, g1=g1)
    text_emb = evaluator.encode_text(captions)
    result = text_metrics(
        gen_emb,
        text_emb,
        real_emb,
        groups=[sample.source for sample in samples],
        batch_size=config.r_precision_batch,
        diversity_pairs=config.diversity_pairs,
        seed=config.seed,
    )
    metrics = {
        "fid": _clean(result.fid),
        "matching": _clean(result.matching),
        "r1": _clean(result.r_precision[1]),
        "r2": _clean(result.r_precision[2]),
        "r3": _clean(result.r_precision[3]),
        "diversity": _clean(result.diversity),
    }
    reference = {
        "matching": _clean(result.real_matching),
        "r1": _clean(result.real_r_precision.get(1, float("nan"))),
        "r2": _clean(result.real_r_precision.get(2, float("nan"))),
        "r3": _clean(result.real_r_precision.get(3, float("nan"))),
        "diversity": _clean(result.real_diversity),
    }
    details = {
        "r_precision_batch": result.r_precision_batch,
        "diversity_pairs": result.diversity_pairs,
        "evaluator": getattr(evaluator, "metadata", {}),
        "evaluator_text_encoder": evaluator.config.text_encoder,
    }
    return metrics, reference, details


def _audio_columns(
    dataset: Any,
    generated: np.ndarray,
    truth: np.ndarray,
    samples: Sequence[EvalSample],
    config: EvalConfig,
    g1: Any,
) -> tuple[dict[str, float | None], dict[str, float | None], dict[str, Any]]:
    from omg_core.eval.audio_metrics import audio_metrics, music_beats

    store = dataset.store
    fps, history, horizon = store.fps, store.history, store.future
    clip_beats: dict[str, np.ndarray] = {}
    music = []
    for sample in samples:
        # Beats are tracked over the clip's whole audio (a steadier tempo than 2 s give), then cut to the window.
        if sample.clip not in clip_beats:
            features = np.asarray(store.clip_array("audio", sample.clip), dtype=np.float64)
            mask = np.asarray(store.clip_array("audio_mask", sample.clip), dtype=bool)
            valid = np.flatnonzero(mask)
            first, last = (int(valid[0]), int(valid[-1]) + 1) if valid.size else (0, 0)
            beats = music_beats(features[first:last], fps=fps, method=config.music_beats) if last > first else np.empty(0)
            clip_beats[sample.clip] = beats + first / fps
        window_start = (sample.start + history) / fps
        beats = clip_beats[sample.clip] - window_start
        music.append(beats[(beats >= 0) & (beats < horizon / fps)])
    result = audio_metrics(generated, truth, music, fps=fps, g1=g1)
    metrics = {
        "beat_align": _clean(result.beat_align),
        "fid_k": _clean(result.fid_k),
        "fid_g": _clean(result.fid_g),
        "pfc": _clean(result.pfc),
    }
    reference = {"beat_align": _clean(result.real_beat_align), "pfc": _clean(result.real_pfc)}
    details = {
        "num_with_music_beats": result.num_with_music_beats,
        "music_beats_per_window": float(np.mean([len(b) for b in music])),
        "beat_method": config.music_beats,
    }
    return metrics, reference, details
