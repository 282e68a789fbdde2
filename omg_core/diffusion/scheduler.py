"""DDIM sampling steps for an x0-predicting denoiser (Song et al., 2020).

The surface mirrors diffusers' schedulers (``set_timesteps``, ``timesteps``,
``step``, ``add_noise``) and matches ``diffusers.DDIMScheduler(
beta_schedule="squaredcos_cap_v2", prediction_type="sample",
clip_sample=False, set_alpha_to_one=True, timestep_spacing="leading",
steps_offset=0)`` numerically (tests/test_diffusion.py checks it).

``set_alpha_to_one=True`` is the paper-standard choice: after the last
inference timestep the chain steps to ``abar = 1`` (no noise), so the final
sample *is* the model's x0 prediction, as in the reference DDIM
implementation. diffusers' alternative (``abar_prev = abar_0``) would leave
``sqrt(1 - abar_0)`` of predicted noise in the output.

``timestep_spacing="official"`` reproduces the official OMG release's sampler
instead: timesteps ``round(k·(T−1)/(n−1))`` (999, 979, ..., 20, 0 for 50 of
1000; its ``test_timestep_respacing="n"``) and the cumulative alphas *of the
respaced chain* as the release computes them — its float32 cosine betas
(clamped to [1e-5, 0.999]), re-derived for the kept timesteps in float64, cast
to float32 and multiplied up in float32 (they differ from the base table in
the last digits).

Step coefficients are computed in float64 from these tables and applied in the
sample's dtype:

    eps_hat = (x_t - sqrt(abar_t) x0_hat) / sqrt(1 - abar_t)
    x_prev  = sqrt(abar_prev) x0_hat + sqrt(1 - abar_prev - sigma^2) eps_hat + sigma z
    sigma   = eta * sqrt((1 - abar_prev) / (1 - abar_t) * (1 - abar_t / abar_prev))
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from torch import Tensor

from omg_core.conditioning import ModelInputError
from omg_core.diffusion.schedule import CosineSchedule
from omg_core.errors import ConfigError

__all__ = ["DDIMScheduler", "TimestepSpacing", "official_timesteps", "official_respaced_alphas_cumprod"]

TimestepSpacing = Literal["leading", "official"]


def official_timesteps(num_train_timesteps: int, num_inference_steps: int) -> list[int]:
    """The release's ``_space_timesteps(T, "n")``: ``round`` of a float stride accumulated from 0 (ascending)."""
    if num_inference_steps == 1:
        return [0]
    stride = (num_train_timesteps - 1) / (num_inference_steps - 1)
    position, steps = 0.0, []
    for _ in range(num_inference_steps):
        steps.append(round(position))
        position += stride
    return sorted(set(steps))


def official_respaced_alphas_cumprod(num_train_timesteps: int, timesteps: list[int]) -> list[float]:
    """The release's ``sample_alphas_cumprod`` for ascending ``timesteps`` (float32 values, as Python floats)."""
    steps = torch.arange(num_train_timesteps + 1, dtype=torch.float64)
    alphas = torch.cos(((steps / num_train_timesteps) + 0.008) / 1.008 * math.pi / 2) ** 2
    alphas = alphas / alphas[0]
    betas = (1 - alphas[1:] / alphas[:-1]).clamp(1e-5, 0.999).float()  # the release's make_beta_schedule
    cumulative = torch.cumprod(1.0 - betas.double(), dim=0)
    kept, previous = [], torch.tensor(1.0, dtype=torch.float64)
    for t in timesteps:
        kept.append(1.0 - cumulative[t] / previous)
        previous = cumulative[t]
    respaced = torch.stack(kept).float()
    return torch.cumprod(1.0 - respaced, dim=0).tolist()


class DDIMScheduler:
    """DDIM over a :class:`CosineSchedule`.

    schedule: the training noise schedule (default: 1000-step cosine).
    eta: stochasticity; 0 (default, the paper's setting) is deterministic DDIM,
        1 is DDPM-like ancestral sampling. With eta > 0 each step draws fresh
        noise from the ``generator`` given to :meth:`step`.
    """

    def __init__(
        self,
        schedule: CosineSchedule | None = None,
        *,
        eta: float = 0.0,
        timestep_spacing: TimestepSpacing = "leading",
    ) -> None:
        if not (math.isfinite(eta) and eta >= 0.0):
            raise ConfigError(f"eta must be a finite number >= 0, got {eta}")
        if timestep_spacing not in ("leading", "official"):
            raise ConfigError(f"timestep_spacing must be 'leading' or 'official', got {timestep_spacing!r}")
        self.schedule = schedule if schedule is not None else CosineSchedule()
        self.eta = float(eta)
        self.timestep_spacing: TimestepSpacing = timestep_spacing
        self.num_inference_steps: int | None = None
        # Per inference timestep: its abar and the timestep after it (-1: the clean end, abar = 1).
        self._abar: dict[int, float] = {}
        self._next: dict[int, int] = {}
        # Before set_timesteps, every training timestep in descending order (as diffusers).
        self.timesteps: Tensor = torch.arange(self.num_train_timesteps - 1, -1, -1, dtype=torch.long)

    @property
    def num_train_timesteps(self) -> int:
        return self.schedule.num_train_timesteps

    def __repr__(self) -> str:
        return (
            f"DDIMScheduler({self.schedule!r}, eta={self.eta}, timestep_spacing={self.timestep_spacing!r}, "
            f"num_inference_steps={self.num_inference_steps})"
        )

    def set_timesteps(self, num_inference_steps: int = 50, device: torch.device | str | None = None) -> None:
        """Choose the inference timesteps.

        "leading" (offset 0): with ``k = T // num_inference_steps`` the timesteps are
        ``(n-1)k, ..., k, 0``: e.g. 980, 960, ..., 0 for 50 of 1000 steps. "official":
        ``round(k·(T−1)/(n−1))`` descending, e.g. 999, 979, ..., 20, 0.
        """
        if isinstance(num_inference_steps, bool) or not isinstance(num_inference_steps, int):
            raise ConfigError(f"num_inference_steps must be an int, got {type(num_inference_steps).__name__}")
        if not 1 <= num_inference_steps <= self.num_train_timesteps:
            raise ConfigError(
                f"num_inference_steps must be in [1, {self.num_train_timesteps}] "
                f"(the schedule's num_train_timesteps), got {num_inference_steps}"
            )
        self.num_inference_steps = num_inference_steps
        if self.timestep_spacing == "official":
            ascending = official_timesteps(self.num_train_timesteps, num_inference_steps)
            abar = official_respaced_alphas_cumprod(self.num_train_timesteps, ascending)
        else:
            stride = self.num_train_timesteps // num_inference_steps
            ascending = [k * stride for k in range(num_inference_steps)]
            abar = [self.schedule.alpha_cumprod(t) for t in ascending]
        self._abar = dict(zip(ascending, abar))
        self._next = {t: (ascending[i - 1] if i > 0 else -1) for i, t in enumerate(ascending)}
        self.timesteps = torch.tensor(ascending[::-1], dtype=torch.long, device=device)

    def previous_timestep(self, t: int) -> int:
        """The timestep one inference step after ``t``; -1 means the clean end (abar = 1)."""
        if self.num_inference_steps is None:
            raise ConfigError("call set_timesteps(num_inference_steps) before stepping the DDIM scheduler")
        if t not in self._next:
            raise ModelInputError(f"timestep {t} is not one of this scheduler's inference timesteps")
        return self._next[t]

    def _coefficients(self, t: int) -> tuple[float, float, float]:
        """(c_x0, c_xt, sigma) in float64 with ``x_prev = c_x0 x0 + c_xt x_t + sigma z``."""
        t_prev = self.previous_timestep(t)
        abar_t = self._abar[t]
        abar_prev = self._abar[t_prev] if t_prev >= 0 else 1.0
        variance = (1.0 - abar_prev) / (1.0 - abar_t) * (1.0 - abar_t / abar_prev)
        sigma = self.eta * math.sqrt(max(variance, 0.0))
        # Weight of eps_hat; clamp against a -1e-17 from rounding when eta = 1.
        direction = math.sqrt(max(1.0 - abar_prev - sigma**2, 0.0))
        c_xt = direction / math.sqrt(1.0 - abar_t)
        c_x0 = math.sqrt(abar_prev) - c_xt * math.sqrt(abar_t)
        return c_x0, c_xt, sigma

    def step(
        self,
        x0_pred: Tensor,
        t: Tensor | int,
        x_t: Tensor,
        *,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
    ) -> Tensor:
        """One DDIM step from ``x_t`` at timestep ``t`` given the model's ``x0_pred``.

        x0_pred, x_t: same shape [B, ...]; t: an int or a 0-dim integer tensor
        (one timestep for the whole batch, as in sampling). With eta > 0 the
        added noise is ``noise`` if given, else drawn from ``generator``.
        Returns x_prev with x_t's shape and dtype.
        """
        if x0_pred.shape != x_t.shape:
            raise ModelInputError(f"x0_pred has shape {list(x0_pred.shape)}, expected x_t's shape {list(x_t.shape)}")
        if isinstance(t, Tensor):
            if t.numel() != 1 or t.is_floating_point() or t.dtype == torch.bool:
                raise ModelInputError(
                    "DDIM step takes one integer timestep for the batch, "
                    f"got a {t.dtype} tensor of shape {list(t.shape)}"
                )
            t = int(t.item())
        elif isinstance(t, bool) or not isinstance(t, int):
            raise ModelInputError(f"timestep must be an int or a 0-dim integer tensor, got {type(t).__name__}")
        c_x0, c_xt, sigma = self._coefficients(t)
        x_prev = c_x0 * x0_pred + c_xt * x_t
        if self.eta > 0.0:
            if noise is not None and generator is not None:
                raise ConfigError("pass either noise or generator to DDIMScheduler.step, not both")
            if noise is None:
                # Drawn at every step (even where sigma = 0) so that a seeded run
                # consumes the generator exactly like diffusers does.
                noise = torch.randn(x_t.shape, generator=generator, device=x_t.device, dtype=x_t.dtype)
            elif noise.shape != x_t.shape:
                raise ModelInputError(f"noise has shape {list(noise.shape)}, expected x_t's shape {list(x_t.shape)}")
            x_prev = x_prev + sigma * noise
        return x_prev

    def add_noise(self, x0: Tensor, noise: Tensor, t: Tensor | int) -> Tensor:
        """The forward process of the underlying schedule (see :meth:`CosineSchedule.add_noise`)."""
        return self.schedule.add_noise(x0, noise, t)
