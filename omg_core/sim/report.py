"""What ``omg track`` reports: execution outcome plus tracking / physical metrics of one clip."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from omg_core.sim.executor import ExecutionResult
from omg_core.sim.metrics import tracking_metrics
from omg_core.sim.soles import sole_points_for_qpos

if TYPE_CHECKING:
    from omg_core.motion.g1 import G1

__all__ = ["body_positions", "tracking_report"]


def body_positions(robot: G1, qpos: np.ndarray) -> np.ndarray:
    """(T, 30, 3) FK body positions of a qpos36 trajectory with the robot's own FK (NaN rows stay NaN)."""
    qpos = np.asarray(qpos, dtype=np.float64)
    finite = np.isfinite(qpos).all(axis=1)
    out = np.full((qpos.shape[0], 30, 3), np.nan)
    if finite.any():
        out[finite] = robot.fk(qpos[finite])
    return out


def tracking_report(result: ExecutionResult, robot: G1) -> dict[str, Any]:
    """Summary of an execution plus MPJPE / g-MPJPE / E_vel / E_acc / jerk / c-slide (JSON-ready).

    Metrics compare FK body positions of the executed trajectory with the
    tracked reference (the reference after the executor's ground shift, so
    the two share a floor); c-slide uses the robot's sole corners with the
    floor at z = 0 of the simulation.
    """
    executed_bodies = body_positions(robot, result.qpos)
    reference_bodies = body_positions(robot, result.reference_qpos)
    metrics = tracking_metrics(
        executed_bodies,
        reference_bodies,
        result.fps,
        executed_sole_points=sole_points_for_qpos(robot, result.qpos),
        reference_sole_points=sole_points_for_qpos(robot, result.reference_qpos),
        ground_height_m=result.config.criteria.ground_height_m,
    )
    report = result.summary()
    report["metrics"] = {key: (None if not np.isfinite(value) else float(value)) for key, value in metrics.items()}
    return report
