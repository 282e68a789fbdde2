"""The plugin system: hooks, entry-point loading, broken-plugin handling, the registry, the ModalitySpec contract.

Fixture plugins are real packages in tests/fixtures/plugins/ (each with its own
pyproject.toml); ``installed`` makes them discoverable through
importlib.metadata exactly as pip would (a dist-info on sys.path), and
tests/test_cli_plugins.py installs them with pip for real.
"""

from __future__ import annotations

import importlib.util
import logging
import re
import subprocess
import sys
import threading
from pathlib import Path
from typing import Literal

import pytest
import torch
from pydantic import BaseModel, ConfigDict, ValidationError
from torch import nn

from omg_core.conditioning import Condition, ContextTokens
from omg_core.errors import ConfigError, PluginError
from omg_core.model.adapters import ContextProjector, FiLMAdapter
from omg_core.plugins import (
    ALLOW_ENV,
    DENY_ENV,
    STRICT_ENV,
    AnyModalityConfig,
    ModalityConfig,
    ModalityModule,
    ModalitySpec,
    UnknownModalityError,
    UnknownTrackerError,
    get_modality,
    get_tracker,
    hookimpl,
    list_modalities,
    list_trackers,
    load_plugins,
    manager,
    modality_provider,
    parse_modality_config,
    plugin_report,
    pm,
    register_plugin,
    reset_plugins,
    unregister_plugin,
    validate_modality_spec,
)
from omg_core.testing import check_modality, registered_modality, registered_plugin

REPO_ROOT = Path(__file__).resolve().parents[1]
FIXTURE_DIR = REPO_ROOT / "tests" / "fixtures" / "plugins"
DOCS = REPO_ROOT / "docs" / "plugins.md"


def _load_fixture_site():
    spec = importlib.util.spec_from_file_location("omg_fixture_site", FIXTURE_DIR / "fixture_site.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


fixture_site = _load_fixture_site()
BROKEN_ENTRY_POINTS = fixture_site.entry_points_of("omg-plugin-broken")


@pytest.fixture(autouse=True)
def isolated_registry(monkeypatch):
    """Each test starts from an empty registry with no installed plugin enabled, and leaves none behind."""
    monkeypatch.delenv(DENY_ENV, raising=False)
    monkeypatch.delenv(STRICT_ENV, raising=False)
    monkeypatch.setenv(ALLOW_ENV, "")  # the built-in modalities have their own tests
    reset_plugins()
    yield
    reset_plugins()


@pytest.fixture
def installed(tmp_path, monkeypatch):
    """Both fixture distributions discoverable as installed; returns enable(*entry_point_names)."""
    site = tmp_path / "site"
    for package in fixture_site.PACKAGES:
        monkeypatch.syspath_prepend(str(fixture_site.write_dist_info(site, package)))
    monkeypatch.syspath_prepend(str(site))

    def enable(*names: str) -> None:
        monkeypatch.setenv(ALLOW_ENV, ",".join(names))
        reset_plugins()

    return enable


@pytest.fixture
def constant_plugin(monkeypatch):
    """The fixture module omg_plugin_constant (its ConstantSpec / TagSpec), imported from source."""
    monkeypatch.syspath_prepend(str(FIXTURE_DIR / "omg-constant"))
    import omg_plugin_constant

    return omg_plugin_constant


def _report() -> dict[str, object]:
    return {info.name: info for info in plugin_report()}


# ---------------------------------------------------------------- hooks (one test per hookspec, see the meta-test)


def test_hook_omg_register_modalities(constant_plugin):
    class Plugin:
        @hookimpl
        def omg_register_modalities(self, register):
            register(constant_plugin.ConstantSpec())
            register(constant_plugin.TagSpec())

    info = register_plugin(Plugin(), name="two-modalities")
    assert info.status == "ok" and info.modalities == ("constant", "tag") and info.package is None
    assert list(list_modalities()) == ["constant", "tag"]
    assert get_modality("constant").interface == "frame"
    assert get_modality("tag").interface == "context"
    assert modality_provider("tag").name == "two-modalities"


def test_hook_omg_register_trackers():
    def hold_reference(**options):
        return ("hold", options)

    class Plugin:
        @hookimpl
        def omg_register_trackers(self, register):
            register("hold_reference", hold_reference)

    with registered_plugin(Plugin(), name="trackers") as info:
        assert info.trackers == ("hold_reference",) and info.modalities == ()
        assert get_tracker("hold_reference") is hold_reference
        assert list(list_trackers()) == ["hold_reference"]
        with pytest.raises(PluginError, match='duplicate tracker "hold_reference".*in-process plugin "trackers"'):
            register_plugin(Plugin(), name="trackers-again")
    with pytest.raises(UnknownTrackerError, match='unknown tracker "hold_reference"; plugin trackers available: none'):
        get_tracker("hold_reference")


def test_hook_omg_register_eval_tasks():
    from omg_core.eval.tasks import EvalTask, get_eval_task
    from omg_core.plugins import list_eval_tasks

    class HoldTask(EvalTask):
        name = "hold"
        modality = "hold"

    class Plugin:
        @hookimpl
        def omg_register_eval_tasks(self, register):
            register(HoldTask())

    with registered_plugin(Plugin(), name="tasks") as info:
        assert info.eval_tasks == ("hold",) and info.modalities == ()
        assert isinstance(get_eval_task("hold"), HoldTask) and "hold" in list_eval_tasks()
        with pytest.raises(PluginError, match='duplicate eval task "hold".*in-process plugin "tasks"'):
            register_plugin(Plugin(), name="tasks-again")
    with pytest.raises(ConfigError, match="unknown eval task 'hold'"):
        get_eval_task("hold")


@pytest.mark.parametrize(
    ("task", "message"),
    [
        ("not a task", "expects an EvalTask instance"),
        ("class", "register an instance"),
        ("rollout", "is the core's own"),
        ("Bad", "expected a lowercase identifier"),
    ],
)
def test_invalid_eval_task_registration(task, message):
    from omg_core.eval.tasks import EvalTask

    class Named(EvalTask):
        name = "rollout" if task == "rollout" else ("Bad" if task == "Bad" else "named")
        modality = "named"

    value = {"not a task": "not a task", "class": Named}.get(task, Named())

    class Plugin:
        @hookimpl
        def omg_register_eval_tasks(self, register):
            register(value)

    with pytest.raises(PluginError, match=message):
        register_plugin(Plugin(), name="bad-task")


def test_signal_names_are_unique_and_not_reserved():
    from omg_core.plugins import SignalSpec
    from omg_core.plugins.signals import validate_signal_spec

    for name, message in (("qpos", "reserved"), ("imu_mask", "reserved"), ("Imu", "invalid signal name")):
        with pytest.raises(PluginError, match=message):
            validate_signal_spec(SignalSpec(name, 3), "test")
    with pytest.raises(PluginError, match="frame_shape"):
        validate_signal_spec(SignalSpec("joints", 66, frame_shape=(22, 2)), "test")
    assert validate_signal_spec(SignalSpec("joints", 66, frame_shape=(22, 3)), "test").shape == (22, 3)


def test_every_signal_spec_and_eval_task_member_is_documented():
    import dataclasses

    from omg_core.eval.tasks import EvalTask
    from omg_core.plugins import SignalSpec

    documented = {heading.split("(")[0] for heading in _doc_headings()}
    fields = {f"SignalSpec.{field.name}" for field in dataclasses.fields(SignalSpec)}
    members = {f"EvalTask.{name}" for name in vars(EvalTask) if not name.startswith("_")}
    members |= {f"EvalTask.{name}" for name in EvalTask.__annotations__}
    missing = sorted((fields | members) - documented)
    assert not missing, f"SignalSpec / EvalTask members without a heading in {DOCS}: {missing}"


@pytest.mark.parametrize(
    ("name", "factory", "message"),
    [
        ("Hold", lambda: None, "invalid tracker name 'Hold'"),
        ("hold", "not callable", "factory must be callable"),
    ],
)
def test_invalid_tracker_registration(name, factory, message):
    class Plugin:
        @hookimpl
        def omg_register_trackers(self, register):
            register(name, factory)

    with pytest.raises(PluginError, match=re.escape(message)):
        register_plugin(Plugin(), name="bad-tracker")
    assert list_trackers() == {}


def test_hookspecs_and_markers():
    assert manager._HOOK_NAMES == ("omg_register_eval_tasks", "omg_register_modalities", "omg_register_trackers")
    assert all(pm.hook.__dict__[name].has_spec() for name in manager._HOOK_NAMES)
    assert hookimpl.project_name == "omg"


# ---------------------------------------------------------------- in-process registration


def _active_report():
    """The plugin report without the installed plugins that OMG_PLUGINS="" disabled (the built-ins)."""
    return [info for info in plugin_report() if info.status != "disabled"]


def test_registered_modality_context_manager(constant_plugin):
    spec = constant_plugin.ConstantSpec()
    with registered_modality(spec) as yielded:
        assert yielded is spec and get_modality("constant") is spec
        assert [info.name for info in _active_report()] == ["in-process-constant"]
    assert "constant" not in list_modalities()
    assert _active_report() == []


def test_unregister_plugin_removes_everything(constant_plugin):
    register_plugin(constant_plugin, name="constant-module")
    unregister_plugin("constant-module")
    assert list_modalities() == {} and not pm.has_plugin("constant-module")
    with pytest.raises(PluginError, match='no plugin named "constant-module"'):
        unregister_plugin("constant-module")
    # The same module object can be registered again once removed.
    assert register_plugin(constant_plugin, name="constant-module").status == "ok"


def test_unknown_modality_lists_available(constant_plugin):
    with (
        registered_modality(constant_plugin.ConstantSpec()),
        pytest.raises(
            UnknownModalityError, match=r'unknown modality "constnt" \(did you mean "constant"\?\); available: constant'
        ),
    ):
        get_modality("constnt")
    with pytest.raises(UnknownModalityError, match="available: none"):
        get_modality("constant")


def test_in_process_duplicate_is_rejected_and_names_both(constant_plugin):
    with registered_modality(constant_plugin.ConstantSpec(), plugin_name="first"):
        with pytest.raises(
            PluginError,
            match='duplicate modality "constant": in-process plugin "second" registers it, but in-process plugin "first"',
        ):
            register_plugin(_plugin_registering(constant_plugin.ConstantSpec()), name="second")
        assert [info.name for info in _active_report()] == ["first"]


def test_plugin_registering_twice_in_one_hook(constant_plugin):
    spec = constant_plugin.ConstantSpec()
    with pytest.raises(PluginError, match='registered twice by in-process plugin "twice"'):
        register_plugin(_plugin_registering(spec, spec), name="twice")


def test_broken_in_process_plugin_registers_nothing(constant_plugin):
    class HalfBroken:
        @hookimpl
        def omg_register_modalities(self, register):
            register(constant_plugin.ConstantSpec())
            raise RuntimeError("second spec failed")

    with pytest.raises(
        PluginError,
        match='Error loading plugin "half": hook omg_register_modalities raised RuntimeError: second spec failed',
    ):
        register_plugin(HalfBroken(), name="half")
    assert list_modalities() == {} and not pm.has_plugin("half") and _active_report() == []


def test_plugin_calling_sys_exit_is_contained():
    class Exits:
        @hookimpl
        def omg_register_modalities(self, register):
            raise SystemExit(3)

    with pytest.raises(PluginError, match="hook omg_register_modalities raised SystemExit: 3"):
        register_plugin(Exits(), name="exits")
    assert not pm.has_plugin("exits")


def test_register_class_instead_of_instance(constant_plugin):
    with pytest.raises(PluginError, match=r"register an instance: register\(ConstantSpec\(\)\)"):
        register_plugin(_plugin_registering(constant_plugin.ConstantSpec), name="class")


def test_misspelt_hookimpl_is_caught_by_check_pending():
    class Misspelt:
        @hookimpl
        def omg_register_modalites(self, register):
            raise AssertionError("never called")

    with pytest.raises(
        PluginError, match='unknown hook "omg_register_modalites" \\(did you mean "omg_register_modalities"\\?\\)'
    ):
        register_plugin(Misspelt(), name="misspelt")
    pm.check_pending()  # the broken plugin was removed again, so the manager is clean


def test_optional_unknown_hook_is_allowed(constant_plugin):
    class Forward:
        @hookimpl(optionalhook=True)
        def omg_register_future_things(self, register):
            raise AssertionError("never called: this omg has no such hook")

        @hookimpl
        def omg_register_modalities(self, register):
            register(constant_plugin.ConstantSpec())

    assert register_plugin(Forward(), name="forward").modalities == ("constant",)


@pytest.mark.parametrize(
    ("plugin_source", "message"),
    [
        ("unmarked", 'function "omg_register_modalities" is not marked with @hookimpl'),
        ("empty", "defines no omg hook implementations"),
        ("wrapper", "wrapper implementations are not supported"),
    ],
)
def test_plugins_without_usable_hooks(plugin_source, message):
    class Unmarked:
        def omg_register_modalities(self, register):
            raise AssertionError("never called")

    class Empty:
        pass

    class Wrapper:
        @hookimpl(wrapper=True)
        def omg_register_modalities(self, register):
            return (yield)

    plugin = {"unmarked": Unmarked, "empty": Empty, "wrapper": Wrapper}[plugin_source]()
    with pytest.raises(PluginError, match=re.escape(message)):
        register_plugin(plugin, name=plugin_source)


# ---------------------------------------------------------------- entry points


def test_entry_point_plugin_loads_with_its_distribution(installed):
    installed("constant")
    (info,) = [info for info in plugin_report() if info.status == "ok"]
    assert (info.name, info.package, info.version) == ("constant", "omg-constant", "0.1.0")
    assert info.modalities == ("constant", "tag") and info.entry_point == "omg_plugin_constant"
    assert get_modality("constant").default_config().dim == 3


@pytest.mark.parametrize(
    ("entry_point", "fragments"),
    [
        ("broken_import", ["import failed: ModuleNotFoundError", "omg_fixture_dependency_that_is_not_installed"]),
        ("hook_raises", ["hook omg_register_modalities raised FileNotFoundError", "hook_raises.safetensors"]),
        ("invalid_spec", ["invalid modality spec", "kind must be declared as kind: Literal['mismatched']"]),
        (
            "duplicate_constant",
            [
                'duplicate modality "constant"',
                'package "omg-plugin-broken" (plugin "duplicate_constant") registers it',
                'package "omg-constant" (plugin "constant") already provides it',
            ],
        ),
        ("misspelt_hook", ['unknown hook "omg_register_modality"', 'did you mean "omg_register_modalities"']),
        ("unmarked_hook", ['function "omg_register_modalities" is not marked with @hookimpl']),
        ("wrong_argument", ["registry"]),
    ],
)
def test_broken_entry_point_is_reported_and_skipped(installed, caplog, entry_point, fragments):
    installed("constant", entry_point)
    with caplog.at_level(logging.WARNING, logger="omg.plugins"):
        report = _report()
    broken = report[entry_point]
    assert broken.status == "broken" and broken.package == "omg-plugin-broken" and broken.version == "0.2.0"
    for fragment in fragments:
        assert fragment in broken.error
    assert broken.modalities == ()
    # The healthy plugin is untouched and the broken one left nothing behind.
    assert report["constant"].status == "ok"
    assert list(list_modalities()) == ["constant", "tag"]
    assert get_modality("constant").input_dim(get_modality("constant").default_config()) == 3
    assert not pm.has_plugin(entry_point)
    pm.check_pending()
    (record,) = [record for record in caplog.records if entry_point in record.getMessage()]
    assert "skipping broken plugin" in record.getMessage() and STRICT_ENV in record.getMessage()


def test_all_broken_entry_points_at_once(installed):
    installed("constant", *BROKEN_ENTRY_POINTS)
    report = _report()
    assert {name for name, info in report.items() if info.status == "broken"} == set(BROKEN_ENTRY_POINTS)
    assert list(list_modalities()) == ["constant", "tag"]
    with pytest.raises(UnknownModalityError, match="broken plugins \\(see `omg plugins list`\\): "):
        get_modality("mismatched")


def test_entry_points_load_in_a_fixed_order(installed):
    """By package name, whatever the sys.path order, so which of two duplicates is reported never changes."""
    installed("constant", "duplicate_constant")
    order = [ep.name for ep in manager._discover_entry_points() if ep.name in {"constant", "duplicate_constant"}]
    assert order == ["constant", "duplicate_constant"]  # omg-constant sorts before omg-plugin-broken
    report = _report()
    assert report["constant"].status == "ok" and report["duplicate_constant"].status == "broken"


def test_builtin_distribution_loads_first(tmp_path, monkeypatch):
    """The omg distribution's own entry points (the built-in modalities) load before any third-party one."""
    site = tmp_path / "site"
    for dist_name, entry_point in (("aaa-third-party", "aaa = json"), ("omg", "zzz_builtin = json")):
        dist_info = site / f"{dist_name.replace('-', '_')}-1.0.dist-info"
        dist_info.mkdir(parents=True)
        (dist_info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist_name}\nVersion: 1.0\n")
        (dist_info / "entry_points.txt").write_text(f"[omg]\n{entry_point}\n")
    monkeypatch.syspath_prepend(str(site))  # shadows the real omg distribution for this test only
    assert [ep.name for ep in manager._discover_entry_points()] == ["zzz_builtin", "aaa"]


@pytest.mark.parametrize(
    ("entry_point", "message"),
    [
        (
            "broken_import",
            (
                'Error importing plugin "broken_import" from package "omg-plugin-broken": ModuleNotFoundError: '
                "No module named 'omg_fixture_dependency_that_is_not_installed'"
            ),
        ),
        (
            "hook_raises",
            (
                'Error loading plugin "hook_raises" from package "omg-plugin-broken": hook omg_register_modalities '
                "raised FileNotFoundError"
            ),
        ),
        (
            "duplicate_constant",
            'Error loading plugin "duplicate_constant" from package "omg-plugin-broken": duplicate modality "constant"',
        ),
    ],
)
def test_strict_mode_makes_a_broken_plugin_fatal(installed, monkeypatch, entry_point, message):
    installed("constant", entry_point)
    monkeypatch.setenv(STRICT_ENV, "1")
    with pytest.raises(PluginError, match=re.escape(message)):
        load_plugins()
    assert not manager._state.loaded and manager._state.modalities == {}
    with pytest.raises(PluginError):  # still fatal on the next try, not silently half-loaded
        list_modalities()
    monkeypatch.setenv(STRICT_ENV, "0")
    assert list(list_modalities()) == ["constant", "tag"]


def test_strict_mode_rejects_unknown_values(monkeypatch):
    monkeypatch.setenv(STRICT_ENV, "maybe")
    with pytest.raises(ConfigError, match="OMG_STRICT_PLUGINS='maybe'"):
        load_plugins()


def test_allow_list(installed):
    installed("constant", "hook_raises")
    report = _report()
    assert report["constant"].status == "ok" and report["hook_raises"].status == "broken"
    for name in set(BROKEN_ENTRY_POINTS) - {"hook_raises"}:
        assert report[name].status == "disabled" and report[name].error == "not listed in OMG_PLUGINS"


def test_empty_allow_list_loads_nothing(installed):
    installed()  # OMG_PLUGINS=""
    report = _report()
    assert {"constant", *BROKEN_ENTRY_POINTS} <= set(report)
    assert all(info.status == "disabled" for info in report.values())
    assert list_modalities() == {}


def test_allow_list_warns_about_unknown_names(installed, caplog):
    installed("constant", "no_such_plugin")
    with caplog.at_level(logging.WARNING, logger="omg.plugins"):
        load_plugins()
    assert any(
        "OMG_PLUGINS names plugins that are not installed: no_such_plugin" in r.getMessage() for r in caplog.records
    )


def test_deny_list(installed, monkeypatch):
    installed("constant", *BROKEN_ENTRY_POINTS)
    monkeypatch.setenv(DENY_ENV, " broken_import , duplicate_constant")
    report = _report()
    assert (
        report["broken_import"].status == "disabled"
        and report["broken_import"].error == "listed in OMG_DISABLE_PLUGINS"
    )
    assert report["duplicate_constant"].status == "disabled"
    assert report["hook_raises"].status == "broken" and report["constant"].status == "ok"


def test_load_plugins_runs_once_across_threads(installed, monkeypatch):
    installed("constant")
    calls = []
    discover = manager._discover_entry_points

    def counting_discover():
        calls.append(threading.get_ident())
        return discover()

    monkeypatch.setattr(manager, "_discover_entry_points", counting_discover)
    barrier = threading.Barrier(8)

    def worker():
        barrier.wait()
        load_plugins()
        assert "constant" in list_modalities()

    threads = [threading.Thread(target=worker) for _ in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    load_plugins()
    assert len(calls) == 1


def test_in_process_registration_checks_against_entry_points(installed, constant_plugin):
    installed("constant")
    with pytest.raises(PluginError, match='in-process plugin "mine" registers it, but package "omg-constant"'):
        register_plugin(_plugin_registering(constant_plugin.ConstantSpec()), name="mine")
    with pytest.raises(PluginError, match='plugin name "constant" is already taken by package "omg-constant"'):
        register_plugin(_plugin_registering(constant_plugin.TagSpec()), name="constant")


# ---------------------------------------------------------------- spec validation


class _Config(ModalityConfig):
    kind: Literal["probe"] = "probe"


def _spec(**overrides) -> ModalitySpec:
    """A minimal valid frame spec, with class attributes / methods overridden for negative tests."""

    class _Identity(nn.Module):
        def forward(self, condition):
            return condition.value  # [B,H,4]

    class Probe(ModalitySpec):
        name = "probe"
        interface = "frame"
        config_class = _Config

        def input_dim(self, config):
            return 4

        def preprocess(self, raw, config, *, horizon, fps):
            return Condition(
                torch.as_tensor(raw, dtype=torch.float32).expand(1, horizon, 4).clone(),
                torch.ones(1, horizon, dtype=torch.bool),
            )

        def build_encoder(self, config, hidden_dim):
            return _Identity()

        def build_adapter(self, config, hidden_dim, num_layers):
            return FiLMAdapter(4, hidden_dim, num_layers)

        def null_condition(self, config, batch_size, horizon):
            return Condition(torch.zeros(batch_size, horizon, 4), torch.zeros(batch_size, horizon, dtype=torch.bool))

        def example_input(self, config, horizon, fps):
            return [0.1, 0.2, 0.3, 0.4]

    for key, value in overrides.items():
        setattr(Probe, key, value)
    return Probe()


def _plugin_registering(*specs):
    class Plugin:
        @hookimpl
        def omg_register_modalities(self, register):
            for spec in specs:
                register(spec)

    return Plugin()


class _NoForbid(ModalityConfig):
    model_config = ConfigDict(extra="ignore")
    kind: Literal["probe"] = "probe"


class _StrKind(ModalityConfig):
    kind: str = "probe"


class _OtherKind(ModalityConfig):
    kind: Literal["other"] = "other"


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"name": "Probe"}, "invalid modality name 'Probe'"),
        ({"name": "2d"}, "invalid modality name '2d'"),
        ({"name": "class"}, "invalid modality name 'class'"),
        ({"name": "history"}, "modality name 'history' is reserved"),
        ({"name": 3}, "modality name must be a str"),
        ({"interface": "global"}, "interface must be one of ['context', 'frame'], got 'global'"),
        ({"config_class": dict}, "config_class must be a ModalityConfig subclass"),
        ({"config_class": ModalityConfig}, "config_class must be a subclass of ModalityConfig"),
        ({"config_class": _NoForbid}, "_NoForbid.model_config must keep extra='forbid'"),
        ({"config_class": _StrKind}, "_StrKind.kind must be declared as kind: Literal['probe']"),
        ({"config_class": _OtherKind}, "_OtherKind.kind must be declared as kind: Literal['probe']"),
        ({"input_dim": lambda self, config: 0}, "input_dim() must return a positive int, got 0"),
        ({"input_dim": lambda self, config: True}, "input_dim() must return a positive int, got True"),
        ({"default_config": lambda self: _Config.model_construct(kind="x")}, "default_config().kind is 'x'"),
        ({"default_config": lambda self: {"kind": "probe"}}, "default_config() must return a _Config"),
    ],
)
def test_invalid_spec_is_rejected_with_the_member_named(overrides, message):
    with pytest.raises(PluginError, match=re.escape(message)):
        validate_modality_spec(_spec(**overrides))


def test_non_spec_objects_are_rejected():
    with pytest.raises(PluginError, match="expects a ModalitySpec instance, got str"):
        validate_modality_spec("audio")
    with pytest.raises(TypeError, match="abstract"):

        class Incomplete(ModalitySpec):
            name = "incomplete"
            interface = "frame"
            config_class = _Config

        Incomplete()


def test_missing_class_attribute_is_named():
    spec = _spec()
    del type(spec).interface
    with pytest.raises(PluginError, match="missing required attribute 'interface'"):
        validate_modality_spec(spec)


# ---------------------------------------------------------------- configs


def test_config_ranges_survive_subclass_overrides(constant_plugin):
    config_class = constant_plugin.ConstantConfig
    assert config_class().dropout == 0.25  # redefined with a plain default in the subclass
    for field, value in (
        ("dropout", 1.5),
        ("dropout", float("nan")),
        ("guidance_scale", -1.0),
        ("guidance_scale", float("inf")),
    ):
        with pytest.raises(ValidationError, match=field):
            config_class(**{field: value})
    with pytest.raises(ValidationError, match="extra_forbidden"):
        config_class(dims=3)
    config = config_class()
    with pytest.raises(ValidationError):
        config.dropout = 2.0  # validate_assignment


def test_parse_modality_config_resolves_kind_through_the_registry(constant_plugin):
    with registered_plugin(constant_plugin, name="constant-module"):
        config = parse_modality_config({"kind": "constant", "dim": 5})
        assert type(config) is constant_plugin.ConstantConfig and config.dim == 5
        assert parse_modality_config(config.model_dump_json()) == config
        assert parse_modality_config(config) is config
        with pytest.raises(UnknownModalityError, match='unknown modality "audio"'):
            parse_modality_config({"kind": "audio"})
        with pytest.raises(ConfigError, match="has no string 'kind' field \\(registered kinds: constant, tag\\)"):
            parse_modality_config({"dim": 5})
        with pytest.raises(ConfigError, match='invalid config for modality "constant".*dim'):
            parse_modality_config({"kind": "constant", "dim": 0})
        with pytest.raises(ConfigError, match="not valid JSON"):
            parse_modality_config("{kind: constant")


def test_any_modality_config_field_round_trips_subclass_fields(constant_plugin):
    class RunConfig(BaseModel):
        model_config = ConfigDict(extra="forbid")
        modalities: list[AnyModalityConfig]

    with registered_plugin(constant_plugin, name="constant-module"):
        run = RunConfig(modalities=[{"kind": "constant", "dim": 7}, {"kind": "tag", "embed_dim": 4}])
        assert [type(config).__name__ for config in run.modalities] == ["ConstantConfig", "TagConfig"]
        restored = RunConfig.model_validate_json(run.model_dump_json())
        assert restored == run and restored.modalities[0].dim == 7 and restored.modalities[1].embed_dim == 4
        assert run.model_dump()["modalities"][0]["encoder_dim"] == 16
        with pytest.raises(ValidationError, match="unknown modality"):
            RunConfig(modalities=[{"kind": "nope"}])


# ---------------------------------------------------------------- the contract check (omg_core.testing)


def test_contract_passes_for_fixture_modalities(constant_plugin):
    check_modality(constant_plugin.ConstantSpec())
    check_modality(constant_plugin.TagSpec(), hidden_dim=16, num_layers=3, horizon=30, batch_size=3)
    check_modality(_spec())


def test_check_modality_leaves_global_rng_alone(constant_plugin):
    torch.manual_seed(0)
    expected = torch.rand(3)
    torch.manual_seed(0)
    check_modality(constant_plugin.ConstantSpec())
    assert torch.equal(torch.rand(3), expected)


class _NotZeroInit(FiLMAdapter):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        nn.init.normal_(self.fc2.weight)


class _UnsavedState(nn.Module):
    """Depends on a plain tensor attribute, which a state_dict does not carry."""

    def __init__(self):
        super().__init__()
        self.scale = nn.Parameter(torch.ones(4))
        self.offset = torch.randn(4)

    def forward(self, condition):
        return condition.value * self.scale + self.offset  # [B,H,4]


class _UnusedParameter(nn.Module):
    def __init__(self):
        super().__init__()
        self.used = nn.Linear(4, 4)
        self.unused = nn.Linear(4, 4)

    def forward(self, condition):
        return self.used(condition.value)  # [B,H,4]


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"name": "Bad"}, "invalid spec: Probe.name: invalid modality name 'Bad'"),
        (
            {"build_adapter": lambda self, config, hidden_dim, num_layers: _NotZeroInit(4, hidden_dim, num_layers)},
            "a freshly built frame adapter must emit exactly zero params",
        ),
        (
            {
                "null_condition": lambda self, config, b, h: Condition(
                    torch.zeros(b, h, 4), torch.ones(b, h, dtype=torch.bool)
                )
            },
            "null_condition() mask must be all False",
        ),
        (
            {
                "null_condition": lambda self, config, b, h: Condition(
                    torch.zeros(b, h, 4), torch.zeros(b, dtype=torch.bool)
                )
            },
            "cannot collate condition 1 with condition 0",
        ),
        (
            {
                "preprocess": lambda self, raw, config, *, horizon, fps: Condition(
                    torch.zeros(1, horizon, 5), torch.ones(1, horizon, dtype=torch.bool)
                )
            },
            "preprocess(): frame modality value must be [1,60,4] ([B,H,input_dim]), got [1, 60, 5]",
        ),
        (
            {
                "preprocess": lambda self, raw, config, *, horizon, fps: Condition(
                    torch.zeros(1, horizon, 4), torch.zeros(1, horizon, dtype=torch.bool)
                )
            },
            "gave an all-False mask",
        ),
        (
            {
                "preprocess": lambda self, raw, config, *, horizon, fps: Condition(
                    torch.rand(1, horizon, 4), torch.ones(1, horizon, dtype=torch.bool)
                )
            },
            "preprocess() is not deterministic",
        ),
        ({"example_input": lambda self, config, horizon, fps: "not numbers"}, "preprocess(example_input()) raised"),
        (
            {"build_encoder": lambda self, config, hidden_dim: _UnsavedState()},
            "outputs differ after a safetensors save/load",
        ),
        (
            {"build_encoder": lambda self, config, hidden_dim: _UnusedParameter()},
            "receive no gradient (unused?): ['encoder.unused.weight', 'encoder.unused.bias']",
        ),
        (
            {"build_encoder": lambda self, config, hidden_dim: nn.Identity()},
            "frame encoder on the collated example must return a Tensor [2,60,Dm], got Condition",
        ),
        (
            {"build_adapter": lambda self, config, hidden_dim, num_layers: FiLMAdapter(4, hidden_dim, num_layers + 1)},
            "params must be [B,layers,H,k*D] = [2, 2, 60, 64] (film), got [2, 3, 60, 64]",
        ),
    ],
)
def test_check_modality_catches_contract_breaches(overrides, message):
    with pytest.raises(AssertionError, match=re.escape(message)) as excinfo:
        check_modality(_spec(**overrides))
    assert str(excinfo.value).startswith("check_modality(")


class _NonFiniteGate(nn.Module):
    def __init__(self, hidden_dim):
        super().__init__()
        self.projector = ContextProjector(8, hidden_dim)

    def forward(self, features, mask):
        tokens = self.projector(features, mask)
        return ContextTokens(tokens.tokens, tokens.mask, gate=torch.tensor(float("nan")))


def test_check_modality_catches_context_breaches(constant_plugin):
    class NonFiniteGate(constant_plugin.TagSpec):
        def build_adapter(self, config, hidden_dim, num_layers):
            return _NonFiniteGate(hidden_dim)

    with pytest.raises(AssertionError, match="context gate must be finite, got nan"):
        check_modality(NonFiniteGate())

    class TensorEncoder(constant_plugin.TagSpec):
        def build_encoder(self, config, hidden_dim):
            return nn.Embedding(4, 8)

    with pytest.raises(AssertionError, match="encoder on the collated example raised TypeError"):
        check_modality(TensorEncoder())


def test_modality_module_calling_convention(constant_plugin):
    spec = constant_plugin.TagSpec()
    config = spec.default_config()
    module = spec.build_module(config, hidden_dim=16, num_layers=2)
    assert isinstance(module, ModalityModule)
    assert {key.split(".")[0] for key in module.state_dict()} == {"encoder", "adapter"}
    condition = spec.collate(
        [spec.preprocess("jump", config, horizon=30, fps=30.0), spec.null_condition(config, 1, 30)]
    )
    tokens = module(condition)
    assert tokens.tokens.shape == (2, 1, 16) and tokens.mask.tolist() == [[True], [False]]
    assert float(tokens.gate.detach()) == pytest.approx(0.05)
    with pytest.raises(PluginError, match="interface must be one of"):
        ModalityModule("global", nn.Identity(), nn.Identity())


def test_collate_rejects_mismatched_conditions(constant_plugin):
    spec = constant_plugin.ConstantSpec()
    config = spec.default_config()
    short = spec.preprocess([0.0, 0.0, 0.0], config, horizon=30, fps=30.0)
    long = spec.preprocess([0.0, 0.0, 0.0], config, horizon=60, fps=30.0)
    with pytest.raises(ValueError, match=re.escape("value [1, 60, 3] vs [1, 30, 3]")):
        spec.collate([short, long])
    with pytest.raises(ValueError, match="at least one Condition"):
        spec.collate([])


def test_testing_module_imports_without_torch():
    code = "import sys, omg_core.testing; print(sorted(m for m in ('torch', 'omg_core.plugins') if m in sys.modules))"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert result.stdout.strip() == "[]"


# ---------------------------------------------------------------- meta-tests (datasette style)


def _offline_contract_configs(tmp_path_factory, g1_moves_dir) -> dict:
    """Configs for built-ins whose default config names hub weights this offline machine does not have."""
    from text_fixtures import TINY_WIDTH, build_tiny_t5, g1_moves_captions

    from omg_modalities.text import TextConfig

    # g1_moves_dir is the conftest fixture: importing `conftest` by name would pick whichever conftest.py
    # pytest loaded last (plugins_example has its own)
    tiny_t5 = build_tiny_t5(tmp_path_factory.mktemp("contract-t5"), g1_moves_captions(g1_moves_dir))
    return {"text": TextConfig(encoder=str(tiny_t5), embed_dim=TINY_WIDTH)}


def test_every_installed_modality_passes_the_contract(monkeypatch, tmp_path_factory, g1_moves_dir):
    """Whatever the omg entry-point group provides (the built-ins first of all) loads cleanly and passes check_modality."""
    monkeypatch.delenv(ALLOW_ENV)
    reset_plugins()
    broken = [
        f"{info.name}: {info.error}" for info in plugin_report() if info.status == "broken" and info.package == "omg"
    ]
    assert not broken, f"built-in plugins failed to load: {broken}"
    specs = list_modalities()
    if not specs:
        pytest.skip('no modality plugins installed (the "omg" entry-point group is empty)')
    offline = _offline_contract_configs(tmp_path_factory, g1_moves_dir)
    failures = []
    for spec in specs.values():
        try:
            check_modality(spec, config=offline.get(spec.name))
        except AssertionError as exc:
            failures.append(str(exc))
    assert not failures, "\n".join(failures)


def _doc_headings() -> list[str]:
    return re.findall(r"^#{2,4} `([^`]+)`", DOCS.read_text(encoding="utf-8"), flags=re.MULTILINE)


def test_every_hook_has_a_test():
    missing = [hook for hook in manager._HOOK_NAMES if not callable(globals().get(f"test_hook_{hook}"))]
    assert not missing, f"hooks without a test_hook_<name> test in {__file__}: {missing}"


def test_every_hook_is_documented():
    documented = {re.match(r"\w+", heading).group(0) for heading in _doc_headings()}
    missing = [hook for hook in manager._HOOK_NAMES if hook not in documented]
    assert not missing, f"hooks without a `### \\`name(args)\\`` heading in {DOCS}: {missing}"


def test_every_modality_spec_member_is_documented():
    members = {name for name in vars(ModalitySpec) if not name.startswith("_")} | set(ModalitySpec.__annotations__)
    documented = {heading.split("(")[0] for heading in _doc_headings()}
    missing = sorted(f"ModalitySpec.{name}" for name in members if f"ModalitySpec.{name}" not in documented)
    assert not missing, f"ModalitySpec members without a heading in {DOCS}: {missing}"
    assert set(ModalitySpec.__abstractmethods__) <= members


def test_every_modality_config_field_is_documented():
    documented = {heading.split("(")[0] for heading in _doc_headings()}
    missing = sorted(
        f"ModalityConfig.{name}" for name in ModalityConfig.model_fields if f"ModalityConfig.{name}" not in documented
    )
    assert not missing, f"ModalityConfig fields without a heading in {DOCS}: {missing}"


def test_every_environment_variable_is_documented():
    text = DOCS.read_text(encoding="utf-8")
    assert all(f"`{variable}" in text for variable in (ALLOW_ENV, DENY_ENV, STRICT_ENV))
