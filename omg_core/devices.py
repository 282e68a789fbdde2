"""Parsing a user's ``--device`` into a ``torch.device`` that exists on this machine, or a one-line error."""

from __future__ import annotations

import re

import torch

from omg_core.errors import ConfigError

__all__ = ["cpu_has_fast_bf16", "parse_device"]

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


# CPU features with native bf16 matrix math (x86 /proc/cpuinfo names; ARM "Features": bf16).
_FAST_BF16_FLAGS = frozenset({"amx_bf16", "avx512_bf16", "bf16"})


def cpu_has_fast_bf16() -> bool:
    """Does this CPU multiply bf16 natively (AMX / AVX-512 BF16 / ARM BF16)?

    Without it, torch emulates bf16 matmuls and bf16 autocast is 3-9x *slower* than fp32 (measured on
    AVX2-only AMD EPYC, docs/runtime.md). Reads /proc/cpuinfo; False where that is not available.
    """
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as handle:
            for line in handle:
                key, _, value = line.partition(":")
                if key.strip().lower() in ("flags", "features"):
                    return bool(_FAST_BF16_FLAGS & set(value.split()))
    except OSError:
        pass
    return False
