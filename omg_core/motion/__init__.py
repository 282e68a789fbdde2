"""G1 embodiment, batched FK, rotations, 125-D features, normalization and motion IO.

Names are resolved lazily, so ``import omg_core.motion.rotations`` (used by plugins at
import time) does not load MuJoCo; ``from omg_core.motion import G1, features`` works as usual.
"""

from __future__ import annotations

import importlib
from typing import Any

_SUBMODULES = {"features", "rotations", "fk", "g1", "io", "normalizer", "validation"}
_NAMES = {
    "ForwardKinematics": "omg_core.motion.fk",
    "RobotModelError": "omg_core.motion.fk",
    "BODY_NAMES": "omg_core.motion.g1",
    "G1": "omg_core.motion.g1",
    "JOINT_NAMES": "omg_core.motion.g1",
    "NUM_BODIES": "omg_core.motion.g1",
    "NUM_JOINTS": "omg_core.motion.g1",
    "QPOS_DIM": "omg_core.motion.g1",
    "FootSole": "omg_core.motion.g1",
    "Motion": "omg_core.motion.io",
    "load_motion": "omg_core.motion.io",
    "save_motion": "omg_core.motion.io",
    "Normalizer": "omg_core.motion.normalizer",
}

__all__ = sorted(_SUBMODULES | set(_NAMES))


def __getattr__(name: str) -> Any:
    if name in _SUBMODULES:
        value: Any = importlib.import_module(f"omg_core.motion.{name}")
    elif name in _NAMES:
        value = getattr(importlib.import_module(_NAMES[name]), name)
    else:
        raise AttributeError(f"module 'omg_core.motion' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
