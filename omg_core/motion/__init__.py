"""G1 embodiment, batched FK, rotations, 125-D features, normalization and motion IO."""

from __future__ import annotations

from omg_core.motion import features, rotations
from omg_core.motion.fk import ForwardKinematics, RobotModelError
from omg_core.motion.g1 import (
    BODY_NAMES,
    G1,
    JOINT_NAMES,
    NUM_BODIES,
    NUM_JOINTS,
    QPOS_DIM,
    FootSole,
)

__all__ = [
    "BODY_NAMES",
    "G1",
    "JOINT_NAMES",
    "NUM_BODIES",
    "NUM_JOINTS",
    "QPOS_DIM",
    "FootSole",
    "ForwardKinematics",
    "RobotModelError",
    "features",
    "rotations",
]
