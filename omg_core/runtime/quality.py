"""What a sampler or backend costs in motion quality, on held-out real histories and a trained model.

For ``windows`` evenly spaced windows of a dataset's ``val`` split, the pipeline continues each
window's 10-frame history for 2 s under its caption (when the model reads text), seeded by the window
number, once per *setting* (a sampler + backend + guidance). Every setting is compared with

- the real continuation: GT MPJPE (mm, root-relative, the 30 FK bodies), jerk (m/s³ of the bodies) and
  its ratio to the real windows' jerk, foot sliding (c-slide, m/s, on the sole points);
- the reference setting (normally 50-step DDIM in fp32) on the same seeds: the MPJPE between the two
  motions (mm) and the largest deviation of the normalized features,

and timed (median and p95 plan seconds, denoiser calls per plan). ``omg bench --model RUN --data DATASET``
and ``benchmarks/sampler_quality.py`` print these columns.
"""

from __future__ import annotations

import math
import os
import statistics
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from omg_core.diffusion.samplers import SamplerConfig
from omg_core.errors import ConfigError
from omg_core.motion import metrics as shared
from omg_core.runtime.acceleration import AccelerationConfig

__all__ = ["QualityRow", "QualitySetting", "QUALITY_KEYS", "sampling_quality", "within_tolerance"]

QUALITY_KEYS = ("gt_mpjpe_mm", "jerk_ratio", "c_slide")
"""The measures a faster setting must keep within a tolerance of the reference's (the issue's 5 %)."""


@dataclass(frozen=True)
class QualitySetting:
    """One row: a sampler, a backend and a guidance (None: the model's default guidance)."""

    sampler: SamplerConfig
    acceleration: AccelerationConfig
    guidance: Any = None


class QualityRow(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str
    sampler: str
    acceleration: str
    guidance: Any = None
    windows: int
    nfe: float = Field(description="Branch predictions computed per plan (mean).")
    plan_s_median: float
    plan_s_p95: float
    gt_mpjpe_mm: float
    gt_g_mpjpe_mm: float
    jerk: float
    jerk_ratio: float
    c_slide: float | None
    ref_mpjpe_mm: float | None = Field(None, description="MPJPE to the reference setting's motions (same seeds).")
    ref_max_abs_dev: float | None = None
    seed_spread_mm: float | None = Field(
        None, description="Reference row only: MPJPE between its motions and its own with other seeds (the scale "
        "of sampling variety the distance to the reference compares with)."
    )
    within: dict[str, bool] = Field(default_factory=dict)


def _clean(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def within_tolerance(row: QualityRow, reference: QualityRow, tolerance: float = 0.05) -> dict[str, bool]:
    """Per quality key: the row is no worse than the reference by more than ``tolerance`` (relative)."""
    result = {}
    for key in QUALITY_KEYS:
        value, base = getattr(row, key), getattr(reference, key)
        if value is None or base is None:
            continue
        if key == "jerk_ratio":  # real motion's jerk (ratio 1) is the target: at most `tolerance` farther from it
            result[key] = abs(value - 1.0) <= abs(base - 1.0) + tolerance
        else:
            result[key] = value <= (1.0 + tolerance) * base
    return result


def sampling_quality(
    pipe: Any,
    data: str | os.PathLike,
    settings: Mapping[str, QualitySetting],
    *,
    reference: str | None = None,
    windows: int = 32,
    tolerance: float = 0.05,
    seed_spread: bool = False,
    progress: Callable[[str], None] | None = None,
) -> list[QualityRow]:
    """One :class:`QualityRow` per setting (``reference``: the setting the others are compared with, default
    the first)."""
    from omg_core.data import WindowDataset

    if not settings:
        raise ConfigError("sampling_quality: no settings to measure")
    names = list(settings)
    reference = names[0] if reference is None else reference
    if reference not in settings:
        raise ConfigError(f"sampling_quality: reference {reference!r} is not one of the settings {names}")
    names.remove(reference)
    names.insert(0, reference)
    say = progress or (lambda message: None)
    val = WindowDataset(data, split="val")
    if len(val) == 0:
        raise ConfigError(f"{data}: the dataset has no validation windows")
    chosen = np.unique(np.linspace(0, len(val) - 1, min(windows, len(val))).round().astype(np.int64))
    batch = val.get_batch(chosen)
    history_len = pipe.history_len
    qpos_windows = batch["qpos"].double().numpy()  # (N, history + future, 36)
    future = qpos_windows[:, history_len:]
    seconds = future.shape[1] / pipe.fps
    robot = pipe.robot
    # raw per-window inputs the batch holds under a modality's name (its captions for a text modality)
    raw_inputs = {name: batch[name] for name in pipe.modalities if isinstance(batch.get(name), list)}

    def inputs_of(i: int) -> dict[str, Any]:
        return {name: values[i] for name, values in raw_inputs.items() if values[i]}

    def bodies(qpos: np.ndarray) -> np.ndarray:
        return robot.fk(torch.as_tensor(qpos, dtype=torch.float64)).numpy()

    def soles(qpos: np.ndarray) -> np.ndarray:
        return robot.sole_points(torch.as_tensor(qpos, dtype=torch.float64)).numpy()

    real_bodies = bodies(future)
    real_jerk = shared.jerk(real_bodies, pipe.fps)
    rows: list[QualityRow] = []
    reference_motion: tuple[np.ndarray, np.ndarray] | None = None
    runs = [(name, 0) for name in names]
    if seed_spread:
        runs.insert(1, (reference, 100_000))  # the reference again with other seeds
    for name, seed_offset in runs:
        setting = settings[name]
        generated, normalized, latencies, nfes = [], [], [], []
        # One untimed plan first: the first one loads encoders and builds the backend (tuning, export).
        pipe.generate(
            history=qpos_windows[0, :history_len], seconds=seconds, seed=0, sampler=setting.sampler,
            acceleration=setting.acceleration, guidance=setting.guidance,
            **inputs_of(0),
        )
        for i in range(len(chosen)):
            inputs = inputs_of(i)
            motion = pipe.generate(
                history=qpos_windows[i, :history_len],
                seconds=seconds,
                seed=i + seed_offset,
                sampler=setting.sampler,
                acceleration=setting.acceleration,
                guidance=setting.guidance,
                **inputs,
            )
            generated.append(motion.qpos.astype(np.float64))
            normalized.append(motion.features_normalized)
            plans = motion.meta["plans"]
            latencies.extend(plan["plan_ms"] / 1e3 for plan in plans)
            nfes.append(float(np.mean([plan["nfe"] for plan in plans])))
        qpos = np.stack(generated)  # (N, T, 36)
        features = np.stack(normalized)
        gen_bodies = bodies(qpos)
        if seed_offset:
            assert reference_motion is not None and rows
            rows[0].seed_spread_mm = shared.mpjpe(gen_bodies, reference_motion[0])
            say(f"{name} with other seeds: {rows[0].seed_spread_mm:.1f} mm from the reference's motions")
            continue
        row = QualityRow(
            name=name,
            sampler=setting.sampler.describe(),
            acceleration=pipe.sampler(setting.acceleration).describe(),
            guidance=setting.guidance,
            windows=len(chosen),
            nfe=float(np.mean(nfes)),
            plan_s_median=statistics.median(latencies),
            plan_s_p95=float(np.percentile(latencies, 95)),
            gt_mpjpe_mm=shared.mpjpe(gen_bodies, real_bodies),
            gt_g_mpjpe_mm=shared.g_mpjpe(gen_bodies, real_bodies),
            jerk=shared.jerk(gen_bodies, pipe.fps),
            jerk_ratio=shared.jerk(gen_bodies, pipe.fps) / real_jerk,
            c_slide=_clean(shared.contact_sliding(soles(qpos), pipe.fps)),
        )
        if reference_motion is None:
            reference_motion = (gen_bodies, features)
        ref_bodies, ref_features = reference_motion
        row.ref_mpjpe_mm = shared.mpjpe(gen_bodies, ref_bodies)
        row.ref_max_abs_dev = float(np.abs(features - ref_features).max())
        if rows:
            row.within = within_tolerance(row, rows[0], tolerance)
        rows.append(row)
        say(
            f"{name}: GT MPJPE {row.gt_mpjpe_mm:.1f} mm, jerk x{row.jerk_ratio:.2f}, "
            f"to reference {row.ref_mpjpe_mm:.1f} mm, plan {1e3 * row.plan_s_median:.0f} ms"
        )
    return rows


def real_reference(pipe: Any, data: str | os.PathLike, windows: int = 32) -> dict[str, float | None]:
    """The real windows' own jerk and foot sliding (what the generated columns are compared with)."""
    from omg_core.data import WindowDataset

    val = WindowDataset(data, split="val")
    chosen = np.unique(np.linspace(0, len(val) - 1, min(windows, len(val))).round().astype(np.int64))
    future = val.get_batch(chosen)["qpos"].double().numpy()[:, pipe.history_len :]
    positions = pipe.robot.fk(torch.as_tensor(future)).numpy()
    sole = pipe.robot.sole_points(torch.as_tensor(future)).numpy()
    return {"jerk": shared.jerk(positions, pipe.fps), "c_slide": _clean(shared.contact_sliding(sole, pipe.fps))}
