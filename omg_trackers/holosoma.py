"""``holosoma``: the G1 whole-body-tracking policies of ``holosoma-inference`` (Amazon FAR) as an OMG tracker.

``pip install "omg[holosoma]"`` installs the package; its ONNX files
(``holosoma_inference/models/wbt/{ppo,fastsac}_g1_29dof_dancing.onnx``) are
loaded from the installed package, never copied. The observation is built
exactly as ``holosoma_inference.policies.wbt.WholeBodyTrackingPolicy``
builds it (checked against the package's source, 0.1.3), with the
reference supplied the way its NPZ target source does:

==================  ===  ==============================================================
term (sorted)       dim  value
==================  ===  ==============================================================
actions             29   the previous raw action (after the ±100 clip)
base_ang_vel        3    pelvis angular velocity, pelvis frame
dof_pos             29   q − default pose
dof_vel             29   q̇
motion_command      58   reference joint angles ‖ reference joint velocities (central
                         difference at the 50 Hz policy rate)
motion_ref_ori_b    6    first two columns, row by row, of R(q_torso⁻¹ · q_torso_ref),
                         each after removing its yaw at the start
==================  ===  ==============================================================

All scales are 1, history 1; terms are concatenated in **alphabetical**
order (holosoma sorts them). Action: ``q_des = default + s · clip(a, ±100)``
with ``s = 0.25 · effort / kp`` per joint for the ppo policy (its training
config says so) and ``s = 1`` for fastsac (the package would apply the
per-joint scale to it too, and the robot then falls on the policy's own
clip); ``kp``/``kd`` from the ONNX metadata; torques clipped to the limits
the policies were trained with (hip roll 139 N·m, the MJCF's is 88).

Options (``tracker_options`` / :class:`HolosomaConfig`): ``policy`` (ppo |
fastsac | a path to another WBT ONNX file), ``heading_correction_gain``
(turn the reference heading toward where the reference root is — the
policy never sees the root position, so it drifts), ``balance="wbc"``
(the ``wbc`` controller tracks the policy's joint targets and keeps the
balance), ``effort_limits`` (``policy`` or ``robot``).
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import mujoco
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from omg_core.errors import ConfigError
from omg_core.plugins import hookimpl
from omg_core.sim.policy import ObservationLayout, OnnxPolicy, PolicyState, PolicyTracker, joint_permutation
from omg_core.sim.reference import sample_qpos_at

if TYPE_CHECKING:
    from omg_core.sim.reference import Reference
    from omg_core.sim.action import Action

__all__ = ["HolosomaConfig", "HolosomaWBTTracker", "package_model_path", "omg_register_trackers", "WBT_LAYOUT"]

PACKAGE = "holosoma_inference"
WBT_POLICIES = {
    "ppo": "models/wbt/ppo_g1_29dof_dancing.onnx",
    "fastsac": "models/wbt/fastsac_g1_29dof_dancing.onnx",
}
TORSO_BODY = "torso_link"  # holosoma's robot.motion["body_name_ref"]

# holosoma_inference.config.config_values.robot.g1_29dof.default_dof_angles (also in the ppo file's training config).
DEFAULT_DOF_ANGLES = np.array(
    [-0.312, 0.0, 0.0, 0.669, -0.363, 0.0] * 2 + [0.0, 0.0, 0.0] + [0.2, 0.2, 0.0, 0.6, 0.0, 0.0, 0.0]
    + [0.2, -0.2, 0.0, 0.6, 0.0, 0.0, 0.0]
)
# The effort limits of holosoma's G1 training config (robot.dof_effort_limit_list of the ppo file).
TRAINING_EFFORT_LIMITS = np.array(
    [88.0, 139.0, 88.0, 139.0, 50.0, 50.0] * 2 + [88.0, 50.0, 50.0] + [25.0, 25.0, 25.0, 25.0, 25.0, 5.0, 5.0] * 2
)
WBT_LAYOUT = ObservationLayout(
    terms={
        "motion_command": 58,
        "motion_ref_ori_b": 6,
        "base_ang_vel": 3,
        "dof_pos": 29,
        "dof_vel": 29,
        "actions": 29,
    },
    order="sorted",
)
ACTION_CLIP = 100.0  # holosoma clips the raw action to ±100 before scaling


class HolosomaConfig(BaseModel):
    """Options of the ``holosoma`` tracker."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    policy: str = Field("ppo", description="ppo | fastsac (from the installed package) or a path to a WBT .onnx")
    action_scale: Literal["auto"] | float = Field(
        "auto", description="auto: the training config's per-joint 0.25·effort/kp when the file has one, else 1"
    )
    effort_limits: Literal["policy", "robot"] = Field(
        "policy", description="torque limits: those the policy was trained with, or the robot model's"
    )
    heading_correction_gain: float = Field(
        0.0, ge=0.0, description="rad of reference heading per m of sideways root error (0: off)"
    )
    heading_correction_max_deg: float = Field(20.0, ge=0.0, le=90.0)
    balance: Literal["none", "wbc"] = Field("none", description="wbc: the QP controller tracks the policy's targets")


def package_model_path(policy: str) -> Path:
    """The ONNX file of a policy shipped in ``holosoma-inference`` (``ppo`` / ``fastsac``) or a given path."""
    if policy not in WBT_POLICIES:
        path = Path(policy).expanduser()
        if not path.is_file():
            raise ConfigError(f"holosoma policy {policy!r}: expected one of {sorted(WBT_POLICIES)} or an .onnx path")
        return path
    spec = importlib.util.find_spec(PACKAGE)
    if spec is None or not spec.submodule_search_locations:
        raise ConfigError(
            'the holosoma tracker needs the PyPI package holosoma-inference: pip install "omg[holosoma]" '
            "(or give policy=PATH to a WBT .onnx file)"
        )
    path = Path(next(iter(spec.submodule_search_locations))) / WBT_POLICIES[policy]
    if not path.is_file():
        raise ConfigError(f"holosoma-inference is installed but has no {WBT_POLICIES[policy]} ({path})")
    return path


def _training_config(policy: OnnxPolicy) -> dict[str, Any]:
    config = policy.metadata.get("experiment_config")
    return config if isinstance(config, dict) else {}


def _quat_conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.empty(4)
    mujoco.mju_mulQuat(out, a, b)
    return out


def _yaw(q: np.ndarray) -> float:
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _yaw_quat(angle: float) -> np.ndarray:
    return np.array([math.cos(angle / 2.0), 0.0, 0.0, math.sin(angle / 2.0)])


def _matrix(q: np.ndarray) -> np.ndarray:
    out = np.empty(9)
    mujoco.mju_quat2Mat(out, q / np.linalg.norm(q))
    return out.reshape(3, 3)


class HolosomaWBTTracker(PolicyTracker):
    """A holosoma whole-body-tracking policy tracking an OMG reference (see the module docstring)."""

    name = "holosoma"

    def __init__(self, config: HolosomaConfig | None = None, **options: Any) -> None:
        if config is not None and options:
            raise ConfigError("HolosomaWBTTracker: give a HolosomaConfig or keyword options, not both")
        try:
            self.config = config or HolosomaConfig(**options)
        except ValueError as exc:
            raise ConfigError(f"holosoma tracker options: {exc}") from exc
        policy = OnnxPolicy(package_model_path(self.config.policy))
        metadata = policy.metadata
        for key in ("dof_names", "kp", "kd"):
            if key not in metadata:
                raise ConfigError(f"{policy.path}: ONNX metadata has no {key!r} (not a holosoma WBT policy?)")
        training = _training_config(policy)
        robot_config = training.get("robot", {})
        names = list(metadata["dof_names"])
        kp = np.asarray(metadata["kp"], dtype=np.float64)
        by_name = joint_permutation(names)  # the constants below are in the G1 (qpos36) joint order
        default_map = robot_config.get("init_state", {}).get("default_joint_angles")
        if isinstance(default_map, dict):
            default = np.array([default_map[name] for name in names], dtype=np.float64)
        else:
            default = DEFAULT_DOF_ANGLES[by_name]
        if "dof_effort_limit_list" in robot_config:
            effort = np.asarray(robot_config["dof_effort_limit_list"], dtype=np.float64)
        else:
            effort = TRAINING_EFFORT_LIMITS[by_name]
        control = robot_config.get("control", {})
        if self.config.action_scale != "auto":
            scale: float | np.ndarray = float(self.config.action_scale)
        elif control.get("action_scales_by_effort_limit_over_p_gain"):
            scale = float(control.get("action_scale", 0.25)) * effort / kp
        elif "action_scale" in control:
            scale = float(control["action_scale"])
        else:
            scale = 1.0  # fastsac: trained on raw actions (the package's per-joint scale makes it fall)
        super().__init__(
            policy,
            WBT_LAYOUT,
            joint_names=names,
            default_joint_pos=default,
            action_scale=scale,
            kp=kp,
            kd=np.asarray(metadata["kd"], dtype=np.float64),
            effort_limits=effort if self.config.effort_limits == "policy" else None,
            action_clip=ACTION_CLIP,
        )
        self._wbc = None
        if self.config.balance == "wbc":
            from omg_core.sim.wbc import WBCTracker

            self._wbc = WBCTracker()

    # ------------------------------------------------------------------ reference tables
    def on_reset(self, model: mujoco.MjModel, reference: Reference, dt: float) -> None:
        torso = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, TORSO_BODY)
        if torso < 0:
            raise ConfigError(f"the holosoma tracker needs a body named {TORSO_BODY!r} in the robot model")
        self._torso = torso
        steps = int(np.ceil(reference.duration / dt + 1e-9)) + 2
        times = np.arange(steps) * dt
        qpos = sample_qpos_at(reference.qpos, reference.fps, times)
        self._ref_qpos = qpos
        # The NPZ target source differentiates the reference at the policy rate (central, one-sided at the ends).
        joints = qpos[:, 7:]
        self._ref_qd = np.gradient(joints, dt, axis=0) if steps > 1 else np.zeros_like(joints)
        scratch = mujoco.MjData(model)
        torso_quat = np.empty((steps, 4))
        robot = self._robot
        for k in range(steps):
            robot.write_qpos36(scratch, qpos[k])
            mujoco.mj_kinematics(model, scratch)
            torso_quat[k] = scratch.xquat[torso]
        self._ref_torso = torso_quat
        self._robot_yaw0: float | None = None
        self._motion_yaw0 = _yaw(torso_quat[0])
        if self._wbc is not None:
            self._wbc_reset = True

    def _index(self, time: float) -> int:
        return int(min(max(round(time / self._dt), 0), self._ref_qpos.shape[0] - 1))

    def _heading_correction(self, state: PolicyState, k: int) -> float:
        gain = self.config.heading_correction_gain
        if gain <= 0:
            return 0.0
        error = self._ref_qpos[k, :2] - state.root_pos[:2]
        heading = _yaw(state.root_quat)
        sideways = -math.sin(heading) * error[0] + math.cos(heading) * error[1]  # + = the reference is to the left
        limit = math.radians(self.config.heading_correction_max_deg)
        return float(np.clip(gain * sideways, -limit, limit))

    # ------------------------------------------------------------------ observation
    def observation_terms(self, state: PolicyState) -> dict[str, np.ndarray]:
        k = self._index(state.time)
        robot_torso = state.data.xquat[self._torso].copy()
        if self._robot_yaw0 is None:
            self._robot_yaw0 = _yaw(robot_torso)  # captured when the policy starts, as holosoma does
        robot_ori = _quat_mul(_yaw_quat(-self._robot_yaw0), robot_torso)
        motion_ori = _quat_mul(_yaw_quat(-self._motion_yaw0 + self._heading_correction(state, k)), self._ref_torso[k])
        relative = _matrix(_quat_mul(_quat_conj(robot_ori), motion_ori))
        return {
            "actions": state.last_action,
            "base_ang_vel": state.root_ang_vel,
            "dof_pos": self.to_policy_order(state.q) - self.default_policy,
            "dof_vel": self.to_policy_order(state.qd),
            "motion_command": np.concatenate(
                [self.to_policy_order(self._ref_qpos[k, 7:]), self.to_policy_order(self._ref_qd[k])]
            ),
            "motion_ref_ori_b": relative[:, :2].reshape(6),
        }

    def extra_inputs(self, state: PolicyState) -> dict[str, np.ndarray]:
        # time_step only indexes the clip embedded in the graph (its replay outputs); the action ignores it.
        if "time_step" not in self.policy.inputs:
            return {}
        return {"time_step": np.array([[state.step]], dtype=np.float32)}

    def act(self, model: mujoco.MjModel, data: mujoco.MjData, reference: Reference, time: float) -> Action:
        action = super().act(model, data, reference, time)
        if self._wbc is None:
            return action
        if self._wbc_reset:
            self._wbc.reset(model, data, reference)
            self._wbc_reset = False
        self._wbc.joint_targets = action.values  # the policy's joint targets become the QP's posture task
        return self._wbc.act(model, data, reference, time)


def create_holosoma_tracker(**options: Any) -> HolosomaWBTTracker:
    """Factory registered as ``holosoma`` (options: :class:`HolosomaConfig`)."""
    return HolosomaWBTTracker(**options)


@hookimpl
def omg_register_trackers(register):  # type: ignore[no-untyped-def]
    register("holosoma", create_holosoma_tracker)
    from omg_trackers.holosoma_loco import create_holosoma_loco_tracker  # the walking policies, same package

    register("holosoma_loco", create_holosoma_loco_tracker)
