"""Trackers: what turns a kinematic reference into actuator commands, and the registry that names them.

A tracker returns an :class:`~omg_core.sim.action.Action` per control step
(the contract, :class:`~omg_core.sim.action.Tracker`, is in
:mod:`omg_core.sim.action`; both are re-exported here).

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
from typing import TYPE_CHECKING, Any

from omg_core.errors import ConfigError, PluginError
from omg_core.sim.action import DEFAULT_ACTION_CLIP, Action, Tracker  # re-exported: the contract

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

DEFAULT_TRACKER = "wbc"  # what omg track / data filter / eval and closed-loop streaming use unless told otherwise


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
