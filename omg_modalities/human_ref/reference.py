"""Human reference motion as the ``human_ref`` modality reads it: 22 world-frame joints, a frame rate, an anchor.

:class:`HumanReference` is the raw input of ``HumanRefSpec.preprocess``. Its
``joints`` are in the **world** frame the robot's history lives in (metres, z
up); ``anchor_qpos`` is the robot's qpos at the last history frame, which
defines the canonical frame (the same one the motion features use). Files are
read by :func:`load_human_reference`:

- ``.npy``: a ``(T, 22, 3)`` SMPL-order array, a ``(T, J>=22, 3)`` SMPL-family
  array (first 22 joints used) or the ``(T, 53, 3)`` holosoma Mixamo mocap; a
  ``.npy`` has no frame rate, so ``fps`` must be given;
- ``.npz`` (AMASS / SMPL-X-style joint exports): joint positions under
  ``joints``, ``Jtr``, ``joint_positions`` or ``positions`` ``(T, J>=22, 3)``,
  the frame rate under ``mocap_framerate``, ``mocap_frame_rate``, ``fps`` or
  ``framerate``, optional ``joint_names`` (J,) strings to pick joints by name.

``up_axis="y"`` converts y-up data (SMPL's native frame, most AMASS exports)
to z-up by rotating +90° about x: ``(x, y, z) -> (x, -z, y)``. ``unit_scale``
converts lengths to metres (0.01 for centimetres).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from omg_core.plugins.spec import ConditionError
from omg_modalities.human_ref.skeleton import NUM_JOINTS, SMPL_JOINT_NAMES, SMPL_PARENTS, select_smpl_joints

__all__ = [
    "FPS_KEYS",
    "JOINT_KEYS",
    "HumanReference",
    "bone_lengths",
    "check_anchor_qpos",
    "load_human_reference",
    "resample_positions",
    "y_up_to_z_up",
]

JOINT_KEYS: tuple[str, ...] = ("joints", "Jtr", "joint_positions", "positions")
FPS_KEYS: tuple[str, ...] = ("mocap_framerate", "mocap_frame_rate", "fps", "framerate")
QPOS_DIM = 36

# A frame time this close past the last sample still counts as covered (float rounding of k / fps).
_TIME_TOLERANCE = 1e-6
# Plausible median pelvis-to-head distance of a human (or the G1 proxy), in metres.
_TORSO_RANGE_M = (0.2, 1.5)

_PELVIS = SMPL_JOINT_NAMES.index("pelvis")
_HEAD = SMPL_JOINT_NAMES.index("head")


def _as_float_array(value: Any, what: str) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ConditionError(
            f"human_ref: {what}: expected a numeric array, got {type(value).__name__} ({exc})"
        ) from None
    return array


def _first_bad_frame(values: np.ndarray) -> int:
    bad = ~np.isfinite(values.reshape(values.shape[0], -1)).all(axis=1)  # (T, ...) -> (T, rest) -> (T,)
    return int(np.flatnonzero(bad)[0])


def check_anchor_qpos(anchor_qpos: Any, what: str = "human_ref: anchor_qpos") -> np.ndarray:
    """``anchor_qpos`` as a finite float64 ``(36,)`` qpos with a non-zero root quaternion, else ConditionError."""
    anchor = np.array(_as_float_array(anchor_qpos, what.split(": ", 1)[-1]))  # a private, writable copy
    if anchor.shape != (QPOS_DIM,):
        raise ConditionError(
            f"{what}: expected the G1 qpos of the last history frame, shape ({QPOS_DIM},) "
            f"[root xyz, root quat wxyz, 29 joints], got shape {anchor.shape}"
        )
    if not np.isfinite(anchor).all():
        raise ConditionError(
            f"{what}: has non-finite values at indices {np.flatnonzero(~np.isfinite(anchor)).tolist()}"
        )
    if np.linalg.norm(anchor[3:7]) < 1e-6:
        raise ConditionError(f"{what}: root quaternion (indices 3:7, wxyz) is zero")
    return anchor


def resample_positions(points: np.ndarray, source_fps: float, target_fps: float) -> np.ndarray:
    """Linearly interpolate ``points`` ``(T, ...)`` sampled at ``source_fps`` onto a ``target_fps`` grid.

    The result covers the same time span: frames ``k / target_fps`` for every k up
    to the last source frame's time, ``floor((T - 1) · target / source) + 1`` frames.
    """
    points = np.asarray(points)
    if points.ndim < 1 or points.shape[0] < 1:
        raise ConditionError(f"human_ref: resample_positions: expected (T, ...) with T >= 1, got shape {points.shape}")
    for name, fps in (("source_fps", source_fps), ("target_fps", target_fps)):
        if not (math.isfinite(fps) and fps > 0):
            raise ConditionError(f"human_ref: resample_positions: {name} must be finite and > 0, got {fps}")
    if source_fps == target_fps:
        return points.copy()
    frames = math.floor((points.shape[0] - 1) * target_fps / source_fps + _TIME_TOLERANCE) + 1
    return _interpolate(points, np.arange(frames) * (source_fps / target_fps))


def _interpolate(points: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Values of ``points`` ``(T, ...)`` at fractional frame indices ``positions`` (N,) in [0, T - 1]."""
    last = points.shape[0] - 1
    positions = np.clip(positions, 0.0, last)
    lower = np.minimum(np.floor(positions).astype(np.int64), max(last - 1, 0))
    upper = np.minimum(lower + 1, last)
    weight = (positions - lower).reshape((-1,) + (1,) * (points.ndim - 1))  # (N,) -> (N, 1, ...)
    return (1.0 - weight) * points[lower] + weight * points[upper]


@dataclass(frozen=True, eq=False)
class HumanReference:
    """22 human joints over time in the world frame, plus the anchor that canonicalizes them.

    Attributes:
        joints: ``(T, 22, 3)`` joint positions in SMPL order (``SMPL_JOINT_NAMES``),
            metres, z up, in the same world frame as the robot's motion.
        fps: frame rate of ``joints``; ``preprocess`` resamples to the motion's rate
            by linear interpolation.
        anchor_qpos: ``(36,)`` G1 qpos of the last history frame. Required by
            ``preprocess``: the joints are canonicalized by its root position and
            heading, exactly like the motion features. Callers that hold the
            history (the pipeline, the trainer) set it, e.g. with :meth:`with_anchor`.
        align_to_anchor: the joints come from another world frame (e.g. a mocap
            file): first move them so that the human's pelvis at ``start_time``
            lies (in x, y) on the anchor's root and the human faces the anchor's
            heading (heights are kept). False: the joints already share the
            robot's world frame (paired data, live capture).
        start_time: seconds into ``joints`` of the first future frame (lets a
            streaming caller slide along a long reference).
    """

    joints: np.ndarray
    fps: float
    anchor_qpos: np.ndarray | None = None
    align_to_anchor: bool = False
    start_time: float = 0.0

    def __post_init__(self) -> None:
        joints = _as_float_array(self.joints, "joints")
        if joints.ndim != 3 or joints.shape[1:] != (NUM_JOINTS, 3) or joints.shape[0] < 1:
            raise ConditionError(
                f"human_ref: joints: expected (T, {NUM_JOINTS}, 3) positions of the SMPL body joints with T >= 1, "
                f"got shape {joints.shape}"
            )
        if not np.isfinite(joints).all():
            frame = _first_bad_frame(joints)
            raise ConditionError(f"human_ref: joints: non-finite value at frame {frame}")
        if isinstance(self.fps, bool) or not isinstance(self.fps, (int, float, np.number)):
            raise ConditionError(f"human_ref: fps: expected a number, got {type(self.fps).__name__}")
        if not (math.isfinite(float(self.fps)) and float(self.fps) > 0):
            raise ConditionError(f"human_ref: fps: must be finite and > 0, got {self.fps}")
        if not (math.isfinite(float(self.start_time)) and float(self.start_time) >= 0):
            raise ConditionError(f"human_ref: start_time: must be finite and >= 0 seconds, got {self.start_time}")
        object.__setattr__(self, "joints", joints.astype(np.float32))
        object.__setattr__(self, "fps", float(self.fps))
        object.__setattr__(self, "start_time", float(self.start_time))
        object.__setattr__(self, "align_to_anchor", bool(self.align_to_anchor))
        if self.anchor_qpos is not None:
            object.__setattr__(self, "anchor_qpos", check_anchor_qpos(self.anchor_qpos))

    @property
    def num_frames(self) -> int:
        return int(self.joints.shape[0])

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame."""
        return (self.num_frames - 1) / self.fps

    def with_anchor(self, anchor_qpos: Any, *, align_to_anchor: bool | None = None) -> HumanReference:
        """A copy with ``anchor_qpos`` (and optionally ``align_to_anchor``) set."""
        align = self.align_to_anchor if align_to_anchor is None else align_to_anchor
        return dataclasses.replace(self, anchor_qpos=anchor_qpos, align_to_anchor=align)

    def resampled(self, fps: float) -> HumanReference:
        """The same motion at ``fps`` (linear interpolation over the same time span)."""
        return dataclasses.replace(self, joints=resample_positions(self.joints, self.fps, fps), fps=fps)

    def window(self, frames: int, fps: float) -> tuple[np.ndarray, np.ndarray]:
        """Joints at ``start_time + k / fps`` for k < ``frames``: ``(frames, 22, 3)`` float32 and a validity mask.

        Frames past the end of the reference are zero with mask False.
        """
        times = self.start_time + np.arange(frames) / fps  # (frames,) seconds into the reference
        source_index = times * self.fps  # fractional frame index into joints
        valid = source_index <= (self.num_frames - 1) + _TIME_TOLERANCE
        window = np.zeros((frames, NUM_JOINTS, 3), dtype=np.float32)
        if valid.any():
            window[valid] = _interpolate(self.joints.astype(np.float64), source_index[valid])
        return window, valid

    @classmethod
    def from_raw(cls, raw: Any) -> HumanReference:
        """Coerce what users pass to ``preprocess``: a HumanReference, or a mapping with keys
        ``joints`` (or ``points``), ``fps`` (default 30), ``anchor_qpos``, ``align_to_anchor``, ``start_time``,
        or with ``path`` (a file for :func:`load_human_reference`, plus its keyword options) instead of ``joints``.
        """
        if isinstance(raw, HumanReference):
            return raw
        if isinstance(raw, (str, Path)):
            raise ConditionError(
                f"human_ref: got the file path {str(raw)!r} without an anchor; pass "
                "{'path': ..., 'anchor_qpos': <last history qpos (36,)>} or "
                "load_human_reference(path).with_anchor(anchor_qpos)"
            )
        if not isinstance(raw, Mapping):
            raise ConditionError(
                "human_ref: expected a HumanReference or a mapping {'joints': (T, 22, 3), 'fps': ..., "
                f"'anchor_qpos': (36,)}}, got {type(raw).__name__}"
            )
        allowed = {"joints", "points", "path", "fps", "anchor_qpos", "align_to_anchor", "start_time"}
        loader_options = {"up_axis", "unit_scale", "validate"}
        unknown = sorted(set(raw) - allowed - loader_options)
        if unknown:
            raise ConditionError(
                f"human_ref: unknown input keys {unknown}; expected some of {sorted(allowed | loader_options)}"
            )
        sources = [key for key in ("joints", "points", "path") if key in raw]
        if len(sources) != 1:
            raise ConditionError(
                f"human_ref: give exactly one of 'joints', 'points' or 'path', got {sources or 'none'}"
            )
        common = {key: raw[key] for key in ("anchor_qpos", "align_to_anchor", "start_time") if key in raw}
        if sources[0] == "path":
            options = {key: raw[key] for key in loader_options if key in raw}
            loaded = load_human_reference(raw["path"], fps=raw.get("fps"), **options)
            return dataclasses.replace(loaded, **common)
        stray = sorted(set(raw) & loader_options)
        if stray:
            raise ConditionError(f"human_ref: {stray} only apply to a 'path' input")
        return cls(joints=raw[sources[0]], fps=raw.get("fps", 30.0), **common)


def y_up_to_z_up(points: np.ndarray) -> np.ndarray:
    """Rotate y-up positions ``(..., 3)`` by +90° about x into z-up: ``(x, y, z) -> (x, -z, y)``."""
    points = np.asarray(points)
    return np.stack([points[..., 0], -points[..., 2], points[..., 1]], axis=-1)


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    from omg_core.errors import InputFileError, UntrustedFileError
    from omg_core.limits import load_npz

    try:  # bounded before anything is inflated (omg_core.limits); never unpickles
        return load_npz(path, "human reference .npz")
    except (InputFileError, UntrustedFileError) as exc:
        raise ConditionError(f"human_ref: {path}: unreadable .npz ({exc})") from None


def _npz_fps(arrays: Mapping[str, np.ndarray], path: Path) -> float | None:
    for key in FPS_KEYS:
        if key in arrays:
            value = np.asarray(arrays[key])
            if value.size != 1 or not np.issubdtype(value.dtype, np.number):
                raise ConditionError(
                    f"human_ref: {path}: {key!r} must be one number (frames per second), got {value!r}"
                )
            return float(value.reshape(()))  # (1,) or () -> ()
    return None


def _check_layout(joints: np.ndarray, path: Path) -> None:
    """Catch the common unit / axis mistakes: pelvis-head distance and which way is up."""
    torso = joints[:, _HEAD] - joints[:, _PELVIS]  # (T, 3)
    length = float(np.median(np.linalg.norm(torso, axis=-1)))
    low, high = _TORSO_RANGE_M
    if not low <= length <= high:
        raise ConditionError(
            f"human_ref: {path}: median pelvis-to-head distance is {length:.3g}, expected {low}-{high} m for a "
            "human: the joints are probably not in metres (pass unit_scale=0.01 for cm, 0.001 for mm) "
            "or not in SMPL order; validate=False skips this check"
        )
    up = np.median(torso, axis=0) / length
    if up[2] < 0.5:
        hint = " (it points along y: pass up_axis='y')" if abs(up[1]) > 0.5 else ""
        raise ConditionError(
            f"human_ref: {path}: the median pelvis-to-head direction is {np.round(up, 2).tolist()}, not z up{hint}; "
            "validate=False skips this check"
        )


def bone_lengths(joints: np.ndarray) -> np.ndarray:
    """Per-frame length of each of the 21 SMPL bones ``(T, 21)`` (joint to its parent)."""
    child = np.arange(1, NUM_JOINTS)
    parent = np.asarray(SMPL_PARENTS[1:])
    return np.linalg.norm(joints[:, child] - joints[:, parent], axis=-1)


def load_human_reference(
    path: str | Path,
    *,
    fps: float | None = None,
    up_axis: Literal["z", "y"] = "z",
    unit_scale: float = 1.0,
    validate: bool = True,
) -> HumanReference:
    """Read a human reference motion file (see the module docstring) as a world-frame :class:`HumanReference`.

    Args:
        path: ``.npy`` or ``.npz`` file.
        fps: frame rate; required for ``.npy``, overrides the file's for ``.npz``.
        up_axis: ``"z"`` (as stored) or ``"y"`` (convert y-up to z-up).
        unit_scale: multiply lengths by this to get metres.
        validate: check that the result looks like a human in metres with z up.

    The result has no anchor yet; set it with :meth:`HumanReference.with_anchor`.
    """
    path = Path(path)
    if up_axis not in ("z", "y"):
        raise ConditionError(f"human_ref: up_axis must be 'z' or 'y', got {up_axis!r}")
    if not (math.isfinite(unit_scale) and unit_scale > 0):
        raise ConditionError(f"human_ref: unit_scale must be finite and > 0, got {unit_scale}")
    if not path.is_file():
        reason = "no such file" if not path.exists() else "not a regular file (a device, FIFO or folder)"
        raise ConditionError(f"human_ref: {path}: {reason}")
    suffix = path.suffix.lower()
    joint_names: tuple[str, ...] | None = None
    if suffix == ".npy":
        from omg_core.errors import InputFileError, UntrustedFileError
        from omg_core.limits import load_npy

        try:
            points = load_npy(path, "human reference .npy")
        except (InputFileError, UntrustedFileError) as exc:
            raise ConditionError(f"human_ref: {path}: unreadable .npy ({exc})") from None
        if fps is None:
            raise ConditionError(f"human_ref: {path}: a .npy file holds no frame rate; pass fps=")
        source_fps = fps
    elif suffix == ".npz":
        arrays = _load_npz(path)
        keys = [key for key in JOINT_KEYS if key in arrays]
        if not keys:
            hint = (
                " (an AMASS parameter file: joint positions need an SMPL body model; export joints first)"
                if "poses" in arrays
                else ""
            )
            raise ConditionError(
                f"human_ref: {path}: no joint positions; expected one of the keys {list(JOINT_KEYS)}, "
                f"found {sorted(arrays)}{hint}"
            )
        points = arrays[keys[0]]
        if "joint_names" in arrays:
            names = np.asarray(arrays["joint_names"])
            if names.dtype.kind not in ("U", "S"):
                raise ConditionError(f"human_ref: {path}: 'joint_names' must be an array of strings, got {names.dtype}")
            joint_names = tuple(str(name) for name in names.astype(str).reshape(-1))
        file_fps = _npz_fps(arrays, path)
        source_fps = fps if fps is not None else file_fps
        if source_fps is None:
            raise ConditionError(
                f"human_ref: {path}: no frame rate; expected one of the keys {list(FPS_KEYS)} or pass fps="
            )
    else:
        raise ConditionError(f"human_ref: {path}: unsupported file type {suffix!r}; expected .npy or .npz")
    points = _as_float_array(points, f"{path}")
    try:
        joints = select_smpl_joints(points, joint_names)
    except ConditionError as exc:
        raise ConditionError(f"{exc} (in {path})") from None
    joints = joints.astype(np.float64) * unit_scale
    if up_axis == "y":
        joints = y_up_to_z_up(joints)
    if not np.isfinite(joints).all():
        raise ConditionError(f"human_ref: {path}: non-finite joint position at frame {_first_bad_frame(joints)}")
    if validate:
        _check_layout(joints, path)
    return HumanReference(joints=joints, fps=source_fps)
