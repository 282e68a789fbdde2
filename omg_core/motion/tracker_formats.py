"""Motion in the formats trackers read: HoloMotion deployment clips and qpos CSVs.

**HoloMotion** (:func:`export_holomotion`, ``omg export holomotion``) writes
the official OMG exporter's ``.npz`` (``np.savez``): the reference resampled
to 50 FPS (``floor(duration · 50) + 1`` frames; joints and root position
linear, root orientation slerp, quaternions normalised with w >= 0), then per
frame MuJoCo forward kinematics of the robot MJCF:

===============================  ============  =====================================================
``ref_dof_pos``                  (T, 29)       joint angles (G1 joint order)
``ref_dof_vel``                  (T, 29)       central differences (one-sided at both ends)
``ref_global_translation``       (T, B, 3)     MuJoCo ``xpos`` of every body but the world
``ref_global_rotation_quat``     (T, B, 4)     MuJoCo ``xquat``, **x y z w**
``ref_global_velocity``          (T, B, 3)     central differences of the translations
``ref_global_angular_velocity``  (T, B, 3)     ``rotvec(q[t+1] · q[t]⁻¹) · fps``, last row repeated
``fps``                          (1,)          target rate
``joint_names`` / ``body_names`` (29,) / (B,)  strings
``metadata``                     (1,)          JSON: source, rates, frames, format, orders (+ extra)
===============================  ============  =====================================================

**CSV** (:func:`export_csv`, ``omg export csv``): one row per frame, no
header, 36 columns: root xyz (m), root quaternion **x y z w**, 29 joint angles
(rad) in the G1 joint order. Layouts differ in their frame rate: ``g1-moves``
(60 FPS, the g1-moves release) and ``beyondmimic`` (30 FPS, the LAFAN1 G1
retargeting CSVs BeyondMimic's ``csv_to_npz`` reads). Both read back with
``load_motion(path, source_fps=...)``.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from omg_core.errors import ConfigError, MotionFormatError
from omg_core.motion.g1 import G1, JOINT_NAMES, QPOS_DIM
from omg_core.motion.io import atomic_write

__all__ = [
    "CSV_LAYOUTS",
    "HOLOMOTION_FPS",
    "ReferenceClip",
    "export_csv",
    "export_holomotion",
    "holomotion_clip",
    "load_reference",
    "resample_reference",
]

HOLOMOTION_FPS = 50.0
CSV_LAYOUTS: Mapping[str, float] = {"g1-moves": 60.0, "beyondmimic": 30.0}  # layout -> its frame rate
_QPOS_KEYS = ("qpos_36", "pred_qpos_36", "qpos")


class ReferenceClip:
    """A reference motion as the exporters read it: ``qpos`` (T,36) float32 wxyz, ``fps``, scalar metadata."""

    def __init__(self, path: Path, qpos: np.ndarray, fps: float, metadata: dict[str, Any]) -> None:
        self.path, self.qpos, self.fps, self.metadata = path, qpos, fps, metadata


def _check_fps(value: Any, where: str) -> float:
    array = np.asarray(value, dtype=np.float64)
    if array.size != 1 or not np.isfinite(array).all() or float(array.reshape(-1)[0]) <= 0:
        raise MotionFormatError(f"{where}: fps must be one positive number, got {array.reshape(-1)[:4].tolist()}")
    return float(array.reshape(-1)[0])


def load_reference(path: str | os.PathLike[str], fps: float | None = None) -> ReferenceClip:
    """Read ``MOTION.npz`` / qpos ``.npz`` (keys ``qpos_36``, ``pred_qpos_36`` or ``qpos``) / a HoloMotion clip /
    ``.npy`` / g1 ``.csv``.

    fps overrides the file's rate (needed for ``.npy``; a CSV defaults to 60, the g1-moves rate).
    Metadata = the file's scalar entries (strings, numbers) other than qpos and fps.
    """
    source = Path(path).expanduser().resolve()
    if not source.is_file():
        raise MotionFormatError(f"{source}: no such motion file")
    metadata: dict[str, Any] = {}
    loaded_fps: float | None = None
    suffix = source.suffix.lower()
    if suffix == ".csv":
        from omg_core.motion.io import read_g1_csv

        motion = read_g1_csv(source, fps=None, source_fps=60.0 if fps is None else fps)
        qpos, loaded_fps = motion.qpos, motion.fps
    elif suffix == ".npy":
        qpos = np.load(source, allow_pickle=False)
    elif suffix == ".npz":
        try:
            archive = np.load(source, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise MotionFormatError(f"{source}: not a readable .npz ({exc})") from None
        with archive:
            key = next((key for key in _QPOS_KEYS if key in archive.files), None)
            if key is None and {"ref_dof_pos", "ref_global_translation", "ref_global_rotation_quat"} <= set(archive.files):
                return _holomotion_reference(source, archive, fps)
            if key is None:
                raise MotionFormatError(f"{source}: no qpos_36, pred_qpos_36 or qpos array (has {archive.files})")
            qpos = np.asarray(archive[key])
            if "fps" in archive.files:
                loaded_fps = _check_fps(archive["fps"], str(source))
            for name in archive.files:
                if name in {*_QPOS_KEYS, "fps"}:
                    continue
                value = archive[name]
                if value.shape == ():
                    metadata[name] = value.item()
                elif value.size == 1 and value.dtype.kind in "US":
                    metadata[name] = value.reshape(-1)[0].item()
    else:
        raise MotionFormatError(f"{source}: unsupported reference motion suffix {source.suffix!r} (.npz, .npy, .csv)")
    qpos = np.asarray(qpos)
    if not np.issubdtype(qpos.dtype, np.number):
        raise MotionFormatError(f"{source}: qpos must be numeric, got dtype {qpos.dtype}")
    qpos = qpos.astype(np.float32)
    if qpos.ndim == 3 and qpos.shape[0] == 1:
        qpos = qpos[0]  # (1,T,36) -> (T,36)
    if qpos.ndim != 2 or qpos.shape[1] != QPOS_DIM:
        raise MotionFormatError(f"{source}: expected qpos of shape (T,{QPOS_DIM}), got {qpos.shape}")
    if qpos.shape[0] == 0:
        raise MotionFormatError(f"{source}: the motion is empty")
    bad = np.argwhere(~np.isfinite(qpos))
    if bad.size:
        raise MotionFormatError(f"{source}: non-finite value at frame {bad[0][0]}, column {bad[0][1]}")
    rate = _check_fps(fps, str(source)) if fps is not None else loaded_fps
    if rate is None:
        raise MotionFormatError(f"{source}: the file records no frame rate; pass --fps")
    return ReferenceClip(source, qpos, rate, metadata)


def _holomotion_reference(source: Path, archive: Any, fps: float | None) -> ReferenceClip:
    """A HoloMotion clip read back as qpos: the root body's translation and orientation, the joints."""
    dof = np.asarray(archive["ref_dof_pos"], dtype=np.float32)
    translation = np.asarray(archive["ref_global_translation"], dtype=np.float32)
    rotation = np.asarray(archive["ref_global_rotation_quat"], dtype=np.float32)
    frames = dof.shape[0]
    if dof.shape != (frames, 29) or translation.shape[:1] != (frames,) or rotation.shape[:1] != (frames,):
        raise MotionFormatError(f"{source}: HoloMotion arrays disagree: {dof.shape}, {translation.shape}, {rotation.shape}")
    names = [str(name) for name in archive["body_names"]] if "body_names" in archive.files else []
    root = names.index("pelvis") if "pelvis" in names else 0
    qpos = np.concatenate([translation[:, root], rotation[:, root][:, [3, 0, 1, 2]], dof], axis=1)  # xyzw -> wxyz
    rate = fps if fps is not None else (_check_fps(archive["fps"], str(source)) if "fps" in archive.files else None)
    if rate is None:
        raise MotionFormatError(f"{source}: the file records no frame rate; pass --fps")
    meta = {"format": "holomotion_deployment_npz"}
    return ReferenceClip(source, qpos.astype(np.float32), float(rate), meta)


def _standardize(quat: np.ndarray) -> np.ndarray:
    """(N,4) float32 unit quaternions with w >= 0, normalised one at a time as the official exporter does.

    (A vectorised norm rounds differently in float32: one ulp here moves every body quaternion.)
    """
    quat = np.asarray(quat, dtype=np.float32)
    out = np.empty_like(quat)
    for row, q in enumerate(quat):
        norm = float(np.linalg.norm(q))
        if norm < 1e-8:
            raise MotionFormatError(f"root quaternion of frame {row} has zero norm")
        q = q / norm
        out[row] = -q if q[0] < 0.0 else q
    return out


def resample_reference(qpos: np.ndarray, source_fps: float, target_fps: float) -> np.ndarray:
    """(T,36) float32 -> (floor(duration · target) + 1, 36): linear joints / root xyz, slerp root (w >= 0)."""
    from scipy.spatial.transform import Rotation, Slerp

    qpos = np.asarray(qpos, dtype=np.float32)
    if np.isclose(source_fps, target_fps) or qpos.shape[0] == 1:
        out = qpos.copy()
        out[:, 3:7] = _standardize(out[:, 3:7])
        return out
    source_t = np.arange(qpos.shape[0], dtype=np.float64) / source_fps
    count = int(np.floor(source_t[-1] * target_fps)) + 1
    target_t = np.clip(np.arange(count, dtype=np.float64) / target_fps, source_t[0], source_t[-1])
    out = np.empty((count, QPOS_DIM), dtype=np.float32)
    for column in (*range(3), *range(7, QPOS_DIM)):
        out[:, column] = np.interp(target_t, source_t, qpos[:, column]).astype(np.float32)
    quat = _standardize(qpos[:, 3:7])
    xyzw = Slerp(source_t, Rotation.from_quat(quat[:, [1, 2, 3, 0]]))(target_t).as_quat().astype(np.float32)
    out[:, 3:7] = _standardize(xyzw[:, [3, 0, 1, 2]])
    return out


def _finite_difference(values: np.ndarray, fps: float) -> np.ndarray:
    out = np.zeros_like(values, dtype=np.float32)
    if values.shape[0] <= 1:
        return out
    dt = 1.0 / float(fps)
    out[0] = (values[1] - values[0]) / dt
    out[-1] = (values[-1] - values[-2]) / dt
    if values.shape[0] > 2:
        out[1:-1] = (values[2:] - values[:-2]) / (2.0 * dt)
    return out


def _angular_velocity(quat_xyzw: np.ndarray, fps: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    frames, bodies = quat_xyzw.shape[:2]
    out = np.zeros((frames, bodies, 3), dtype=np.float32)
    if frames <= 1:
        return out
    r0 = Rotation.from_quat(quat_xyzw[:-1].reshape(-1, 4))
    r1 = Rotation.from_quat(quat_xyzw[1:].reshape(-1, 4))
    out[:-1] = ((r1 * r0.inv()).as_rotvec().astype(np.float32) / (1.0 / float(fps))).reshape(frames - 1, bodies, 3)
    out[-1] = out[-2]
    return out


def holomotion_clip(qpos: np.ndarray, fps: float, robot: G1 | None = None) -> dict[str, np.ndarray]:
    """The HoloMotion arrays of ``qpos`` (T,36) already at ``fps`` (see the module docs), without metadata."""
    robot = robot if robot is not None else G1.load()
    qpos = np.asarray(qpos, dtype=np.float32)
    if qpos.ndim != 2 or qpos.shape[1] != QPOS_DIM or qpos.shape[0] == 0:
        raise MotionFormatError(f"holomotion: expected qpos of shape (T,{QPOS_DIM}) with T >= 1, got {qpos.shape}")
    model = robot.mj_model
    data = mujoco.MjData(model)
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body) or "" for body in range(1, model.nbody)]
    bodies = np.array([i + 1 for i, name in enumerate(names) if name])
    names = [name for name in names if name]
    translation = np.zeros((qpos.shape[0], len(bodies), 3), dtype=np.float32)
    rotation_wxyz = np.zeros((qpos.shape[0], len(bodies), 4), dtype=np.float32)
    mj_qpos = robot.qpos_to_mujoco(qpos.astype(np.float64))
    for frame in range(qpos.shape[0]):
        data.qpos[:] = mj_qpos[frame]
        data.qvel[:] = 0.0
        mujoco.mj_forward(model, data)
        translation[frame] = data.xpos[bodies]
        rotation_wxyz[frame] = data.xquat[bodies]
    dof = qpos[:, 7:].copy()
    rotation_xyzw = rotation_wxyz[..., [1, 2, 3, 0]]
    return {
        "ref_dof_pos": dof,
        "ref_dof_vel": _finite_difference(dof, fps),
        "ref_global_translation": translation,
        "ref_global_rotation_quat": rotation_xyzw,
        "ref_global_velocity": _finite_difference(translation, fps),
        "ref_global_angular_velocity": _angular_velocity(rotation_xyzw, fps),
        "fps": np.asarray([float(fps)], dtype=np.float32),
        "joint_names": np.asarray(JOINT_NAMES, dtype=np.str_),
        "body_names": np.asarray(names, dtype=np.str_),
    }


def _write_npz(out: Path, arrays: Mapping[str, np.ndarray], *, compressed: bool = False) -> Path:
    if out.suffix.lower() != ".npz":
        raise ConfigError(f"{out}: write an .npz file (got suffix {out.suffix!r})")
    out.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buffer, **arrays)
    with atomic_write(out) as handle:
        handle.write(buffer.getvalue())
    return out


def export_holomotion(
    reference: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    target_fps: float = HOLOMOTION_FPS,
    reference_fps: float | None = None,
    robot: G1 | None = None,
    metadata: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Write the HoloMotion clip of ``reference`` to ``out`` (atomically); returns a summary."""
    if not (np.isfinite(target_fps) and target_fps > 0):
        raise ConfigError(f"target fps must be positive, got {target_fps}")
    clip = load_reference(reference, fps=reference_fps)
    qpos = resample_reference(clip.qpos, clip.fps, float(target_fps))
    arrays = holomotion_clip(qpos, float(target_fps), robot)
    meta: dict[str, Any] = {
        "source_reference": str(clip.path),
        "source_fps": float(clip.fps),
        "target_fps": float(target_fps),
        "frames": int(qpos.shape[0]),
        "format": "holomotion_deployment_npz",
        "quat_order": "xyzw",
        "joint_order": "g1_urdf",
        "body_order": "mujoco_body_order_without_world",
    }
    if clip.metadata:
        meta["source_metadata"] = clip.metadata
    if metadata:
        meta.update(metadata)
    arrays["metadata"] = np.asarray([json.dumps(meta, sort_keys=True)], dtype=np.str_)
    path = _write_npz(Path(out).expanduser().resolve(), arrays)
    return {"out": str(path), "frames": int(qpos.shape[0]), "fps": float(target_fps), "bodies": len(arrays["body_names"])}


def export_csv(
    reference: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    layout: str = "g1-moves",
    fps: float | None = None,
    reference_fps: float | None = None,
) -> dict[str, Any]:
    """Write ``reference`` as a qpos CSV of ``layout`` (x y z w root quaternion) at ``fps`` (default: the layout's)."""
    if layout not in CSV_LAYOUTS:
        raise ConfigError(f"unknown CSV layout {layout!r}; expected one of {', '.join(CSV_LAYOUTS)}")
    rate = CSV_LAYOUTS[layout] if fps is None else float(fps)
    if not (np.isfinite(rate) and rate > 0):
        raise ConfigError(f"--fps must be positive, got {fps}")
    clip = load_reference(reference, fps=reference_fps)
    from omg_core.motion.io import resample_qpos

    qpos = resample_qpos(clip.qpos.astype(np.float64), clip.fps, rate)
    qpos[:, 3:7] = _standardize(qpos[:, 3:7])
    table = qpos[:, [0, 1, 2, 4, 5, 6, 3, *range(7, QPOS_DIM)]]  # wxyz -> xyzw
    out_path = Path(out).expanduser()
    if out_path.suffix.lower() != ".csv":
        raise ConfigError(f"{out_path}: write a .csv file (got suffix {out_path.suffix!r})")
    text = io.StringIO()
    np.savetxt(text, table.astype(np.float32), delimiter=",", fmt="%.9g")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(out_path) as handle:
        handle.write(text.getvalue().encode())
    return {"out": str(out_path), "frames": int(table.shape[0]), "fps": rate, "layout": layout}
