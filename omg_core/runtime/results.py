"""What generation returns: :class:`GeneratedMotion` (``OMG.generate``, ``generate_timeline``).

Its own module so that everything producing one (the pipeline, condition-sequence
generation) can import it without importing the pipeline.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from omg_core.motion.g1 import G1
from omg_core.motion.io import Motion, save_motion

__all__ = ["GeneratedMotion"]


@dataclass
class GeneratedMotion:
    """What :meth:`OMG.generate` returns.

    qpos:     (T, 36) float32 world-frame G1 motion (root xyz, root quat wxyz, 29 joints).
    features: (T, 125) the model's denormalized canonical features; each plan's frames
              are relative to that plan's anchor (``anchors[i]`` for frames from ``plan_starts[i]``).
    features_normalized: (T, 125) the same in the model's normalized space.
    fps:      frames per second.
    meta:     JSON-ready provenance: conditions, guidance, seed, steps, model, omg version, timings.
    """

    qpos: np.ndarray
    features: np.ndarray
    features_normalized: np.ndarray
    fps: float
    meta: dict[str, Any]
    anchors: np.ndarray
    plan_starts: list[int] = field(default_factory=list)

    @property
    def num_frames(self) -> int:
        return int(self.qpos.shape[0])

    @property
    def duration(self) -> float:
        return self.num_frames / self.fps

    def to_motion(self, *, body_pos: bool = True, robot: G1 | None = None) -> Motion:
        """As a :class:`~omg_core.motion.io.Motion` (with FK body positions unless ``body_pos=False``)."""
        bodies = None
        if body_pos:
            g1 = robot if robot is not None else G1.load()
            bodies = g1.fk(self.qpos.astype(np.float64)).astype(np.float32)  # (T, 30, 3)
        return Motion(qpos=self.qpos, fps=self.fps, body_pos=bodies, meta=dict(self.meta))

    def save(self, path: str | os.PathLike, *, body_pos: bool = True, robot: G1 | None = None) -> Path:
        """Write a ``MOTION.npz`` (qpos, fps, body_pos, meta) atomically; returns the path."""
        return save_motion(path, self.to_motion(body_pos=body_pos, robot=robot))
