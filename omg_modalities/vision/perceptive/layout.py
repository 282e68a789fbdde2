"""Seeded episode layouts of the perceptive-locomotion task: colour order, square positions and spacing, start heading.

The colour command alone must not solve the task, only command + image:
per episode the three squares' left-to-right colour order is permuted, the
row moves forward/back and sideways, the gaps between squares change, and
the robot starts facing a random heading — so the commanded square is
somewhere different relative to the robot every time, and only the camera
tells where. World frame as in :mod:`omg_modalities.vision.scene`: z up,
the robot starts at the origin, squares in a row along y at forward
distance x.

Documented ranges (:class:`LayoutConfig` defaults):

==================  ===============  ==============================================
quantity            range            meaning
==================  ===============  ==============================================
distance_m          1.5 – 2.5 m      forward (x) distance of the row's centre line
lateral_offset_m    −0.3 – 0.3 m     sideways (y) shift of the middle square
gap_m               0.05 – 0.30 m    free space between neighbouring squares
start_heading_deg   −20° – 20°       the robot's initial yaw (0: facing +x)
square_size_m       0.5 m            side of every square (fixed)
==================  ===============  ==============================================

Squares of one row are separated by ``gap_m ≥ 0`` along y, so layouts never
overlap by construction; :func:`squares_overlap` checks it anyway and
:func:`sample_layout` refuses a config whose draw could overlap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from omg_core.errors import ConfigError
from omg_modalities.vision.scene import TARGET_COLORS, TargetSquare

__all__ = ["Layout", "LayoutConfig", "layout_seeds", "sample_layout", "squares_overlap"]


def _check_range(name: str, value: tuple[float, float]) -> tuple[float, float]:
    low, high = value
    if not (math.isfinite(low) and math.isfinite(high) and low <= high):
        raise ValueError(f"{name}: expected finite (low, high) with low <= high, got {value}")
    return value


class LayoutConfig(BaseModel):
    """The ranges an episode's layout is drawn from (see the module docstring)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    colors: tuple[str, ...] = Field(("yellow", "blue", "red"), min_length=1, description="Square colours.")
    square_size_m: float = Field(0.5, gt=0.0, le=2.0, description="Side of each square (m).")
    distance_m: tuple[float, float] = Field((1.5, 2.5), description="Forward distance of the row (m).")
    lateral_offset_m: tuple[float, float] = Field((-0.3, 0.3), description="Sideways shift of the row centre (m).")
    gap_m: tuple[float, float] = Field((0.05, 0.30), description="Free space between neighbouring squares (m).")
    start_heading_deg: tuple[float, float] = Field((-20.0, 20.0), description="Robot's initial yaw (deg).")

    @field_validator("colors")
    @classmethod
    def _known(cls, colors: tuple[str, ...]) -> tuple[str, ...]:
        unknown = [color for color in colors if color not in TARGET_COLORS]
        if unknown or len(set(colors)) != len(colors):
            raise ValueError(f"colors: expected distinct names from {sorted(TARGET_COLORS)}, got {list(colors)}")
        return colors

    @model_validator(mode="after")
    def _ranges(self) -> LayoutConfig:
        for name in ("distance_m", "lateral_offset_m", "gap_m", "start_heading_deg"):
            _check_range(name, getattr(self, name))
        if self.gap_m[0] < 0.0:
            raise ValueError(f"gap_m: squares would overlap with a negative gap, got {self.gap_m}")
        if self.distance_m[0] - self.square_size_m / 2.0 < 0.5:
            raise ValueError(
                f"distance_m: the nearest square edge must be >= 0.5 m in front of the start, got {self.distance_m}"
            )
        if max(abs(v) for v in self.start_heading_deg) > 90.0:
            raise ValueError(f"start_heading_deg: expected within ±90°, got {self.start_heading_deg}")
        return self


@dataclass(frozen=True)
class Layout:
    """One episode's squares (left +y to right −y), the robot's start heading (rad) and the seed it came from."""

    seed: int
    targets: tuple[TargetSquare, ...]
    start_heading: float

    def target(self, color: str) -> TargetSquare:
        for square in self.targets:
            if square.name == color:
                return square
        raise ConfigError(f"layout {self.seed}: no {color!r} square; it has {[s.name for s in self.targets]}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "start_heading_rad": self.start_heading,
            "squares": [{"color": s.name, "center": list(s.center), "size": s.size} for s in self.targets],
        }


def squares_overlap(targets: tuple[TargetSquare, ...]) -> bool:
    """Whether any two axis-aligned squares share interior area (touching edges do not count)."""
    for i, a in enumerate(targets):
        for b in targets[i + 1 :]:
            half = (a.size + b.size) / 2.0
            if abs(a.center[0] - b.center[0]) < half - 1e-12 and abs(a.center[1] - b.center[1]) < half - 1e-12:
                return True
    return False


def sample_layout(seed: int, config: LayoutConfig | None = None) -> Layout:
    """The layout of episode ``seed`` (a non-negative int): the same seed always gives the same layout."""
    config = config or LayoutConfig()
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"layout seed: expected a non-negative int, got {seed!r}")
    rng = np.random.default_rng([int(seed), 0x5EED22])
    order = [config.colors[i] for i in rng.permutation(len(config.colors))]
    distance = float(rng.uniform(*config.distance_m))
    offset = float(rng.uniform(*config.lateral_offset_m))
    gaps = rng.uniform(*config.gap_m, size=max(len(order) - 1, 0))
    heading = math.radians(float(rng.uniform(*config.start_heading_deg)))
    size = config.square_size_m
    # y of each centre, left to right, then shifted so the middle of the row sits at `offset`
    ys = [0.0]
    for gap in gaps:
        ys.append(ys[-1] - size - float(gap))
    middle = (ys[0] + ys[-1]) / 2.0
    targets = tuple(
        TargetSquare(name=color, rgb=TARGET_COLORS[color], center=(distance, y - middle + offset), size=size)
        for color, y in zip(order, ys)
    )
    if squares_overlap(targets):  # unreachable with gap >= 0; a guard against future edits
        raise ConfigError(f"layout {seed}: squares overlap: {targets}")
    return Layout(seed=int(seed), targets=targets, start_heading=heading)


def layout_seeds(base_seed: int, count: int, *, split: str = "train") -> list[int]:
    """``count`` layout seeds for ``split`` ("train" or "eval"), disjoint between the two splits.

    Train layouts use seeds ``base·10⁶ + 2k``, held-out eval layouts ``base·10⁶ + 2k + 1``.
    """
    if split not in ("train", "eval"):
        raise ConfigError(f"layout split: expected 'train' or 'eval', got {split!r}")
    if base_seed < 0 or count < 0:
        raise ConfigError(f"layout seeds: expected non-negative base seed and count, got {base_seed}, {count}")
    parity = 0 if split == "train" else 1
    return [base_seed * 1_000_000 + 2 * k + parity for k in range(count)]
