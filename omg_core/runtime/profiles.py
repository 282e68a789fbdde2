"""Sampling profiles: what generation does by default for a checkpoint (``config.json: sampling_profile``).

``omg`` is ours: 10-step DDIM on the official timestep rule with CFG below t = 700 (chosen by measured
quality, docs/runtime.md; ``steps=N`` keeps that rule and interval, ``sampler=`` picks another), every step's x0 kept in the training data's
range when the normalizer knows it, seam blending and temporal ensembling of overlapping plans, the
checkpoint's recommended guidance, and the paper's guidance defaults (one global scale for a lone
modality). ``official`` is the release's ``MotionGenerator.generate``: timesteps ``round(k·999/49)`` and
its respaced alphas, per-modality guidance with each modality's default (text 2.5, audio 1.0, human
reference 1.0) whenever no scale is given, the random stream of the release (one ``randn`` per plan for
x_T, then the 49 draws its ``eta = 0`` sampler discards, so a seed gives the release's noise), and none
of our extras. Every setting can still be asked for per call (e.g. ``seam_blend_frames=8``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from omg_core.diffusion.samplers import SamplerConfig
from omg_core.diffusion.scheduler import TimestepSpacing
from omg_core.errors import ConfigError

__all__ = ["PROFILES", "ProfileName", "SamplingProfile", "sampling_profile"]

ProfileName = Literal["omg", "official"]


@dataclass(frozen=True)
class SamplingProfile:
    """The defaults of one profile (see the module docstring)."""

    name: ProfileName
    seam_blend_frames: int
    ensemble_decay: float
    clip_x0: bool | None  # None: on when the normalizer has a data range
    recommended_guidance: bool  # use the checkpoint's recommended_guidance
    lone_modality_global: bool  # a lone modality without scales gets the global 2.5, else per-modality defaults
    timestep_spacing: TimestepSpacing
    discard_step_noise: bool  # consume steps - 1 draws per plan after x_T, as the release's sampler does
    sampler: SamplerConfig = SamplerConfig()  # the default sampler (name, steps, spacing, guidance interval)


PROFILES: dict[str, SamplingProfile] = {
    "omg": SamplingProfile(
        "omg",
        seam_blend_frames=8,
        ensemble_decay=0.5,
        clip_x0=None,
        recommended_guidance=True,
        lone_modality_global=True,
        timestep_spacing="leading",
        discard_step_noise=False,
        # Chosen by the held-out quality table of docs/runtime.md ("Few-step sampling"): 10 DDIM steps on the
        # official timestep rule stayed within 5 % of 50-step DDIM on GT MPJPE, jerk and foot sliding (DPM-Solver++
        # did not on foot sliding), and CFG only below t = 700 kept that while skipping 3 of 10 null branches.
        sampler=SamplerConfig(name="ddim", steps=10, timestep_spacing="official", guidance_interval=(0, 700)),
    ),
    "official": SamplingProfile(
        "official",
        seam_blend_frames=0,
        ensemble_decay=math.inf,
        clip_x0=False,
        recommended_guidance=False,
        lone_modality_global=False,
        timestep_spacing="official",
        discard_step_noise=True,
    ),
}


def sampling_profile(name: str) -> SamplingProfile:
    try:
        return PROFILES[name]
    except KeyError:
        raise ConfigError(f"unknown sampling profile {name!r}; expected one of {', '.join(PROFILES)}") from None
