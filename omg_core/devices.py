"""Parsing a user's ``--device`` into a ``torch.device`` that exists on this machine, or a one-line error."""

from __future__ import annotations

import re

import torch

from omg_core.errors import ConfigError

__all__ = ["parse_device"]

_DEVICE = re.compile(r"^(cpu|cuda|mps)(?::(\d+))?$")


def parse_device(device: torch.device | str) -> torch.device:
    """``cpu``, ``cuda``, ``cuda:N`` or ``mps`` as a ``torch.device``; :class:`ConfigError` for anything else.

    The device must be present: ``cuda`` without CUDA, or ``cuda:3`` on a two-GPU
    machine, is an error here rather than a traceback from deep inside torch.
    """
    if isinstance(device, torch.device):
        text = str(device)
    elif isinstance(device, str):
        text = device.strip()
    else:
        raise ConfigError(f"device: expected a string such as cpu or cuda:0, got {type(device).__name__}")
    match = _DEVICE.match(text)
    if match is None:
        raise ConfigError(f"device {text!r}: expected cpu, cuda, cuda:N or mps")
    kind, index = match.group(1), match.group(2)
    if kind == "cpu" and index not in (None, "0"):
        raise ConfigError(f"device {text!r}: the CPU has no index; use cpu")
    if kind == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"device {text!r}: CUDA is not available on this machine (use --device cpu)")
        if index is not None and int(index) >= torch.cuda.device_count():
            raise ConfigError(f"device {text!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    if kind == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"device {text!r}: MPS is not available on this machine")
    return torch.device(text)
