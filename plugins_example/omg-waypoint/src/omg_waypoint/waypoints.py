"""Waypoint inputs: loading them (files, mappings, arrays) and turning them into per-frame features.

A waypoint says where the robot's pelvis should be on the ground plane at a
time, and optionally which way it should face:

- ``t``: seconds since the input starts (0 = the last history frame, the
  anchor of the first plan; generated frame ``g`` is at ``(g + 1) / fps``),
  or instead ``frame``: the 0-based index ``g`` of a generated frame;
- ``xy``: the pelvis position in the **world** frame, metres (the default
  history stands at the origin facing +x, so ``(1, 0)`` is one metre ahead);
- ``heading`` (optional): the pelvis yaw in the world frame, radians
  (NaN or absent: any heading).

World coordinates let the runtime replan: each plan re-expresses the same
waypoints in its own anchor frame (``with_anchor``), which is what the model
was trained on. Per future frame the model sees 5 numbers (``FEATURE_DIM``):
``[x, y, cos ψ, sin ψ, has_heading]`` in the anchor's canonical frame (x
forward, y left, ψ relative to the anchor's heading), with a per-frame mask
that is True only at waypoint frames; ``cos``/``sin`` are 0 without heading.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from omg_core.plugins.spec import ConditionError

__all__ = [
    "FEATURE_DIM",
    "Waypoints",
    "canonical_waypoint_features",
    "load_waypoints",
    "waypoint_features",
]

FEATURE_DIM = 5  # x, y, cos(heading), sin(heading), has_heading

_FORMATS = ".json, .npz or .npy"


def _fail(source: str, message: str) -> ConditionError:
    return ConditionError(f"waypoint: {source}: {message}")


@dataclass(frozen=True)
class Waypoints:
    """N waypoints in the world frame (see the module docstring for the meaning of each field).

    times:       (N,) seconds since the input starts, or None when ``frames`` is given.
    frames:      (N,) int generated-frame indices, or None when ``times`` is given.
    xy:          (N, 2) world pelvis positions (m).
    heading:     (N,) world pelvis yaw (rad); NaN = free.
    anchor_qpos: (36,) the plan's anchor (set by the runtime through :meth:`with_anchor`), or None.
    start_time:  seconds of the input that the plan's first future frame follows (advanced by the
                 runtime for later plans; 0 for the first one).
    source:      where it came from, for error messages.
    """

    xy: np.ndarray
    heading: np.ndarray
    times: np.ndarray | None = None
    frames: np.ndarray | None = None
    anchor_qpos: np.ndarray | None = None
    start_time: float = 0.0  # a number, not None: the runtime then advances it from 0 for later plans
    source: str = "waypoints"

    def __post_init__(self) -> None:
        src = self.source
        xy = np.asarray(self.xy, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] == 0:
            raise _fail(src, f"field 'xy': expected (N, 2) world positions in metres with N >= 1, got {xy.shape}")
        count = xy.shape[0]
        heading = np.asarray(self.heading, dtype=np.float64).reshape(-1) if self.heading is not None else None
        if heading is None or heading.size == 0:
            heading = np.full(count, np.nan)
        if heading.shape != (count,):
            raise _fail(src, f"field 'heading': expected ({count},) radians (one per waypoint), got {heading.shape}")
        if (self.times is None) == (self.frames is None):
            raise _fail(src, "give exactly one of 't' (seconds) and 'frame' (generated-frame indices)")
        if not np.isfinite(xy).all():
            raise _fail(src, "field 'xy' has non-finite values")
        if np.isinf(heading).any():
            raise _fail(src, "field 'heading' has infinite values (use NaN for a free heading)")
        object.__setattr__(self, "xy", xy)
        object.__setattr__(self, "heading", heading)
        if self.times is not None:
            times = np.asarray(self.times, dtype=np.float64).reshape(-1)
            if times.shape != (count,) or not np.isfinite(times).all() or (times < 0).any():
                raise _fail(src, f"field 't': expected ({count},) finite seconds >= 0, got {times.shape} {times[:4]}")
            object.__setattr__(self, "times", times)
        else:
            frames = np.asarray(self.frames)
            if frames.dtype.kind == "f" and np.isfinite(frames).all() and (frames == np.round(frames)).all():
                frames = frames.astype(np.int64)  # JSON / npz may store whole numbers as floats
            if frames.dtype.kind not in "iu" or frames.reshape(-1).shape != (count,) or (frames < 0).any():
                raise _fail(src, f"field 'frame': expected ({count},) integer frame indices >= 0, got {frames!r:.80}")
            object.__setattr__(self, "frames", frames.reshape(-1).astype(np.int64))
        if self.anchor_qpos is not None:
            anchor = np.asarray(self.anchor_qpos, dtype=np.float64)
            if anchor.shape != (36,) or not np.isfinite(anchor).all():
                raise _fail(src, f"anchor_qpos: expected a finite (36,) G1 qpos, got {anchor.shape}")
            object.__setattr__(self, "anchor_qpos", anchor)
        start = float(self.start_time)
        if not np.isfinite(start) or start < 0:
            raise _fail(src, f"start_time: expected finite seconds >= 0, got {self.start_time!r}")
        object.__setattr__(self, "start_time", start)

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    def with_anchor(self, anchor_qpos: Any) -> Waypoints:
        """The same waypoints, to be expressed in the frame of ``anchor_qpos`` (36,) (the runtime calls this per plan)."""
        return dataclasses.replace(self, anchor_qpos=np.asarray(anchor_qpos, dtype=np.float64))

    @classmethod
    def from_raw(cls, raw: Any) -> Waypoints:
        """Waypoints from any accepted raw input: Waypoints, a path, a mapping or an (N, 3|4) array."""
        if isinstance(raw, Waypoints):
            return raw
        if isinstance(raw, (str, os.PathLike)):
            return load_waypoints(raw)
        if isinstance(raw, Mapping):
            return _from_mapping(raw, "input mapping")
        if isinstance(raw, (np.ndarray, Tensor, list, tuple)):
            return _from_table(np.asarray(raw, dtype=np.float64), "input array")
        raise ConditionError(
            f"waypoint: unsupported input {type(raw).__name__}; expected a {_FORMATS} path, a mapping "
            "{'t' | 'frame', 'xy', 'heading'?}, an (N, 3|4) array [t, x, y, heading?] or Waypoints"
        )


def _from_table(table: np.ndarray, source: str) -> Waypoints:
    """(N, 3) ``[t, x, y]`` or (N, 4) ``[t, x, y, heading]`` rows (seconds, metres, radians)."""
    if table.ndim != 2 or table.shape[1] not in (3, 4):
        raise _fail(source, f"expected an (N, 3) [t, x, y] or (N, 4) [t, x, y, heading] array, got {table.shape}")
    heading = table[:, 3] if table.shape[1] == 4 else None
    return Waypoints(times=table[:, 0], xy=table[:, 1:3], heading=heading, source=source)


def _from_mapping(data: Mapping[str, Any], source: str) -> Waypoints:
    """``{'t' | 'frame': (N,), 'xy': (N, 2), 'heading'?: (N,), 'anchor_qpos'?, 'start_time'?, 'path'?}``."""
    try:
        return _parse_mapping(data, source)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, ConditionError):
            raise
        raise _fail(source, f"fields t/frame, xy, heading must be numbers ({exc})") from exc


def _parse_mapping(data: Mapping[str, Any], source: str) -> Waypoints:
    if "path" in data:
        loaded = load_waypoints(data["path"])
        extra = {key: data[key] for key in ("anchor_qpos", "start_time") if data.get(key) is not None}
        return dataclasses.replace(loaded, **extra) if extra else loaded
    known = {"t", "frame", "xy", "heading", "anchor_qpos", "start_time", "path"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise _fail(source, f"unknown field(s) {unknown}; expected {sorted(known)}")
    if "xy" not in data:
        raise _fail(source, "missing field 'xy' ((N, 2) world positions in metres)")
    heading = data.get("heading")
    if heading is not None:  # JSON writes a free heading as null
        values = np.asarray(heading, dtype=object).reshape(-1)
        heading = np.asarray([np.nan if value is None else value for value in values], dtype=np.float64)
    xy = np.asarray(data["xy"], dtype=np.float64)
    if xy.shape == (2,):  # one waypoint given as [x, y]
        xy = xy[None]
    start_time = data.get("start_time")
    return Waypoints(
        xy=xy,
        heading=heading,
        times=None if data.get("t") is None else np.asarray(data["t"], dtype=np.float64),
        frames=None if data.get("frame") is None else np.asarray(data["frame"]),
        anchor_qpos=data.get("anchor_qpos"),
        start_time=0.0 if start_time is None else start_time,
        source=source,
    )


def _from_json(path: Path) -> Waypoints:
    """``{"waypoints": [{"t": 1.0, "xy": [0.5, 0], "heading": 0.0}, ...]}`` or the bare list."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _fail(str(path), f"not readable as JSON ({exc})") from exc
    items = data.get("waypoints") if isinstance(data, dict) else data
    if not isinstance(items, list) or not items or not all(isinstance(item, dict) for item in items):
        raise _fail(str(path), 'expected {"waypoints": [{"t": seconds, "xy": [x, y], "heading": rad?}, ...]} '
                    "with at least one waypoint")
    keys = [("t" in item, "frame" in item) for item in items]
    if any(has_t == has_frame for has_t, has_frame in keys) or len(set(keys)) != 1:
        raise _fail(str(path), "every waypoint needs exactly one of 't' (seconds) or 'frame', the same one for all")
    for index, item in enumerate(items):
        unknown = sorted(set(item) - {"t", "frame", "xy", "heading"})
        if unknown:
            raise _fail(str(path), f"waypoints[{index}]: unknown field(s) {unknown}; expected t|frame, xy, heading")
        xy = item.get("xy")
        if not (isinstance(xy, list) and len(xy) == 2):
            raise _fail(str(path), f"waypoints[{index}].xy: expected [x, y] in metres, got {xy!r}")
    timing = "t" if keys[0][0] else "frame"
    mapping = {
        timing: [item[timing] for item in items],
        "xy": [item["xy"] for item in items],
        "heading": [item.get("heading") for item in items],
    }
    return _from_mapping(mapping, str(path))


def load_waypoints(path: str | os.PathLike[str]) -> Waypoints:
    """Read a waypoint file (.json, .npz with arrays t|frame, xy, heading?, or an (N, 3|4) .npy)."""
    file = Path(path)
    if not file.is_file():
        raise ConditionError(f"waypoint: {file}: no such file (expected a {_FORMATS} waypoint file)")
    suffix = file.suffix.lower()
    if suffix == ".json":
        return _from_json(file)
    try:
        if suffix == ".npy":
            return _from_table(np.load(file, allow_pickle=False).astype(np.float64), str(file))
        if suffix == ".npz":
            with np.load(file, allow_pickle=False) as archive:
                arrays = {key: archive[key] for key in archive.files}
            return _from_mapping(arrays, str(file))
    except ConditionError:
        raise
    except (OSError, ValueError) as exc:
        raise _fail(str(file), f"not a readable {suffix} file ({exc})") from exc
    raise ConditionError(f"waypoint: {file}: unsupported file type {suffix!r}; expected {_FORMATS}")


# --------------------------------------------------------------------------- features


def canonical_waypoint_features(xy: Tensor, heading: Tensor | None, anchor_qpos: Tensor) -> Tensor:
    """World positions ``(..., T, 2)`` and yaw ``(..., T)`` (NaN/None: free) -> ``(..., T, 5)`` in the anchor frame.

    ``anchor_qpos`` is ``(..., 36)``. Layout ``[x, y, cos ψ, sin ψ, has_heading]``.
    """
    from omg_core.motion.features import anchor_frame
    from omg_core.motion.rotations import quat_yaw

    position, heading_quat = anchor_frame(anchor_qpos)  # (..., 3), (..., 4)
    yaw_a = quat_yaw(heading_quat)[..., None].to(xy.dtype)  # (..., 1)
    cos_a, sin_a = torch.cos(yaw_a), torch.sin(yaw_a)
    dx = xy[..., 0] - position[..., None, 0].to(xy.dtype)  # (..., T)
    dy = xy[..., 1] - position[..., None, 1].to(xy.dtype)
    # rotate by -yaw_a: the anchor's forward axis becomes +x
    local = torch.stack([cos_a * dx + sin_a * dy, -sin_a * dx + cos_a * dy], dim=-1)  # (..., T, 2)
    if heading is None:
        heading = torch.full(xy.shape[:-1], float("nan"), dtype=xy.dtype, device=xy.device)
    has = torch.isfinite(heading)  # (..., T)
    relative = torch.where(has, heading - yaw_a, 0.0)
    direction = torch.stack([torch.cos(relative), torch.sin(relative)], dim=-1) * has[..., None]  # (..., T, 2)
    return torch.cat([local, direction, has[..., None].to(xy.dtype)], dim=-1)


def waypoint_features(waypoints: Waypoints, *, horizon: int, fps: float) -> tuple[Tensor, Tensor]:
    """The plan's features ``(H, 5)`` float32 and mask ``(H,)`` bool for ``waypoints`` (needs ``anchor_qpos``).

    Waypoints outside this plan's frames are left out (a later plan sees them); two
    waypoints on one frame are an error.
    """
    src = waypoints.source
    if waypoints.anchor_qpos is None:
        raise _fail(
            src,
            "anchor_qpos is missing: waypoints are world positions and are expressed in the frame of the robot's "
            "last history frame; pass waypoints.with_anchor(history_qpos[-1]) or {'t': ..., 'xy': ..., "
            "'anchor_qpos': (36,)} (OMG.generate and omg generate do this for you)",
        )
    if waypoints.times is not None:
        frames = np.rint((waypoints.times - waypoints.start_time) * fps).astype(np.int64) - 1
    else:
        frames = waypoints.frames - int(round(waypoints.start_time * fps))  # type: ignore[operator]
    inside = (frames >= 0) & (frames < horizon)
    chosen = frames[inside]
    if np.unique(chosen).size != chosen.size:
        duplicate = int(np.flatnonzero(np.bincount(chosen) > 1)[0])
        raise _fail(src, f"two waypoints fall on generated frame {duplicate} (at {fps:g} FPS); keep one per frame")
    features = torch.zeros(horizon, FEATURE_DIM, dtype=torch.float32)
    mask = torch.zeros(horizon, dtype=torch.bool)
    if chosen.size:
        xy = torch.from_numpy(waypoints.xy[inside])  # (n, 2) float64
        heading = torch.from_numpy(waypoints.heading[inside])  # (n,)
        anchor = torch.from_numpy(waypoints.anchor_qpos)
        index = torch.from_numpy(chosen)
        features[index] = canonical_waypoint_features(xy, heading, anchor).to(torch.float32)
        mask[index] = True
    return features, mask
