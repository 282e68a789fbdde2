"""Raw vision input -> a batch-of-1 Condition: image array or image file, plus the command name.

The Condition holds ``value`` images ``[B,3,S,S]`` float32 in [0, 1], a per-sample
``mask`` ``[B]`` and ``extra["command"]`` ids ``[B]`` int64 (indices into
``VisionConfig.commands``).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from omg_core.conditioning import Condition
from omg_core.plugins.spec import ConditionError
from omg_modalities.vision.config import VisionConfig

__all__ = [
    "COMMAND_KEY",
    "ImageLike",
    "VisionInput",
    "command_id",
    "image_to_tensor",
    "load_image",
    "preprocess_vision",
]

COMMAND_KEY = "command"

ImageLike = np.ndarray | torch.Tensor | str | os.PathLike


class VisionInput(NamedTuple):
    """One raw vision condition: an egocentric RGB frame and the target command.

    image: an (S, S, 3) uint8 array (0..255) or float array (0..1), channels last, or the
        path of an image file (PNG, JPEG, ...; read with pillow and converted to RGB).
    command: one of ``VisionConfig.commands`` (default yellow / blue / red).

    A plain ``(image, command)`` tuple or a ``{"image": ..., "command": ...}`` mapping
    is accepted wherever a VisionInput is.
    """

    image: ImageLike
    command: str


def _as_vision_input(raw: Any) -> VisionInput:
    if isinstance(raw, VisionInput):
        return raw
    if isinstance(raw, Mapping):
        keys = set(raw)
        if keys != {"image", COMMAND_KEY}:
            raise ConditionError(
                "vision input: expected a mapping with exactly the keys 'image' and 'command', "
                f"got {sorted(map(str, keys))}"
            )
        return VisionInput(raw["image"], raw[COMMAND_KEY])
    if isinstance(raw, (tuple, list)) and len(raw) == 2:
        return VisionInput(raw[0], raw[1])
    raise ConditionError(
        "vision input: expected VisionInput(image, command), an (image, command) pair or "
        f"{{'image': ..., 'command': ...}}, got {type(raw).__name__}"
    )


def command_id(command: Any, config: VisionConfig) -> int:
    """Index of ``command`` in ``config.commands`` (case and surrounding spaces ignored)."""
    if not isinstance(command, str):
        raise ConditionError(
            f"vision input 'command': expected one of {list(config.commands)} as a str, "
            f"got {type(command).__name__} {command!r}"
        )
    name = command.strip().lower()
    if name not in config.commands:
        raise ConditionError(
            f"vision input 'command': unknown command {command!r}; expected one of {list(config.commands)}"
        )
    return config.commands.index(name)


def load_image(path: str | os.PathLike) -> np.ndarray:
    """(H, W, 3) uint8 RGB pixels of an image file (alpha dropped, palette / grey expanded)."""
    from PIL import Image, UnidentifiedImageError

    from omg_core import limits
    from omg_core.errors import InputFileError, LimitExceededError

    file = Path(path)
    if not file.exists():
        raise ConditionError(f"vision input 'image': {file}: no such image file")
    try:
        limits.check("file_bytes", limits.regular_file(file, "image"), str(file))
        with Image.open(file) as image:  # reads the header only: the size is checked before decoding
            limits.check_image(image.width, image.height, f"vision input 'image': {file}")
            return np.asarray(image.convert("RGB"), dtype=np.uint8).copy()
    except LimitExceededError:
        raise
    except InputFileError as exc:
        raise ConditionError(f"vision input 'image': {exc}") from None
    except (UnidentifiedImageError, OSError, ValueError, Image.DecompressionBombError, SyntaxError, EOFError) as exc:
        raise ConditionError(f"vision input 'image': {file}: cannot read as an image ({exc})") from exc


def image_to_tensor(image: ImageLike, config: VisionConfig, *, source: str = "image") -> torch.Tensor:
    """One image (array or file) -> ``[3,S,S]`` float32 in [0, 1], validated and, if allowed, resized.

    uint8 pixels are scaled by 1/255; float pixels must already lie in [0, 1].
    ``source`` names the input in error messages.
    """
    where = f"vision input {source!r}"
    if isinstance(image, (str, os.PathLike)):
        where = f"vision input {source!r} ({os.fspath(image)})"
        image = load_image(image)
    if isinstance(image, torch.Tensor):
        image = image.detach().cpu().numpy()
    if not isinstance(image, np.ndarray):
        raise ConditionError(f"{where}: expected an image array or an image file path, got {type(image).__name__}")
    size = config.image_size
    if image.ndim != 3 or image.shape[2] != 3:
        hint = ""
        if image.ndim == 3 and image.shape[0] == 3:
            hint = " (this looks channels-first: use image.transpose(1, 2, 0))"
        elif image.ndim == 3 and image.shape[2] == 4:
            hint = " (RGBA: drop the alpha channel with image[..., :3])"
        raise ConditionError(f"{where}: expected an RGB image of shape ({size}, {size}, 3), got {image.shape}{hint}")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ConditionError(f"{where}: empty image of shape {image.shape}")
    if image.dtype == np.uint8:
        pixels = image.astype(np.float32) / 255.0
    elif np.issubdtype(image.dtype, np.floating):
        pixels = image.astype(np.float32)
        finite = np.isfinite(pixels)
        if not finite.all():
            row, column, channel = np.argwhere(~finite)[0]
            raise ConditionError(
                f"{where}: non-finite pixel at row {row}, column {column}, channel {channel} "
                f"({int((~finite).sum())} non-finite values)"
            )
        low, high = float(pixels.min()), float(pixels.max())
        if low < 0.0 or high > 1.0:
            hint = " (0..255 floats? pass uint8 or divide by 255)" if high > 1.0 and high <= 255.0 else ""
            raise ConditionError(f"{where}: float pixels must lie in [0, 1], got range [{low:.6g}, {high:.6g}]{hint}")
    else:
        raise ConditionError(f"{where}: expected dtype uint8 (0..255) or float (0..1), got {image.dtype}")

    tensor = torch.from_numpy(np.ascontiguousarray(pixels)).permute(2, 0, 1)  # [h,w,3] -> [3,h,w]
    if tuple(tensor.shape[1:]) != (size, size):
        if not config.resize:
            raise ConditionError(
                f"{where}: expected an RGB image of shape ({size}, {size}, 3), got {image.shape}; "
                "resize it first or set the vision config's resize=True"
            )
        resized = F.interpolate(tensor[None], size=(size, size), mode="bilinear", antialias=True, align_corners=False)
        tensor = resized[0].clamp_(0.0, 1.0)  # [1,3,S,S] -> [3,S,S]; bilinear overshoot stays in range
    return tensor.contiguous()


def preprocess_vision(raw: Any, config: VisionConfig) -> Condition:
    """A raw :class:`VisionInput` (or pair / mapping) -> Condition(value [1,3,S,S], mask [1], extra command [1])."""
    vision_input = _as_vision_input(raw)
    command = command_id(vision_input.command, config)
    image = image_to_tensor(vision_input.image, config)  # [3,S,S]
    return Condition(
        value=image[None],  # [3,S,S] -> [1,3,S,S]
        mask=torch.ones(1, dtype=torch.bool),
        extra={COMMAND_KEY: torch.tensor([command], dtype=torch.long)},
    )
