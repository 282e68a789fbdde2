"""DPM-Solver++(2M) for an x0-predicting denoiser (Lu et al., 2022, "DPM-Solver++", algorithm 2).

A multistep second-order solver of the diffusion ODE in the data-prediction
form: each step reuses the previous step's x0 prediction, so it costs one
denoiser evaluation like DDIM but is second-order accurate, which is what lets
a plan take 10 steps instead of 50. With ``sigma_t = sqrt((1 - abar_t) / abar_t)``,
``alpha_t = 1 / sqrt(1 + sigma_t^2)``, ``lambda_t = log(alpha_t / (alpha_t sigma_t))``
and ``h = lambda_next - lambda_t``:

    first order (the first step and the last):  x_next = (s_next / s_t) x_t - a_next (e^-h - 1) D0
    second order (midpoint):                    x_next = ... - 0.5 a_next (e^-h - 1) D1,
                                                D0 = x0_t, D1 = (x0_t - x0_prev) / r, r = h_prev / h

where ``s = alpha * sigma`` is the noise std of x_t. The last step goes to
``sigma = 0`` (the clean sample) with the first-order update, so the final
sample is that step's x0 prediction, as with our DDIM's ``abar = 1`` end.

The surface is the one of :class:`~omg_core.diffusion.DDIMScheduler`
(``set_timesteps``, ``timesteps``, ``step(x0_pred, t, x_t)``, ``add_noise``)
and the numbers are those of ``diffusers.DPMSolverMultistepScheduler(
beta_schedule="squaredcos_cap_v2", prediction_type="sample",
algorithm_type="dpmsolver++", solver_order=2, solver_type="midpoint",
lower_order_final=True, final_sigmas_type="zero")`` (tests/test_samplers.py
checks them to 1e-5 on a fixed model and noise). Coefficients are computed in
float64 from our cosine table (diffusers: float32); the update runs in float32.

Timestep spacings (``timestep_spacing``):

- ``"linspace"`` (diffusers' default for this scheduler): ``round(linspace(0, T-1, n+1))`` without 0,
  descending: 999, 899, ..., 100 for 10 of 1000 — the last model call is at t ≈ T/n;
- ``"official"``: the release's rule ``round(k·(T−1)/(n−1))``, 999 ... 0 — the last call is at t = 0;
- ``"leading"``: ``k·(T // n)``, (n−1)·(T//n) ... 0 (our DDIM default's timesteps).
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from torch import Tensor

from omg_core.conditioning import ModelInputError
from omg_core.diffusion.schedule import CosineSchedule
from omg_core.diffusion.scheduler import official_timesteps
from omg_core.errors import ConfigError

__all__ = ["DPMSolverMultistepScheduler", "DPMSpacing", "solver_timesteps"]

DPMSpacing = Literal["linspace", "official", "leading"]
_SPACINGS = ("linspace", "official", "leading")


def solver_timesteps(spacing: str, num_train_timesteps: int, num_inference_steps: int) -> list[int]:
    """The inference timesteps of ``spacing``, descending (see the module docstring)."""
    T, n = num_train_timesteps, num_inference_steps
    if spacing == "official":
        return official_timesteps(T, n)[::-1]
    if spacing == "leading":
        stride = T // n
        return [k * stride for k in range(n)][::-1]
    if spacing == "linspace":
        # numpy's linspace(0, T-1, n+1).round()[::-1][:-1]: round half to even, as numpy does.
        step = (T - 1) / n
        points = [round(i * step) for i in range(n + 1)]
        points[-1] = T - 1
        steps = sorted(set(points[1:]), reverse=True)
        return steps
    raise ConfigError(f"timestep_spacing must be one of {', '.join(_SPACINGS)}, got {spacing!r}")


class DPMSolverMultistepScheduler:
    """DPM-Solver++(2M) over a :class:`CosineSchedule` for x0 predictions (deterministic).

    Stateful: every :meth:`step` remembers its x0 prediction for the next one, so the
    steps of a chain must be taken in the order of :attr:`timesteps`;
    :meth:`set_timesteps` starts a new chain.
    """

    order = 2

    def __init__(self, schedule: CosineSchedule | None = None, *, timestep_spacing: DPMSpacing = "linspace") -> None:
        if timestep_spacing not in _SPACINGS:
            raise ConfigError(f"timestep_spacing must be one of {', '.join(_SPACINGS)}, got {timestep_spacing!r}")
        self.schedule = schedule if schedule is not None else CosineSchedule()
        self.timestep_spacing: DPMSpacing = timestep_spacing
        self.num_inference_steps: int | None = None
        self.timesteps: Tensor = torch.arange(self.num_train_timesteps - 1, -1, -1, dtype=torch.long)
        self._sigmas: list[float] = []  # per inference step, then the final 0
        self._index: dict[int, int] = {}
        self._step_index = 0
        self._previous_x0: Tensor | None = None

    @property
    def num_train_timesteps(self) -> int:
        return self.schedule.num_train_timesteps

    def __repr__(self) -> str:
        return (
            f"DPMSolverMultistepScheduler({self.schedule!r}, timestep_spacing={self.timestep_spacing!r}, "
            f"num_inference_steps={self.num_inference_steps})"
        )

    def set_timesteps(self, num_inference_steps: int = 10, device: torch.device | str | None = None) -> None:
        """Choose the inference timesteps and start a new chain."""
        if isinstance(num_inference_steps, bool) or not isinstance(num_inference_steps, int):
            raise ConfigError(f"num_inference_steps must be an int, got {type(num_inference_steps).__name__}")
        if not 1 <= num_inference_steps <= self.num_train_timesteps:
            raise ConfigError(
                f"num_inference_steps must be in [1, {self.num_train_timesteps}] "
                f"(the schedule's num_train_timesteps), got {num_inference_steps}"
            )
        descending = solver_timesteps(self.timestep_spacing, self.num_train_timesteps, num_inference_steps)
        self.set_custom_timesteps(descending, device=device)
        self.num_inference_steps = num_inference_steps

    def set_custom_timesteps(self, timesteps: list[int], device: torch.device | str | None = None) -> None:
        """Use these (strictly descending, in-range) training timesteps as the chain."""
        steps = [int(t) for t in timesteps]
        if not steps or any(a <= b for a, b in zip(steps, steps[1:])):
            raise ConfigError(f"timesteps must be a non-empty strictly descending list, got {steps}")
        if steps[0] >= self.num_train_timesteps or steps[-1] < 0:
            raise ConfigError(f"timesteps must lie in [0, {self.num_train_timesteps - 1}], got {steps}")
        abar = [self.schedule.alpha_cumprod(t) for t in steps]
        self._sigmas = [math.sqrt((1.0 - a) / a) for a in abar] + [0.0]
        self._index = {t: i for i, t in enumerate(steps)}
        self.timesteps = torch.tensor(steps, dtype=torch.long, device=device)
        self.num_inference_steps = len(steps)
        self._step_index = 0
        self._previous_x0 = None

    @staticmethod
    def _alpha_sigma(sigma: float) -> tuple[float, float, float]:
        """(alpha_t, noise std s_t = alpha_t sigma_t, lambda_t) for the ODE's sigma (lambda = +inf at sigma 0)."""
        alpha = 1.0 / math.sqrt(sigma * sigma + 1.0)
        noise = sigma * alpha
        lam = math.inf if noise == 0.0 else math.log(alpha) - math.log(noise)
        return alpha, noise, lam

    def _coefficients(self, index: int, second_order: bool) -> tuple[float, float, float]:
        """(c_xt, c_d0, c_d1) in float64 with x_next = c_xt x_t + c_d0 D0 + c_d1 D1 (D1 unscaled by r)."""
        alpha_n, noise_n, lam_n = self._alpha_sigma(self._sigmas[index + 1])
        _, noise_t, lam_t = self._alpha_sigma(self._sigmas[index])
        h = lam_n - lam_t
        expm = -1.0 if math.isinf(h) else math.expm1(-h)  # e^-h - 1
        c_xt = noise_n / noise_t
        c_d0 = -alpha_n * expm
        if not second_order:
            return c_xt, c_d0, 0.0
        _, _, lam_p = self._alpha_sigma(self._sigmas[index - 1])
        r = (lam_t - lam_p) / h
        return c_xt, c_d0, -0.5 * alpha_n * expm / r

    def step(
        self,
        x0_pred: Tensor,
        t: Tensor | int,
        x_t: Tensor,
        *,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
    ) -> Tensor:
        """One DPM-Solver++(2M) step from ``x_t`` at timestep ``t`` given the model's ``x0_pred`` [B,...].

        ``generator`` and ``noise`` are accepted for the common scheduler surface and unused (the solver is
        deterministic). Returns x_next with x_t's shape and dtype.
        """
        del generator
        if noise is not None:
            raise ConfigError("DPMSolverMultistepScheduler is deterministic: it takes no noise")
        if self.num_inference_steps is None:
            raise ConfigError("call set_timesteps(num_inference_steps) before stepping the DPM-Solver scheduler")
        if x0_pred.shape != x_t.shape:
            raise ModelInputError(f"x0_pred has shape {list(x0_pred.shape)}, expected x_t's shape {list(x_t.shape)}")
        if isinstance(t, Tensor):
            if t.numel() != 1 or t.is_floating_point() or t.dtype == torch.bool:
                raise ModelInputError(
                    f"DPM-Solver step takes one integer timestep for the batch, got a {t.dtype} tensor of shape "
                    f"{list(t.shape)}"
                )
            t = int(t.item())
        elif isinstance(t, bool) or not isinstance(t, int):
            raise ModelInputError(f"timestep must be an int or a 0-dim integer tensor, got {type(t).__name__}")
        index = self._index.get(t)
        if index is None:
            raise ModelInputError(f"timestep {t} is not one of this scheduler's inference timesteps")
        if index != self._step_index:
            expected = int(self.timesteps[self._step_index]) if self._step_index < len(self._index) else None
            raise ModelInputError(
                f"DPM-Solver is a multistep solver: steps go in the order of .timesteps (expected {expected}, got {t}); "
                "call set_timesteps() to start a new chain"
            )
        last = index == len(self._index) - 1
        second_order = self._previous_x0 is not None and not last
        c_xt, c_d0, c_d1 = self._coefficients(index, second_order)
        x0 = x0_pred.float()
        x_next = c_xt * x_t.float() + c_d0 * x0
        if second_order:
            assert self._previous_x0 is not None
            x_next = x_next + c_d1 * (x0 - self._previous_x0)
        self._previous_x0 = x0
        self._step_index += 1
        return x_next.to(x_t.dtype)

    def add_noise(self, x0: Tensor, noise: Tensor, t: Tensor | int) -> Tensor:
        """The forward process of the underlying schedule (see :meth:`CosineSchedule.add_noise`)."""
        return self.schedule.add_noise(x0, noise, t)
