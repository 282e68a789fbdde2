"""OMG's plugin system: hooks, the ModalitySpec contract and the registry the CLI and pipeline use.

Write a plugin (see ``docs/plugins.md``)::

    from omg_core.plugins import hookimpl

    @hookimpl
    def omg_register_modalities(register):
        register(MyModalitySpec())

and expose its module as an entry point of group ``"omg"`` in your
``pyproject.toml``. Look modalities up with :func:`get_modality` /
:func:`list_modalities`.
"""

from __future__ import annotations

from omg_core.plugins.hookspecs import hookimpl, hookspec
from omg_core.plugins.manager import (
    ALLOW_ENV,
    DENY_ENV,
    ENTRY_POINT_GROUP,
    STRICT_ENV,
    AnyModalityConfig,
    PluginInfo,
    PluginStatus,
    UnknownModalityError,
    UnknownTrackerError,
    get_modality,
    get_tracker,
    list_eval_tasks,
    list_modalities,
    list_signals,
    list_trackers,
    load_plugins,
    modality_provider,
    parse_modality_config,
    plugin_report,
    pm,
    register_plugin,
    reset_plugins,
    resolve_modalities,
    resolve_modality,
    unregister_plugin,
)
from omg_core.plugins.signals import SignalSpec
from omg_core.plugins.spec import (
    INTERFACES,
    RESERVED_MODALITY_NAMES,
    ConditionError,
    Interface,
    ModalityConfig,
    ModalityModule,
    ModalitySpec,
    OfficialKeys,
    validate_modality_name,
    validate_modality_spec,
)

__all__ = [
    "ALLOW_ENV",
    "DENY_ENV",
    "ENTRY_POINT_GROUP",
    "INTERFACES",
    "RESERVED_MODALITY_NAMES",
    "STRICT_ENV",
    "AnyModalityConfig",
    "ConditionError",
    "Interface",
    "ModalityConfig",
    "ModalityModule",
    "ModalitySpec",
    "OfficialKeys",
    "PluginInfo",
    "PluginStatus",
    "SignalSpec",
    "UnknownModalityError",
    "UnknownTrackerError",
    "get_modality",
    "get_tracker",
    "hookimpl",
    "hookspec",
    "list_eval_tasks",
    "list_modalities",
    "list_signals",
    "list_trackers",
    "load_plugins",
    "modality_provider",
    "parse_modality_config",
    "plugin_report",
    "pm",
    "register_plugin",
    "reset_plugins",
    "resolve_modalities",
    "resolve_modality",
    "unregister_plugin",
    "validate_modality_name",
    "validate_modality_spec",
]
