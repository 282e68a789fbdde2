"""The G1 ``qpos36`` layout and the quick check every consumer of qpos arrays shares (numpy only, no MuJoCo).

``qpos36`` = root position xyz (m), root quaternion **wxyz**, 29 joint angles (rad)
in the G1 joint order (:data:`omg_core.motion.g1.JOINT_NAMES`).
"""

from __future__ import annotations

import numpy as np

from omg_core.errors import MotionFormatError

__all__ = ["QPOS_DIM", "ROOT_POS", "ROOT_QUAT", "unit_root_qpos"]

QPOS_DIM = 36
ROOT_POS = slice(0, 3)
ROOT_QUAT = slice(3, 7)


def unit_root_qpos(frames: np.ndarray, what: str = "qpos") -> np.ndarray:
    """``frames`` (T, 36) as a float64 copy with unit root quaternions, after the cheap fatal checks.

    The one quick check of qpos handed to the runtime, the simulator or a renderer
    (no report, no joint limits: :func:`validate_qpos` is the full check of a file).
    The caller checks the shape it accepts; this raises :class:`MotionFormatError`
    naming ``what``, the frame and the column of the first non-finite value, or the
    frame whose root quaternion is zero.
    """
    frames = np.asarray(frames, dtype=np.float64)
    if frames.ndim != 2 or frames.shape[1] != QPOS_DIM:
        raise MotionFormatError(f"{what}: expected qpos of shape (T, {QPOS_DIM}), got {tuple(frames.shape)}")
    bad = np.argwhere(~np.isfinite(frames))
    if bad.size:
        frame, column = (int(v) for v in bad[0])
        raise MotionFormatError(f"{what}: non-finite value at frame {frame}, column {column}")
    norms = np.linalg.norm(frames[:, ROOT_QUAT], axis=1)  # (T,)
    if (norms < 1e-6).any():
        frame = int(np.flatnonzero(norms < 1e-6)[0])
        raise MotionFormatError(f"{what}: frame {frame} has a zero root quaternion (columns 3:7, wxyz)")
    frames = frames.copy()
    frames[:, ROOT_QUAT] /= norms[:, None]
    return frames
