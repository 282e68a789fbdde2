"""The tracker contract: :class:`Action` (one control step's command) and the :class:`Tracker` protocol.

A tracker is called once per control step (50 Hz by default) with the
simulator state and the reference, and returns an :class:`Action`:

- ``Action.targets(q_des)``: desired joint positions (29,). The executor
  applies the paper's joint-space PD law at *every* physics substep,
  ``τ = Kp (q_des − q) − Kd q̇`` clipped to the effort limits, with the
  robot model's gains;
- ``Action.torques(tau)``: joint torques (29,), clipped to the effort limits
  and held for the control step;
- ``Action.impedance(q_des, qd_des, tau_ff, kp, kd)``: the motor command of the
  G1's low-level interface, ``τ = τ_ff + kp (q_des − q) + kd (q̇_des − q̇)``
  evaluated at every physics substep and clipped to the effort limits
  (``kp``/``kd`` default to the robot model's gains). Model-based trackers
  use it to add joint feedback between their control updates.

Learned trackers (e.g. an ONNX policy with its own observation builder)
usually emit *normalized* actions; :meth:`Action.from_normalized` applies the
paper's ``action_clip`` (10.0) and maps them to targets with the policy's
default pose and action scale.

Tracker implementations (the built-in ``pd`` and ``wbc``, plugins) import this
module; the registry that names them is :mod:`omg_core.sim.trackers`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    import mujoco

    from omg_core.sim.reference import Reference

__all__ = ["DEFAULT_ACTION_CLIP", "NUM_JOINTS", "Action", "Tracker"]

NUM_JOINTS = 29
DEFAULT_ACTION_CLIP = 10.0  # paper, app/data_details: actions are clipped to ±10 before conversion


@dataclass(frozen=True)
class Action:
    """One control step's command for the 29 actuated joints (qpos joint order)."""

    kind: Literal["targets", "torques", "impedance"]
    values: np.ndarray  # (29,) float64: rad for targets and impedance (q_des), N·m for torques
    # impedance only, each (29,) float64 (None: the robot model's gains for kp / kd, zeros otherwise)
    velocities: np.ndarray | None = None  # q̇_des (rad/s)
    feedforward: np.ndarray | None = None  # τ_ff (N·m)
    kp: np.ndarray | None = None  # N·m/rad
    kd: np.ndarray | None = None  # N·m·s/rad
    effort_limits: np.ndarray | None = None  # N·m, |τ| bound of this command (None: the robot model's)

    def __post_init__(self) -> None:
        values = np.asarray(self.values, dtype=np.float64)
        if values.shape != (NUM_JOINTS,):
            raise ValueError(f"Action.values must have shape ({NUM_JOINTS},), got {values.shape}")
        if self.kind not in ("targets", "torques", "impedance"):
            raise ValueError(f"Action.kind must be 'targets', 'torques' or 'impedance', got {self.kind!r}")
        object.__setattr__(self, "values", values)
        extras = ("velocities", "feedforward", "kp", "kd", "effort_limits")
        for name in extras:
            value = getattr(self, name)
            if value is None:
                continue
            if self.kind != "impedance":
                raise ValueError(f"Action.{name} only applies to kind 'impedance', not {self.kind!r}")
            array = np.asarray(value, dtype=np.float64)
            if array.shape != (NUM_JOINTS,):
                raise ValueError(f"Action.{name} must have shape ({NUM_JOINTS},), got {array.shape}")
            if name in ("kp", "kd") and (array < 0).any():
                raise ValueError(f"Action.{name} must be >= 0")
            if name == "effort_limits" and not (array > 0).all():
                raise ValueError("Action.effort_limits must be > 0")
            object.__setattr__(self, name, array)

    @property
    def finite(self) -> bool:
        """All command values are finite (a NaN/inf command ends the rollout)."""
        optional = (self.velocities, self.feedforward, self.kp, self.kd, self.effort_limits)
        arrays = [self.values] + [a for a in optional if a is not None]
        return all(bool(np.isfinite(a).all()) for a in arrays)

    @classmethod
    def targets(cls, q_des: np.ndarray) -> Action:
        """Desired joint positions (rad), tracked by the executor's PD law."""
        return cls("targets", q_des)

    @classmethod
    def torques(cls, tau: np.ndarray) -> Action:
        """Joint torques (N·m), clipped to the effort limits by the executor."""
        return cls("torques", tau)

    @classmethod
    def impedance(
        cls,
        q_des: np.ndarray,
        qd_des: np.ndarray | None = None,
        tau_ff: np.ndarray | None = None,
        kp: np.ndarray | None = None,
        kd: np.ndarray | None = None,
        effort_limits: np.ndarray | None = None,
    ) -> Action:
        """Motor command ``τ = τ_ff + kp (q_des − q) + kd (q̇_des − q̇)``, evaluated every physics substep.

        q_des / qd_des / tau_ff: (29,) rad, rad/s (default 0), N·m (default 0);
        kp / kd: (29,) gains (default: the robot model's); effort_limits: (29,)
        torque bound of this command (default: the robot model's; a learned
        policy may state the limits it was trained with). The joint range does
        not clip ``q_des`` here: with feed-forward torque and velocity the
        target is a point on a trajectory, not a posture.
        """
        return cls(
            "impedance", q_des, velocities=qd_des, feedforward=tau_ff, kp=kp, kd=kd, effort_limits=effort_limits
        )

    @classmethod
    def from_normalized(
        cls,
        action: np.ndarray,
        default_joint_pos: np.ndarray,
        action_scale: float | np.ndarray,
        action_clip: float = DEFAULT_ACTION_CLIP,
    ) -> Action:
        """A policy's normalized action -> PD targets: ``q0 + scale · clip(a, ±action_clip)``.

        This is how we read the paper's ``action_clip = 10.0``: a bound on the
        network's raw (normalized) output, applied before the conversion to
        desired joint positions, not a bound in radians.
        """
        if action_clip <= 0:
            raise ValueError(f"action_clip must be > 0, got {action_clip}")
        clipped = np.clip(np.asarray(action, dtype=np.float64), -action_clip, action_clip)
        return cls("targets", np.asarray(default_joint_pos, dtype=np.float64) + np.asarray(action_scale) * clipped)


@runtime_checkable
class Tracker(Protocol):
    """What the executor needs from a tracker.

    ``reset`` is called once after the simulator has been initialized from the
    reference's first frame; ``act`` once per control step, at simulation time
    ``time`` (s), before the physics substeps of that step. Trackers must not
    step the simulation or write to ``data`` except ``data.userdata``.
    """

    name: str

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, reference: Reference) -> None: ...

    def act(self, model: mujoco.MjModel, data: mujoco.MjData, reference: Reference, time: float) -> Action: ...
