"""What the whole-body controller reads from a compiled simulation scene: addresses, limits, feet, friction.

The tracker only sees ``MjModel``/``MjData``; everything it needs is found
from the scene's actuators (one per joint, qpos36 joint order, see
:mod:`omg_core.sim.scene`) and the G1 description's sole rectangles
(:func:`omg_core.motion.g1.foot_soles`, in the ankle-roll link frames, the
same for every G1 MJCF).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from omg_core.errors import ConfigError
from omg_core.motion.g1 import foot_soles

__all__ = ["RobotIndex", "NUM_JOINTS"]

NUM_JOINTS = 29


@dataclass(frozen=True)
class RobotIndex:
    """Index maps and physical constants of the robot in a scene.

    joint_qpos / joint_dof: (29,) addresses in ``qpos`` / ``qvel`` (qpos36 joint order).
    effort: (29,) torque limits (N·m) of the scene's actuators; joint_range: (29, 2) rad.
    foot_bodies: (2,) MuJoCo body ids of the left / right foot; sole_corners: (2, 4, 3) in those bodies' frames.
    friction: (2,) sliding friction coefficient of each sole against the floor (MuJoCo takes the larger of the two geoms').
    gravity: (3,) world gravity (m/s²).
    """

    nv: int
    root_body: int
    root_qpos: int
    root_dof: int
    joint_qpos: np.ndarray
    joint_dof: np.ndarray
    effort: np.ndarray
    joint_range: np.ndarray
    foot_bodies: np.ndarray
    sole_corners: np.ndarray
    friction: np.ndarray
    mass: float
    gravity: np.ndarray

    @classmethod
    def from_model(cls, model: mujoco.MjModel) -> RobotIndex:
        free = np.flatnonzero(model.jnt_type == int(mujoco.mjtJoint.mjJNT_FREE))
        if free.size != 1:
            raise ConfigError(f"whole-body control needs exactly one floating-base joint, the model has {free.size}")
        root_joint = int(free[0])
        if model.nu != NUM_JOINTS:
            raise ConfigError(f"whole-body control expects {NUM_JOINTS} joint actuators (the scene's), got {model.nu}")
        if (model.actuator_trntype != int(mujoco.mjtTrn.mjTRN_JOINT)).any():
            raise ConfigError("whole-body control expects one joint actuator per joint (the simulation scene's)")
        joints = model.actuator_trnid[:, 0]
        limited = model.actuator_forcelimited.astype(bool)
        effort = np.where(limited, np.abs(model.actuator_forcerange[:, 1]), np.inf)
        if not np.isfinite(effort).all():
            raise ConfigError("whole-body control needs a torque limit on every actuator")
        soles = foot_soles()
        bodies, corners, friction = [], [], []
        floor = np.flatnonzero((model.geom_type == int(mujoco.mjtGeom.mjGEOM_PLANE)) & (model.geom_bodyid == 0))
        if floor.size == 0:
            raise ConfigError("whole-body control needs a floor plane in the scene")
        floor_mu = float(model.geom_friction[int(floor[0]), 0])
        for sole in soles:
            body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, sole.body)
            if body < 0:
                raise ConfigError(f"foot body {sole.body!r} not found in the model")
            geoms = np.flatnonzero((model.geom_bodyid == body) & ((model.geom_contype | model.geom_conaffinity) != 0))
            if geoms.size == 0:
                raise ConfigError(f"foot body {sole.body!r} has no collision geometry")
            mu = float(np.min(np.maximum(model.geom_friction[geoms, 0], floor_mu)))
            bodies.append(body)
            corners.append(np.asarray(sole.corners, dtype=np.float64))
            friction.append(mu)
        root_body = int(model.jnt_bodyid[root_joint])
        return cls(
            nv=int(model.nv),
            root_body=root_body,
            root_qpos=int(model.jnt_qposadr[root_joint]),
            root_dof=int(model.jnt_dofadr[root_joint]),
            joint_qpos=model.jnt_qposadr[joints].astype(np.int64),
            joint_dof=model.jnt_dofadr[joints].astype(np.int64),
            effort=effort.astype(np.float64),
            joint_range=model.jnt_range[joints].astype(np.float64),
            foot_bodies=np.asarray(bodies, dtype=np.int64),
            sole_corners=np.stack(corners),
            friction=np.asarray(friction),
            mass=float(model.body_subtreemass[root_body]),
            gravity=np.asarray(model.opt.gravity, dtype=np.float64).copy(),
        )

    def write_qpos36(self, data: mujoco.MjData, qpos36: np.ndarray, qvel35: np.ndarray | None = None) -> None:
        data.qpos[self.root_qpos : self.root_qpos + 7] = qpos36[:7]
        data.qpos[self.joint_qpos] = qpos36[7:]
        if qvel35 is None:
            data.qvel[:] = 0.0
        else:
            data.qvel[self.root_dof : self.root_dof + 6] = qvel35[:6]
            data.qvel[self.joint_dof] = qvel35[6:]

    def sole_points(self, data: mujoco.MjData) -> np.ndarray:
        """(2, 4, 3) world sole corners in ``data``'s kinematics."""
        out = np.empty((2, 4, 3))
        for foot, body in enumerate(self.foot_bodies):
            rotation = data.xmat[body].reshape(3, 3)  # (9,) -> (3, 3) body to world
            out[foot] = data.xpos[body] + self.sole_corners[foot] @ rotation.T
        return out
