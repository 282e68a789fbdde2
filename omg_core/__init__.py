"""OMG core: the modality-agnostic motion generation framework.

Public names are imported lazily so that ``import omg_core`` (and ``omg --version``)
stays cheap; ``from omg_core import OMGDenoiser, hookimpl, ModalitySpec`` works as usual.
"""

from __future__ import annotations

import importlib
from typing import Any

from omg_core._version import __version__

_LAZY = {
    "hookimpl": "omg_core.plugins.hookspecs",
    "ModalitySpec": "omg_core.plugins.spec",
    "ModalityConfig": "omg_core.plugins.spec",
    "OMGDenoiser": "omg_core.model.denoiser",
    "MotionDiT": "omg_core.model.dit",
    "save_pretrained": "omg_core.model.pretrained",
    "load_pretrained": "omg_core.model.pretrained",
    "OMG": "omg_core.runtime.pipeline",
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'omg_core' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
