"""The velocity-command G1 walking policies of ``holosoma-inference`` (``models/loco/g1_29dof/*.onnx``) in MuJoCo.

Unlike the whole-body-tracking policies (:mod:`omg_trackers.holosoma`),
these follow a command ``(v_x, v_y, ω_z)`` — forward and sideways speed in
the pelvis's heading frame (m/s) and yaw rate (rad/s) — and stand still on
a zero command. The observation is built as
``holosoma_inference.policies.locomotion.LocomotionPolicy`` builds it
(checked against the package's source, 0.1.3):

=================  ===  =====  ===========================================================
term (sorted)      dim  scale  value
=================  ===  =====  ===========================================================
actions            29   1      the previous raw action (after the ±100 clip)
base_ang_vel       3    0.25   pelvis angular velocity, pelvis frame
command_ang_vel    1    1      ω_z
command_lin_vel    2    1      (v_x, v_y)
cos_phase          2    1      cos of the two feet's gait phases
dof_pos            29   1      q − default pose
dof_vel            29   0.05   q̇
projected_gravity  3    1      gravity direction in the pelvis frame
sin_phase          2    1      sin of the phases
=================  ===  =====  ===========================================================

Phase: period 1 s, advanced by 2π/50 per control step, held at (π, π)
while the command is below 0.01 and reset to (0, π) when walking starts.
Action: ``q_des = default + 0.25 · clip(a, ±100)``, tracked by PD with the
ONNX metadata's ``kp``/``kd`` at every physics substep, torques clipped to
the training effort limits.
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from omg_core.errors import ConfigError
from omg_core.sim.policy import ObservationLayout, OnnxPolicy, joint_permutation
from omg_trackers.holosoma import DEFAULT_DOF_ANGLES, PACKAGE, TRAINING_EFFORT_LIMITS

__all__ = ["LOCO_LAYOUT", "LOCO_POLICIES", "HolosomaLocomotion", "loco_model_path", "standing_qpos"]

LOCO_POLICIES = {
    "ppo": "models/loco/g1_29dof/ppo_g1_29dof.onnx",
    "fastsac": "models/loco/g1_29dof/fastsac_g1_29dof.onnx",
}
LOCO_LAYOUT = ObservationLayout(
    terms={
        "actions": 29,
        "base_ang_vel": 3,
        "command_ang_vel": 1,
        "command_lin_vel": 2,
        "cos_phase": 2,
        "dof_pos": 29,
        "dof_vel": 29,
        "projected_gravity": 3,
        "sin_phase": 2,
    },
    scales={"base_ang_vel": 0.25, "dof_vel": 0.05},
    order="sorted",
)
POLICY_RATE_HZ = 50.0
GAIT_PERIOD_S = 1.0
ACTION_SCALE = 0.25
ACTION_CLIP = 100.0
STAND_THRESHOLD = 0.01
STANDING_PELVIS_HEIGHT_M = 0.793  # pelvis height of the default pose with both soles on the floor


def loco_model_path(policy: str) -> Path:
    """The ONNX file of a locomotion policy shipped in ``holosoma-inference`` (``ppo`` / ``fastsac``) or a path."""
    if policy not in LOCO_POLICIES:
        path = Path(policy).expanduser()
        if not path.is_file():
            raise ConfigError(f"holosoma locomotion policy {policy!r}: expected one of {sorted(LOCO_POLICIES)} or an .onnx path")
        return path
    spec = importlib.util.find_spec(PACKAGE)
    if spec is None or not spec.submodule_search_locations:
        raise ConfigError('the holosoma locomotion policy needs the PyPI package holosoma-inference: pip install "omg[holosoma]"')
    path = Path(next(iter(spec.submodule_search_locations))) / LOCO_POLICIES[policy]
    if not path.is_file():
        raise ConfigError(f"holosoma-inference is installed but has no {LOCO_POLICIES[policy]} ({path})")
    return path


def standing_qpos(x: float = 0.0, y: float = 0.0, heading: float = 0.0) -> np.ndarray:
    """A (36,) qpos36 of the G1 standing in the policies' default pose at (x, y) facing ``heading`` (rad)."""
    qpos = np.zeros(36)
    qpos[:3] = (x, y, STANDING_PELVIS_HEIGHT_M)
    qpos[3:7] = (math.cos(heading / 2.0), 0.0, 0.0, math.sin(heading / 2.0))
    qpos[7:] = DEFAULT_DOF_ANGLES
    return qpos


def _rotate_inverse(quat: np.ndarray, vector: np.ndarray) -> np.ndarray:
    out = np.empty(3)
    conjugate = np.array([quat[0], -quat[1], -quat[2], -quat[3]])
    mujoco.mju_rotVecQuat(out, vector, conjugate)
    return out


class _RobotAddresses:
    """Where the G1's free joint and 29 joints (qpos36 order) live in ``qpos`` / ``qvel``."""

    def __init__(self, root_qpos: int, root_dof: int, joint_qpos: np.ndarray, joint_dof: np.ndarray) -> None:
        self.root_qpos, self.root_dof, self.joint_qpos, self.joint_dof = root_qpos, root_dof, joint_qpos, joint_dof

    @classmethod
    def from_model(cls, model: mujoco.MjModel) -> _RobotAddresses:
        from omg_core.motion.g1 import JOINT_NAMES

        free = np.flatnonzero(model.jnt_type == int(mujoco.mjtJoint.mjJNT_FREE))
        if free.size != 1:
            raise ConfigError(f"holosoma locomotion: expected one floating-base joint, the model has {free.size}")
        ids = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name) for name in JOINT_NAMES])
        if (ids < 0).any():
            missing = [name for name, index in zip(JOINT_NAMES, ids) if index < 0]
            raise ConfigError(f"holosoma locomotion: the model has no joints {missing}")
        return cls(
            int(model.jnt_qposadr[free[0]]), int(model.jnt_dofadr[free[0]]),
            model.jnt_qposadr[ids].astype(np.int64), model.jnt_dofadr[ids].astype(np.int64),
        )


class HolosomaLocomotion:
    """One G1 in an ``MjModel`` driven by a holosoma locomotion policy at 50 Hz (see the module docstring).

    ``step(data, command)`` runs one control step: observation, policy, then
    PD substeps until 1/50 s of physics has passed. The model must be a G1
    with the 29 joints (any scene around it); its ``opt.timestep`` must
    divide 0.02 s.
    """

    def __init__(self, model: mujoco.MjModel, *, policy: str = "ppo") -> None:
        self.model = model
        self.policy = OnnxPolicy(loco_model_path(policy))
        metadata = self.policy.metadata
        for key in ("dof_names", "kp", "kd"):
            if key not in metadata:
                raise ConfigError(f"{self.policy.path}: ONNX metadata has no {key!r} (not a holosoma locomotion policy?)")
        self.observation_input = next(iter(self.policy.inputs))
        self.action_output = self.policy.outputs[0]
        if self.policy.input_dim(self.observation_input) != LOCO_LAYOUT.size:
            raise ConfigError(
                f"{self.policy.path}: observation has {self.policy.input_dim(self.observation_input)} values, "
                f"the locomotion layout builds {LOCO_LAYOUT.size}"
            )
        self.robot = _RobotAddresses.from_model(model)
        perm = joint_permutation(list(metadata["dof_names"]))  # policy order -> qpos36 index
        self.perm = perm
        self.kp = np.empty(29)
        self.kd = np.empty(29)
        self.kp[perm] = np.asarray(metadata["kp"], dtype=np.float64)
        self.kd[perm] = np.asarray(metadata["kd"], dtype=np.float64)
        self.default = DEFAULT_DOF_ANGLES.copy()  # qpos36 joint order
        self.effort = TRAINING_EFFORT_LIMITS.copy()
        ratio = (1.0 / POLICY_RATE_HZ) / model.opt.timestep
        self.substeps = int(round(ratio))
        if self.substeps < 1 or abs(ratio - self.substeps) > 1e-6:
            raise ConfigError(f"model timestep {model.opt.timestep} s does not divide the policy period 0.02 s")
        self.reset()

    def reset(self) -> None:
        self.last_action = np.zeros(29)
        self.phase = np.array([math.pi, math.pi])
        self.standing = True
        self.history = LOCO_LAYOUT.new_history()
        self.steps = 0

    def _update_phase(self, command: np.ndarray) -> None:
        self.phase = np.fmod(self.phase + 2.0 * math.pi / (POLICY_RATE_HZ * GAIT_PERIOD_S) + math.pi, 2.0 * math.pi) - math.pi
        if np.linalg.norm(command[:2]) < STAND_THRESHOLD and abs(command[2]) < STAND_THRESHOLD:
            self.phase = np.array([math.pi, math.pi])
            self.standing = True
        elif self.standing:
            self.phase = np.array([0.0, math.pi])
            self.standing = False

    def observation(self, data: mujoco.MjData, command: np.ndarray) -> np.ndarray:
        robot = self.robot
        quat = data.qpos[robot.root_qpos + 3 : robot.root_qpos + 7]
        q = data.qpos[robot.joint_qpos]
        qd = data.qvel[robot.joint_dof]
        terms = {
            "actions": self.last_action,
            "base_ang_vel": data.qvel[robot.root_dof + 3 : robot.root_dof + 6].copy(),
            "command_ang_vel": np.array([command[2]]),
            "command_lin_vel": command[:2].copy(),
            "cos_phase": np.cos(self.phase),
            "dof_pos": (q - self.default)[self.perm],
            "dof_vel": qd[self.perm],
            "projected_gravity": _rotate_inverse(quat, np.array([0.0, 0.0, -1.0])),
            "sin_phase": np.sin(self.phase),
        }
        return LOCO_LAYOUT.assemble(terms, self.history)

    def step(self, data: mujoco.MjData, command: Any) -> None:
        """One 50 Hz control step with ``command`` = (v_x, v_y, ω_z) in the heading frame."""
        command = np.asarray(command, dtype=np.float64).reshape(3)
        self._update_phase(command)
        observation = self.observation(data, command)
        raw = self.policy.run({self.observation_input: observation}, [self.action_output])[self.action_output]
        action = np.clip(np.asarray(raw, dtype=np.float64).reshape(-1), -ACTION_CLIP, ACTION_CLIP)
        self.last_action = action
        targets = self.default.copy()
        targets[self.perm] += ACTION_SCALE * action  # policy order -> qpos36 order
        robot = self.robot
        for _ in range(self.substeps):
            q = data.qpos[robot.joint_qpos]
            qd = data.qvel[robot.joint_dof]
            torque = np.clip(self.kp * (targets - q) - self.kd * qd, -self.effort, self.effort)
            data.ctrl[:] = 0.0
            data.qfrc_applied[:] = 0.0
            data.qfrc_applied[robot.joint_dof] = torque
            mujoco.mj_step(self.model, data)
        self.steps += 1
