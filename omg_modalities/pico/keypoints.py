"""Pico VR keypoints as the ``pico`` modality reads them: headset + two controllers, world frame, timestamps.

:class:`PicoKeypoints` is the raw input of ``PicoSpec.preprocess``: for each
frame, the position (m) and orientation (unit quaternion **wxyz**) of the three
tracked devices in :data:`PICO_DEVICES` order, in the **world** frame the
robot's history lives in (z up), plus ``anchor_qpos``, the robot's qpos at the
last history frame, which defines the canonical frame.

Recorded sessions are read by :func:`load_pico_keypoints` from an ``.npz`` with

- ``keypoints``: ``(T, 3, 7)`` float, per device ``[x, y, z, qw, qx, qy, qz]``,
  devices in the order head, left hand, right hand;
- ``fps``: scalar frame rate, **or** ``timestamps``: ``(T,)`` strictly
  increasing seconds (any origin) for irregular capture (headsets stream at
  72-90 Hz with jitter); both given -> ``timestamps`` wins.

Pico's SDK reports poses in the OpenXR convention (y up, -z forward, x right;
the same for the device frames). ``convention="openxr"`` converts them to OMG's
(z up, x forward, y left): ``p' = M p`` and ``R' = M R Mᵀ`` with
``M = [[0, 0, -1], [-1, 0, 0], [0, 1, 0]]``, so a device held level and pointing
forward has the identity orientation in both.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from omg_core.plugins.spec import ConditionError

__all__ = [
    "NUM_DEVICES",
    "OPENXR_TO_OMG",
    "PICO_DEVICES",
    "PicoKeypoints",
    "check_anchor_qpos",
    "load_pico_keypoints",
    "openxr_to_omg",
]

PICO_DEVICES: tuple[str, ...] = ("head", "left_hand", "right_hand")
NUM_DEVICES = len(PICO_DEVICES)
QPOS_DIM = 36

# Change of basis from OpenXR axes (x right, y up, z back) to OMG's (x forward, y left, z up).
OPENXR_TO_OMG = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])

# A frame time this close past the last sample still counts as covered (float rounding).
_TIME_TOLERANCE = 1e-6


def _as_float_array(value: Any, what: str) -> np.ndarray:
    try:
        return np.array(value, dtype=np.float64)  # a private copy
    except (TypeError, ValueError) as exc:
        raise ConditionError(f"pico: {what}: expected a numeric array, got {type(value).__name__} ({exc})") from None


def _first_bad(values: np.ndarray) -> tuple[int, str]:
    """(frame, device) of the first non-finite entry of a (T, 3, ...) array."""
    bad = ~np.isfinite(values.reshape(values.shape[0], values.shape[1], -1)).all(axis=2)  # (T, 3, ...) -> (T, 3)
    frame, device = np.argwhere(bad)[0]
    return int(frame), PICO_DEVICES[int(device)]


def check_anchor_qpos(anchor_qpos: Any) -> np.ndarray:
    """``anchor_qpos`` as a finite float64 ``(36,)`` qpos with a non-zero root quaternion, else ConditionError."""
    anchor = _as_float_array(anchor_qpos, "anchor_qpos")
    if anchor.shape != (QPOS_DIM,):
        raise ConditionError(
            f"pico: anchor_qpos: expected the G1 qpos of the last history frame, shape ({QPOS_DIM},) "
            f"[root xyz, root quat wxyz, 29 joints], got shape {anchor.shape}"
        )
    if not np.isfinite(anchor).all():
        raise ConditionError(
            f"pico: anchor_qpos: non-finite values at indices {np.flatnonzero(~np.isfinite(anchor)).tolist()}"
        )
    if np.linalg.norm(anchor[3:7]) < 1e-6:
        raise ConditionError("pico: anchor_qpos: root quaternion (indices 3:7, wxyz) is zero")
    return anchor


def openxr_to_omg(positions: np.ndarray, quaternions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenXR-convention poses -> OMG convention: positions ``(..., 3)``, quaternions wxyz ``(..., 4)``."""
    from omg_core.motion.rotations import matrix_to_quat, quat_mul

    basis = torch.as_tensor(OPENXR_TO_OMG)
    positions = torch.as_tensor(positions, dtype=torch.float64) @ basis.T  # p' = M p for row vectors
    q_basis = matrix_to_quat(basis)  # (4,): M as a rotation (det M = +1)
    q_inverse = q_basis * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=torch.float64)
    quats = torch.as_tensor(quaternions, dtype=torch.float64)
    converted = quat_mul(quat_mul(q_basis.expand_as(quats), quats), q_inverse.expand_as(quats))  # M R Mᵀ
    return positions.numpy(), converted.numpy()


@dataclass(frozen=True, eq=False)
class PicoKeypoints:
    """Headset and controller poses over time in the world frame, plus the anchor that canonicalizes them.

    Attributes:
        positions: ``(T, 3, 3)`` device positions (m, z up), devices in ``PICO_DEVICES`` order.
        quaternions: ``(T, 3, 4)`` device orientations, wxyz (normalized here).
        times: ``(T,)`` strictly increasing sample times in seconds.
        anchor_qpos: ``(36,)`` G1 qpos of the last history frame; required by
            ``preprocess``, set by whoever holds the history (:meth:`with_anchor`).
        start_time: time (same clock as ``times``) of the first future frame;
            None = ``times[0]``.
    """

    positions: np.ndarray
    quaternions: np.ndarray
    times: np.ndarray
    anchor_qpos: np.ndarray | None = None
    start_time: float | None = None

    def __post_init__(self) -> None:
        positions = _as_float_array(self.positions, "positions")
        quaternions = _as_float_array(self.quaternions, "quaternions")
        times = _as_float_array(self.times, "times")
        if positions.ndim != 3 or positions.shape[1:] != (NUM_DEVICES, 3) or positions.shape[0] < 1:
            raise ConditionError(
                f"pico: positions: expected (T, {NUM_DEVICES}, 3) for {list(PICO_DEVICES)} with T >= 1, "
                f"got shape {positions.shape}"
            )
        frames = positions.shape[0]
        if quaternions.shape != (frames, NUM_DEVICES, 4):
            raise ConditionError(
                f"pico: quaternions: expected ({frames}, {NUM_DEVICES}, 4) wxyz to match positions, "
                f"got shape {quaternions.shape}"
            )
        if times.shape != (frames,):
            raise ConditionError(
                f"pico: times: expected ({frames},) seconds to match positions, got shape {times.shape}"
            )
        for name, values in (("positions", positions), ("quaternions", quaternions)):
            if not np.isfinite(values).all():
                frame, device = _first_bad(values)
                raise ConditionError(f"pico: {name}: non-finite value at frame {frame}, device {device!r}")
        norms = np.linalg.norm(quaternions, axis=-1)  # (T, 3)
        if (norms < 1e-6).any():
            frame, device = np.argwhere(norms < 1e-6)[0]
            raise ConditionError(
                f"pico: quaternions: zero quaternion at frame {frame}, device {PICO_DEVICES[device]!r}"
            )
        if not np.isfinite(times).all():
            raise ConditionError(
                f"pico: times: non-finite value at frame {int(np.flatnonzero(~np.isfinite(times))[0])}"
            )
        steps = np.diff(times)
        if (steps <= 0).any():
            frame = int(np.flatnonzero(steps <= 0)[0]) + 1
            raise ConditionError(
                f"pico: times must be strictly increasing; frame {frame} at {times[frame]:.6f} s follows "
                f"{times[frame - 1]:.6f} s"
            )
        object.__setattr__(self, "positions", positions)
        object.__setattr__(self, "quaternions", quaternions / norms[..., None])
        object.__setattr__(self, "times", times)
        if self.start_time is not None:
            start = float(self.start_time)
            if not math.isfinite(start) or start < times[0] - _TIME_TOLERANCE:
                raise ConditionError(
                    f"pico: start_time {self.start_time} must be finite and >= times[0] = {times[0]:.6f}"
                )
            object.__setattr__(self, "start_time", start)
        if self.anchor_qpos is not None:
            object.__setattr__(self, "anchor_qpos", check_anchor_qpos(self.anchor_qpos))

    @classmethod
    def from_array(
        cls,
        keypoints: Any,
        *,
        fps: float | None = None,
        timestamps: Any = None,
        anchor_qpos: Any = None,
        start_time: float | None = None,
    ) -> PicoKeypoints:
        """From a ``(T, 3, 7)`` array ``[x, y, z, qw, qx, qy, qz]`` per device, with ``fps`` or ``timestamps``."""
        array = _as_float_array(keypoints, "keypoints")
        if array.ndim != 3 or array.shape[1:] != (NUM_DEVICES, 7):
            raise ConditionError(
                f"pico: keypoints: expected (T, {NUM_DEVICES}, 7) = [x, y, z, qw, qx, qy, qz] for "
                f"{list(PICO_DEVICES)}, got shape {array.shape}"
            )
        if timestamps is not None:
            times = _as_float_array(timestamps, "timestamps")  # shape checked against T in __post_init__
        elif fps is not None:
            if isinstance(fps, bool) or not (math.isfinite(float(fps)) and float(fps) > 0):
                raise ConditionError(f"pico: fps must be finite and > 0, got {fps!r}")
            times = np.arange(array.shape[0]) / float(fps)
        else:
            raise ConditionError("pico: keypoints need a clock: give fps= or timestamps=")
        return cls(array[..., :3], array[..., 3:], times, anchor_qpos=anchor_qpos, start_time=start_time)

    @classmethod
    def from_raw(cls, raw: Any) -> PicoKeypoints:
        """Coerce what users pass to ``preprocess``: a PicoKeypoints, or a mapping with ``keypoints`` (T, 3, 7)
        and ``fps`` / ``timestamps``, or with ``path`` (an ``.npz`` for :func:`load_pico_keypoints`, plus
        ``convention``), each with ``anchor_qpos`` and optionally ``start_time``.
        """
        if isinstance(raw, PicoKeypoints):
            return raw
        if isinstance(raw, (str, Path)):
            raise ConditionError(
                f"pico: got the file path {str(raw)!r} without an anchor; pass "
                "{'path': ..., 'anchor_qpos': <last history qpos (36,)>} or "
                "load_pico_keypoints(path).with_anchor(anchor_qpos)"
            )
        if not isinstance(raw, Mapping):
            raise ConditionError(
                "pico: expected PicoKeypoints or a mapping {'keypoints': (T, 3, 7), 'fps': ..., 'anchor_qpos': (36,)}, "
                f"got {type(raw).__name__}"
            )
        allowed = {"keypoints", "path", "fps", "timestamps", "anchor_qpos", "start_time", "convention"}
        unknown = sorted(set(raw) - allowed)
        if unknown:
            raise ConditionError(f"pico: unknown input keys {unknown}; expected some of {sorted(allowed)}")
        sources = [key for key in ("keypoints", "path") if key in raw]
        if len(sources) != 1:
            raise ConditionError(f"pico: give exactly one of 'keypoints' or 'path', got {sources or 'none'}")
        common = {key: raw[key] for key in ("anchor_qpos", "start_time") if key in raw}
        if sources[0] == "path":
            stray = sorted({"fps", "timestamps"} & set(raw))
            if stray:
                raise ConditionError(f"pico: {stray} are read from the file; do not pass them with 'path'")
            loaded = load_pico_keypoints(raw["path"], convention=raw.get("convention", "omg"))
            return dataclasses.replace(loaded, **common)
        keypoints = raw["keypoints"]
        if raw.get("convention", "omg") == "openxr":
            array = _as_float_array(keypoints, "keypoints")
            if array.ndim == 3 and array.shape[1:] == (NUM_DEVICES, 7):
                positions, quats = openxr_to_omg(array[..., :3], array[..., 3:])
                keypoints = np.concatenate([positions, quats], axis=-1)
        elif raw.get("convention", "omg") != "omg":
            raise ConditionError(f"pico: convention must be 'omg' or 'openxr', got {raw['convention']!r}")
        return cls.from_array(keypoints, fps=raw.get("fps"), timestamps=raw.get("timestamps"), **common)

    @property
    def num_frames(self) -> int:
        return int(self.positions.shape[0])

    @property
    def duration(self) -> float:
        return float(self.times[-1] - self.times[0])

    def with_anchor(self, anchor_qpos: Any, *, start_time: float | None = None) -> PicoKeypoints:
        """A copy with ``anchor_qpos`` (and optionally ``start_time``) set."""
        start = self.start_time if start_time is None else start_time
        return dataclasses.replace(self, anchor_qpos=anchor_qpos, start_time=start)

    def window(self, frames: int, fps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Poses at ``start_time + k / fps`` for k < ``frames``.

        Returns positions ``(frames, 3, 3)`` (linear interpolation), quaternions
        ``(frames, 3, 4)`` (slerp) and a ``(frames,)`` mask; frames after the last
        sample are identity / zero with mask False.
        """
        from omg_core.motion.rotations import quat_slerp

        start = self.times[0] if self.start_time is None else self.start_time
        times = start + np.arange(frames) / fps  # (frames,) seconds on the recording's clock
        valid = times <= self.times[-1] + _TIME_TOLERANCE
        positions = np.zeros((frames, NUM_DEVICES, 3))
        quaternions = np.zeros((frames, NUM_DEVICES, 4))
        quaternions[..., 0] = 1.0
        if valid.any():
            query = np.clip(times[valid], self.times[0], self.times[-1])
            upper = np.clip(np.searchsorted(self.times, query, side="right"), 1, max(self.num_frames - 1, 1))
            lower = upper - 1
            if self.num_frames == 1:
                upper = lower = np.zeros_like(upper)
                weight = np.zeros(query.shape)
            else:
                weight = (query - self.times[lower]) / (self.times[upper] - self.times[lower])
            w = weight[:, None, None]  # (N,) -> (N, 1, 1)
            positions[valid] = (1.0 - w) * self.positions[lower] + w * self.positions[upper]
            slerped = quat_slerp(
                torch.as_tensor(self.quaternions[lower]),
                torch.as_tensor(self.quaternions[upper]),
                torch.as_tensor(weight)[:, None].expand(-1, NUM_DEVICES),  # (N,) -> (N, 3)
            )
            quaternions[valid] = slerped.numpy()
        return positions, quaternions, valid


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    from omg_core.errors import InputFileError, UntrustedFileError
    from omg_core.limits import load_npz

    try:  # bounded before anything is inflated (omg_core.limits); never unpickles
        return load_npz(path, "Pico recording .npz")
    except (InputFileError, UntrustedFileError) as exc:
        raise ConditionError(f"pico: {path}: unreadable .npz ({exc})") from None


def load_pico_keypoints(path: str | Path, *, convention: Literal["omg", "openxr"] = "omg") -> PicoKeypoints:
    """Read a recorded Pico session (``.npz``, see the module docstring) as world-frame :class:`PicoKeypoints`.

    ``convention="openxr"`` converts poses stored in the Pico / OpenXR axes to OMG's.
    The result has no anchor yet; set it with :meth:`PicoKeypoints.with_anchor`.
    """
    path = Path(path)
    if convention not in ("omg", "openxr"):
        raise ConditionError(f"pico: convention must be 'omg' or 'openxr', got {convention!r}")
    if not path.is_file():
        reason = "no such file" if not path.exists() else "not a regular file (a device, FIFO or folder)"
        raise ConditionError(f"pico: {path}: {reason}")
    if path.suffix.lower() != ".npz":
        raise ConditionError(f"pico: {path}: unsupported file type {path.suffix!r}; expected .npz")
    arrays = _load_npz(path)
    if "keypoints" not in arrays:
        raise ConditionError(f"pico: {path}: missing key 'keypoints' (T, 3, 7); found {sorted(arrays)}")
    keypoints = _as_float_array(arrays["keypoints"], f"{path}: keypoints")
    if keypoints.ndim != 3 or keypoints.shape[1:] != (NUM_DEVICES, 7):
        raise ConditionError(
            f"pico: {path}: 'keypoints' must be (T, {NUM_DEVICES}, 7) = [x, y, z, qw, qx, qy, qz] for "
            f"{list(PICO_DEVICES)}, got shape {keypoints.shape}"
        )
    timestamps = arrays.get("timestamps")
    fps = None
    if timestamps is None:
        if "fps" not in arrays:
            raise ConditionError(f"pico: {path}: no clock; expected 'fps' (scalar) or 'timestamps' (T,) seconds")
        fps_array = np.asarray(arrays["fps"])
        if fps_array.size != 1 or not np.issubdtype(fps_array.dtype, np.number):
            raise ConditionError(f"pico: {path}: 'fps' must be one number, got {fps_array!r}")
        fps = float(fps_array.reshape(()))  # (1,) or () -> ()
    if convention == "openxr":
        positions, quats = openxr_to_omg(keypoints[..., :3], keypoints[..., 3:])
        keypoints = np.concatenate([positions, quats], axis=-1)
    try:
        return PicoKeypoints.from_array(keypoints, fps=fps, timestamps=timestamps)
    except ConditionError as exc:
        raise ConditionError(f"{exc} (in {path})") from None
