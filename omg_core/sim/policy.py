"""Learned trackers: ONNX policies that turn an observation of the robot and the reference into joint targets.

This is the contract for tracking policies trained elsewhere (HoloMotion,
BeyondMimic, holosoma's whole-body tracking; see ``docs/physics.md``):

1. **Rate.** The policy runs once per control step of the executor (50 Hz,
   the rate these policies are trained at); the executor's PD law is then
   evaluated at every physics substep with the *policy's* gains.
2. **Observation.** Named terms (arrays), each multiplied by its scale,
   concatenated in a fixed order — holosoma and IsaacLab-style managers
   sort term names alphabetically — with an optional per-term history
   (oldest first, zero-filled at the start). :class:`ObservationLayout`
   does this; a subclass of :class:`PolicyTracker` only computes the terms.
3. **Action.** ``q_des = default + scale · clip(a, ±action_clip)`` in the
   policy's joint order (mapped to qpos36 order by joint name), tracked by
   the executor's PD with the policy's ``kp``/``kd`` (from the ONNX
   metadata when it carries them) and the torque limits it was trained
   with (:meth:`omg_core.sim.trackers.Action.impedance`).

ONNX files are run with ``onnxruntime`` (one intra-op thread: one executor,
one core); ``pip install "omg[onnx]"``.
"""

from __future__ import annotations

import json
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from omg_core.errors import ConfigError
from omg_core.motion.g1 import JOINT_NAMES
from omg_core.sim.action import Action

if TYPE_CHECKING:
    from omg_core.sim.reference import Reference

__all__ = ["OnnxPolicy", "ObservationLayout", "PolicyState", "PolicyTracker", "joint_permutation"]

NUM_JOINTS = 29


def _decode(value: str) -> Any:
    try:
        return json.loads(value)
    except (json.JSONDecodeError, TypeError):
        return value


class OnnxPolicy:
    """An ONNX policy: the onnxruntime session, its input / output names and its metadata (JSON-decoded)."""

    def __init__(self, path: str | Path, threads: int = 1) -> None:
        try:
            import onnx
            import onnxruntime
        except ImportError as exc:
            raise ConfigError(f"ONNX policies need onnx and onnxruntime: pip install 'omg[onnx]' ({exc})") from exc
        self.path = Path(path)
        if not self.path.is_file():
            raise ConfigError(f"policy file not found: {self.path}")
        try:
            proto = onnx.load(str(self.path), load_external_data=False)
        except Exception as exc:  # onnx raises DecodeError and friends
            raise ConfigError(f"{self.path}: not a readable ONNX model ({exc})") from exc
        self.metadata: dict[str, Any] = {prop.key: _decode(prop.value) for prop in proto.metadata_props}
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        self.session = onnxruntime.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])
        self.inputs = {node.name: tuple(node.shape) for node in self.session.get_inputs()}
        self.outputs = [node.name for node in self.session.get_outputs()]

    def input_dim(self, name: str) -> int:
        shape = self.inputs.get(name)
        if shape is None:
            raise ConfigError(f"{self.path}: no input {name!r} (inputs: {sorted(self.inputs)})")
        last = shape[-1]
        if not isinstance(last, int):
            raise ConfigError(f"{self.path}: input {name!r} has a dynamic last dimension {last!r}")
        return last

    def run(self, feeds: dict[str, np.ndarray], outputs: list[str] | None = None) -> dict[str, np.ndarray]:
        names = outputs or self.outputs
        values = self.session.run(names, feeds)
        return dict(zip(names, values, strict=True))


@dataclass(frozen=True)
class ObservationLayout:
    """Named observation terms -> one flat vector: scale, history, concatenation order.

    terms: ``{name: dimension}``; scales: ``{name: factor}`` (default 1);
    order: ``"sorted"`` (alphabetical, as holosoma's and IsaacLab's managers
    concatenate) or an explicit list of names; history: frames per term.
    """

    terms: dict[str, int]
    scales: dict[str, float] | None = None
    order: str | tuple[str, ...] = "sorted"
    history: int = 1

    @property
    def names(self) -> list[str]:
        if self.order == "sorted":
            return sorted(self.terms)
        names = list(self.order)
        if sorted(names) != sorted(self.terms):
            raise ConfigError(f"observation order {names} does not list the terms {sorted(self.terms)}")
        return names

    @property
    def size(self) -> int:
        return sum(self.terms.values()) * self.history

    def new_history(self) -> dict[str, deque[np.ndarray]]:
        return {name: deque(maxlen=self.history) for name in self.terms}

    def assemble(self, values: dict[str, np.ndarray], history: dict[str, deque[np.ndarray]]) -> np.ndarray:
        """(1, size) float32: each term scaled, pushed to its history, histories concatenated in order."""
        parts = []
        scales = self.scales or {}
        for name in self.names:
            if name not in values:
                raise ConfigError(f"observation term {name!r} was not computed")
            term = np.asarray(values[name], dtype=np.float64).reshape(-1) * scales.get(name, 1.0)
            if term.shape[0] != self.terms[name]:
                raise ConfigError(f"observation term {name!r}: {term.shape[0]} values, expected {self.terms[name]}")
            buffer = history[name]
            buffer.append(term)
            frames = [np.zeros_like(term)] * (self.history - len(buffer)) + list(buffer)
            parts.extend(frames)
        return np.concatenate(parts).astype(np.float32)[None]


def joint_permutation(policy_joint_names: list[str] | tuple[str, ...]) -> np.ndarray:
    """(29,) index ``p`` with ``qpos36_joints[p] == policy order`` (so ``q_policy = q[p]``)."""
    names = list(policy_joint_names)
    if sorted(names) != sorted(JOINT_NAMES):
        missing = sorted(set(JOINT_NAMES) - set(names))
        extra = sorted(set(names) - set(JOINT_NAMES))
        raise ConfigError(f"policy joints do not match the G1's 29: missing {missing}, unknown {extra}")
    return np.array([JOINT_NAMES.index(name) for name in names], dtype=np.int64)


@dataclass
class PolicyState:
    """What an observation builder sees at one control step (all in qpos36 joint order, world frame).

    q, qd: (29,) joint angles / velocities; root_pos (3,), root_quat (4,) wxyz;
    root_lin_vel (3,) world; root_ang_vel (3,) pelvis frame (MuJoCo's free joint);
    data: a private ``MjData`` with the robot's kinematics computed (for body poses);
    last_action: (29,) the policy's previous raw action (policy order).
    """

    time: float
    dt: float
    q: np.ndarray
    qd: np.ndarray
    root_pos: np.ndarray
    root_quat: np.ndarray
    root_lin_vel: np.ndarray
    root_ang_vel: np.ndarray
    data: mujoco.MjData
    last_action: np.ndarray
    reference: Reference
    step: int


class PolicyTracker:
    """Base class of ONNX tracking policies (see the module docstring for the contract).

    Subclasses set ``name`` and implement :meth:`observation_terms` (and
    :meth:`extra_inputs` when the graph has inputs besides the observation).
    ``joint_names``, ``default_joint_pos``, ``action_scale``, ``kp``, ``kd`` and
    ``effort_limits`` are in the policy's joint order.
    """

    name = "policy"

    def __init__(
        self,
        policy: OnnxPolicy,
        layout: ObservationLayout,
        *,
        joint_names: list[str] | tuple[str, ...],
        default_joint_pos: np.ndarray,
        action_scale: float | np.ndarray,
        kp: np.ndarray,
        kd: np.ndarray,
        effort_limits: np.ndarray | None = None,
        action_clip: float = 100.0,
        observation_input: str = "obs",
        action_output: str = "actions",
    ) -> None:
        self.policy = policy
        self.layout = layout
        self.perm = joint_permutation(joint_names)  # policy order -> qpos36 index
        self.default_policy = np.asarray(default_joint_pos, dtype=np.float64).reshape(NUM_JOINTS)  # policy order
        self.action_scale = np.broadcast_to(np.asarray(action_scale, dtype=np.float64), (NUM_JOINTS,)).copy()
        self.action_clip = float(action_clip)
        self.observation_input = observation_input
        self.action_output = action_output
        dim = policy.input_dim(observation_input)
        if dim != layout.size:
            raise ConfigError(
                f"{policy.path}: observation input {observation_input!r} has {dim} values, the layout builds "
                f"{layout.size} ({', '.join(f'{n}:{layout.terms[n]}' for n in layout.names)})"
            )
        if action_output not in policy.outputs:
            raise ConfigError(f"{policy.path}: no output {action_output!r} (outputs: {policy.outputs})")
        # Gains and limits are given in policy order; the executor wants qpos36 order.
        self.kp = self._to_qpos_order(kp, "kp")
        self.kd = self._to_qpos_order(kd, "kd")
        self.effort_limits = None if effort_limits is None else self._to_qpos_order(effort_limits, "effort_limits")
        self.default = self._to_qpos_order(self.default_policy, "default_joint_pos")
        self._data: mujoco.MjData | None = None
        self._model: mujoco.MjModel | None = None

    def _to_qpos_order(self, values: np.ndarray, what: str) -> np.ndarray:
        array = np.asarray(values, dtype=np.float64).reshape(-1)
        if array.shape != (NUM_JOINTS,):
            raise ConfigError(f"{self.policy.path}: {what} has {array.shape[0]} values, expected {NUM_JOINTS}")
        out = np.empty(NUM_JOINTS)
        out[self.perm] = array
        return out

    # ------------------------------------------------------------------ hooks for subclasses
    def observation_terms(self, state: PolicyState) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def extra_inputs(self, state: PolicyState) -> dict[str, np.ndarray]:
        return {}

    def on_reset(self, model: mujoco.MjModel, reference: Reference, dt: float) -> None:
        """Precompute per-reference tables (called from :meth:`reset`)."""

    # ------------------------------------------------------------------ Tracker protocol
    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, reference: Reference) -> None:
        from omg_core.sim.wbc.robot import RobotIndex

        if self._model is not model:
            self._model = model
            self._data = mujoco.MjData(model)
            self._robot = RobotIndex.from_model(model)
        self._dt = reference.grid_dt or 0.02
        self._history = self.layout.new_history()
        self._last_action = np.zeros(NUM_JOINTS)
        self._step = 0
        self.on_reset(model, reference, self._dt)

    def state(self, data: mujoco.MjData, reference: Reference, time: float) -> PolicyState:
        assert self._data is not None and self._model is not None
        own, robot = self._data, self._robot
        own.qpos[:] = data.qpos
        own.qvel[:] = data.qvel
        mujoco.mj_kinematics(self._model, own)
        root_q = own.qpos[robot.root_qpos : robot.root_qpos + 7]
        root_v = own.qvel[robot.root_dof : robot.root_dof + 6]
        return PolicyState(
            time=time,
            dt=self._dt,
            q=own.qpos[robot.joint_qpos].copy(),
            qd=own.qvel[robot.joint_dof].copy(),
            root_pos=root_q[:3].copy(),
            root_quat=root_q[3:7].copy(),
            root_lin_vel=root_v[:3].copy(),
            root_ang_vel=root_v[3:6].copy(),
            data=own,
            last_action=self._last_action,
            reference=reference,
            step=self._step,
        )

    def act(self, model: mujoco.MjModel, data: mujoco.MjData, reference: Reference, time: float) -> Action:
        state = self.state(data, reference, time)
        observation = self.layout.assemble(self.observation_terms(state), self._history)
        feeds = {self.observation_input: observation, **self.extra_inputs(state)}
        raw = self.policy.run(feeds, [self.action_output])[self.action_output]
        action = np.clip(np.asarray(raw, dtype=np.float64).reshape(-1), -self.action_clip, self.action_clip)
        if action.shape != (NUM_JOINTS,):
            raise ConfigError(f"{self.policy.path}: action has {action.shape[0]} values, expected {NUM_JOINTS}")
        self._last_action = action
        self._step += 1
        targets = self.default.copy()
        targets[self.perm] += self.action_scale * action  # policy order -> qpos36 order
        return Action.impedance(targets, kp=self.kp, kd=self.kd, effort_limits=self.effort_limits)

    def to_policy_order(self, values: np.ndarray) -> np.ndarray:
        """(29,) qpos36-order values in the policy's joint order."""
        return np.asarray(values)[self.perm]
