"""The discrete cosine noise schedule (Nichol & Dhariwal, 2021).

The forward process is ``x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps`` for
integer ``t`` in ``[0, T)``, with ``abar`` the cumulative product of
``1 - beta``. The betas discretize ``f(s) = cos((s + 0.008) / 1.008 * pi/2)^2``
exactly as diffusers' ``beta_schedule="squaredcos_cap_v2"`` does:
``beta_i = min(1 - f((i + 1) / T) / f(i / T), max_beta)``.

All tables are float64 master copies; they are cast to the data's dtype and
device only at the point of use, so the float32 (or bf16) arithmetic of a
training step never accumulates the rounding error of a float32 cumprod.
"""

from __future__ import annotations

import math

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import Tensor

from omg_core.conditioning import ModelInputError
from omg_core.errors import ConfigError

__all__ = ["CosineSchedule", "ScheduleConfig", "as_timestep_batch"]

# Offset s of the cosine schedule: keeps beta_0 away from 0 so that the
# smallest noise level is still visible to the model (Nichol & Dhariwal, sec. 3.2).
_COSINE_OFFSET = 0.008


class ScheduleConfig(BaseModel):
    """What defines a cosine schedule; stored in a checkpoint's config.json."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    # Number of discrete training noise levels T (timesteps are 0 .. T-1).
    num_train_timesteps: int = Field(default=1000, ge=1)
    # Cap on every beta; < 1 so that abar never becomes exactly 0 at t = T-1.
    max_beta: float = Field(default=0.999, gt=0.0, lt=1.0)


def _alpha_bar(s: float) -> float:
    return math.cos((s + _COSINE_OFFSET) / (1.0 + _COSINE_OFFSET) * math.pi / 2.0) ** 2


def as_timestep_batch(t: Tensor | int, batch: int, num_train_timesteps: int | None, *, device: torch.device) -> Tensor:
    """Integer timesteps as a ``[batch]`` int64 tensor on ``device``.

    ``t`` may be a Python int, a 0-dim tensor (broadcast to the batch) or a
    ``[batch]`` tensor. Raises :class:`ModelInputError` naming the offending shape
    or value when ``t`` is not an integer in ``[0, num_train_timesteps)``
    (the range is not checked when ``num_train_timesteps`` is None).
    """
    if isinstance(t, Tensor):
        if t.is_floating_point() or t.is_complex() or t.dtype == torch.bool:
            raise ModelInputError(f"timesteps must be integers, got a tensor of dtype {t.dtype}")
        if t.dim() == 0:
            t = t.reshape(1).expand(batch)  # [] -> [batch]
        elif t.dim() != 1 or t.shape[0] != batch:
            raise ModelInputError(f"timesteps must have shape [] or [{batch}], got {list(t.shape)}")
        t = t.to(device=device, dtype=torch.long)
    elif isinstance(t, int) and not isinstance(t, bool):
        t = torch.full((batch,), t, dtype=torch.long, device=device)
    else:
        raise ModelInputError(f"timesteps must be an int or an integer tensor, got {type(t).__name__}")
    if num_train_timesteps is None:
        return t
    low, high = int(t.min()), int(t.max())
    if low < 0 or high >= num_train_timesteps:
        bad = low if low < 0 else high
        raise ModelInputError(f"timestep {bad} is outside [0, {num_train_timesteps - 1}]")
    return t


class CosineSchedule:
    """Discrete cosine schedule with ``num_train_timesteps`` noise levels.

    Attributes (float64, CPU, indexed by timestep ``t``):
        betas, alphas (= 1 - betas), alphas_cumprod (``abar_t``, strictly
        decreasing from just below 1 towards 0).
    """

    def __init__(self, num_train_timesteps: int = 1000, max_beta: float = 0.999) -> None:
        try:
            self.config = ScheduleConfig(num_train_timesteps=num_train_timesteps, max_beta=max_beta)
        except ValueError as error:  # pydantic.ValidationError is a ValueError
            raise ConfigError(f"invalid cosine schedule: {error}") from error
        steps = self.config.num_train_timesteps
        betas = [
            min(1.0 - _alpha_bar((i + 1) / steps) / _alpha_bar(i / steps), self.config.max_beta) for i in range(steps)
        ]
        self.betas: Tensor = torch.tensor(betas, dtype=torch.float64)
        self.alphas: Tensor = 1.0 - self.betas
        self.alphas_cumprod: Tensor = torch.cumprod(self.alphas, dim=0)
        # Tables cast to (device, dtype) on first use; add_noise runs every
        # training step, so the cast is done once, not per call.
        self._cast_cache: dict[tuple[str, torch.device, torch.dtype], Tensor] = {}

    @classmethod
    def from_config(cls, config: ScheduleConfig) -> CosineSchedule:
        return cls(num_train_timesteps=config.num_train_timesteps, max_beta=config.max_beta)

    @property
    def num_train_timesteps(self) -> int:
        return self.config.num_train_timesteps

    @property
    def max_beta(self) -> float:
        return self.config.max_beta

    def __repr__(self) -> str:
        return f"CosineSchedule(num_train_timesteps={self.num_train_timesteps}, max_beta={self.max_beta})"

    def alpha_cumprod(self, t: int) -> float:
        """``abar_t`` of one integer timestep as a float64 Python number."""
        if not 0 <= t < self.num_train_timesteps:
            raise ModelInputError(f"timestep {t} is outside [0, {self.num_train_timesteps - 1}]")
        return float(self.alphas_cumprod[t])

    def _table(self, name: str, device: torch.device, dtype: torch.dtype) -> Tensor:
        key = (name, device, dtype)
        table = self._cast_cache.get(key)
        if table is None:
            if name == "sqrt_abar":
                master = self.alphas_cumprod.sqrt()
            elif name == "sqrt_one_minus_abar":
                master = (1.0 - self.alphas_cumprod).sqrt()
            else:  # "snr"
                master = self.alphas_cumprod / (1.0 - self.alphas_cumprod)
            # Cast on the CPU first: some accelerators (MPS) have no float64.
            table = master.to(dtype=dtype).to(device=device)
            self._cast_cache[key] = table
        return table

    def add_noise(self, x0: Tensor, noise: Tensor, t: Tensor | int) -> Tensor:
        """Forward process ``sqrt(abar_t) x0 + sqrt(1 - abar_t) noise``.

        x0, noise: [B, ...] of the same shape and dtype; t: int, 0-dim, or [B]
        integer timesteps. Returns x_t with x0's shape and dtype.
        """
        if noise.shape != x0.shape:
            raise ModelInputError(f"noise has shape {list(noise.shape)}, expected x0's shape {list(x0.shape)}")
        if x0.dim() == 0:
            raise ModelInputError("x0 must have a batch dimension, got a 0-dim tensor")
        batch = x0.shape[0]
        t = as_timestep_batch(t, batch, self.num_train_timesteps, device=x0.device)
        broadcast = (batch,) + (1,) * (x0.dim() - 1)
        signal = self._table("sqrt_abar", x0.device, x0.dtype)[t].view(broadcast)  # [B] -> [B,1,...]
        sigma = self._table("sqrt_one_minus_abar", x0.device, x0.dtype)[t].view(broadcast)  # [B] -> [B,1,...]
        return signal * x0 + sigma * noise

    def sample_timesteps(
        self,
        batch: int,
        generator: torch.Generator | None = None,
        *,
        device: torch.device | str | None = None,
    ) -> Tensor:
        """Training timesteps, uniform over ``[0, T)``: int64 ``[batch]``.

        Drawn on the generator's device unless ``device`` is given.
        """
        if batch < 1:
            raise ConfigError(f"batch must be >= 1, got {batch}")
        if device is None:
            device = generator.device if generator is not None else torch.device("cpu")
        return torch.randint(0, self.num_train_timesteps, (batch,), generator=generator, device=device)

    def snr(self, t: Tensor | int, *, dtype: torch.dtype = torch.float32) -> Tensor:
        """Signal-to-noise ratio ``abar_t / (1 - abar_t)`` at integer timesteps ``t``.

        A Python int gives a 0-dim tensor; a tensor gives a tensor of its shape
        on its device (used e.g. for min-SNR loss weighting).
        """
        if isinstance(t, Tensor):
            if t.is_floating_point() or t.dtype == torch.bool:
                raise ModelInputError(f"timesteps must be integers, got a tensor of dtype {t.dtype}")
            if t.numel() and (int(t.min()) < 0 or int(t.max()) >= self.num_train_timesteps):
                raise ModelInputError(
                    f"timesteps span [{int(t.min())}, {int(t.max())}], outside [0, {self.num_train_timesteps - 1}]"
                )
            return self._table("snr", t.device, dtype)[t.long()]
        abar = self.alpha_cumprod(t)
        return torch.tensor(abar / (1.0 - abar), dtype=dtype)
