"""Finding and reading the recorded signals of a clip (see :mod:`omg_core.plugins.signals` for the rules).

The build asks the plugin registry which signals exist (every registered
modality's :attr:`~omg_core.plugins.spec.ModalitySpec.signals`); this module
finds each signal's file for a clip, checks it and resamples it to the dataset
frame rate. Stored arrays are float32 ``(T, channels)`` with a bool ``(T,)`` mask.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from omg_core.data.errors import ClipRejected, SourceError
from omg_core.errors import InputFileError, UntrustedFileError
from omg_core.limits import load_npy
from omg_core.plugins.signals import SignalSpec, mask_kind

__all__ = ["SignalFile", "StoredSignal", "build_signals", "find_signal_files", "read_signal", "signal_arrays"]


def resample_frames(
    values: np.ndarray, source_fps: float, target_fps: float, num_frames: int, offset_s: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Frame-aligned values ``(T_src, D)`` sampled at motion frames ``k / target_fps + offset_s``, k < num_frames.

    Linear interpolation between source frames; motion frames outside the
    source's time range get zeros and mask False. Returns ((num_frames, D) float64, (num_frames,) bool).
    """
    source = np.asarray(values, dtype=np.float64)
    position = (np.arange(num_frames, dtype=np.float64) / target_fps + offset_s) * source_fps  # source frame index
    last = source.shape[0] - 1
    mask = (position >= -1e-9) & (position <= last + 1e-9)
    position = np.clip(position, 0.0, max(last, 0))
    lower = np.floor(position).astype(np.int64)
    upper = np.minimum(lower + 1, last)
    frac = (position - lower)[:, None]
    out = source[lower] * (1.0 - frac) + source[upper] * frac
    out[~mask] = 0.0
    return out, mask


@dataclass(frozen=True)
class SignalFile:
    """Where one clip's signal is: the ``.npy`` file, its frame rate (None: the motion file's) and time offset."""

    path: Path
    fps: float | None = None
    offset_s: float = 0.0


@dataclass(frozen=True)
class StoredSignal:
    """One clip's signal at the dataset rate: values ``(T, channels)`` float32 and mask ``(T,)`` bool."""

    values: np.ndarray
    mask: np.ndarray


def build_signals(modality_data: Mapping[str, Path]) -> tuple[dict[str, SignalSpec], dict[str, Path]]:
    """The registered signals and the ``--modality-data`` folder of each signal that has one.

    ``modality_data`` keys are modality names (every signal of that modality) or signal names; an unknown
    name, or a folder that does not exist, is a :class:`SourceError` naming what is available.
    """
    from omg_core.plugins import list_signals

    registered = list_signals()
    signals = {name: spec for name, (_, spec) in registered.items()}
    by_modality: dict[str, list[str]] = {}
    for name, (modality, _) in registered.items():
        by_modality.setdefault(modality, []).append(name)
    folders: dict[str, Path] = {}
    for key, folder in modality_data.items():
        names = by_modality.get(key) or ([key] if key in signals else [])
        if not names:
            available = sorted(set(by_modality) | set(signals))
            raise SourceError(
                f"--modality-data {key}={folder}: no installed modality or signal {key!r} stores recorded data "
                f"(modalities/signals that do: {', '.join(available) or 'none'}; see omg plugins list)"
            )
        folder = Path(folder)
        if not folder.is_dir():
            raise SourceError(f"--modality-data {key}={folder}: no such folder")
        for name in names:
            folders[name] = folder.resolve()
    return signals, folders


def find_signal_files(
    motion_path: Path,
    clip_name: str,
    signals: Mapping[str, SignalSpec],
    folders: Mapping[str, Path],
    sidecar_entries: Mapping[str, SignalFile] | None = None,
) -> dict[str, SignalFile]:
    """The file of every signal this clip has: sidecar entry, then ``--modality-data`` folder, then convention."""
    found: dict[str, SignalFile] = {}
    for name, spec in signals.items():
        if sidecar_entries and name in sidecar_entries:
            found[name] = sidecar_entries[name]
            continue
        folder = folders.get(name)
        candidates = []
        if folder is not None:
            candidates += [folder / f"{clip_name}{spec.suffix}", folder / f"{clip_name}.npy"]
        candidates.append(motion_path.with_name(motion_path.stem + spec.suffix))
        for candidate in candidates:
            if candidate.is_file():
                found[name] = SignalFile(candidate.resolve())
                break
    return found


def read_signal(
    spec: SignalSpec, where: SignalFile, *, num_frames: int, fps: float, motion_source_fps: float
) -> StoredSignal:
    """Load, check and resample one signal file to ``num_frames`` motion frames at ``fps``."""

    path = where.path
    column = f"signals.{spec.name}"
    try:
        array = load_npy(path, f"signal {spec.name!r}")
    except (InputFileError, UntrustedFileError) as exc:
        raise ClipRejected("unreadable", f"{path}: signal {spec.name!r} is not a readable .npy array ({exc})", column=column) from exc
    if not isinstance(array, np.ndarray) or not np.issubdtype(array.dtype, np.floating):
        kind = array.dtype if isinstance(array, np.ndarray) else type(array).__name__
        raise ClipRejected("bad_array", f"{path}: signal {spec.name!r} must be a floating-point array, got {kind}", column=column)
    shapes = {(spec.channels,), spec.shape}
    if array.ndim < 2 or tuple(array.shape[1:]) not in shapes or array.shape[0] == 0:
        expected = " or ".join(f"(T, {', '.join(map(str, shape))})" for shape in sorted(shapes))
        raise ClipRejected(
            "bad_array", f"{path}: signal {spec.name!r} has shape {tuple(array.shape)}, expected {expected}", column=column
        )
    values = array.reshape(array.shape[0], spec.channels)
    if not np.isfinite(values).all():
        frame = int(np.flatnonzero(~np.isfinite(values).all(axis=1))[0])
        raise ClipRejected(
            "non_finite", f"{path}: signal {spec.name!r}: non-finite value at frame {frame}", frame=frame, column=column
        )
    source_fps = where.fps or motion_source_fps
    if not spec.resample:  # features of the dataset's own frames: row i is frame i
        count = min(values.shape[0], num_frames)
        resampled = np.zeros((num_frames, spec.channels), dtype=np.float64)
        resampled[:count] = values[:count]
        mask = np.arange(num_frames) < count
        return StoredSignal(resampled.astype(np.float32), mask)
    resampled, mask = resample_frames(values, source_fps, fps, num_frames, where.offset_s)
    if not mask.any():
        raise ClipRejected(
            "sidecar",
            f"{path}: signal {spec.name!r} ({values.shape[0]} frames at {source_fps:g} fps, offset {where.offset_s:g} s) "
            "does not overlap the motion",
            column=column,
        )
    return StoredSignal(resampled.astype(np.float32), mask)


def signal_arrays(signals: Mapping[str, StoredSignal]) -> dict[str, np.ndarray]:
    """``{NAME: values, NAME_mask: mask}`` of a clip's signals: the shard kinds they are stored as."""
    out: dict[str, np.ndarray] = {}
    for name in sorted(signals):
        out[name] = signals[name].values
        out[mask_kind(name)] = signals[name].mask
    return out
