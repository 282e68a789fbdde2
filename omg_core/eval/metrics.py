"""The metric namespace of ``omg eval``: the shared metrics, the failure rates and the Fréchet distance.

The body-position metrics (g-MPJPE, MPJPE, EE error, E_vel, E_acc, Jerk,
c-slide, several-draw metrics) are defined in :mod:`omg_core.motion.metrics`
and re-exported here, so ``omg eval``, ``omg track`` and the sampler quality
check cannot disagree. Defined here, because they aggregate the simulator's
rules or compare distributions:

=============  ===========================================================  ============
metric         definition                                                   unit
=============  ===========================================================  ============
Fall rate      fraction of sequences that fell (root height / tilt rule)    fraction
J-Limit        fraction of sequences with ``max_{t,j} e > ε = 1e-4`` rad     fraction
FID            Fréchet distance between Gaussians fitted to two feature sets  —
=============  ===========================================================  ============

**Falls** follow the paper's rule (sections/data): a frame is a fall frame
when ``h < 0.20 m``, ``θ > 85°`` or ``(h < 0.35 m and θ > 60°)``; a sequence
has *fallen* when a fall lasts at least 10 consecutive frames or its state
becomes non-finite (a blown-up simulation). The rule itself lives in
:mod:`omg_core.sim.falls`; this module only aggregates it.
The fall rule is imported when a rate is computed: it loads the simulator,
which the body-position metrics do not need.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from omg_core.errors import ConfigError, MotionFormatError
from omg_core.motion.g1 import NUM_JOINTS, QPOS_DIM
from omg_core.motion.metrics import (
    END_EFFECTOR_BODIES,
    ROOT_BODY,
    ContactConfig,
    contact_sliding,
    contact_steps,
    e_acc,
    e_vel,
    ee_error,
    foot_contacts,
    g_mpjpe,
    jerk,
    mpjpe,
    multi_draw_metrics,
    root_relative,
    tracking_metrics,
)

if TYPE_CHECKING:
    from omg_core.sim.falls import FallCriteria

__all__ = [
    "END_EFFECTOR_BODIES",
    "JOINT_LIMIT_EPS",
    "ROOT_BODY",
    "ContactConfig",
    "contact_sliding",
    "contact_steps",
    "e_acc",
    "e_vel",
    "ee_error",
    "fall_rate",
    "foot_contacts",
    "frechet_distance",
    "frechet_distance_from_stats",
    "g_mpjpe",
    "gaussian_statistics",
    "jerk",
    "joint_limit_rate",
    "joint_limit_violated",
    "mpjpe",
    "multi_draw_metrics",
    "root_relative",
    "sequence_fallen",
    "tracking_metrics",
]

JOINT_LIMIT_EPS = 1e-4  # rad, the paper's ε of J-Limit


# --------------------------------------------------------------------------- execution failures


def _qpos_batch(qpos: object, name: str) -> np.ndarray:
    array = np.asarray(qpos, dtype=np.float64)
    if array.ndim == 2:
        array = array[None]  # (T, 36) -> (1, T, 36)
    if array.ndim != 3 or array.shape[-1] != QPOS_DIM:
        raise MotionFormatError(f"{name}: expected qpos of shape (T, {QPOS_DIM}) or (N, T, {QPOS_DIM}), got {tuple(array.shape)}")
    return array


def sequence_fallen(qpos: np.ndarray, criteria: FallCriteria | None = None) -> bool:
    """Whether one sequence ``(T, 36)`` fell: a fall run of >= ``persist_frames`` frames, or a non-finite state."""
    from omg_core.sim.falls import (
        FallCriteria,
        fall_frames,
        first_persistent_run,
        nonfinite_frames,
    )

    criteria = criteria or FallCriteria()
    qpos = np.asarray(qpos, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[-1] != QPOS_DIM:
        raise MotionFormatError(f"sequence_fallen: expected qpos of shape (T, {QPOS_DIM}), got {tuple(qpos.shape)}")
    if nonfinite_frames(qpos).any():
        return True
    return first_persistent_run(fall_frames(qpos, criteria), criteria.persist_frames) is not None


def fall_rate(qpos: np.ndarray | Sequence[np.ndarray], criteria: FallCriteria | None = None) -> float:
    """Fall Rate: ``1/N Σ_i 1[sequence_i fallen]`` over ``(N, T, 36)`` (or a list of ``(T_i, 36)``)."""
    sequences = _sequence_list(qpos, "fall_rate")
    return float(np.mean([sequence_fallen(sequence, criteria) for sequence in sequences]))


def joint_limit_violated(qpos: np.ndarray, joint_limits: np.ndarray, eps: float = JOINT_LIMIT_EPS) -> bool:
    """Whether ``max_{t,j} e_{t,j} > eps`` for one sequence ``(T, 36)``; e is the excess outside the joint range."""
    from omg_core.sim.falls import joint_limit_excess

    excess = joint_limit_excess(np.asarray(qpos, dtype=np.float64), _joint_limits(joint_limits))  # (T, 29)
    with np.errstate(invalid="ignore"):
        return bool((excess > eps).any())


def joint_limit_rate(
    qpos: np.ndarray | Sequence[np.ndarray], joint_limits: np.ndarray, eps: float = JOINT_LIMIT_EPS
) -> float:
    """J-Limit: ``1/N Σ_i 1[max_{t,j} e_{i,t,j} > eps]`` over ``(N, T, 36)`` (or a list of ``(T_i, 36)``)."""
    if not eps >= 0:
        raise ConfigError(f"joint-limit eps must be >= 0, got {eps!r}")
    limits = _joint_limits(joint_limits)
    sequences = _sequence_list(qpos, "joint_limit_rate")
    return float(np.mean([joint_limit_violated(sequence, limits, eps) for sequence in sequences]))


def _joint_limits(joint_limits: np.ndarray) -> np.ndarray:
    limits = np.asarray(joint_limits, dtype=np.float64)
    if limits.shape != (NUM_JOINTS, 2):
        raise ConfigError(f"joint limits: expected shape ({NUM_JOINTS}, 2) [lower, upper] rad, got {limits.shape}")
    return limits


def _sequence_list(qpos: np.ndarray | Sequence[np.ndarray], name: str) -> list[np.ndarray]:
    if isinstance(qpos, np.ndarray) or not isinstance(qpos, Sequence):
        sequences = list(_qpos_batch(qpos, name))
    else:
        sequences = [np.asarray(sequence, dtype=np.float64) for sequence in qpos]
    if not sequences:
        raise ConfigError(f"{name}: no sequences given")
    for index, sequence in enumerate(sequences):
        if sequence.ndim != 2 or sequence.shape[-1] != QPOS_DIM:
            raise MotionFormatError(
                f"{name}: sequence {index}: expected qpos of shape (T, {QPOS_DIM}), got {tuple(sequence.shape)}"
            )
    return sequences


# --------------------------------------------------------------------------- distribution distance


def gaussian_statistics(features: np.ndarray, name: str = "features") -> tuple[np.ndarray, np.ndarray]:
    """Empirical mean ``(D,)`` and covariance ``(D, D)`` (unbiased, ``N − 1``) of features ``(N, D)``."""
    features = np.asarray(features, dtype=np.float64)
    if features.ndim != 2:
        raise MotionFormatError(f"{name}: expected a feature matrix (N, D), got shape {tuple(features.shape)}")
    if features.shape[0] < 2:
        raise ConfigError(f"{name}: a covariance needs at least 2 samples, got {features.shape[0]}")
    if not np.isfinite(features).all():
        row = int(np.flatnonzero(~np.isfinite(features).all(axis=1))[0])
        raise MotionFormatError(f"{name}: sample {row} has non-finite features")
    return features.mean(axis=0), np.cov(features, rowvar=False, ddof=1).reshape(features.shape[1], features.shape[1])


def _psd_sqrt(matrix: np.ndarray) -> np.ndarray:
    """Symmetric square root of a covariance; eigenvalues within ``D · eps · λ_max`` of 0 (round-off) become 0."""
    eigvals, eigvecs = np.linalg.eigh((matrix + matrix.T) / 2)
    tolerance = eigvals.size * np.finfo(np.float64).eps * max(float(np.abs(eigvals).max(initial=0.0)), 1e-300)
    roots = np.sqrt(np.where(eigvals > tolerance, eigvals, 0.0))
    return (eigvecs * roots) @ eigvecs.T


def frechet_distance_from_stats(
    mu_real: np.ndarray, sigma_real: np.ndarray, mu_gen: np.ndarray, sigma_gen: np.ndarray
) -> float:
    """``‖μ_r − μ_g‖² + Tr(Σ_r + Σ_g − 2 (Σ_r Σ_g)^{1/2})``.

    ``Tr (Σ_r Σ_g)^{1/2}`` is the sum of the singular values of
    ``Σ_r^{1/2} Σ_g^{1/2}`` (their squares are the eigenvalues of ``Σ_r Σ_g``),
    which stays exact for the rank-deficient covariances of few samples in many
    dimensions, where a general matrix square root goes complex and the
    symmetric form ``Σ_r^{1/2} Σ_g Σ_r^{1/2}`` squares the condition number.
    """
    mu_real, mu_gen = np.asarray(mu_real, np.float64), np.asarray(mu_gen, np.float64)
    sigma_real, sigma_gen = np.asarray(sigma_real, np.float64), np.asarray(sigma_gen, np.float64)
    dim = mu_real.shape[0]
    if mu_gen.shape != (dim,) or sigma_real.shape != (dim, dim) or sigma_gen.shape != (dim, dim):
        raise MotionFormatError(
            f"Fréchet distance: statistics disagree in dimension: mu {mu_real.shape} / {mu_gen.shape}, "
            f"sigma {sigma_real.shape} / {sigma_gen.shape}"
        )
    trace_sqrt = float(np.linalg.svd(_psd_sqrt(sigma_real) @ _psd_sqrt(sigma_gen), compute_uv=False).sum())
    diff = mu_real - mu_gen
    distance = float(diff @ diff + np.trace(sigma_real) + np.trace(sigma_gen) - 2.0 * trace_sqrt)
    return max(distance, 0.0)  # round-off can leave -1e-15 for identical statistics


def frechet_distance(real: np.ndarray, generated: np.ndarray) -> float:
    """Fréchet distance between Gaussians fitted to real ``(N, D)`` and generated ``(M, D)`` features (FID)."""
    mu_real, sigma_real = gaussian_statistics(real, "real features")
    mu_gen, sigma_gen = gaussian_statistics(generated, "generated features")
    if mu_real.shape != mu_gen.shape:
        raise MotionFormatError(
            f"Fréchet distance: real features are {mu_real.shape[0]}-D, generated {mu_gen.shape[0]}-D"
        )
    return frechet_distance_from_stats(mu_real, sigma_real, mu_gen, sigma_gen)
