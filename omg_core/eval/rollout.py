"""Long-rollout metrics (``omg eval --task rollout``): does 30 s of online replanning stay upright and finite?

A *rollout* is the motion the pipeline produces when it keeps replanning
from its own output (:meth:`omg_core.runtime.OMG.generate` with ``seconds``
far beyond the model's 2 s horizon): plan 2 s, keep ``execute_seconds``,
replan from the kept frames. Errors compound, so a model that is fine over
one horizon can drift into the floor, blow up or tip over. These metrics
look at the kinematic motion itself (no simulator); the tracker-executed
fall rate is computed by the runner on top.

**Upright.** A frame is upright when the pelvis height (qpos z, floor at 0)
is at least ``pelvis_height_min_m = 0.45`` m and the torso tilt (angle
between ``torso_link``'s up axis and world +z) is at most
``torso_tilt_max_deg = 100``°. A rollout is upright when *every* frame is
upright and finite. The thresholds are chosen so that every frame of all 52
real g1-moves clips passes (their lowest pelvis is 0.55 m in a squat, their
largest torso tilt 98.5° in a deep bow, ``M_Move8``), while lying, sitting
or kneeling on the floor (pelvis ≲ 0.4 m) or a torso past upside-down fail.
The G1 stands with its pelvis at ≈ 0.79 m.

Every metric takes a list of sequences ``(T_i, 36)`` (lengths may differ:
the real continuations end with their clip) and pools its terms over all of
them, as :mod:`omg_core.eval.metrics` does over a batch.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from omg_core.errors import ConfigError, MotionFormatError
from omg_core.eval import metrics as shared

__all__ = ["UprightCriteria", "rollout_metrics", "torso_tilt_deg", "upright_frames"]

TORSO_BODY = "torso_link"


class UprightCriteria(BaseModel):
    """When a rollout frame counts as upright (see the module docstring for how the defaults were chosen)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    pelvis_height_min_m: float = Field(0.45, gt=0.0, description="pelvis (qpos z) at least this high above the floor")
    torso_tilt_max_deg: float = Field(
        100.0, gt=0.0, le=180.0, description="torso_link's up axis at most this far from world +z"
    )


def _sequence(qpos: Any, index: int) -> np.ndarray:
    array = np.asarray(qpos, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 36 or array.shape[0] < 1:
        raise MotionFormatError(f"rollout {index}: expected qpos of shape (T, 36), got {tuple(array.shape)}")
    return array


def torso_tilt_deg(qpos: np.ndarray, g1: Any) -> np.ndarray:
    """(T,) angle in degrees between ``torso_link``'s up axis and world +z; NaN on non-finite frames."""
    from omg_core.motion.rotations import quat_normalize, quat_tilt_angle

    qpos = _sequence(qpos, 0)
    tilt = np.full(qpos.shape[0], np.nan)
    finite = np.isfinite(qpos).all(axis=1)
    if finite.any():
        _, quat = g1.fk_full(torch.as_tensor(qpos[finite]))  # (T', 30, 4) wxyz
        torso = quat[:, g1.body_index(TORSO_BODY)]
        tilt[finite] = np.degrees(quat_tilt_angle(quat_normalize(torso)).numpy())
    return tilt


def upright_frames(qpos: np.ndarray, g1: Any, criteria: UprightCriteria | None = None) -> np.ndarray:
    """(T,) bool: the frame is finite, its pelvis high enough and its torso tilted little enough."""
    criteria = criteria or UprightCriteria()
    qpos = _sequence(qpos, 0)
    tilt = torso_tilt_deg(qpos, g1)
    with np.errstate(invalid="ignore"):
        return (
            np.isfinite(qpos).all(axis=1)
            & (qpos[:, 2] >= criteria.pelvis_height_min_m)
            & (tilt <= criteria.torso_tilt_max_deg)
        )


def _finite_or_none(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def _pooled(values: list[float], counts: list[int]) -> float:
    """Mean of per-sequence means weighted by their term counts: the pooled mean over every term."""
    total = sum(c for v, c in zip(values, counts) if c > 0 and math.isfinite(v))
    if total == 0:
        return float("nan")
    return sum(v * c for v, c in zip(values, counts) if c > 0 and math.isfinite(v)) / total


def rollout_metrics(
    sequences: Sequence[np.ndarray],
    g1: Any,
    fps: float,
    criteria: UprightCriteria | None = None,
    expected_frames: int | None = None,
) -> tuple[dict[str, float | None], dict[str, Any]]:
    """The rollout columns of ``sequences`` (each ``(T_i, 36)``) and per-sequence details.

    expected_frames: a sequence shorter than this (the pipeline stops replanning
    when a plan goes non-finite) counts as not finite and not upright.

    Returns ``(metrics, details)``; metrics: ``finite_rate``, ``upright_rate``,
    ``min_pelvis_height_m``, ``max_pelvis_height_m`` (a rollout floating off the floor stays "upright":
    this shows it), ``max_torso_tilt_deg``, ``jerk``, ``c_slide``,
    ``target_j_limit_rate`` (J-Limit of the kinematic motion), ``frames``.
    """
    criteria = criteria or UprightCriteria()
    if not sequences:
        raise ConfigError("rollout metrics: no sequences given")
    arrays = [_sequence(q, i) for i, q in enumerate(sequences)]
    finite, upright, heights, tops, tilts, first_bad = [], [], [], [], [], []
    jerks, jerk_counts, slides, slide_counts = [], [], [], []
    for qpos in arrays:
        complete = expected_frames is None or qpos.shape[0] >= expected_frames
        rows_finite = np.isfinite(qpos).all(axis=1)
        finite.append(bool(complete and rows_finite.all()))
        ok = upright_frames(qpos, g1, criteria)
        upright.append(bool(complete and ok.all()))
        bad = np.flatnonzero(~ok)
        first_bad.append(int(bad[0]) if bad.size else None)
        with np.errstate(invalid="ignore"):
            heights.append(float(np.nanmin(qpos[:, 2])) if rows_finite.any() else float("nan"))
            tops.append(float(np.nanmax(qpos[:, 2])) if rows_finite.any() else float("nan"))
        tilt = torso_tilt_deg(qpos, g1)
        tilts.append(float(np.nanmax(tilt)) if np.isfinite(tilt).any() else float("nan"))
        bodies = np.full(qpos.shape[:1] + (30, 3), np.nan)
        if rows_finite.any():
            bodies[rows_finite] = g1.fk(qpos[rows_finite])
        jerks.append(shared.jerk(bodies, fps))
        third = np.diff(bodies, n=3, axis=0) if bodies.shape[0] >= 4 else np.empty((0, 30, 3))
        jerk_counts.append(int(np.isfinite(third).all(axis=(1, 2)).sum()))
        soles = np.full(qpos.shape[:1] + (2, 4, 3), np.nan)  # (T, feet, sole corners, 3)
        if rows_finite.any():
            soles[rows_finite] = g1.sole_points(torch.as_tensor(qpos[rows_finite])).numpy()
        slides.append(shared.contact_sliding(soles, fps) if soles.shape[0] >= 2 else float("nan"))
        slide_counts.append(int(shared.contact_steps(soles, fps).sum()) if soles.shape[0] >= 2 else 0)
    finite_heights = [h for h in heights if math.isfinite(h)]
    finite_tops = [h for h in tops if math.isfinite(h)]
    finite_tilts = [t for t in tilts if math.isfinite(t)]
    metrics: dict[str, float | None] = {
        "finite_rate": float(np.mean(finite)),
        "upright_rate": float(np.mean(upright)),
        "min_pelvis_height_m": min(finite_heights) if finite_heights else None,
        "max_pelvis_height_m": max(finite_tops) if finite_tops else None,
        "max_torso_tilt_deg": max(finite_tilts) if finite_tilts else None,
        "jerk": _finite_or_none(_pooled(jerks, jerk_counts)),
        "c_slide": _finite_or_none(_pooled(slides, slide_counts)),
        "target_j_limit_rate": shared.joint_limit_rate(arrays, g1.joint_limits),
        "frames": float(np.mean([q.shape[0] for q in arrays])),
    }
    details = {
        "finite": finite,
        "upright": upright,
        "first_non_upright_frame": first_bad,
        "min_pelvis_height_m": [_finite_or_none(h) for h in heights],
        "max_pelvis_height_m": [_finite_or_none(h) for h in tops],
        "max_torso_tilt_deg": [_finite_or_none(t) for t in tilts],
        "frames": [int(q.shape[0]) for q in arrays],
        "criteria": criteria.model_dump(),
    }
    return metrics, details
