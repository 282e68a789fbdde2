"""``omg eval --task human_ref``: motion retargeting from a human reference (paper table: reconstruction errors).

Windows qualify when the dataset stores a human reference over their whole
future; the model is conditioned on those world-frame joints. The task's
columns are the reconstruction errors against the window's real future and the
tracker's errors against the target motion.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from omg_core.plugins.eval_columns import FAILURE_COLUMNS, PHYSICAL_COLUMNS, Column, tracker_columns
from omg_core.plugins.eval_task import EvalTask, TaskContext

__all__ = ["HumanRefTask"]


class HumanRefTask(EvalTask):
    name = "human_ref"
    modality = "human_ref"
    num_samples = 512
    condition = "a human reference over the whole future"

    @property
    def columns(self) -> list[Column]:
        return [
            Column("mpjpe_mm", "MPJPE", "lower", unit="mm"),
            Column("g_mpjpe_mm", "g-MPJPE", "lower", unit="mm"),
            Column("ee_error_mm", "EE Error", "lower", unit="mm"),
            Column("e_vel_mm", "E_vel", "lower", unit="mm/frame"),
            Column("e_acc_mm", "E_acc", "lower", unit="mm/frame^2"),
            *PHYSICAL_COLUMNS,
            *tracker_columns("Target "),
            *FAILURE_COLUMNS,
        ]

    def inputs(self, sample: Any, context: TaskContext, future_qpos: np.ndarray) -> dict[str, Any]:
        joints, _ = context.signal(sample, "human")  # (H, 66) world frame, the stored signal
        joints = joints.astype(np.float64).reshape(joints.shape[0], -1, 3)  # (H, 66) -> (H, 22, 3)
        return {"human_ref": {"joints": joints, "fps": context.fps}}
