"""Recorded signals a modality stores in a dataset: :class:`SignalSpec`.

A modality whose input is *recorded* alongside the motion (an IMU suit, a
gamepad, a second camera's features) declares the per-frame signals it needs
on its :class:`~omg_core.plugins.spec.ModalitySpec` (``signals = (SignalSpec(...),)``).
``omg data build`` then finds them for every clip, resamples them to the
dataset's frame rate, stores them in their own shards (``shards/NAME-00000.npy``
float32 ``(N, channels)`` + ``shards/NAME_mask-00000.npy`` bool ``(N,)``) and
``WindowDataset`` batches them under ``batch[NAME]`` ``[B,H,channels]`` and
``batch[NAME + "_mask"]`` ``[B,H]`` over the window's H future frames. The
spec's :meth:`~omg_core.plugins.spec.ModalitySpec.from_signals` turns them into
the modality's Condition. Nothing in the core names the signal.

Where a clip's signal comes from (first match wins; ``docs/plugins.md``,
"Recorded signals"):

1. ``"signals": {"NAME": {"path": ..., "fps": ..., "offset_s": ...}}`` in the
   clip's ``<clip>.sidecar.json`` (paths relative to the sidecar);
2. ``omg data build SOURCES --modality-data MODALITY=DIR`` (or
   ``SIGNAL=DIR``): ``DIR/<clip name>.NAME.npy``, else ``DIR/<clip name>.npy``
   where the clip name is the motion file's path relative to its source folder
   without the suffix (the same name a captions table uses);
3. by convention, the file next to the motion file: ``clip.csv`` ->
   ``clip.NAME.npy``;
4. a LeRobot v3 source: the frame column :attr:`SignalSpec.lerobot_column`
   (with the optional bool column :attr:`SignalSpec.lerobot_mask_column`).

A signal file is a float ``.npy`` of ``(T, channels)`` (or ``(T, *frame_shape)``
whose product is ``channels``) at the motion file's own frame rate unless the
sidecar says ``fps``; it is linearly resampled to the dataset's rate, and motion
frames it does not cover get mask False. A malformed file rejects its clip with
the reason in the build report.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Literal

from omg_core.errors import PluginError

__all__ = [
    "RESERVED_SIGNAL_NAMES",
    "SignalSpec",
    "mask_kind",
    "validate_signal_spec",
]

# batch keys and shard kinds the core itself uses; a signal may take none of them
RESERVED_SIGNAL_NAMES: frozenset[str] = frozenset(
    {"qpos", "world", "history", "future", "anchor_qpos", "text", "text_mask", "clip", "start", "source", "signals"}
)
_NAME_PATTERN = re.compile(r"[a-z][a-z0-9_]*")
_MAX_NAME_LENGTH = 48
_MAX_CHANNELS = 1 << 16


def mask_kind(name: str) -> str:
    """The shard kind (and batch key) of signal ``name``'s per-frame validity mask."""
    return f"{name}_mask"


@dataclass(frozen=True)
class SignalSpec:
    """One per-frame signal a modality stores in datasets.

    name: shard kind and batch key (``[a-z][a-z0-9_]*``, not ending in ``_mask``, not a core key such as
        ``qpos``); unique across installed plugins (it may equal its own modality's name).
    channels: values per frame (the stored ``(N, channels)`` width).
    frame_shape: the per-frame shape files may use instead of ``(channels,)`` (e.g. ``(22, 3)`` joints); its
        product must be ``channels``. Default: ``(channels,)``.
    description: what the values are, in which units and frame (shown by ``omg data info``).
    lerobot_column / lerobot_mask_column: the LeRobot v3 frame columns holding the signal (``channels`` floats
        per frame) and its bool validity, if LeRobot datasets carry it.
    resample: True (default): a file at another rate is linearly resampled to the dataset's; False: the values
        are features of the dataset's own frames (row i = dataset frame i, e.g. precomputed audio features),
        never interpolated — a file's rows are taken as they are and a LeRobot root must have the dataset's fps.
    dtype: the stored dtype (float32).
    """

    name: str
    channels: int
    frame_shape: tuple[int, ...] | None = None
    description: str = ""
    lerobot_column: str | None = None
    lerobot_mask_column: str | None = None
    resample: bool = True
    dtype: Literal["float32"] = "float32"

    @property
    def suffix(self) -> str:
        """The sidecar file suffix of this signal next to a motion file: ``clip.csv`` -> ``clip<suffix>``."""
        return f".{self.name}.npy"

    @property
    def shape(self) -> tuple[int, ...]:
        return self.frame_shape if self.frame_shape is not None else (self.channels,)

    def describe(self) -> dict[str, object]:
        """What a dataset manifest records about the signal (enough to read its shards without the plugin)."""
        return {"channels": self.channels, "dtype": self.dtype, "description": self.description}


def validate_signal_spec(signal: object, owner: str) -> SignalSpec:
    """Return ``signal`` if it is a valid SignalSpec, else raise PluginError naming ``owner`` (the modality)."""
    if not isinstance(signal, SignalSpec):
        raise PluginError(f"{owner}: signals must hold SignalSpec instances, got {type(signal).__name__} {signal!r}")
    name = signal.name
    if not isinstance(name, str) or not _NAME_PATTERN.fullmatch(name) or len(name) > _MAX_NAME_LENGTH:
        raise PluginError(
            f"{owner}: invalid signal name {name!r}: expected a lowercase identifier [a-z][a-z0-9_]* of at most "
            f"{_MAX_NAME_LENGTH} characters"
        )
    if name in RESERVED_SIGNAL_NAMES or name.endswith("_mask"):
        raise PluginError(
            f"{owner}: signal name {name!r} is reserved (core keys {sorted(RESERVED_SIGNAL_NAMES)} and names "
            "ending in '_mask')"
        )
    channels = signal.channels
    if isinstance(channels, bool) or not isinstance(channels, int) or not (0 < channels <= _MAX_CHANNELS):
        raise PluginError(f"{owner}: signal {name!r}: channels must be an int in 1..{_MAX_CHANNELS}, got {channels!r}")
    if signal.frame_shape is not None:
        shape = signal.frame_shape
        if (
            not isinstance(shape, tuple)
            or not shape
            or not all(isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in shape)
            or math.prod(shape) != channels
        ):
            raise PluginError(
                f"{owner}: signal {name!r}: frame_shape must be a tuple of positive ints whose product is "
                f"channels={channels}, got {shape!r}"
            )
    if not isinstance(signal.resample, bool):
        raise PluginError(f"{owner}: signal {name!r}: resample must be a bool, got {signal.resample!r}")
    if signal.dtype != "float32":
        raise PluginError(f"{owner}: signal {name!r}: dtype must be 'float32', got {signal.dtype!r}")
    for field_name in ("lerobot_column", "lerobot_mask_column"):
        value = getattr(signal, field_name)
        if value is not None and (not isinstance(value, str) or not value or len(value) > 256):
            raise PluginError(f"{owner}: signal {name!r}: {field_name} must be a non-empty string, got {value!r}")
    return signal
