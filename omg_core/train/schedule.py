"""Learning-rate schedule: linear warm-up, then cosine (or constant) decay to a floor.

The schedule is a pure function of the optimizer step, so resuming needs no
schedule state beyond the step counter (the checkpoint stores the config it
was built from and checks it on resume). ``lr_at(step)`` is the rate used by
update number ``step`` (0-based)::

    step < W:        lr · (step + 1) / W                       (the first update already moves)
    W <= step < T:   min + (lr − min) · ½ (1 + cos(π · (step − W) / (T − 1 − W)))
    step >= T - 1:   min                                        (the last update uses the floor)
"""

from __future__ import annotations

import math
from typing import Any

from torch.optim import Optimizer

from omg_core.errors import CheckpointError, ConfigError
from omg_core.train.config import LRScheduleConfig

__all__ = ["WarmupCosineSchedule"]


class WarmupCosineSchedule:
    """The paper's schedule for ``total_steps`` updates peaking at ``peak_lr``.

    Args:
        peak_lr: rate at the end of warm-up.
        total_steps: number of optimizer updates of the run.
        config: warm-up length, floor and decay shape.
    """

    def __init__(self, peak_lr: float, total_steps: int, config: LRScheduleConfig | None = None) -> None:
        self.config = config or LRScheduleConfig()
        if not (math.isfinite(peak_lr) and peak_lr > 0):
            raise ConfigError(f"peak learning rate must be finite and > 0, got {peak_lr!r}")
        if total_steps < 1:
            raise ConfigError(f"total_steps must be >= 1, got {total_steps}")
        if self.config.min_lr > peak_lr:
            raise ConfigError(f"lr_schedule.min_lr ({self.config.min_lr:g}) exceeds the peak lr ({peak_lr:g})")
        self.peak_lr = float(peak_lr)
        self.total_steps = int(total_steps)

    @property
    def warmup_steps(self) -> int:
        return self.config.warmup_steps

    def lr_at(self, step: int) -> float:
        """Learning rate of update ``step`` (0-based)."""
        if step < 0:
            raise ConfigError(f"step must be >= 0, got {step}")
        warmup, floor = self.config.warmup_steps, self.config.min_lr
        if step < warmup:
            return self.peak_lr * (step + 1) / warmup
        if self.config.decay == "constant":
            return self.peak_lr
        decay_span = self.total_steps - 1 - warmup
        if decay_span <= 0:
            return floor
        progress = min(1.0, (step - warmup) / decay_span)
        return floor + (self.peak_lr - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))

    def apply(self, optimizer: Optimizer, step: int) -> float:
        """Set every param group's ``lr`` for update ``step``; returns the rate."""
        lr = self.lr_at(step)
        for group in optimizer.param_groups:
            group["lr"] = lr * group.get("lr_scale", 1.0)
        return lr

    def state_dict(self) -> dict[str, Any]:
        return {"peak_lr": self.peak_lr, "total_steps": self.total_steps, **self.config.model_dump()}

    def check_state(self, state: dict[str, Any]) -> list[str]:
        """Differences between a checkpoint's schedule and this one (resuming with another schedule is allowed)."""
        current = self.state_dict()
        unknown = sorted(set(state) - set(current))
        if unknown:
            raise CheckpointError(f"LR schedule state has unknown fields {unknown}")
        return [f"{key}: {state[key]!r} -> {current[key]!r}" for key in current if state.get(key) != current[key]]

    def __repr__(self) -> str:
        return (
            f"WarmupCosineSchedule(peak_lr={self.peak_lr:g}, total_steps={self.total_steps}, "
            f"warmup_steps={self.config.warmup_steps}, min_lr={self.config.min_lr:g}, decay={self.config.decay!r})"
        )
