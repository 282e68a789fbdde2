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

__all__ = [
    "LOCO_LAYOUT",
    "LOCO_POLICIES",
    "HolosomaLocoTracker",
    "HolosomaLocomotion",
    "create_holosoma_loco_tracker",
    "loco_model_path",
    "standing_qpos",
]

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

    def joint_targets(self, data: mujoco.MjData, command: Any) -> np.ndarray:
        """One control step's (29,) PD targets (qpos36 joint order) for ``command`` = (v_x, v_y, ω_z)."""
        command = np.asarray(command, dtype=np.float64).reshape(3)
        self._update_phase(command)
        observation = self.observation(data, command)
        raw = self.policy.run({self.observation_input: observation}, [self.action_output])[self.action_output]
        action = np.clip(np.asarray(raw, dtype=np.float64).reshape(-1), -ACTION_CLIP, ACTION_CLIP)
        self.last_action = action
        targets = self.default.copy()
        targets[self.perm] += ACTION_SCALE * action  # policy order -> qpos36 order
        self.steps += 1
        return targets

    def step(self, data: mujoco.MjData, command: Any) -> None:
        """One 50 Hz control step with ``command`` = (v_x, v_y, ω_z) in the heading frame: policy, then PD substeps."""
        targets = self.joint_targets(data, command)
        robot = self.robot
        for _ in range(self.substeps):
            q = data.qpos[robot.joint_qpos]
            qd = data.qvel[robot.joint_dof]
            torque = np.clip(self.kp * (targets - q) - self.kd * qd, -self.effort, self.effort)
            data.ctrl[:] = 0.0
            data.qfrc_applied[:] = 0.0
            data.qfrc_applied[robot.joint_dof] = torque
            mujoco.mj_step(self.model, data)


def _yaw(quat: np.ndarray) -> float:
    w, x, y, z = quat
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class HolosomaLocoTracker:
    """Tracker ``holosoma_loco``: executes a reference's *root path* with the holosoma walking policy.

    Each 50 Hz control step turns the reference into a velocity command — the
    reference pelvis velocity plus ``position_gain`` × the horizontal position
    error toward the reference ``lookahead_s`` ahead, rotated into the heading
    frame, and ``heading_gain`` × the yaw error — clipped to the policy's command
    ranges (±1), zero below ``deadband`` (the policy then stands). Legs and arms
    are the policy's own: the reference's joint angles are not tracked. It is the
    tracker for locomotion plans (where the whole-body trackers cannot keep a
    walking G1 up); runs that continue a previous simulation (``initial_state``:
    MuJoCo time > 0) keep the gait phase and last action.
    """

    name = "holosoma_loco"

    def __init__(
        self,
        policy: str = "ppo",
        position_gain: float = 1.0,
        heading_gain: float = 1.5,
        lookahead_s: float = 0.3,
        deadband: float = 0.05,
    ) -> None:
        for label, value in (("position_gain", position_gain), ("heading_gain", heading_gain), ("lookahead_s", lookahead_s),
                             ("deadband", deadband)):
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"holosoma_loco tracker: {label} must be a finite number >= 0, got {value!r}")
        self.policy_name = policy
        self.position_gain, self.heading_gain = float(position_gain), float(heading_gain)
        self.lookahead_s, self.deadband = float(lookahead_s), float(deadband)
        loco_model_path(policy)  # fail early, naming the package, when it is missing
        self._walker: HolosomaLocomotion | None = None

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, reference: Any) -> None:
        if self._walker is None or self._walker.model is not model:
            self._walker = HolosomaLocomotion(model, policy=self.policy_name)
        elif data.time <= 0.0:  # a fresh simulation, not the continuation of the previous run
            self._walker.reset()

    def command(self, data: mujoco.MjData, reference: Any, time: float) -> np.ndarray:
        walker = self._walker
        assert walker is not None
        root = walker.robot.root_qpos
        position = data.qpos[root : root + 2]
        yaw = _yaw(data.qpos[root + 3 : root + 7])
        ahead = min(time + self.lookahead_s, reference.duration)
        target = reference.qpos_at(ahead)
        velocity = np.asarray(reference.qvel_at(time)[:2], dtype=np.float64)
        world = velocity + self.position_gain * (target[:2] - position) / max(self.lookahead_s, 1e-3)
        cos_yaw, sin_yaw = math.cos(yaw), math.sin(yaw)
        forward = cos_yaw * world[0] + sin_yaw * world[1]
        sideways = -sin_yaw * world[0] + cos_yaw * world[1]
        turn = self.heading_gain * _wrap(_yaw(target[3:7]) - yaw)
        command = np.clip(np.array([forward, sideways, turn]), -1.0, 1.0)
        if np.linalg.norm(command[:2]) < self.deadband and abs(command[2]) < self.deadband:
            command[:] = 0.0
        return command

    def act(self, model: mujoco.MjModel, data: mujoco.MjData, reference: Any, time: float) -> Any:
        from omg_core.sim.trackers import Action

        walker = self._walker
        assert walker is not None
        targets = walker.joint_targets(data, self.command(data, reference, time))
        return Action.impedance(targets, kp=walker.kp, kd=walker.kd, effort_limits=walker.effort)


def create_holosoma_loco_tracker(**options: Any) -> HolosomaLocoTracker:
    """Factory registered as ``holosoma_loco`` (options: policy, position_gain, heading_gain, lookahead_s, deadband)."""
    try:
        return HolosomaLocoTracker(**options)
    except TypeError as exc:
        raise ConfigError(f"holosoma_loco tracker options: {exc}") from None
