"""Tracking and physical-plausibility metrics for ``omg track`` (paper, app/exp_details, "Shared Evaluation Metrics").

The definitions live in one place, :mod:`omg_core.motion.metrics` (``omg eval``
and the sampler quality check use the same functions); this module re-exports
the ones the simulator's reports use, so ``omg track`` and ``omg eval`` can never
disagree:

- ``g_mpjpe`` / ``mpjpe``: global / root-relative body position error (mm);
- ``e_vel`` / ``e_acc``: error of first / second finite differences (mm/frame, mm/frame²);
- ``jerk``: mean ‖p[t+3] − 3p[t+2] + 3p[t+1] − p[t]‖ · fps³ (m/s³);
- ``foot_contacts`` / ``contact_sliding``: the per-frame foot height test and c-slide (m/s);
- ``tracking_metrics``: all of them for one executed clip vs its reference, JSON-ready.

Inputs are world body positions ``(T, J, 3)`` (or batches ``(B, T, J, 3)``) in
metres; frames with non-finite positions are left out of every mean.
"""

from __future__ import annotations

from omg_core.motion.metrics import (
    contact_sliding,
    e_acc,
    e_vel,
    foot_contacts,
    g_mpjpe,
    jerk,
    mpjpe,
    tracking_metrics,
)

__all__ = [
    "contact_sliding",
    "e_acc",
    "e_vel",
    "foot_contacts",
    "g_mpjpe",
    "jerk",
    "mpjpe",
    "tracking_metrics",
]
