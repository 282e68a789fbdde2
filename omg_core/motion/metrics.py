"""Body-position metrics of the paper's table "Shared Evaluation Metrics" (app/exp_details).

This module is the one place these metrics are defined: pure numpy over FK body
positions, so everything above the motion layer can use them. ``omg track``
(:mod:`omg_core.sim.metrics`), ``omg eval`` (:mod:`omg_core.eval.metrics`, which
adds the fall / joint-limit rates and the Fréchet distance) and the sampler
quality check (:mod:`omg_core.runtime.quality`) all take them from here. Every function takes
world-frame FK body positions in metres, either one sequence ``(T, J, 3)`` or a
batch ``(B, T, J, 3)`` (J = 30 G1 bodies, pelvis first), and returns a plain
float pooled over every term of the batch exactly as the paper's sums are
written (``1/(BTJ) Σ_{b,t,j}``, not a mean of per-sequence means):

=============  ===========================================================  ============
metric         definition                                                   unit
=============  ===========================================================  ============
g-MPJPE        ``1000 · mean ‖p^pred − p^ref‖``                            mm
MPJPE          the same on root-relative ``p̃ = p − p_pelvis``              mm
EE error       g-MPJPE over the end effectors (:data:`END_EFFECTOR_BODIES`)  mm
E_vel          ``1000 · mean ‖v^pred − v^ref‖``, ``v = p[t+1] − p[t]``     mm/frame
E_acc          ``1000 · mean ‖a^pred − a^ref‖``, ``a = p[t+2] − 2p[t+1] + p[t]``  mm/frame²
Jerk           ``mean ‖p[t+3] − 3p[t+2] + 3p[t+1] − p[t]‖ · fps³``          m/s³
c-slide        mean over contact steps of ``max_p ‖s^xy[t+1,p] − s^xy[t,p]‖ · fps``  m/s
=============  ===========================================================  ============

**Several draws per window** (:func:`multi_draw_metrics`, ours, from the
stochastic motion-prediction literature: DLow, BeLFusion). A diffusion model
is a sampler, so one draw's MPJPE against the one real future pays for the
spread of plausible futures as well as for the model's error. With K draws
``p^k`` of each window, all root-relative:

=======================  ===================================================================  ====
best-of-K MPJPE          ``mean_b min_k MPJPE(p^k_b, p^ref_b)`` (minADE)                      mm
best-of-K final error    ``mean_b min_k`` mean body error at the last frame (minFDE)          mm
mean-of-K MPJPE          ``MPJPE(mean_k p^k, p^ref)``: the error of the draws' average        mm
draws MPJPE              MPJPE pooled over all B·K draws (the one-draw MPJPE, less noisy)     mm
APD                      ``mean_b mean_{k≠l} mean_{t,j} ‖p^k − p^l‖``: the draws' spread      mm
=======================  ===================================================================  ====

Frames with a non-finite position are left out of every mean (a diverged
simulation still gets metrics over the part that ran); a metric with no valid
term is NaN.

**Foot contact** (c-slide). A foot's sole proxy points ``S_f`` are the four
corners of its sole rectangle (:meth:`omg_core.motion.G1.sole_points`). The
pair of frames ``(t, t+1)`` is a *contact step* of foot f when, at both
frames, the foot's lowest sole point is less than
``height_threshold_m = 0.025`` m above the ground, **and** that lowest point
moves vertically slower than ``vertical_speed_threshold_m_per_s = 0.3`` m/s
between them (a foot passing through the height band while being lifted or
planted is not standing on the ground). The horizontal speed is what c-slide
measures, so it is deliberately not part of the contact test: a threshold on
it would cap the metric.

Fall rate and J-Limit, which aggregate the simulator's fall rule, are in
:mod:`omg_core.eval.metrics`.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from omg_core.errors import ConfigError, MotionFormatError
from omg_core.motion.g1 import BODY_NAMES

__all__ = [
    "END_EFFECTOR_BODIES",
    "ROOT_BODY",
    "ContactConfig",
    "contact_sliding",
    "contact_steps",
    "e_acc",
    "e_vel",
    "ee_error",
    "foot_contacts",
    "g_mpjpe",
    "jerk",
    "mpjpe",
    "multi_draw_metrics",
    "root_relative",
    "tracking_metrics",
]

ROOT_BODY = 0  # the pelvis is the first FK body

END_EFFECTOR_BODIES: tuple[str, ...] = (
    "left_wrist_yaw_link",
    "right_wrist_yaw_link",
    "left_ankle_roll_link",
    "right_ankle_roll_link",
    "torso_link",
)
"""The EE-error points among the 30 FK bodies: hands, feet and head.

The G1's hands are its wrist-yaw links and its feet the ankle-roll links. Its
head has no joint of its own: it is welded to ``torso_link``, the FK point that
carries it (body-level metrics use the 30 FK points only, paper app/exp_details).
"""
_EE_INDICES = tuple(BODY_NAMES.index(name) for name in END_EFFECTOR_BODIES)


class ContactConfig(BaseModel):
    """When a foot counts as standing on the ground (c-slide); see the module docstring."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    height_threshold_m: float = Field(
        0.025, gt=0.0, description="the foot's lowest sole point must be less than this above the ground"
    )
    vertical_speed_threshold_m_per_s: float = Field(
        0.3, gt=0.0, description="and must move vertically slower than this between the two frames"
    )
    ground_height_m: float = Field(0.0, description="height of the floor")


# --------------------------------------------------------------------------- helpers


def _positions(positions: object, name: str) -> np.ndarray:
    array = np.asarray(positions, dtype=np.float64)
    if array.ndim not in (3, 4) or array.shape[-1] != 3:
        raise MotionFormatError(
            f"{name}: expected body positions of shape (T, J, 3) or (B, T, J, 3), got {tuple(array.shape)}"
        )
    return array


def _pair(pred: object, ref: object) -> tuple[np.ndarray, np.ndarray]:
    pred_array = _positions(pred, "prediction")
    ref_array = _positions(ref, "reference")
    if pred_array.shape != ref_array.shape:
        raise MotionFormatError(
            "expected prediction and reference body positions of equal shape, got "
            f"{tuple(pred_array.shape)} and {tuple(ref_array.shape)}"
        )
    return pred_array, ref_array


def _mean_norm(diff: np.ndarray) -> float:
    """Mean Euclidean norm over all (b, t, j), leaving out frames (b, t) with any non-finite entry."""
    norms = np.linalg.norm(diff, axis=-1)  # (..., T', J)
    valid = np.isfinite(norms).all(axis=-1)  # (..., T')
    if not valid.any():
        return float("nan")
    return float(norms[valid].mean())


def root_relative(positions: np.ndarray) -> np.ndarray:
    """``p̃ = p − p_pelvis`` for positions ``(..., T, J, 3)``."""
    return positions - positions[..., ROOT_BODY : ROOT_BODY + 1, :]


# --------------------------------------------------------------------------- reconstruction


def g_mpjpe(pred: np.ndarray, ref: np.ndarray) -> float:
    """Global body position error (mm): ``1000 · mean ‖p^pred − p^ref‖``."""
    pred, ref = _pair(pred, ref)
    return 1000.0 * _mean_norm(pred - ref)


def mpjpe(pred: np.ndarray, ref: np.ndarray) -> float:
    """Root-relative body position error (mm): the pelvis translation of each frame removed."""
    pred, ref = _pair(pred, ref)
    return 1000.0 * _mean_norm(root_relative(pred) - root_relative(ref))


def ee_error(pred: np.ndarray, ref: np.ndarray, bodies: Sequence[int] | None = None) -> float:
    """End-effector position error (mm): g-MPJPE over hands, feet and head (:data:`END_EFFECTOR_BODIES`).

    bodies: other FK body indices to use instead (needs the full 30 bodies otherwise).
    """
    pred, ref = _pair(pred, ref)
    indices = list(_EE_INDICES if bodies is None else bodies)
    if not indices:
        raise ConfigError("ee_error: no end-effector bodies given")
    if max(indices) >= pred.shape[-2] or min(indices) < -pred.shape[-2]:
        raise MotionFormatError(
            f"ee_error: body indices {indices} do not fit positions with {pred.shape[-2]} bodies "
            f"(the default end effectors need the {len(BODY_NAMES)} G1 FK bodies)"
        )
    return 1000.0 * _mean_norm(pred[..., indices, :] - ref[..., indices, :])


def e_vel(pred: np.ndarray, ref: np.ndarray) -> float:
    """Velocity error (mm/frame) of first finite differences; NaN below 2 frames."""
    pred, ref = _pair(pred, ref)
    if pred.shape[-3] < 2:
        return float("nan")
    return 1000.0 * _mean_norm(np.diff(pred, axis=-3) - np.diff(ref, axis=-3))


def e_acc(pred: np.ndarray, ref: np.ndarray) -> float:
    """Acceleration error (mm/frame²) of second finite differences; NaN below 3 frames."""
    pred, ref = _pair(pred, ref)
    if pred.shape[-3] < 3:
        return float("nan")
    return 1000.0 * _mean_norm(np.diff(pred, n=2, axis=-3) - np.diff(ref, n=2, axis=-3))


def multi_draw_metrics(draws: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    """Best-of-K, mean-of-K, pooled MPJPE and APD (mm) of ``draws (B, K, T, J, 3)`` against ``ref (B, T, J, 3)``.

    Frames with a non-finite position are left out of each draw's means; a window whose draws are all
    non-finite is left out of the best-of-K means.
    """
    draws = np.asarray(draws, dtype=np.float64)
    ref = _positions(ref, "reference")
    if draws.ndim != 5 or draws.shape[-1] != 3 or draws.shape[:1] + draws.shape[2:] != ref.shape or ref.ndim != 4:
        raise MotionFormatError(
            f"multi_draw_metrics: expected draws (B, K, T, J, 3) and a reference (B, T, J, 3) of the same B, T, J; "
            f"got {tuple(draws.shape)} and {tuple(ref.shape)}"
        )
    num_draws = draws.shape[1]
    if num_draws < 2:
        raise ConfigError(f"multi_draw_metrics: needs at least 2 draws per window, got {num_draws}")
    local = root_relative(draws)  # (B, K, T, J, 3)
    local_ref = root_relative(ref)[:, None]  # (B, 1, T, J, 3)
    errors = np.linalg.norm(local - local_ref, axis=-1)  # (B, K, T, J)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows stay NaN on purpose
        per_draw = np.nanmean(errors, axis=(2, 3))  # (B, K) one draw's MPJPE (m)
        final = np.nanmean(errors[:, :, -1], axis=-1)  # (B, K) its error at the last frame
        best = np.nanmin(np.where(np.isfinite(per_draw), per_draw, np.inf), axis=1)  # (B,)
        best_final = np.nanmin(np.where(np.isfinite(final), final, np.inf), axis=1)
        # APD over ordered pairs k != l, one draw against the others at a time: (B, K, K, T, J) would not fit
        spread_sum, spread_count = 0.0, 0
        for k in range(num_draws):
            spread = np.linalg.norm(np.delete(local, k, axis=1) - local[:, k : k + 1], axis=-1)  # (B, K - 1, T, J)
            finite = np.isfinite(spread)
            spread_sum += float(spread[finite].sum())
            spread_count += int(finite.sum())
        apd = spread_sum / spread_count if spread_count else float("nan")
        mean_draw = np.nanmean(draws, axis=1)  # (B, T, J, 3)
    finite_best = best[np.isfinite(best)]
    finite_final = best_final[np.isfinite(best_final)]
    return {
        "best_of_k_mpjpe_mm": 1000.0 * float(finite_best.mean()) if finite_best.size else float("nan"),
        "best_of_k_final_mm": 1000.0 * float(finite_final.mean()) if finite_final.size else float("nan"),
        "mean_of_k_mpjpe_mm": mpjpe(mean_draw, ref),
        "draws_mpjpe_mm": 1000.0 * _mean_norm(local - local_ref),
        "apd_mm": 1000.0 * float(apd),
    }


# --------------------------------------------------------------------------- physical plausibility


def jerk(positions: np.ndarray, fps: float) -> float:
    """Mean third-order variation ``‖p[t+3] − 3p[t+2] + 3p[t+1] − p[t]‖ · fps³`` (m/s³); NaN below 4 frames."""
    positions = _positions(positions, "jerk")
    _check_fps(fps)
    if positions.shape[-3] < 4:
        return float("nan")
    return _mean_norm(np.diff(positions, n=3, axis=-3)) * float(fps) ** 3


def _check_fps(fps: float) -> None:
    if isinstance(fps, bool) or not np.isfinite(fps) or fps <= 0:
        raise ConfigError(f"fps must be a positive number, got {fps!r}")


def _sole_points(sole_points: object) -> np.ndarray:
    array = np.asarray(sole_points, dtype=np.float64)
    if array.ndim not in (4, 5) or array.shape[-1] != 3:
        raise MotionFormatError(
            f"sole points: expected shape (T, F, P, 3) or (B, T, F, P, 3) (F feet, P points per foot), "
            f"got {tuple(array.shape)}"
        )
    return array


def foot_contacts(
    sole_points: np.ndarray, height_threshold_m: float = 0.025, ground_height_m: float = 0.0
) -> np.ndarray:
    """Per-frame height test ``(..., T, F)`` bool: foot f's lowest sole point is below the threshold.

    sole_points: ``(..., T, F, P, 3)`` world positions of P sole proxy points per foot.
    Non-finite frames are never in contact.
    """
    sole_points = _sole_points(sole_points)
    lowest = sole_points[..., 2].min(axis=-1) - ground_height_m  # (..., T, F)
    with np.errstate(invalid="ignore"):
        return lowest < height_threshold_m


def contact_steps(sole_points: np.ndarray, fps: float, config: ContactConfig | None = None) -> np.ndarray:
    """Contact steps ``(..., T-1, F)`` bool: foot f stands on the ground from frame t to t+1.

    Both frames pass the height test and the lowest sole point's vertical
    speed between them is below ``config.vertical_speed_threshold_m_per_s``.
    """
    config = config or ContactConfig()
    sole_points = _sole_points(sole_points)
    _check_fps(fps)
    low = foot_contacts(sole_points, config.height_threshold_m, config.ground_height_m)  # (..., T, F)
    lowest = sole_points[..., 2].min(axis=-1)  # (..., T, F)
    with np.errstate(invalid="ignore"):
        slow = np.abs(np.diff(lowest, axis=-2)) * fps < config.vertical_speed_threshold_m_per_s
    return low[..., :-1, :] & low[..., 1:, :] & slow


def contact_sliding(
    sole_points: np.ndarray,
    fps: float,
    contacts: np.ndarray | None = None,
    height_threshold_m: float = 0.025,
    ground_height_m: float = 0.0,
    vertical_speed_threshold_m_per_s: float = 0.3,
) -> float:
    """c-slide (m/s): mean over contact steps (t, f) of ``max_{p∈S_f} ‖s^xy[t+1,p] − s^xy[t,p]‖ · fps``.

    sole_points: ``(..., T, F, P, 3)``. contacts: optional per-frame flags
    ``(..., T, F)``; a step then counts when the foot is in contact at both
    frames. By default steps come from :func:`contact_steps` with the given
    thresholds. NaN when no step is in contact.
    """
    sole_points = _sole_points(sole_points)
    _check_fps(fps)
    if sole_points.shape[-4] < 2:
        return float("nan")
    if contacts is None:
        config = ContactConfig(
            height_threshold_m=height_threshold_m,
            vertical_speed_threshold_m_per_s=vertical_speed_threshold_m_per_s,
            ground_height_m=ground_height_m,
        )
        steps = contact_steps(sole_points, fps, config)
    else:
        contacts = np.asarray(contacts, dtype=bool)
        if contacts.shape != sole_points.shape[:-2]:
            raise MotionFormatError(
                f"contacts: expected shape {sole_points.shape[:-2]} to match the sole points, got {contacts.shape}"
            )
        steps = contacts[..., :-1, :] & contacts[..., 1:, :]
    step = np.linalg.norm(np.diff(sole_points[..., :2], axis=-4), axis=-1)  # (..., T-1, F, P)
    speed = step.max(axis=-1) * fps  # (..., T-1, F)
    in_contact = steps & np.isfinite(speed)
    if not in_contact.any():
        return float("nan")
    return float(speed[in_contact].mean())


# --------------------------------------------------------------------------- one executed clip


def tracking_metrics(
    executed_body_pos: np.ndarray,
    reference_body_pos: np.ndarray,
    fps: float,
    executed_sole_points: np.ndarray | None = None,
    reference_sole_points: np.ndarray | None = None,
    ground_height_m: float = 0.0,
) -> dict[str, float]:
    """The shared metrics of one executed clip vs its reference (what ``omg track`` reports), JSON-ready."""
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
