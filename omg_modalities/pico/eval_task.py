"""``omg eval --task pico``: VR teleoperation from G1-proxy Pico devices (paper table plus the keypoint error).

Every window qualifies: the inputs are the headset and controller poses a G1
would give wearing the devices over its real future (G1 proxy devices, see
``docs/modalities/pico.md``); ``kp_error_mm`` compares those devices on the
generated motion with the real ones.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from omg_core.eval import metrics as shared
from omg_core.plugins.eval_columns import FAILURE_COLUMNS, PHYSICAL_COLUMNS, Column, tracker_columns
from omg_core.motion.proxy_devices import proxy_device_poses
from omg_core.plugins.eval_task import EvalTask, TaskContext, TaskMetrics

__all__ = ["PicoTask"]


class PicoTask(EvalTask):
    name = "pico"
    modality = "pico"
    num_samples = 512
    condition = "any window"

    @property
    def columns(self) -> list[Column]:
        return [
            Column("mpjpe_mm", "MPJPE", "lower", unit="mm"),
            Column("g_mpjpe_mm", "g-MPJPE", "lower", unit="mm"),
            Column("e_vel_mm", "E_vel", "lower", unit="mm/frame"),
            Column("e_acc_mm", "E_acc", "lower", unit="mm/frame^2"),
            Column("kp_error_mm", "KP Error", "lower", unit="mm"),
            Column("ee_error_mm", "EE Error", "lower", unit="mm"),
            *PHYSICAL_COLUMNS,
            *tracker_columns("Target "),
            *FAILURE_COLUMNS,
        ]

    def eligible(self, batch: Any) -> np.ndarray:
        return np.ones(len(batch["clip"]), dtype=bool)  # inputs come from the motion itself

    def inputs(self, sample: Any, context: TaskContext, future_qpos: np.ndarray) -> dict[str, Any]:
        return {"pico": {"keypoints": proxy_device_poses(future_qpos, context.g1), "fps": context.fps}}

    def metrics(self, motions: np.ndarray, context: TaskContext, state: Any) -> TaskMetrics:
        g1 = context.g1
        devices = np.stack([proxy_device_poses(q, g1)[..., :3] for q in motions])  # (N, H, 3, 3)
        devices_true = np.stack([proxy_device_poses(q, g1)[..., :3] for q in context.truth])
        return TaskMetrics({"kp_error_mm": shared.g_mpjpe(devices, devices_true)})
