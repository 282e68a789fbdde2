"""Trackers: what turns a kinematic reference into actuator commands.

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

The built-in ``"pd"`` tracker emits the reference joint angles as targets
(no policy, no feedback on the root): exactly the paper's joint-space PD
tracking controller. The built-in ``"wbc"`` tracker is a whole-body
inverse-dynamics QP controller (:mod:`omg_core.sim.wbc`). Other trackers come from plugins implementing the
``omg_register_trackers(register)`` hook (see :mod:`omg_core.plugins`) or,
in-process, from :func:`register_tracker`.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, Protocol, runtime_checkable

import numpy as np

from omg_core.errors import ConfigError, PluginError

if TYPE_CHECKING:
    import mujoco

    from omg_core.sim.reference import Reference

__all__ = [
    "Action",
    "Tracker",
    "TrackerFactory",
    "PDTracker",
    "DEFAULT_ACTION_CLIP",
    "register_tracker",
    "unregister_tracker",
    "available_trackers",
    "create_tracker",
]

NUM_JOINTS = 29
DEFAULT_TRACKER = "wbc"  # what omg track / data filter / eval and closed-loop streaming use unless told otherwise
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


@dataclass
class PDTracker:
    """The paper's joint-space PD tracking controller: targets = reference joints.

    lookahead_s: use the reference at ``time + lookahead_s`` as target
        (0 = the paper's plain PD; a positive value offsets the PD lag).
    """

    lookahead_s: float = 0.0
    name: str = field(default="pd", init=False)

    def __post_init__(self) -> None:
        if self.lookahead_s < 0:
            raise ConfigError(f"PDTracker.lookahead_s must be >= 0, got {self.lookahead_s}")

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, reference: Reference) -> None:
        return None

    def act(self, model: mujoco.MjModel, data: mujoco.MjData, reference: Reference, time: float) -> Action:
        qpos = reference.qpos_at(time + self.lookahead_s)
        return Action.targets(qpos[7:])


TrackerFactory = Callable[..., Tracker]


def _wbc_factory(**options: Any) -> Tracker:
    """The built-in ``wbc`` whole-body QP controller (:mod:`omg_core.sim.wbc`; imported on first use)."""
    from omg_core.sim.wbc import WBCTracker

    return WBCTracker(**options)


_BUILTIN: dict[str, TrackerFactory] = {"pd": PDTracker, "wbc": _wbc_factory}
_registry: dict[str, TrackerFactory] = dict(_BUILTIN)
_registry_lock = threading.Lock()


def register_tracker(name: str, factory: TrackerFactory, *, replace: bool = False) -> None:
    """Make a tracker available by name in this process (``execute(..., tracker=name)``).

    Installed packages register trackers through the plugin hook
    ``omg_register_trackers(register)`` instead; this function is for
    in-process use (notebooks, tests, scripts).

    factory: called with the tracker options (keyword arguments); returns an
        object satisfying :class:`Tracker`.
    replace: allow overriding an existing name (the built-in ``"pd"`` included).
    """
    if not isinstance(name, str) or not name.isidentifier() or name != name.lower():
        raise PluginError(f"invalid tracker name {name!r}: expected a lowercase identifier")
    if not callable(factory):
        raise PluginError(f"tracker {name!r}: factory must be callable, got {type(factory).__name__}")
    with _registry_lock:
        if name in _registry and not replace:
            raise PluginError(f"tracker {name!r} is already registered (pass replace=True to override)")
        _registry[name] = factory


def unregister_tracker(name: str) -> None:
    """Remove an in-process tracker; a replaced built-in gets its default factory back."""
    with _registry_lock:
        if name not in _registry:
            raise PluginError(f"tracker {name!r} is not registered in-process")
        if name in _BUILTIN:
            _registry[name] = _BUILTIN[name]
        else:
            del _registry[name]


def _plugin_trackers() -> dict[str, TrackerFactory]:
    """Factories registered by installed plugins through ``omg_register_trackers``."""
    from omg_core.plugins import list_trackers

    return list_trackers()


def available_trackers() -> list[str]:
    """Names of all trackers: built-in, registered in-process, and from plugins (sorted)."""
    with _registry_lock:
        names = set(_registry)
    return sorted(names | set(_plugin_trackers()))


def create_tracker(name: str, **options: Any) -> Tracker:
    """Instantiate the tracker registered as ``name`` with ``options``."""
    with _registry_lock:
        factory = _registry.get(name)
    if factory is None:
        # In-process registrations shadow plugin trackers of the same name.
        factory = _plugin_trackers().get(name)
    if factory is None:
        raise ConfigError(f"unknown tracker {name!r}; available: {', '.join(available_trackers())}")
    try:
        tracker = factory(**options)
    except TypeError as exc:
        raise ConfigError(f"tracker {name!r}: invalid options {sorted(options)}: {exc}") from exc
    for attribute in ("reset", "act"):
        if not callable(getattr(tracker, attribute, None)):
            raise PluginError(f"tracker {name!r}: factory returned {type(tracker).__name__} without {attribute}()")
    return tracker
