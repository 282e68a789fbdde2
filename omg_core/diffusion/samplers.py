"""Samplers by name: which scheduler, how many steps, which timesteps, and where CFG runs.

A :class:`SamplerConfig` is what a user picks (``--sampler dpmpp_2m --steps 10``)
and what a motion file's meta records; :func:`make_scheduler` builds the scheduler
object (``set_timesteps`` / ``step`` / ``add_noise``, the diffusers surface).

=============  ===================================================================
``ddim``       DDIM, eta = 0 (:class:`DDIMScheduler`): the paper's sampler, 50 steps
``dpmpp_2m``   DPM-Solver++(2M) (:class:`DPMSolverMultistepScheduler`): second order,
               one denoiser call per step like DDIM, for 10-25 steps
=============  ===================================================================

``guidance_interval = (low, high)`` applies classifier-free guidance only at the
steps whose timestep ``t`` lies in ``[low, high]`` (Kynkäänniemi et al., 2024,
"Applying guidance in a limited interval"); the other steps run the one
conditional branch (every given modality kept), which halves the work of a
2-branch step. None: guidance at every step.
"""

from __future__ import annotations

from typing import Literal, Protocol

import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator
from torch import Tensor

from omg_core.diffusion.dpm_solver import DPMSolverMultistepScheduler
from omg_core.diffusion.schedule import CosineSchedule
from omg_core.diffusion.scheduler import DDIMScheduler
from omg_core.errors import ConfigError

__all__ = [
    "SAMPLER_NAMES",
    "SamplerConfig",
    "SamplerName",
    "Scheduler",
    "make_scheduler",
    "parse_guidance_interval",
    "parse_sampler",
    "sampler_config",
]

SamplerName = Literal["ddim", "dpmpp_2m"]
SAMPLER_NAMES: tuple[str, ...] = ("ddim", "dpmpp_2m")
Spacing = Literal["leading", "official", "linspace"]
_SPACINGS: dict[str, tuple[str, ...]] = {"ddim": ("leading", "official"), "dpmpp_2m": ("linspace", "official", "leading")}


class Scheduler(Protocol):
    """What the sampling loops need from a scheduler (DDIM, DPM-Solver++, ...)."""

    timesteps: Tensor
    num_inference_steps: int | None

    def set_timesteps(self, num_inference_steps: int, device: torch.device | str | None = None) -> None: ...

    def step(
        self, x0_pred: Tensor, t: Tensor | int, x_t: Tensor, *, generator: torch.Generator | None = None
    ) -> Tensor: ...

    def add_noise(self, x0: Tensor, noise: Tensor, t: Tensor | int) -> Tensor: ...


class SamplerConfig(BaseModel):
    """One sampler setting (see the module docstring)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: SamplerName = Field("ddim", description="'ddim' or 'dpmpp_2m' (DPM-Solver++(2M)).")
    steps: int = Field(50, ge=1, le=1000, description="Denoising steps (one denoiser call per step and CFG branch).")
    timestep_spacing: Spacing | None = Field(
        None,
        description="'leading', 'official' (round(k·999/(n−1))) or 'linspace' (dpmpp_2m only); None: the sampling "
        "profile's for DDIM, 'official' for dpmpp_2m.",
    )
    guidance_interval: tuple[int, int] | None = Field(
        None, description="CFG only at timesteps in [low, high] (0..999); other steps run the conditional branch."
    )

    @model_validator(mode="after")
    def _check(self) -> SamplerConfig:
        if self.timestep_spacing is not None and self.timestep_spacing not in _SPACINGS[self.name]:
            raise ValueError(
                f"sampler {self.name!r} takes timestep_spacing {' or '.join(map(repr, _SPACINGS[self.name]))}, "
                f"got {self.timestep_spacing!r}"
            )
        if self.guidance_interval is not None:
            low, high = self.guidance_interval
            if not 0 <= low <= high:
                raise ValueError(f"guidance_interval (low, high) needs 0 <= low <= high, got {self.guidance_interval}")
        return self

    def spacing(self, profile_spacing: str = "leading") -> str:
        """The timestep spacing this sampler uses under a profile whose DDIM spacing is ``profile_spacing``."""
        if self.timestep_spacing is not None:
            return self.timestep_spacing
        return profile_spacing if self.name == "ddim" else "official"

    def guided_at(self, t: int) -> bool:
        """Whether CFG runs at timestep ``t``."""
        if self.guidance_interval is None:
            return True
        low, high = self.guidance_interval
        return low <= t <= high

    def describe(self) -> str:
        """A short label, e.g. ``dpmpp_2m-10(official)+cfg[0,600]``."""
        text = f"{self.name}-{self.steps}"
        if self.timestep_spacing is not None:
            text += f"({self.timestep_spacing})"
        if self.guidance_interval is not None:
            text += f"+cfg[{self.guidance_interval[0]},{self.guidance_interval[1]}]"
        return text


def parse_guidance_interval(text: str | None) -> tuple[int, int] | None:
    """``"0,600"`` -> (0, 600); None or ``""`` -> None."""
    if text is None or not text.strip():
        return None
    parts = [part.strip() for part in text.split(",")]
    try:
        low, high = (int(part) for part in parts)
    except ValueError:
        raise ConfigError(f"guidance interval {text!r}: expected LOW,HIGH timesteps, e.g. 0,600") from None
    if not 0 <= low <= high:
        raise ConfigError(f"guidance interval {text!r}: needs 0 <= LOW <= HIGH")
    return low, high


def parse_sampler(text: str) -> SamplerConfig:
    """``NAME[-STEPS][:SPACING][@LOW-HIGH]``, e.g. ``dpmpp_2m-10:official@0-700`` or ``ddim``."""
    spec, _, interval = text.strip().partition("@")
    spec, _, spacing = spec.partition(":")
    name, dash, steps = spec.rpartition("-")
    if not dash:
        name, steps = spec, ""
    if name not in SAMPLER_NAMES:
        raise ConfigError(
            f"sampler {text!r}: unknown sampler {name!r}; expected NAME[-STEPS][:SPACING][@LOW-HIGH] with NAME one of "
            f"{', '.join(SAMPLER_NAMES)}"
        )
    try:
        return SamplerConfig(
            name=name,
            steps=int(steps) if steps else _DEFAULT_STEPS[name],
            timestep_spacing=spacing or None,
            guidance_interval=parse_guidance_interval(interval.replace("-", ",")) if interval else None,
        )
    except ValueError as error:  # int() or pydantic
        raise ConfigError(f"sampler {text!r}: {error}") from error


def sampler_config(
    sampler: str | SamplerConfig | None,
    *,
    steps: int | None = None,
    default: SamplerConfig | None = None,
    guidance_interval: tuple[int, int] | None = None,
) -> SamplerConfig:
    """Resolve a user's ``sampler`` (name, config or None: ``default``) with optional ``steps`` / interval overrides."""
    base = default if default is not None else SamplerConfig()
    if sampler is None:
        config = base
    elif isinstance(sampler, SamplerConfig):
        config = sampler
    elif isinstance(sampler, str):
        if sampler not in SAMPLER_NAMES:
            raise ConfigError(f"unknown sampler {sampler!r}; expected one of {', '.join(SAMPLER_NAMES)}")
        # A bare name keeps the default's settings when it names the default's sampler, else its own defaults.
        config = base if sampler == base.name else SamplerConfig(name=sampler, steps=_DEFAULT_STEPS[sampler])
    else:
        raise ConfigError(f"sampler: expected a name ({', '.join(SAMPLER_NAMES)}) or a SamplerConfig, got {sampler!r}")
    update: dict[str, object] = {}
    if steps is not None:
        if isinstance(steps, bool) or not isinstance(steps, int) or not 1 <= steps <= 1000:
            raise ConfigError(f"steps must be a positive int (at most 1000), got {steps!r}")
        update["steps"] = steps
    if guidance_interval is not None:
        update["guidance_interval"] = guidance_interval
    if not update:
        return config
    try:
        return SamplerConfig.model_validate({**config.model_dump(), **update})
    except ValueError as error:
        raise ConfigError(f"invalid sampler settings: {error}") from error


_DEFAULT_STEPS = {"ddim": 50, "dpmpp_2m": 10}


def make_scheduler(
    config: SamplerConfig, *, profile_spacing: str = "leading", schedule: CosineSchedule | None = None
) -> Scheduler:
    """The scheduler object of ``config`` (timesteps not yet set)."""
    spacing = config.spacing(profile_spacing)
    if config.name == "ddim":
        if spacing not in ("leading", "official"):
            raise ConfigError(f"DDIM takes timestep_spacing 'leading' or 'official', got {spacing!r}")
        return DDIMScheduler(schedule, timestep_spacing=spacing)  # type: ignore[arg-type]
    return DPMSolverMultistepScheduler(schedule, timestep_spacing=spacing)  # type: ignore[arg-type]
