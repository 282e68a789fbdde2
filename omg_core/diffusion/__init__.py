"""Diffusion: cosine schedule, x0-prediction loss, DDIM scheduler, guidance, sampling loop."""

from __future__ import annotations

from omg_core.conditioning import HISTORY_KEY  # re-exported: the history key is shared vocabulary
from omg_core.diffusion.guidance import (
    DEFAULT_GUIDANCE_SCALE,
    GlobalGuidanceConfig,
    Guidance,
    GuidanceConfig,
    GuidancePlan,
    ModalityGuidanceConfig,
    ModelFn,
    NoGuidanceConfig,
)
from omg_core.diffusion.loss import x0_mse
from omg_core.diffusion.sampling import SamplingCallback, X0Projection, X0Range, clip_x0, ddim_sample
from omg_core.diffusion.schedule import CosineSchedule, ScheduleConfig
from omg_core.diffusion.scheduler import DDIMScheduler

__all__ = [
    "CosineSchedule",
    "ScheduleConfig",
    "DDIMScheduler",
    "Guidance",
    "GuidanceConfig",
    "GuidancePlan",
    "NoGuidanceConfig",
    "GlobalGuidanceConfig",
    "ModalityGuidanceConfig",
    "DEFAULT_GUIDANCE_SCALE",
    "HISTORY_KEY",
    "ModelFn",
    "x0_mse",
    "ddim_sample",
    "clip_x0",
    "SamplingCallback",
    "X0Projection",
    "X0Range",
]
