"""Tracking and physical-plausibility metrics on FK body positions (paper, app/exp_details,
"Shared Evaluation Metrics").

All functions take world body positions ``(T, J, 3)`` in metres (J = 30 G1 FK
bodies, pelvis first) and return plain floats:

- ``g_mpjpe``: mean ‖p_pred − p_ref‖ in mm;
- ``mpjpe``: the same on root-relative positions p̃ = p − p_pelvis, in mm;
- ``e_vel`` / ``e_acc``: mean error of first / second finite differences, in
  mm/frame and mm/frame²;
- ``jerk``: mean ‖p[t+3] − 3p[t+2] + 3p[t+1] − p[t]‖ · fps³, in m/s³;
- ``contact_sliding``: mean over foot-contact frames of the fastest horizontal
  sole-point speed, in m/s.

Frames with non-finite positions are left out (a diverged simulation still
gets metrics over the part that ran); a metric with no valid term is NaN.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "g_mpjpe",
    "mpjpe",
    "e_vel",
    "e_acc",
    "jerk",
    "foot_contacts",
    "contact_sliding",
    "tracking_metrics",
]

ROOT_BODY = 0  # pelvis is the first FK body


def _pair(pred: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pred = np.asarray(pred, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    if pred.shape != ref.shape or pred.ndim != 3 or pred.shape[-1] != 3:
        raise ValueError(f"expected two (T, J, 3) arrays of equal shape, got {pred.shape} and {ref.shape}")
    return pred, ref


def _mean_norm(diff: np.ndarray) -> float:
    """Mean Euclidean norm over all (t, j), skipping frames with any non-finite entry."""
    norms = np.linalg.norm(diff, axis=-1)  # (T', J)
    valid = np.isfinite(norms).all(axis=-1)
    if not valid.any():
        return float("nan")
    return float(norms[valid].mean())


def g_mpjpe(pred: np.ndarray, ref: np.ndarray) -> float:
    """Global body position error, mm."""
    pred, ref = _pair(pred, ref)
    return 1000.0 * _mean_norm(pred - ref)


def mpjpe(pred: np.ndarray, ref: np.ndarray) -> float:
    """Root-relative body position error, mm (root = pelvis translation removed)."""
    pred, ref = _pair(pred, ref)
    return 1000.0 * _mean_norm((pred - pred[:, ROOT_BODY : ROOT_BODY + 1]) - (ref - ref[:, ROOT_BODY : ROOT_BODY + 1]))


def e_vel(pred: np.ndarray, ref: np.ndarray) -> float:
    """Velocity error, mm/frame (first differences)."""
    pred, ref = _pair(pred, ref)
    if pred.shape[0] < 2:
        return float("nan")
    return 1000.0 * _mean_norm(np.diff(pred, axis=0) - np.diff(ref, axis=0))


def e_acc(pred: np.ndarray, ref: np.ndarray) -> float:
    """Acceleration error, mm/frame² (second differences)."""
    pred, ref = _pair(pred, ref)
    if pred.shape[0] < 3:
        return float("nan")
    return 1000.0 * _mean_norm(np.diff(pred, n=2, axis=0) - np.diff(ref, n=2, axis=0))


def jerk(positions: np.ndarray, fps: float) -> float:
    """Mean third-order variation of body positions, m/s³."""
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 3 or positions.shape[-1] != 3:
        raise ValueError(f"expected (T, J, 3) positions, got {positions.shape}")
    if positions.shape[0] < 4:
        return float("nan")
    return _mean_norm(np.diff(positions, n=3, axis=0)) * fps**3


def foot_contacts(
    sole_points: np.ndarray, height_threshold_m: float = 0.025, ground_height_m: float = 0.0
) -> np.ndarray:
    """(T, F) bool: foot f touches the ground at frame t (its lowest sole point is below the threshold).

    sole_points: (T, F, P, 3) world positions of P sole proxy points per foot.
    """
    sole_points = np.asarray(sole_points, dtype=np.float64)
    if sole_points.ndim != 4 or sole_points.shape[-1] != 3:
        raise ValueError(f"expected (T, F, P, 3) sole points, got {sole_points.shape}")
    lowest = sole_points[..., 2].min(axis=-1) - ground_height_m  # (T, F)
    with np.errstate(invalid="ignore"):
        return lowest < height_threshold_m


def contact_sliding(
    sole_points: np.ndarray,
    fps: float,
    contacts: np.ndarray | None = None,
    height_threshold_m: float = 0.025,
    ground_height_m: float = 0.0,
) -> float:
    """c-slide: mean over contact pairs (t, f) of max_p ‖s^xy[t+1, p] − s^xy[t, p]‖ · fps, m/s.

    A pair counts when the foot is in contact at both t and t+1.
    contacts: (T, F) precomputed flags; by default from :func:`foot_contacts`.
    """
    sole_points = np.asarray(sole_points, dtype=np.float64)
    if contacts is None:
        contacts = foot_contacts(sole_points, height_threshold_m, ground_height_m)
    if sole_points.shape[0] < 2:
        return float("nan")
    step = np.linalg.norm(np.diff(sole_points[..., :2], axis=0), axis=-1)  # (T-1, F, P)
    speed = step.max(axis=-1) * fps  # (T-1, F)
    in_contact = contacts[:-1] & contacts[1:] & np.isfinite(speed)
    if not in_contact.any():
        return float("nan")
    return float(speed[in_contact].mean())


def tracking_metrics(
    executed_body_pos: np.ndarray,
    reference_body_pos: np.ndarray,
    fps: float,
    executed_sole_points: np.ndarray | None = None,
    reference_sole_points: np.ndarray | None = None,
    ground_height_m: float = 0.0,
) -> dict[str, float]:
    """All shared metrics of one executed clip vs its reference, JSON-ready."""
    metrics = {
        "mpjpe_mm": mpjpe(executed_body_pos, reference_body_pos),
        "g_mpjpe_mm": g_mpjpe(executed_body_pos, reference_body_pos),
        "e_vel_mm_per_frame": e_vel(executed_body_pos, reference_body_pos),
        "e_acc_mm_per_frame2": e_acc(executed_body_pos, reference_body_pos),
        "jerk_m_per_s3": jerk(executed_body_pos, fps),
        "reference_jerk_m_per_s3": jerk(reference_body_pos, fps),
    }
    if executed_sole_points is not None:
        metrics["c_slide_m_per_s"] = contact_sliding(executed_sole_points, fps, ground_height_m=ground_height_m)
    if reference_sole_points is not None:
        metrics["reference_c_slide_m_per_s"] = contact_sliding(
            reference_sole_points, fps, ground_height_m=ground_height_m
        )
    return metrics
