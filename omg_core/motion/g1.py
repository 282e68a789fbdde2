"""The Unitree G1 (29 DoF) embodiment: names and order, limits, gains, feet, and batched FK.

``G1.load()`` opens a robot description (MJCF), checks that it is a G1 with the
expected joint tree, and exposes what the rest of OMG needs about the robot::

    g1 = G1.load()                       # shipped model (or $OMG_G1_MJCF)
    g1 = G1.load("../shared/g1/scene_29dof.xml")
    pos = g1.fk(qpos)                    # (..., 36) -> (..., 30, 3) world positions
    pos, quat = g1.fk_full(qpos)         # + (..., 30, 4) wxyz orientations

Names and order are fixed by the G1 29-DoF kinematics table (MIT, Unitree / the
OMG authors): ``qpos36 = [root xyz, root quat wxyz, 29 joint angles in
JOINT_NAMES order]``; FK returns the 30 bodies of ``BODY_NAMES``.

Robot parameters come from the MJCF where it states them and otherwise from
the sidecar shipped next to our model (``assets/g1/g1_29dof_omg.json``, which
documents its sources); ``G1.param_sources`` says which was used.
"""

from __future__ import annotations

import difflib
import functools
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any, overload

import mujoco
import numpy as np
import torch
from torch import Tensor

from omg_core.motion.fk import ForwardKinematics, RobotModelError
from omg_core.motion.qpos import QPOS_DIM
from omg_core.motion.rotations import quat_rotate

__all__ = [
    "BODY_NAMES",
    "G1",
    "G1_MJCF_ENV",
    "JOINT_NAMES",
    "NUM_BODIES",
    "NUM_JOINTS",
    "QPOS_DIM",
    "SHIPPED_MJCF",
    "FootSole",
    "foot_soles",
    "RobotModelError",
]

JOINT_NAMES: tuple[str, ...] = (
    "left_hip_pitch_joint",
    "left_hip_roll_joint",
    "left_hip_yaw_joint",
    "left_knee_joint",
    "left_ankle_pitch_joint",
    "left_ankle_roll_joint",
    "right_hip_pitch_joint",
    "right_hip_roll_joint",
    "right_hip_yaw_joint",
    "right_knee_joint",
    "right_ankle_pitch_joint",
    "right_ankle_roll_joint",
    "waist_yaw_joint",
    "waist_roll_joint",
    "waist_pitch_joint",
    "left_shoulder_pitch_joint",
    "left_shoulder_roll_joint",
    "left_shoulder_yaw_joint",
    "left_elbow_joint",
    "left_wrist_roll_joint",
    "left_wrist_pitch_joint",
    "left_wrist_yaw_joint",
    "right_shoulder_pitch_joint",
    "right_shoulder_roll_joint",
    "right_shoulder_yaw_joint",
    "right_elbow_joint",
    "right_wrist_roll_joint",
    "right_wrist_pitch_joint",
    "right_wrist_yaw_joint",
)
"""The 29 actuated joints in qpos order (``qpos[7 + i]`` is ``JOINT_NAMES[i]``)."""

BODY_NAMES: tuple[str, ...] = (
    "pelvis",
    "left_hip_pitch_link",
    "left_hip_roll_link",
    "left_hip_yaw_link",
    "left_knee_link",
    "left_ankle_pitch_link",
    "left_ankle_roll_link",
    "right_hip_pitch_link",
    "right_hip_roll_link",
    "right_hip_yaw_link",
    "right_knee_link",
    "right_ankle_pitch_link",
    "right_ankle_roll_link",
    "waist_yaw_link",
    "waist_roll_link",
    "torso_link",
    "left_shoulder_pitch_link",
    "left_shoulder_roll_link",
    "left_shoulder_yaw_link",
    "left_elbow_link",
    "left_wrist_roll_link",
    "left_wrist_pitch_link",
    "left_wrist_yaw_link",
    "right_shoulder_pitch_link",
    "right_shoulder_roll_link",
    "right_shoulder_yaw_link",
    "right_elbow_link",
    "right_wrist_roll_link",
    "right_wrist_pitch_link",
    "right_wrist_yaw_link",
)
"""The 30 FK points: the pelvis (root) and the 29 links, in FK output order."""

NUM_JOINTS = len(JOINT_NAMES)
NUM_BODIES = len(BODY_NAMES)
G1_MJCF_ENV = "OMG_G1_MJCF"
"""Environment variable naming the MJCF that ``G1.load()`` uses when no path is given."""

_ASSET_DIR = Path(__file__).resolve().parents[1] / "assets" / "g1"
SHIPPED_MJCF = _ASSET_DIR / "g1_29dof_omg.xml"
"""The G1 description shipped with OMG (primitive geometry, floor, motors)."""
_SIDECAR = _ASSET_DIR / "g1_29dof_omg.json"


@dataclass(frozen=True, eq=False)
class FootSole:
    """One foot's sole: a rectangle in its ankle-roll link frame, for contact metrics."""

    side: str  # "left" | "right"
    body: str  # link the sole is fixed to
    body_index: int  # index of that link among the 30 FK bodies
    corners: np.ndarray  # (4, 3) sole corners in the link frame: toe-left, toe-right, heel-right, heel-left
    center: np.ndarray  # (3,) sole centre in the link frame (on the sole plane)

    @property
    def length(self) -> float:
        """Heel-to-toe extent (m)."""
        return float(self.corners[0, 0] - self.corners[3, 0])

    @property
    def width(self) -> float:
        """Side-to-side extent (m)."""
        return float(self.corners[0, 1] - self.corners[1, 1])


def _readonly(array: np.ndarray) -> np.ndarray:
    array = np.array(array, dtype=np.float64)
    array.setflags(write=False)
    return array


@functools.lru_cache(maxsize=1)
def _sidecar() -> Mapping[str, Any]:
    with _SIDECAR.open(encoding="utf-8") as fh:
        data = json.load(fh)
    missing = [name for name in JOINT_NAMES if name not in data["joints"]]
    if missing:
        raise RobotModelError(f"{_SIDECAR}: joints missing from the sidecar: {missing}")
    return data


@functools.lru_cache(maxsize=1)
def foot_soles() -> tuple[FootSole, FootSole]:
    """The (left, right) sole rectangles of the G1 description (the same for every G1 MJCF: link frames)."""
    sidecar = _sidecar()
    feet = []
    for side in ("left", "right"):
        spec = sidecar["feet"][side]
        cx, cy, cz = spec["sole_center"]
        hx, hy = spec["sole_half_extent"]
        corners = np.array(
            [[cx + hx, cy + hy, cz], [cx + hx, cy - hy, cz], [cx - hx, cy - hy, cz], [cx - hx, cy + hy, cz]]
        )
        body_index = BODY_NAMES.index(spec["body"])
        feet.append(FootSole(side, spec["body"], body_index, _readonly(corners), _readonly([cx, cy, cz])))
    return feet[0], feet[1]


def _resolve_path(path: str | os.PathLike[str] | None) -> tuple[Path, str]:
    if path is not None:
        return Path(path).expanduser(), "argument"
    env = os.environ.get(G1_MJCF_ENV, "").strip()
    if env:
        return Path(env).expanduser(), f"${G1_MJCF_ENV}"
    return SHIPPED_MJCF, "shipped model"


class G1:
    """The G1 embodiment described by one MJCF. Build with :meth:`G1.load`.

    Arrays are float64 numpy, read-only, in ``JOINT_NAMES`` order:
    ``joint_limits`` (29, 2) rad, ``effort_limits`` (29,) N m,
    ``velocity_limits`` (29,) rad/s, ``kp`` (29,) N m/rad, ``kd`` (29,)
    N m s/rad, ``armature`` (29,) kg m². ``total_mass`` is in kg.
    """

    joint_names: tuple[str, ...] = JOINT_NAMES
    body_names: tuple[str, ...] = BODY_NAMES

    def __init__(self, mjcf_path: Path, model: mujoco.MjModel) -> None:
        """Use :meth:`G1.load`; this expects a compiled, validated model."""
        self.mjcf_path = mjcf_path
        self._mj_model = model
        where = str(mjcf_path)
        sidecar = _sidecar()
        jids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name) for name in JOINT_NAMES]
        dofs = np.array([model.jnt_dofadr[j] for j in jids])
        # OMG qpos36 -> this model's qpos: free joint first, then each named hinge's address.
        free_joint = int(model.body_jntadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, BODY_NAMES[0])])
        free_adr = int(model.jnt_qposadr[free_joint])
        self._mj_qpos_index = np.concatenate(
            [np.arange(free_adr, free_adr + 7), [model.jnt_qposadr[j] for j in jids]]
        ).astype(np.int64)
        self._identity_layout = bool(np.array_equal(self._mj_qpos_index, np.arange(QPOS_DIM)))

        sources: dict[str, str] = {}
        self.joint_limits = _readonly(model.jnt_range[jids])
        sources["joint_limits"] = f"{where}: joint range"
        self.armature = _readonly(model.dof_armature[dofs])
        sources["armature"] = f"{where}: joint armature"
        root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, BODY_NAMES[0])
        self.total_mass = float(model.body_subtreemass[root])
        sources["total_mass"] = f"{where}: body masses"

        effort, stated_by = self._effort_limits_from_model(model, jids)
        if effort is None:
            effort = np.array([sidecar["joints"][n]["effort_limit"] for n in JOINT_NAMES], dtype=np.float64)
            sources["effort_limits"] = f"{_SIDECAR.name}: effort_limit"
        else:
            sources["effort_limits"] = f"{where}: {stated_by}"
        self.effort_limits = _readonly(effort)

        self.velocity_limits = _readonly([sidecar["joints"][n]["velocity_limit"] for n in JOINT_NAMES])
        sources["velocity_limits"] = f"{_SIDECAR.name}: velocity_limit"

        gains = self._pd_gains_from_model(model, jids)
        if gains is None:
            groups = sidecar["motor_groups"]
            kp = [groups[sidecar["joints"][n]["motor_group"]]["kp"] for n in JOINT_NAMES]
            kd = [groups[sidecar["joints"][n]["motor_group"]]["kd"] for n in JOINT_NAMES]
            gains = (np.array(kp, dtype=np.float64), np.array(kd, dtype=np.float64))
            sources["kp"] = sources["kd"] = f"{_SIDECAR.name}: motor_groups (BeyondMimic rule)"
        else:
            sources["kp"] = sources["kd"] = f"{where}: position actuators"
        self.kp = _readonly(gains[0])
        self.kd = _readonly(gains[1])

        self.feet: tuple[FootSole, FootSole] = foot_soles()
        sources["feet"] = f"{_SIDECAR.name}: feet"
        self.stand_qpos = _readonly(sidecar["stand_qpos"])
        sources["stand_qpos"] = f"{_SIDECAR.name}: stand_qpos"
        self.param_sources: Mapping[str, str] = MappingProxyType(sources)

        self.kinematics = ForwardKinematics.from_mjmodel(model, BODY_NAMES, JOINT_NAMES, source=where)
        self._sole_corners = torch.as_tensor(np.stack([f.corners for f in self.feet]))  # (2, 4, 3)
        self._sole_bodies = [f.body_index for f in self.feet]

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(cls, path: str | os.PathLike[str] | None = None) -> G1:
        """Open and validate a G1 MJCF.

        ``path`` -> that file; ``None`` -> ``$OMG_G1_MJCF`` if set, else the shipped
        model. Loads are cached per file (and its modification time), so calling
        this repeatedly is cheap; the returned object is shared, treat it as read-only.
        Raises :class:`RobotModelError` naming the file and what is wrong.
        """
        resolved, origin = _resolve_path(path)
        if not resolved.is_file():
            raise RobotModelError(f"G1 MJCF not found: {resolved} (from {origin})")
        resolved = resolved.resolve()
        stat = resolved.stat()
        return _load_cached(str(resolved), stat.st_mtime_ns, stat.st_size)

    @property
    def mj_model(self) -> mujoco.MjModel:
        """The compiled model (compiled once, at load, because validation needs it); shared, read-only.

        For simulation with changed options use :meth:`compile` to get a private copy.
        """
        return self._mj_model

    def compile(self) -> mujoco.MjModel:
        """A freshly compiled, private ``MjModel`` of this MJCF (safe to modify)."""
        return _compile(self.mjcf_path)

    # ------------------------------------------------------------------ names
    def joint_index(self, name: str) -> int:
        """Position of joint ``name`` in ``JOINT_NAMES`` (its qpos column is ``7 + index``)."""
        try:
            return JOINT_NAMES.index(name)
        except ValueError:
            raise KeyError(_unknown_name("joint", name, JOINT_NAMES)) from None

    def body_index(self, name: str) -> int:
        """Position of body ``name`` among the 30 FK bodies."""
        try:
            return BODY_NAMES.index(name)
        except ValueError:
            raise KeyError(_unknown_name("body", name, BODY_NAMES)) from None

    # ------------------------------------------------------------------ kinematics
    @overload
    def fk(self, qpos: Tensor) -> Tensor: ...
    @overload
    def fk(self, qpos: np.ndarray) -> np.ndarray: ...
    def fk(self, qpos: Tensor | np.ndarray) -> Tensor | np.ndarray:
        """World positions of the 30 bodies: qpos ``(..., 36)`` -> ``(..., 30, 3)``.

        Torch in, torch out (any batch shape, float32/float64, any device,
        differentiable); a numpy array gives a float64 numpy array.
        """
        if isinstance(qpos, np.ndarray):
            return self.kinematics.positions(torch.as_tensor(qpos, dtype=torch.float64)).numpy()
        return self.kinematics.positions(qpos)

    @overload
    def fk_full(self, qpos: Tensor) -> tuple[Tensor, Tensor]: ...
    @overload
    def fk_full(self, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...
    def fk_full(self, qpos: Tensor | np.ndarray) -> tuple[Tensor, Tensor] | tuple[np.ndarray, np.ndarray]:
        """Positions ``(..., 30, 3)`` and orientations, unit quaternions wxyz with w >= 0, ``(..., 30, 4)``."""
        if isinstance(qpos, np.ndarray):
            pos, quat = self.kinematics.poses(torch.as_tensor(qpos, dtype=torch.float64))
            return pos.numpy(), quat.numpy()
        return self.kinematics.poses(qpos)

    def sole_points(self, qpos: Tensor) -> Tensor:
        """World positions of the sole corners, ``(..., 2 feet [left, right], 4 corners, 3)``.

        Corner order per foot: toe-left, toe-right, heel-right, heel-left (see :class:`FootSole`).
        """
        pos, quat = self.kinematics.poses(qpos)
        foot_pos = pos[..., self._sole_bodies, :]  # (..., 2, 3)
        foot_quat = quat[..., self._sole_bodies, :]  # (..., 2, 4)
        corners = self._sole_corners.to(device=pos.device, dtype=pos.dtype)  # (2, 4, 3)
        return foot_pos[..., None, :] + quat_rotate(foot_quat[..., None, :], corners)

    # ------------------------------------------------------------------ MuJoCo qpos layout
    def qpos_to_mujoco(self, qpos: np.ndarray) -> np.ndarray:
        """OMG qpos36 ``(..., 36)`` -> this model's ``qpos`` layout ``(..., nq)`` (a copy)."""
        qpos = np.asarray(qpos, dtype=np.float64)
        if qpos.shape[-1:] != (QPOS_DIM,):
            raise ValueError(f"qpos must have shape (..., {QPOS_DIM}), got {qpos.shape}")
        if self._identity_layout:
            return qpos.copy()
        out = np.zeros(qpos.shape[:-1] + (QPOS_DIM,))
        out[..., self._mj_qpos_index] = qpos
        return out

    def mujoco_to_qpos(self, mj_qpos: np.ndarray) -> np.ndarray:
        """This model's ``qpos`` ``(..., nq)`` -> OMG qpos36 ``(..., 36)`` (a copy)."""
        mj_qpos = np.asarray(mj_qpos, dtype=np.float64)
        if mj_qpos.shape[-1:] != (QPOS_DIM,):
            raise ValueError(f"MuJoCo qpos must have shape (..., {QPOS_DIM}), got {mj_qpos.shape}")
        return mj_qpos[..., self._mj_qpos_index]

    # ------------------------------------------------------------------ internals
    @staticmethod
    def _effort_limits_from_model(model: mujoco.MjModel, jids: list[int]) -> tuple[np.ndarray | None, str]:
        """Per-joint torque limits stated by the MJCF: joint actuatorfrcrange, else motor ranges."""
        limited = model.jnt_actfrclimited[jids].astype(bool)
        if limited.all():
            return np.abs(model.jnt_actfrcrange[jids]).max(axis=1), "joint actuatorfrcrange"
        # A joint-transmission motor per joint: |gear| * ctrlrange (or its forcerange).
        limits = np.full(len(jids), np.nan)
        for a in range(model.nu):
            if model.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT:
                continue
            jid = int(model.actuator_trnid[a, 0])
            if jid not in jids:
                continue
            if model.actuator_forcelimited[a]:
                limits[jids.index(jid)] = np.abs(model.actuator_forcerange[a]).max()
            elif (
                model.actuator_ctrllimited[a]
                and model.actuator_gaintype[a] == mujoco.mjtGain.mjGAIN_FIXED
                and model.actuator_biastype[a] == mujoco.mjtBias.mjBIAS_NONE
            ):  # a motor: force = gear * ctrl
                limits[jids.index(jid)] = abs(model.actuator_gear[a, 0]) * np.abs(model.actuator_ctrlrange[a]).max()
        if np.isfinite(limits).all():
            return limits, "actuator ranges"
        return None, ""

    @staticmethod
    def _pd_gains_from_model(model: mujoco.MjModel, jids: list[int]) -> tuple[np.ndarray, np.ndarray] | None:
        """kp, kd of MJCF position actuators (gain kp, bias [0, -kp, -kd]) on every joint, if present."""
        kp = np.full(len(jids), np.nan)
        kd = np.full(len(jids), np.nan)
        for a in range(model.nu):
            if model.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT or model.actuator_trnid[a, 0] not in jids:
                continue
            if model.actuator_biastype[a] != mujoco.mjtBias.mjBIAS_AFFINE:
                continue
            gain = float(model.actuator_gainprm[a, 0])
            if gain <= 0 or not np.isclose(model.actuator_biasprm[a, 1], -gain):
                continue
            i = jids.index(int(model.actuator_trnid[a, 0]))
            kp[i] = gain
            kd[i] = -float(model.actuator_biasprm[a, 2])
        if np.isfinite(kp).all():
            return kp, kd
        return None

    def __repr__(self) -> str:
        return f"G1(mjcf_path={str(self.mjcf_path)!r}, total_mass={self.total_mass:.2f} kg)"


def _unknown_name(kind: str, name: str, names: tuple[str, ...]) -> str:
    close = difflib.get_close_matches(name, names, n=3)
    hint = f"; did you mean {', '.join(map(repr, close))}?" if close else ""
    return f"unknown G1 {kind} {name!r}{hint}"


def _compile(path: Path) -> mujoco.MjModel:
    try:
        return mujoco.MjModel.from_xml_path(str(path))
    except ValueError as exc:  # MuJoCo reports XML and compile errors as ValueError
        raise RobotModelError(f"G1 MJCF {path} does not compile: {exc}") from exc


def _validate(path: Path, model: mujoco.MjModel) -> None:
    problems = []
    if model.nq != QPOS_DIM or model.nv != QPOS_DIM - 1:
        problems.append(f"nq={model.nq}, nv={model.nv} (expected nq={QPOS_DIM}, nv={QPOS_DIM - 1})")
    missing_joints = [n for n in JOINT_NAMES if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) < 0]
    if missing_joints:
        problems.append(f"missing joints {missing_joints}")
    missing_bodies = [n for n in BODY_NAMES if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) < 0]
    if missing_bodies:
        problems.append(f"missing bodies {missing_bodies}")
    not_hinge = [
        n
        for n in JOINT_NAMES
        if n not in missing_joints
        and model.jnt_type[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)] != mujoco.mjtJoint.mjJNT_HINGE
    ]
    if not_hinge:
        problems.append(f"joints that are not hinges {not_hinge}")
    if problems:
        raise RobotModelError(f"G1 MJCF {path} is not a 29-DoF G1: " + "; ".join(problems))


@functools.lru_cache(maxsize=8)
def _load_cached(path: str, mtime_ns: int, size: int) -> G1:
    del mtime_ns, size  # only part of the cache key: an edited file is loaded again
    resolved = Path(path)
    model = _compile(resolved)
    _validate(resolved, model)
    return G1(resolved, model)
