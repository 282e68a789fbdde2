"""Per-channel feature normalization ``x̄ = (x − μ) / max(σ, σ_min)``.

The paper (app. "Normalization") normalizes every channel of the 125-D
canonical features with training-split statistics and clamps σ by a small
positive minimum. :class:`FeatureStatsAccumulator` computes μ and σ in one
streaming pass (Chan et al.'s parallel update in float64, so datasets much
larger than memory and very long sums stay exact); :class:`Normalizer` holds
them as module buffers and is saved as ``normalizer.safetensors``.

Choice of the σ floor (:data:`DEFAULT_STD_FLOOR` = 1e-2): every channel is a
length in m or an angle in rad (or a 6D rotation entry, unitless in [-1, 1]).
A channel that varies by less than 1 cm / 0.6° in the training data carries
no usable signal, and dividing by its tiny σ would amplify sampling noise of
the unit-variance diffusion output by up to 1/σ when denormalized. With the
floor, such a channel's unit of normalized error is at most 1 cm / 0.6°. The
official OMG statistics' smallest σ is 0.039, so the floor never changes them.

**Data range.** A normalizer computed from a dataset also keeps each
channel's minimum and maximum over the same frames (``low``, ``high``, raw
units). The sampler can clip the denoiser's x0 prediction to that range
(:meth:`Normalizer.normalized_range`; ``clip_x0`` in
:class:`omg_core.runtime.OMG`), the motion analogue of clipping images to
[-1, 1]: it keeps a replanning rollout from drifting into root tilts or body
offsets no training frame has. The official statistics carry no range.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from torch import Tensor, nn

from omg_core._version import __version__
from omg_core.errors import CheckpointError, ConfigError, MotionFormatError
from omg_core.fileio import save_safetensors

__all__ = [
    "DEFAULT_STD_FLOOR",
    "OFFICIAL_FEATURE_LAYOUT",
    "OFFICIAL_FEATURE_DIM",
    "FeatureStatsAccumulator",
    "Normalizer",
]

DEFAULT_STD_FLOOR = 1e-2
# 'feature' of ../shared/g1/stats/g1_125d_stats.json: root pos 3 + root rot6d 6 + joints 29 + 29 links × 3.
OFFICIAL_FEATURE_LAYOUT = "root_pos_local+root_rot_local_rot6d_6+joint_dof_29+body_link_pos_local_29x3"
OFFICIAL_FEATURE_DIM = 125
_FORMAT_TAG = "omg-normalizer"

ArrayLike = Tensor | np.ndarray


def _as_float64_rows(batch: ArrayLike) -> np.ndarray:
    """Any (..., C) array/tensor -> (N, C) float64 numpy."""
    if isinstance(batch, Tensor):
        array = batch.detach().to("cpu", torch.float64).numpy()
    else:
        array = np.asarray(batch, dtype=np.float64)
    if array.ndim == 0:
        raise MotionFormatError("features must have shape (..., C), got a scalar")
    return array.reshape(-1, array.shape[-1])  # (..., C) -> (N, C)


class FeatureStatsAccumulator:
    """Streaming per-channel mean and (population) standard deviation.

    Feed batches of shape (..., C) with :meth:`update`; shards computed
    separately combine with :meth:`merge`. Accumulates count, mean and the
    sum of squared deviations (M2) in float64 with Chan's pairwise update,
    which stays accurate where naive ``Σx²`` sums cancel catastrophically.
    """

    def __init__(self, num_channels: int | None = None) -> None:
        self.num_channels = num_channels
        self.count = 0
        self._mean: np.ndarray | None = None
        self._m2: np.ndarray | None = None
        self._low: np.ndarray | None = None
        self._high: np.ndarray | None = None

    def update(self, batch: ArrayLike) -> FeatureStatsAccumulator:
        """Add every frame of ``batch`` (..., C); non-finite values are an error."""
        rows = _as_float64_rows(batch)
        if self.num_channels is None:
            self.num_channels = rows.shape[1]
        if rows.shape[1] != self.num_channels:
            raise MotionFormatError(f"features must have {self.num_channels} channels, got shape {tuple(rows.shape)}")
        if rows.shape[0] == 0:
            return self
        finite = np.isfinite(rows)
        if not finite.all():
            row, channel = (int(i[0]) for i in np.nonzero(~finite))
            raise MotionFormatError(
                f"non-finite feature value {rows[row, channel]} at row {row} (of this batch), channel {channel}"
            )
        batch_count = rows.shape[0]
        batch_mean = rows.mean(axis=0)
        batch_m2 = ((rows - batch_mean) ** 2).sum(axis=0)
        self._combine(batch_count, batch_mean, batch_m2, rows.min(axis=0), rows.max(axis=0))
        return self

    def merge(self, other: FeatureStatsAccumulator) -> FeatureStatsAccumulator:
        """Fold another accumulator's data into this one."""
        if other.count == 0:
            return self
        if self.num_channels is not None and other.num_channels != self.num_channels:
            raise MotionFormatError(
                f"cannot merge statistics of {other.num_channels} channels into {self.num_channels}"
            )
        self.num_channels = other.num_channels
        assert other._mean is not None and other._m2 is not None
        assert other._low is not None and other._high is not None
        self._combine(other.count, other._mean, other._m2, other._low, other._high)
        return self

    def _combine(self, count: int, mean: np.ndarray, m2: np.ndarray, low: np.ndarray, high: np.ndarray) -> None:
        if self.count == 0 or self._mean is None or self._m2 is None or self._low is None or self._high is None:
            self.count, self._mean, self._m2 = count, mean.copy(), m2.copy()
            self._low, self._high = low.copy(), high.copy()
            return
        self._low, self._high = np.minimum(self._low, low), np.maximum(self._high, high)
        total = self.count + count
        delta = mean - self._mean
        self._mean = self._mean + delta * (count / total)
        self._m2 = self._m2 + m2 + delta * delta * (self.count * count / total)
        self.count = total

    def _require_data(self) -> None:
        if self.count == 0:
            raise MotionFormatError("no feature frames were accumulated; statistics are undefined")

    @property
    def mean(self) -> np.ndarray:
        """(C,) float64 mean."""
        self._require_data()
        assert self._mean is not None
        return self._mean.copy()

    @property
    def var(self) -> np.ndarray:
        """(C,) float64 population variance (divides by N: it describes the data, not a sample)."""
        self._require_data()
        assert self._m2 is not None
        return self._m2 / self.count

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.var)

    @property
    def low(self) -> np.ndarray:
        """(C,) float64 per-channel minimum."""
        self._require_data()
        assert self._low is not None
        return self._low.copy()

    @property
    def high(self) -> np.ndarray:
        """(C,) float64 per-channel maximum."""
        self._require_data()
        assert self._high is not None
        return self._high.copy()

    def to_normalizer(self, std_floor: float = DEFAULT_STD_FLOOR) -> Normalizer:
        return Normalizer(self.mean, self.std, std_floor=std_floor, count=self.count, low=self.low, high=self.high)


class Normalizer(nn.Module):
    """Per-channel ``(x − μ) / σ`` with ``σ = max(σ_data, std_floor)``.

    ``mean`` and ``std`` are float32 buffers of shape (C,); :meth:`normalize`
    and :meth:`denormalize` accept any (..., C) floating tensor and compute on
    its device and dtype. ``std`` holds the floored σ; ``raw_std`` the data's.
    ``low`` / ``high`` (optional, raw units) are the data's per-channel range.
    """

    mean: Tensor
    std: Tensor
    raw_std: Tensor
    low: Tensor | None
    high: Tensor | None

    def __init__(
        self,
        mean: ArrayLike | Iterable[float],
        std: ArrayLike | Iterable[float],
        *,
        std_floor: float = DEFAULT_STD_FLOOR,
        count: int | None = None,
        low: ArrayLike | Iterable[float] | None = None,
        high: ArrayLike | Iterable[float] | None = None,
    ) -> None:
        super().__init__()
        if not (isinstance(std_floor, (int, float)) and math.isfinite(std_floor) and std_floor > 0):
            raise ConfigError(f"std_floor must be a positive number, got {std_floor!r}")
        mean_t = torch.as_tensor(np.asarray(mean, dtype=np.float64))
        std_t = torch.as_tensor(np.asarray(std, dtype=np.float64))
        if mean_t.ndim != 1 or mean_t.shape != std_t.shape or mean_t.numel() == 0:
            raise ConfigError(
                f"mean and std must be non-empty vectors of equal length, got {tuple(mean_t.shape)} "
                f"and {tuple(std_t.shape)}"
            )
        if not (torch.isfinite(mean_t).all() and torch.isfinite(std_t).all()) or (std_t < 0).any():
            raise ConfigError("mean must be finite and std finite and >= 0")
        self.std_floor = float(std_floor)
        self.count = count
        self.register_buffer("mean", mean_t.to(torch.float32))
        self.register_buffer("raw_std", std_t.to(torch.float32))
        self.register_buffer("std", std_t.clamp_min(self.std_floor).to(torch.float32))
        if (low is None) != (high is None):
            raise ConfigError("low and high (the data range) must be given together")
        low_t = high_t = None
        if low is not None and high is not None:
            low_t = torch.as_tensor(np.asarray(low, dtype=np.float64))
            high_t = torch.as_tensor(np.asarray(high, dtype=np.float64))
            if low_t.shape != mean_t.shape or high_t.shape != mean_t.shape:
                raise ConfigError(
                    f"low and high must have the mean's shape {tuple(mean_t.shape)}, got {tuple(low_t.shape)} and "
                    f"{tuple(high_t.shape)}"
                )
            if not (torch.isfinite(low_t).all() and torch.isfinite(high_t).all()):
                raise ConfigError("low and high must be finite")
            if (low_t > high_t).any():
                channel = int(torch.nonzero(low_t > high_t)[0, 0])
                raise ConfigError(f"low[{channel}] = {low_t[channel].item()} > high[{channel}] = {high_t[channel].item()}")
            low_t, high_t = low_t.to(torch.float32), high_t.to(torch.float32)
        self.register_buffer("low", low_t)  # None: no range (not in the state dict)
        self.register_buffer("high", high_t)

    # ----------------------------------------------------------------- construction

    @classmethod
    def from_data(cls, data: ArrayLike | Iterable[ArrayLike], *, std_floor: float = DEFAULT_STD_FLOOR) -> Normalizer:
        """Statistics of one (..., C) array/tensor, or of an iterable of them (streamed)."""
        accumulator = FeatureStatsAccumulator()
        if isinstance(data, (Tensor, np.ndarray)):
            accumulator.update(data)
        else:
            for batch in data:
                accumulator.update(batch)
        return accumulator.to_normalizer(std_floor)

    @classmethod
    def from_official_stats(cls, path: str | Path, *, std_floor: float = DEFAULT_STD_FLOOR) -> Normalizer:
        """Load the official OMG ``g1_125d_stats.json`` (``feature``, ``mean``, ``std``, ``count``)."""
        path = Path(path)
        try:
            stats = json.loads(path.read_text(encoding="utf-8"))
        except OSError as exc:
            raise CheckpointError(f"{path}: cannot read normalization stats: {exc.strerror or exc}") from exc
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise CheckpointError(f"{path}: not a JSON file ({exc})") from exc
        if not isinstance(stats, dict):
            raise CheckpointError(f"{path}: expected a JSON object with 'feature', 'mean', 'std'")
        feature = stats.get("feature")
        if feature != OFFICIAL_FEATURE_LAYOUT:
            raise CheckpointError(
                f"{path}: field 'feature' is {feature!r}, expected {OFFICIAL_FEATURE_LAYOUT!r} "
                "(the 125-D OMG feature layout)"
            )
        arrays = {}
        for key in ("mean", "std"):
            value = stats.get(key)
            try:
                array = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError):
                array = np.empty(0)
            if array.shape != (OFFICIAL_FEATURE_DIM,):
                raise CheckpointError(
                    f"{path}: field {key!r} must be a list of {OFFICIAL_FEATURE_DIM} numbers, "
                    f"got shape {array.shape if value is not None else 'missing'}"
                )
            if not np.isfinite(array).all():
                index = int(np.flatnonzero(~np.isfinite(array))[0])
                raise CheckpointError(f"{path}: field {key!r}[{index}] is {array[index]}, expected a finite number")
            arrays[key] = array
        if (arrays["std"] <= 0).any():
            index = int(np.flatnonzero(arrays["std"] <= 0)[0])
            raise CheckpointError(f"{path}: field 'std'[{index}] is {arrays['std'][index]}, expected > 0")
        count = stats.get("count")
        return cls(
            arrays["mean"],
            arrays["std"],
            std_floor=std_floor,
            count=int(count) if isinstance(count, int) else None,
        )

    # ----------------------------------------------------------------- maths

    @property
    def num_channels(self) -> int:
        return int(self.mean.shape[0])

    @property
    def has_range(self) -> bool:
        """Whether the data's per-channel range is known (``low`` / ``high``)."""
        return self.low is not None and self.high is not None

    def normalized_range(self) -> tuple[Tensor, Tensor]:
        """The data range ``(low, high)`` in normalized units, each (C,); raises without a range."""
        if self.low is None or self.high is None:
            raise ConfigError(
                "this normalizer has no data range (low/high): it was not computed from a dataset "
                "(the official statistics have none); rebuild it with the dataset's statistics"
            )
        return (self.low - self.mean) / self.std, (self.high - self.mean) / self.std

    def with_range(self, low: ArrayLike | Iterable[float], high: ArrayLike | Iterable[float]) -> Normalizer:
        """A copy with the data range ``low`` / ``high`` (raw units) and the same μ, σ, floor and count."""
        return Normalizer(
            self.mean.double().numpy(),
            self.raw_std.double().numpy(),
            std_floor=self.std_floor,
            count=self.count,
            low=low,
            high=high,
        )

    @property
    def floored_channels(self) -> list[int]:
        """Channels whose data σ was below ``std_floor`` (their σ was raised to it)."""
        return torch.nonzero(self.raw_std < self.std_floor).flatten().tolist()

    def _stats_like(self, x: Tensor) -> tuple[Tensor, Tensor]:
        if not isinstance(x, Tensor):
            raise TypeError(f"expected a torch.Tensor, got {type(x).__name__}")
        if not x.is_floating_point():
            raise MotionFormatError(f"features must be floating point, got dtype {x.dtype}")
        if x.ndim == 0 or x.shape[-1] != self.num_channels:
            raise MotionFormatError(f"features must have shape (..., {self.num_channels}), got {tuple(x.shape)}")
        return self.mean.to(device=x.device, dtype=x.dtype), self.std.to(device=x.device, dtype=x.dtype)

    def normalize(self, x: Tensor) -> Tensor:
        """(..., C) raw features -> normalized features (same shape, device, dtype)."""
        mean, std = self._stats_like(x)
        return (x - mean) / std

    def denormalize(self, x: Tensor) -> Tensor:
        """(..., C) normalized features -> raw features."""
        mean, std = self._stats_like(x)
        return x * std + mean

    def forward(self, x: Tensor) -> Tensor:
        return self.normalize(x)

    def extra_repr(self) -> str:
        return (
            f"num_channels={self.num_channels}, std_floor={self.std_floor:g}, count={self.count}, "
            f"range={'yes' if self.has_range else 'no'}"
        )

    # ----------------------------------------------------------------- files

    def save(self, path: str | Path) -> Path:
        """Write ``mean``, ``std``, ``raw_std`` (and ``low`` / ``high`` when known) and the floor atomically."""
        path = Path(path)
        buffers = {"mean": self.mean, "std": self.std, "raw_std": self.raw_std, "low": self.low, "high": self.high}
        tensors = {
            key: value.detach().to("cpu", torch.float32).contiguous() for key, value in buffers.items() if value is not None
        }
        metadata = {
            "format": _FORMAT_TAG,
            "std_floor": repr(self.std_floor),
            "omg_version": __version__,
        }
        if self.count is not None:
            metadata["count"] = str(self.count)
        save_safetensors(tensors, path, metadata)  # atomic; canonical header, so the same statistics give the same bytes
        return path

    @classmethod
    def load(cls, path: str | Path, *, num_channels: int | None = None) -> Normalizer:
        """Read a file written by :meth:`save`; ``num_channels`` checks the expected C."""
        path = Path(path)
        if not path.is_file():
            raise CheckpointError(f"{path}: normalizer file not found")
        try:
            with safe_open(str(path), framework="pt") as handle:
                metadata: dict[str, Any] = handle.metadata() or {}
                tensors = {key: handle.get_tensor(key) for key in handle.keys()}
        except (SafetensorError, OSError, ValueError) as exc:
            raise CheckpointError(f"{path}: not a readable safetensors file ({exc})") from exc
        if metadata.get("format") != _FORMAT_TAG:
            raise CheckpointError(
                f"{path}: metadata 'format' is {metadata.get('format')!r}, expected {_FORMAT_TAG!r} "
                "(not a normalizer file)"
            )
        missing = [key for key in ("mean", "std", "raw_std") if key not in tensors]
        if missing:
            raise CheckpointError(f"{path}: missing tensors {missing} (found {sorted(tensors)})")
        mean, std, raw_std = tensors["mean"], tensors["std"], tensors["raw_std"]
        if ("low" in tensors) != ("high" in tensors):
            raise CheckpointError(f"{path}: has only one of the tensors 'low' and 'high' (the data range needs both)")
        ranged = [(key, tensors[key]) for key in ("low", "high") if key in tensors]
        expected = (num_channels,) if num_channels is not None else (mean.numel(),)
        for key, tensor in (("mean", mean), ("std", std), ("raw_std", raw_std), *ranged):
            if tuple(tensor.shape) != expected or tensor.ndim != 1:
                raise CheckpointError(f"{path}: tensor {key!r} has shape {tuple(tensor.shape)}, expected {expected}")
            if not torch.isfinite(tensor).all():
                index = int(torch.nonzero(~torch.isfinite(tensor))[0, 0])
                raise CheckpointError(f"{path}: tensor {key!r}[{index}] is {tensor[index].item()}, expected finite")
        try:
            std_floor = float(metadata["std_floor"])
        except (KeyError, ValueError) as exc:
            raise CheckpointError(f"{path}: metadata 'std_floor' missing or not a number") from exc
        if not (math.isfinite(std_floor) and std_floor > 0):
            raise CheckpointError(f"{path}: metadata 'std_floor' is {std_floor}, expected > 0")
        if (raw_std < 0).any():
            index = int(torch.nonzero(raw_std < 0)[0, 0])
            raise CheckpointError(f"{path}: tensor 'raw_std'[{index}] is negative")
        if not torch.allclose(std, raw_std.clamp_min(std_floor)):
            raise CheckpointError(f"{path}: tensor 'std' is not raw_std floored at {std_floor:g} (file edited?)")
        if ranged and (tensors["low"] > tensors["high"]).any():
            channel = int(torch.nonzero(tensors["low"] > tensors["high"])[0, 0])
            raise CheckpointError(f"{path}: tensor 'low'[{channel}] is above 'high'[{channel}]")
        count = metadata.get("count")
        return cls(
            mean.to(torch.float64).numpy(),
            raw_std.to(torch.float64).numpy(),
            std_floor=std_floor,
            count=int(count) if count is not None and count.isdigit() else None,
            low=tensors["low"].to(torch.float64).numpy() if ranged else None,
            high=tensors["high"].to(torch.float64).numpy() if ranged else None,
        )
