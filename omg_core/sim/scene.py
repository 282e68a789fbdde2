"""The simulation scene: the robot's MJCF plus a floor and the PD actuators we drive.

The executor never uses the robot MJCF's own actuators: whatever the file
declares (torque motors, position servos or none), the scene replaces them
with one *general* actuator per joint, in qpos joint order, whose force is

    τ = gain · ctrl + b0 + b1 · q + b2 · q̇,   clipped to ±effort_limit.

With ``gain = Kp, b = (0, −Kp, −Kd)`` and ``ctrl = q_des`` this is exactly the
paper's PD law evaluated at every physics substep; with ``gain = 1, b = 0`` it
is a plain torque motor (used for trackers that emit torques); with
``gain = kp, b = (τ_ff + kd·q̇_des, −kp, −kd)`` and ``ctrl = q_des`` it is the
G1's low-level motor command (an impedance with feed-forward torque). Doing
the PD inside MuJoCo keeps the substep loop in C (``mj_step(..., nstep)``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import mujoco
import numpy as np

from omg_core.errors import ConfigError

if TYPE_CHECKING:
    from omg_core.motion.g1 import G1

__all__ = ["SimScene", "build_scene", "GRAVITY"]

GRAVITY = 9.81
NUM_JOINTS = 29
FLOOR_GEOM_NAME = "omg_floor"


@dataclass
class SimScene:
    """A compiled scene and the index maps between qpos36 and the MuJoCo model.

    joint_qpos_adr / joint_dof_adr: (29,) addresses of each qpos36 joint in
        ``MjData.qpos`` / ``MjData.qvel``; root_qpos_adr / root_dof_adr: the
        free joint's first address.
    kp, kd, effort_limits: (29,) the gains and torque limits the actuators use.
    mass: total robot mass (kg); weight = mass · g.
    """

    model: mujoco.MjModel
    robot: G1
    root_body_id: int
    root_qpos_adr: int
    root_dof_adr: int
    joint_qpos_adr: np.ndarray
    joint_dof_adr: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    effort_limits: np.ndarray
    mass: float
    actuator_mode: Literal["targets", "torques", "impedance"] = "targets"

    @property
    def weight(self) -> float:
        return self.mass * GRAVITY

    @property
    def timestep(self) -> float:
        return float(self.model.opt.timestep)

    def set_actuator_mode(self, mode: Literal["targets", "torques", "impedance"]) -> None:
        """Switch all 29 actuators between PD-to-target, direct torque and impedance (see :meth:`set_impedance`)."""
        if mode == self.actuator_mode and mode != "impedance":
            return
        if mode == "impedance":
            self.actuator_mode = mode  # the gains are written per command by set_impedance
            return
        self.model.actuator_biasprm[:, 0] = 0.0
        self.set_effort_limits(None)
        if mode == "targets":
            self.model.actuator_gainprm[:, 0] = self.kp
            self.model.actuator_biasprm[:, 1] = -self.kp
            self.model.actuator_biasprm[:, 2] = -self.kd
        elif mode == "torques":
            self.model.actuator_gainprm[:, 0] = 1.0
            self.model.actuator_biasprm[:, 1] = 0.0
            self.model.actuator_biasprm[:, 2] = 0.0
        else:
            raise ValueError(f"actuator mode must be 'targets' or 'torques', got {mode!r}")
        self.actuator_mode = mode

    def set_effort_limits(self, effort_limits: np.ndarray | None) -> None:
        """Torque bound of the actuators (None: the robot model's)."""
        limits = self.effort_limits if effort_limits is None else np.asarray(effort_limits, dtype=np.float64)
        self.model.actuator_forcerange[:, 0] = -limits
        self.model.actuator_forcerange[:, 1] = limits

    def set_impedance(
        self,
        kp: np.ndarray | None,
        kd: np.ndarray | None,
        qd_des: np.ndarray | None,
        tau_ff: np.ndarray | None,
        effort_limits: np.ndarray | None = None,
    ) -> None:
        """Actuator parameters for ``τ = τ_ff + kp (ctrl − q) + kd (q̇_des − q̇)`` (``ctrl`` = q_des).

        None: the robot model's gains for kp / kd and torque limits, zero for q̇_des / τ_ff.
        """
        self.set_effort_limits(effort_limits)
        kp = self.kp if kp is None else kp
        kd = self.kd if kd is None else kd
        bias = np.zeros(NUM_JOINTS) if tau_ff is None else np.array(tau_ff, dtype=np.float64)
        if qd_des is not None:
            bias += kd * qd_des
        self.model.actuator_gainprm[:, 0] = kp
        self.model.actuator_biasprm[:, 0] = bias
        self.model.actuator_biasprm[:, 1] = -kp
        self.model.actuator_biasprm[:, 2] = -kd
        self.actuator_mode = "impedance"

    # qpos36 <-> MjData

    def write_state(self, data: mujoco.MjData, qpos36: np.ndarray, qvel35: np.ndarray | None = None) -> None:
        """Set ``data`` to a qpos36 state (and MuJoCo-convention qvel35; zero when None)."""
        data.qpos[self.root_qpos_adr : self.root_qpos_adr + 7] = qpos36[:7]
        data.qpos[self.joint_qpos_adr] = qpos36[7:]
        if qvel35 is None:
            data.qvel[:] = 0.0
        else:
            data.qvel[self.root_dof_adr : self.root_dof_adr + 6] = qvel35[:6]
            data.qvel[self.joint_dof_adr] = qvel35[6:]

    def read_qpos(self, data: mujoco.MjData, out: np.ndarray | None = None) -> np.ndarray:
        """(36,) qpos36 of the current state."""
        out = np.empty(36, dtype=np.float64) if out is None else out
        out[:7] = data.qpos[self.root_qpos_adr : self.root_qpos_adr + 7]
        out[7:] = data.qpos[self.joint_qpos_adr]
        return out

    def read_qvel(self, data: mujoco.MjData) -> np.ndarray:
        """(35,) MuJoCo-convention velocity of the current state."""
        out = np.empty(35, dtype=np.float64)
        out[:6] = data.qvel[self.root_dof_adr : self.root_dof_adr + 6]
        out[6:] = data.qvel[self.joint_dof_adr]
        return out


def _has_floor(spec: mujoco.MjSpec) -> bool:
    for geom in spec.worldbody.geoms:
        if geom.type == mujoco.mjtGeom.mjGEOM_PLANE:
            return True
    return False


def _add_floor(spec: mujoco.MjSpec) -> None:
    texture = spec.add_texture()
    texture.name = "omg_floor_grid"
    texture.type = mujoco.mjtTexture.mjTEXTURE_2D
    texture.builtin = mujoco.mjtBuiltin.mjBUILTIN_CHECKER
    texture.mark = mujoco.mjtMark.mjMARK_EDGE
    texture.rgb1 = [0.82, 0.84, 0.86]
    texture.rgb2 = [0.70, 0.73, 0.76]
    texture.markrgb = [0.35, 0.38, 0.42]
    texture.width = 300
    texture.height = 300
    material = spec.add_material()
    material.name = "omg_floor_grid"
    textures = [""] * int(mujoco.mjtTextureRole.mjNTEXROLE)
    textures[int(mujoco.mjtTextureRole.mjTEXROLE_RGB)] = "omg_floor_grid"
    material.textures = textures
    material.texrepeat = [2.0, 2.0]  # one checker cell per 0.5 m with texuniform
    material.texuniform = True
    material.reflectance = 0.0
    floor = spec.worldbody.add_geom()
    floor.name = FLOOR_GEOM_NAME
    floor.type = mujoco.mjtGeom.mjGEOM_PLANE
    floor.size = [0.0, 0.0, 0.05]  # infinite plane, 5 cm grid spacing when rendered
    floor.material = "omg_floor_grid"
    floor.contype = 1
    floor.conaffinity = 1
    floor.condim = 3
    floor.friction = [1.0, 0.005, 0.0001]


def _add_lights(spec: mujoco.MjSpec) -> None:
    if len(spec.lights) > 0:
        return
    light = spec.worldbody.add_light()
    light.name = "omg_key_light"
    light.pos = [-3.0, -3.0, 5.0]
    light.dir = [3.0, 3.0, -5.0]
    light.diffuse = [0.6, 0.6, 0.6]
    light.castshadow = False


def build_scene(robot: G1, *, timestep: float) -> SimScene:
    """Compile ``robot``'s MJCF into a simulation scene with a floor and PD actuators.

    timestep: physics step (s), e.g. 1 / (50 Hz · 10 substeps) = 0.002.
    """
    if not timestep > 0:
        raise ConfigError(f"physics timestep must be > 0, got {timestep}")
    path = Path(robot.mjcf_path)
    try:
        spec = mujoco.MjSpec.from_file(str(path))
    except Exception as exc:  # mujoco raises ValueError with the parser's message
        raise ConfigError(f"{path}: cannot parse MJCF: {exc}") from exc
    for actuator in list(spec.actuators):
        spec.delete(actuator)
    if not _has_floor(spec):
        _add_floor(spec)
    _add_lights(spec)
    spec.option.timestep = timestep

    joint_names = list(robot.joint_names)
    if len(joint_names) != NUM_JOINTS:
        raise ConfigError(f"{path}: robot has {len(joint_names)} joints, expected {NUM_JOINTS}")
    kp = np.asarray(robot.kp, dtype=np.float64).reshape(NUM_JOINTS)
    kd = np.asarray(robot.kd, dtype=np.float64).reshape(NUM_JOINTS)
    effort = np.asarray(robot.effort_limits, dtype=np.float64).reshape(NUM_JOINTS)
    for index, name in enumerate(joint_names):
        if not (np.isfinite(kp[index]) and kp[index] > 0 and np.isfinite(kd[index]) and kd[index] >= 0):
            raise ConfigError(f"{path}: joint {name}: invalid PD gains kp={kp[index]}, kd={kd[index]}")
        if not (np.isfinite(effort[index]) and effort[index] > 0):
            raise ConfigError(f"{path}: joint {name}: invalid effort limit {effort[index]}")
        actuator = spec.add_actuator()
        actuator.name = f"omg_pd_{name}"
        actuator.target = name
        actuator.trntype = mujoco.mjtTrn.mjTRN_JOINT
        actuator.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        actuator.biastype = mujoco.mjtBias.mjBIAS_AFFINE
        gain = np.zeros(10)
        gain[0] = kp[index]
        bias = np.zeros(10)
        bias[1] = -kp[index]
        bias[2] = -kd[index]
        actuator.gainprm = gain
        actuator.biasprm = bias
        actuator.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
        actuator.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        actuator.forcerange = [-effort[index], effort[index]]
    try:
        model = spec.compile()
    except Exception as exc:
        raise ConfigError(f"{path}: cannot compile MJCF with the simulation actuators: {exc}") from exc

    free_joints = np.flatnonzero(model.jnt_type == int(mujoco.mjtJoint.mjJNT_FREE))
    if free_joints.size != 1:
        raise ConfigError(f"{path}: expected exactly one free (floating-base) joint, found {free_joints.size}")
    root_joint = int(free_joints[0])
    joint_ids = []
    for name in joint_names:
        joint_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if joint_id < 0:
            raise ConfigError(f"{path}: joint {name!r} (qpos36 order) not found in the MJCF")
        joint_ids.append(joint_id)
    joint_ids_arr = np.asarray(joint_ids)
    root_body_id = int(model.jnt_bodyid[root_joint])
    return SimScene(
        model=model,
        robot=robot,
        root_body_id=root_body_id,
        root_qpos_adr=int(model.jnt_qposadr[root_joint]),
        root_dof_adr=int(model.jnt_dofadr[root_joint]),
        joint_qpos_adr=model.jnt_qposadr[joint_ids_arr].astype(np.int64),
        joint_dof_adr=model.jnt_dofadr[joint_ids_arr].astype(np.int64),
        kp=kp,
        kd=kd,
        effort_limits=effort,
        mass=float(model.body_subtreemass[root_body_id]),
    )
