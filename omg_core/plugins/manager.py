"""The plugin manager and the modality / tracker registry.

One ``pluggy.PluginManager("omg")`` holds every plugin. :func:`load_plugins`
imports the setuptools entry points of group ``"omg"`` once, one at a time: a
plugin that fails to import, whose hook raises, that registers an invalid spec,
a modality name another package already provides, or a misspelt hook, is
recorded as *broken* (name, package, error), logged and skipped, and the others
still load. Built-in modalities (``omg_modalities``) are entry points of the
``omg`` distribution and take exactly this path.

Environment variables (read when loading):

``OMG_PLUGINS``
    comma-separated allow-list of entry-point names; set but empty loads none.
``OMG_DISABLE_PLUGINS``
    comma-separated deny-list of entry-point names.
``OMG_STRICT_PLUGINS=1``
    a broken plugin raises :class:`~omg_core.errors.PluginError` instead.
"""

from __future__ import annotations

import difflib
import importlib.metadata
import inspect
import json
import logging
import os
import threading
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

import pluggy
from pydantic import PlainSerializer, PlainValidator, SerializationInfo, ValidationError

from omg_core.errors import ConfigError, PluginError
from omg_core.plugins import hookspecs
from omg_core.plugins.signals import SignalSpec
from omg_core.plugins.spec import ModalityConfig, ModalitySpec, validate_modality_spec

__all__ = [
    "ALLOW_ENV",
    "DENY_ENV",
    "ENTRY_POINT_GROUP",
    "STRICT_ENV",
    "AnyModalityConfig",
    "PluginInfo",
    "PluginStatus",
    "UnknownModalityError",
    "UnknownTrackerError",
    "get_modality",
    "get_tracker",
    "list_eval_tasks",
    "list_modalities",
    "list_trackers",
    "list_signals",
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
]

logger = logging.getLogger("omg.plugins")

ENTRY_POINT_GROUP = "omg"
STRICT_ENV = "OMG_STRICT_PLUGINS"
ALLOW_ENV = "OMG_PLUGINS"
DENY_ENV = "OMG_DISABLE_PLUGINS"
# Entry points of our own distribution (the built-in modalities) load first, so
# they keep their names if a third-party package registers the same one.
_BUILTIN_DISTRIBUTION = "omg"
_TRUE_VALUES = frozenset({"1", "true", "yes", "on"})
_FALSE_VALUES = frozenset({"", "0", "false", "no", "off"})

PluginStatus = Literal["ok", "broken", "disabled"]

pm = pluggy.PluginManager("omg")
pm.add_hookspecs(hookspecs)
_HOOK_NAMES: tuple[str, ...] = tuple(
    sorted(name for name in vars(hookspecs) if pm.parse_hookspec_opts(hookspecs, name) is not None)
)


class UnknownModalityError(PluginError, LookupError):
    """No installed plugin provides the requested modality."""


class UnknownTrackerError(PluginError, LookupError):
    """No installed plugin provides the requested tracker."""


@dataclass(frozen=True)
class PluginInfo:
    """One plugin as ``omg plugins list`` shows it.

    name: the entry-point name (or the in-process registration name).
    package, version: the distribution that provides it; None when it was
        registered in-process with :func:`register_plugin`.
    status: "ok", "broken" (failed to load; see error) or "disabled" (by
        OMG_PLUGINS / OMG_DISABLE_PLUGINS).
    modalities, trackers, eval_tasks: the names it registered (empty unless ok).
    entry_point: the entry point's target, e.g. "omg_modalities.audio:plugin".
    """

    name: str
    package: str | None
    version: str | None
    status: PluginStatus
    error: str | None = None
    modalities: tuple[str, ...] = ()
    trackers: tuple[str, ...] = ()
    eval_tasks: tuple[str, ...] = ()
    entry_point: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "package": self.package,
            "version": self.version,
            "status": self.status,
            "error": self.error,
            "modalities": list(self.modalities),
            "trackers": list(self.trackers),
            "eval_tasks": list(self.eval_tasks),
            "entry_point": self.entry_point,
        }


@dataclass(frozen=True)
class _Provider:
    plugin: str
    package: str | None

    def describe(self) -> str:
        if self.package is None:
            return f'in-process plugin "{self.plugin}"'
        return f'package "{self.package}" (plugin "{self.plugin}")'


@dataclass
class _State:
    loaded: bool = False
    plugins: dict[str, PluginInfo] = field(default_factory=dict)
    plugin_objects: dict[str, object] = field(default_factory=dict)
    modalities: dict[str, tuple[ModalitySpec, _Provider]] = field(default_factory=dict)
    trackers: dict[str, tuple[Callable[..., Any], _Provider]] = field(default_factory=dict)
    eval_tasks: dict[str, tuple[Any, _Provider]] = field(default_factory=dict)


_state = _State()
# Re-entrant: a plugin's import may itself call get_modality() (e.g. to reuse another modality's spec).
_lock = threading.RLock()


class _RegistrationError(PluginError):
    """Raised by a register callback; passes through the hook unchanged (no 'hook raised' wrapping)."""


# ---------------------------------------------------------------- environment


def _strict() -> bool:
    value = os.environ.get(STRICT_ENV, "").strip().lower()
    if value in _TRUE_VALUES:
        return True
    if value in _FALSE_VALUES:
        return False
    raise ConfigError(f"{STRICT_ENV}={os.environ[STRICT_ENV]!r}: expected 1/0 (or true/false, yes/no, on/off)")


def _name_list(variable: str) -> frozenset[str] | None:
    value = os.environ.get(variable)
    if value is None:
        return None
    return frozenset(part.strip() for part in value.split(",") if part.strip())


# ---------------------------------------------------------------- discovery


def _distribution_of(entry_point: importlib.metadata.EntryPoint) -> tuple[str | None, str | None]:
    dist = getattr(entry_point, "dist", None)
    if dist is None:
        return None, None
    return dist.metadata["Name"], dist.version


def _discover_entry_points() -> list[importlib.metadata.EntryPoint]:
    """Entry points of group "omg", deduplicated and in a fixed order (built-ins first, then by package)."""
    seen: set[tuple[str | None, str]] = set()
    unique: list[importlib.metadata.EntryPoint] = []
    for entry_point in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        package, _ = _distribution_of(entry_point)
        key = (None if package is None else package.lower(), entry_point.name)
        if key in seen:  # the same distribution found twice on sys.path (e.g. editable + installed)
            continue
        seen.add(key)
        unique.append(entry_point)

    def order(entry_point: importlib.metadata.EntryPoint) -> tuple[bool, str, str]:
        package = (_distribution_of(entry_point)[0] or "").lower()
        return package != _BUILTIN_DISTRIBUTION, package, entry_point.name

    return sorted(unique, key=order)


# ---------------------------------------------------------------- registration of one plugin


def _hook_suggestion(name: str) -> str:
    matches = difflib.get_close_matches(name, _HOOK_NAMES, n=1, cutoff=0.6)
    return f' (did you mean "{matches[0]}"?)' if matches else ""


def _hook_functions(plugin: object) -> list[str]:
    """Names of the plugin's routines that look like omg hooks (``omg_`` prefix)."""
    return [
        attribute
        for attribute in dir(plugin)
        if attribute.startswith("omg_") and inspect.isroutine(getattr(plugin, attribute, None))
    ]


def _check_hook_markers(plugin: object) -> None:
    """Catch a hook function that lacks the @hookimpl marker (pluggy would silently ignore it)."""
    for attribute in _hook_functions(plugin):
        if attribute in _HOOK_NAMES and pm.parse_hookimpl_opts(plugin, attribute) is None:
            raise PluginError(
                f'function "{attribute}" is not marked with @hookimpl (from omg_core.plugins import hookimpl)'
            )


def _check_pending(plugin: object) -> None:
    """pm.check_pending(), with a message naming the misspelt hook and the likely intended one."""
    try:
        pm.check_pending()
    except pluggy.PluginValidationError as exc:
        unknown = [
            caller.name
            for caller in pm.get_hookcallers(plugin) or []
            if not caller.has_spec()
            and any(impl.plugin is plugin and not impl.optionalhook for impl in caller.get_hookimpls())
        ]
        if not unknown:
            raise PluginError(str(exc)) from exc
        hook = unknown[0]
        raise PluginError(
            f'unknown hook "{hook}"{_hook_suggestion(hook)}; omg hooks are: {", ".join(_HOOK_NAMES)}'
        ) from exc


def _collect(plugin: object) -> tuple[list[ModalitySpec], list[tuple[str, Callable[..., Any]]], list[Any]]:
    """Call this plugin's own hook implementations with staging register callbacks."""
    modalities: list[ModalitySpec] = []
    trackers: list[tuple[str, Callable[..., Any]]] = []
    eval_tasks: list[Any] = []

    def register_eval_task(task: Any) -> None:
        from omg_core.plugins.eval_task import validate_eval_task

        try:
            eval_tasks.append(validate_eval_task(task))
        except PluginError as exc:
            raise _RegistrationError(f"invalid eval task: {exc}") from exc

    def register_modality(spec: ModalitySpec) -> None:
        try:
            modalities.append(validate_modality_spec(spec))
        except PluginError as exc:
            raise _RegistrationError(f"invalid modality spec: {exc}") from exc

    def register_tracker(name: str, factory: Callable[..., Any]) -> None:
        if not isinstance(name, str) or not name.isidentifier() or name != name.lower():
            raise _RegistrationError(f"invalid tracker name {name!r}: expected a lowercase identifier")
        if not callable(factory):
            raise _RegistrationError(f"tracker {name!r}: factory must be callable, got {type(factory).__name__}")
        trackers.append((name, factory))

    callbacks: dict[str, Callable[..., None]] = {
        "omg_register_modalities": register_modality,
        "omg_register_trackers": register_tracker,
        "omg_register_eval_tasks": register_eval_task,
    }
    hook_callers = pm.get_hookcallers(plugin) or []
    if not hook_callers:
        unmarked = [name for name in _hook_functions(plugin) if _hook_suggestion(name)]
        hint = f'; "{unmarked[0]}"{_hook_suggestion(unmarked[0])} is not marked with @hookimpl' if unmarked else ""
        raise PluginError(f"defines no omg hook implementations (hooks: {', '.join(_HOOK_NAMES)}){hint}")
    for caller in hook_callers:
        if not caller.has_spec():
            continue  # an optionalhook=True implementation of a hook this omg version does not have
        register = callbacks[caller.name]
        for impl in caller.get_hookimpls():
            if impl.plugin is not plugin:
                continue
            if impl.hookwrapper or impl.wrapper:
                raise PluginError(f"{caller.name}: wrapper implementations are not supported; use a plain @hookimpl")
            try:
                # argnames are verified against the hookspec by pm.register, so only "register" can occur.
                impl.function(**{argument: register for argument in impl.argnames})
            except _RegistrationError:
                raise
            except (Exception, SystemExit) as exc:
                raise PluginError(f"hook {caller.name} raised {type(exc).__name__}: {exc}") from exc
    return modalities, trackers, eval_tasks


def _check_unique(
    provider: _Provider,
    modalities: list[ModalitySpec],
    trackers: list[tuple[str, Callable[..., Any]]],
    eval_tasks: list[Any] = (),  # type: ignore[assignment]
) -> None:
    staged_tasks: set[str] = set()
    for task in eval_tasks:
        if task.name in _state.eval_tasks or task.name in staged_tasks:
            other = _state.eval_tasks[task.name][1].describe() if task.name in _state.eval_tasks else provider.describe()
            raise PluginError(
                f'duplicate eval task "{task.name}": {provider.describe()} registers it, but {other} already provides it'
            )
        staged_tasks.add(task.name)
    staged: set[str] = set()
    for spec in modalities:
        if spec.name in _state.modalities:
            _, other = _state.modalities[spec.name]
            raise PluginError(
                f'duplicate modality "{spec.name}": {provider.describe()} registers it, '
                f"but {other.describe()} already provides it"
            )
        if spec.name in staged:
            raise PluginError(f'duplicate modality "{spec.name}": registered twice by {provider.describe()}')
        staged.add(spec.name)
    _check_signals_unique(provider, modalities)
    staged.clear()
    for name, _ in trackers:
        if name in _state.trackers:
            _, other = _state.trackers[name]
            raise PluginError(
                f'duplicate tracker "{name}": {provider.describe()} registers it, but {other.describe()} already provides it'
            )
        if name in staged:
            raise PluginError(f'duplicate tracker "{name}": registered twice by {provider.describe()}')
        staged.add(name)


def _check_signals_unique(provider: _Provider, modalities: list[ModalitySpec]) -> None:
    """A signal name is a dataset shard kind and a batch key: one owner, and no other modality's name."""
    owners = {signal.name: name for name, (spec, _) in _state.modalities.items() for signal in spec.signals}
    names = set(_state.modalities) | {spec.name for spec in modalities}
    for spec in modalities:
        for signal in spec.signals:
            if signal.name in owners:
                raise PluginError(
                    f'duplicate signal "{signal.name}": modality "{spec.name}" of {provider.describe()} declares it, '
                    f'but modality "{owners[signal.name]}" already stores it'
                )
            if signal.name in names and signal.name != spec.name:
                raise PluginError(
                    f'signal "{signal.name}" of modality "{spec.name}" ({provider.describe()}) takes the name of '
                    "another modality (a signal may share only its own modality's name)"
                )
            owners[signal.name] = spec.name


def _add_plugin(
    plugin: object,
    name: str,
    package: str | None,
    version: str | None,
    entry_point: str | None,
) -> PluginInfo:
    """Register one plugin all-or-nothing; returns its PluginInfo (status ok or broken). Caller holds _lock."""
    provider = _Provider(plugin=name, package=package)
    registered = False
    try:
        if name in _state.plugins and _state.plugins[name].status != "disabled":
            owner = _state.plugins[name].package
            raise PluginError(
                f'plugin name "{name}" is already taken'
                + (f' by package "{owner}"' if owner else " by an in-process plugin")
            )
        if pm.is_registered(plugin):
            raise PluginError(f'this object is already registered as plugin "{pm.get_name(plugin)}"')
        _check_hook_markers(plugin)
        try:
            pm.register(plugin, name=name)
        except (pluggy.PluginValidationError, ValueError) as exc:
            # pluggy leaves a plugin that fails hook verification half-registered.
            if pm.has_plugin(name):
                pm.unregister(name=name)
            lines = "; ".join(line.strip() for line in str(exc).splitlines() if line.strip())
            signatures = ", ".join(f"{hook}(register)" for hook in _HOOK_NAMES)
            raise PluginError(f"{lines} (omg hooks: {signatures})") from exc
        registered = True
        _check_pending(plugin)
        modalities, trackers, eval_tasks = _collect(plugin)
        _check_unique(provider, modalities, trackers, eval_tasks)
    # Plugin code may raise anything; it must not take the caller down.
    except (Exception, SystemExit) as exc:  # noqa: BLE001
        if registered and pm.is_registered(plugin):
            pm.unregister(plugin)
        error = str(exc) if isinstance(exc, PluginError) else f"{type(exc).__name__}: {exc}"
        return PluginInfo(name, package, version, "broken", error=error, entry_point=entry_point)

    for spec in modalities:
        _state.modalities[spec.name] = (spec, provider)
    for tracker_name, factory in trackers:
        _state.trackers[tracker_name] = (factory, provider)
    for task in eval_tasks:
        _state.eval_tasks[task.name] = (task, provider)
    _state.plugin_objects[name] = plugin
    return PluginInfo(
        name,
        package,
        version,
        "ok",
        modalities=tuple(spec.name for spec in modalities),
        trackers=tuple(tracker_name for tracker_name, _ in trackers),
        eval_tasks=tuple(task.name for task in eval_tasks),
        entry_point=entry_point,
    )


def _remove_plugin(name: str) -> None:
    plugin = _state.plugin_objects.pop(name, None)
    if plugin is not None and pm.is_registered(plugin):
        pm.unregister(plugin)
    _state.modalities = {key: value for key, value in _state.modalities.items() if value[1].plugin != name}
    _state.trackers = {key: value for key, value in _state.trackers.items() if value[1].plugin != name}
    _state.eval_tasks = {key: value for key, value in _state.eval_tasks.items() if value[1].plugin != name}
    _state.plugins.pop(name, None)


def _reset_locked() -> None:
    for name in list(_state.plugins):
        _remove_plugin(name)
    _state.plugins.clear()
    _state.plugin_objects.clear()
    _state.modalities.clear()
    _state.trackers.clear()
    _state.eval_tasks.clear()
    _state.loaded = False


# ---------------------------------------------------------------- public API


def load_plugins() -> None:
    """Load every installed ``omg`` entry point once (later calls return at once).

    Raises PluginError only with ``OMG_STRICT_PLUGINS=1`` (the first broken
    plugin is fatal); otherwise broken plugins are logged and reported by
    :func:`plugin_report`.
    """
    if _state.loaded:
        return
    with _lock:
        if _state.loaded:
            return
        strict = _strict()
        allow = _name_list(ALLOW_ENV)
        deny = _name_list(DENY_ENV) or frozenset()
        entry_points = _discover_entry_points()
        if allow:
            missing = sorted(allow - {entry_point.name for entry_point in entry_points})
            if missing:
                logger.warning("%s names plugins that are not installed: %s", ALLOW_ENV, ", ".join(missing))
        for entry_point in entry_points:
            package, version = _distribution_of(entry_point)
            target = entry_point.value
            if allow is not None and entry_point.name not in allow:
                reason = f"not listed in {ALLOW_ENV}"
            elif entry_point.name in deny:
                reason = f"listed in {DENY_ENV}"
            else:
                reason = None
            if reason is not None:
                if entry_point.name not in _state.plugins:
                    _state.plugins[entry_point.name] = PluginInfo(
                        entry_point.name, package, version, "disabled", error=reason, entry_point=target
                    )
                continue

            source = f' from package "{package}"' if package else ""
            cause: BaseException | None = None
            try:
                plugin = entry_point.load()
            except (Exception, SystemExit) as exc:
                cause = exc
                logger.debug("traceback of plugin %r", entry_point.name, exc_info=True)
                info = PluginInfo(
                    entry_point.name,
                    package,
                    version,
                    "broken",
                    error=f"import failed: {type(exc).__name__}: {exc}",
                    entry_point=target,
                )
                fatal = f'Error importing plugin "{entry_point.name}"{source}: {type(exc).__name__}: {exc}'
            else:
                info = _add_plugin(plugin, entry_point.name, package, version, target)
                fatal = f'Error loading plugin "{entry_point.name}"{source}: {info.error}'

            if info.status == "broken":
                if strict:
                    _reset_locked()
                    raise PluginError(fatal) from cause
                logger.warning(
                    'skipping broken plugin "%s"%s: %s (set %s=1 to make this an error)',
                    entry_point.name,
                    source,
                    info.error,
                    STRICT_ENV,
                )
                if entry_point.name in _state.plugins:
                    # Two packages claim the same entry-point name: keep the first one's record.
                    _state.plugins[f"{entry_point.name} ({package})"] = info
                    continue
            _state.plugins[entry_point.name] = info
        _state.loaded = True


def register_plugin(plugin: object, name: str | None = None) -> PluginInfo:
    """Register a plugin object (a module, class or instance with @hookimpl functions) in-process.

    For tests and notebooks. Loads the installed plugins first so duplicates
    are detected against them, and raises PluginError if ``plugin`` is broken
    (nothing is registered then). Undo with :func:`unregister_plugin`.
    """
    load_plugins()
    with _lock:
        plugin_name = name if name is not None else pm.get_canonical_name(plugin)
        info = _add_plugin(plugin, plugin_name, None, None, None)
        if info.status == "broken":
            raise PluginError(f'Error loading plugin "{plugin_name}": {info.error}')
        _state.plugins[plugin_name] = info
        return info


def unregister_plugin(name: str) -> None:
    """Remove a plugin and everything it registered (unknown names raise PluginError)."""
    with _lock:
        if name not in _state.plugins:
            raise PluginError(f'no plugin named "{name}"; registered: {", ".join(_state.plugins) or "none"}')
        _remove_plugin(name)


def reset_plugins() -> None:
    """Forget every plugin; the next registry call loads the entry points again (for tests)."""
    with _lock:
        _reset_locked()


def plugin_report() -> list[PluginInfo]:
    """Every known plugin (ok, broken and disabled) in load order."""
    load_plugins()
    with _lock:
        return list(_state.plugins.values())


def list_modalities() -> dict[str, ModalitySpec]:
    """All registered modalities by name (sorted)."""
    load_plugins()
    with _lock:
        return {name: _state.modalities[name][0] for name in sorted(_state.modalities)}


def list_signals() -> dict[str, tuple[str, SignalSpec]]:
    """Every recorded signal the registered modalities store: ``{signal name: (modality name, SignalSpec)}``."""
    load_plugins()
    with _lock:
        return {
            signal.name: (name, signal)
            for name in sorted(_state.modalities)
            for signal in _state.modalities[name][0].signals
        }


def _broken_hint() -> str:
    broken = [info.name for info in _state.plugins.values() if info.status == "broken"]
    if not broken:
        return ""
    return f"; broken plugins (see `omg plugins list`): {', '.join(broken)}"


def get_modality(name: str) -> ModalitySpec:
    """The registered ModalitySpec called ``name``; unknown names raise UnknownModalityError listing the available ones."""
    load_plugins()
    with _lock:
        if name in _state.modalities:
            return _state.modalities[name][0]
        available = ", ".join(sorted(_state.modalities)) or "none"
        close = difflib.get_close_matches(name, list(_state.modalities), n=1)
        suggestion = f' (did you mean "{close[0]}"?)' if close else ""
        raise UnknownModalityError(f'unknown modality "{name}"{suggestion}; available: {available}{_broken_hint()}')


def list_eval_tasks() -> dict[str, Any]:
    """All eval tasks registered through ``omg_register_eval_tasks``, by name (sorted): ``omg eval --task NAME``."""
    load_plugins()
    with _lock:
        return {name: _state.eval_tasks[name][0] for name in sorted(_state.eval_tasks)}


def list_trackers() -> dict[str, Callable[..., Any]]:
    """All tracker factories registered through ``omg_register_trackers``, by name (sorted)."""
    load_plugins()
    with _lock:
        return {name: _state.trackers[name][0] for name in sorted(_state.trackers)}


def get_tracker(name: str) -> Callable[..., Any]:
    """The tracker factory registered as ``name``; unknown names raise UnknownTrackerError."""
    load_plugins()
    with _lock:
        if name in _state.trackers:
            return _state.trackers[name][0]
        available = ", ".join(sorted(_state.trackers)) or "none"
        raise UnknownTrackerError(f'unknown tracker "{name}"; plugin trackers available: {available}{_broken_hint()}')


def modality_provider(name: str) -> PluginInfo:
    """The PluginInfo of the plugin that provides modality ``name``."""
    get_modality(name)
    with _lock:
        return _state.plugins[_state.modalities[name][1].plugin]


def resolve_modality(modality: ModalitySpec | ModalityConfig | Mapping[str, Any] | str) -> tuple[ModalitySpec, ModalityConfig]:
    """``(spec, config)`` of a modality given by name, config dict / instance or spec, through the registry.

    This is where names become specs: the denoiser takes the result
    (``OMGDenoiser(backbone, resolve_modalities([...]))``) and never asks the registry itself.
    A name gets the spec's default config; a spec passed in is used as given.
    """
    if isinstance(modality, ModalitySpec):
        return modality, modality.default_config()
    if isinstance(modality, str):
        spec = get_modality(modality)
        return spec, spec.default_config()
    config = parse_modality_config(modality)
    return get_modality(config.kind), config


def resolve_modalities(
    modalities: Iterable[ModalitySpec | ModalityConfig | Mapping[str, Any] | str],
) -> list[tuple[ModalitySpec, ModalityConfig]]:
    """:func:`resolve_modality` of each, in order."""
    return [resolve_modality(modality) for modality in modalities]


def parse_modality_config(data: ModalityConfig | Mapping[str, Any] | str | bytes) -> ModalityConfig:
    """Validate a modality config (dict or JSON) with the config class its ``kind`` names in the registry."""
    if isinstance(data, ModalityConfig):
        return data
    if isinstance(data, (str, bytes)):
        try:
            data = json.loads(data)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"modality config is not valid JSON: {exc}") from exc
    if not isinstance(data, Mapping):
        raise ConfigError(f"modality config must be a mapping with a 'kind' field, got {type(data).__name__}")
    kind = data.get("kind")
    if not isinstance(kind, str):
        available = ", ".join(list_modalities()) or "none"
        raise ConfigError(f"modality config {dict(data)!r} has no string 'kind' field (registered kinds: {available})")
    spec = get_modality(kind)
    try:
        return spec.config_class.model_validate(dict(data))
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(part) for part in error['loc']) or '(root)'}: {error['msg']} (got {error.get('input')!r})"
            for error in exc.errors()
        )
        raise ConfigError(f'invalid config for modality "{kind}" ({spec.config_class.__name__}): {problems}') from exc


def _validate_any_modality_config(value: Any) -> ModalityConfig:
    try:
        return parse_modality_config(value)
    except PluginError as exc:  # pydantic reports only ValueError / AssertionError as validation errors
        raise ValueError(str(exc)) from exc


def _serialize_modality_config(config: ModalityConfig, info: SerializationInfo) -> dict[str, Any]:
    return config.model_dump(mode=info.mode)


AnyModalityConfig = Annotated[
    ModalityConfig,
    PlainValidator(_validate_any_modality_config, json_schema_input_type=dict[str, Any]),
    PlainSerializer(_serialize_modality_config, return_type=dict[str, Any]),
]
"""Field type for "a config of whichever registered modality its kind names" in other pydantic models.

``class RunConfig(BaseModel): modalities: list[AnyModalityConfig]`` validates
each entry through the registry and dumps each with all of its subclass's
fields (a plain ``ModalityConfig`` annotation would keep only the base ones).
"""
