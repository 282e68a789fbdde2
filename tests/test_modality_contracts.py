"""One contract suite over every registered modality (built-in or installed), instead of a copy per modality.

Each modality is registered through the ``omg`` entry-point group exactly like a
third-party plugin, is listed by ``omg plugins list --json`` with what its spec
says, and passes :func:`omg_core.testing.check_modality` with its default config.
What is particular to one modality (its paper defaults, its inputs) stays in its
own ``test_modality_<name>.py``.
"""

from __future__ import annotations

import json
from importlib.metadata import entry_points

import pytest
from typer.testing import CliRunner

from omg_core.cli.main import app
from omg_core.plugins import (
    ALLOW_ENV,
    DENY_ENV,
    INTERFACES,
    STRICT_ENV,
    get_modality,
    plugin_report,
    reset_plugins,
)
from omg_core.testing import check_modality
from text_fixtures import TINY_WIDTH, build_tiny_t5, g1_moves_captions

# What the built-in plugins register: the interface each declares, and the listing facts each documents.
BUILTIN_INTERFACES = {"text": "context", "audio": "frame", "human_ref": "frame", "pico": "frame", "vision": "context"}
BUILTIN_LISTED = {  # input_dim, dropout, guidance_scale, config fields
    "text": (768, 0.3, 3.0, {"encoder": "google-t5/t5-base", "max_length": 50}),
    "audio": (35, 0.1, 1.5, {}),
    "human_ref": (66, 0.5, 2.0, {}),
    "pico": (18, 0.1, 2.0, {}),
    "vision": (3 * 8 * 8, 0.1, 2.5, {"gate_init": 0.05, "commands": ["yellow", "blue", "red"]}),
}


def _installed_modalities() -> dict[str, str]:
    """Every modality an installed ``omg`` entry point provides: modality -> plugin (read once, at collection)."""
    reset_plugins()
    try:
        return {name: info.name for info in plugin_report() if info.status == "ok" for name in info.modalities}
    finally:
        reset_plugins()


MODALITIES = _installed_modalities()
OMG_GROUP = {ep.name: ep.value for ep in entry_points(group="omg")}


@pytest.fixture(params=sorted(MODALITIES))
def modality(request, monkeypatch) -> str:
    """A registry with only this modality's entry point loaded (others may be mid-development)."""
    name = request.param
    monkeypatch.setenv(ALLOW_ENV, MODALITIES[name])
    monkeypatch.delenv(DENY_ENV, raising=False)
    monkeypatch.delenv(STRICT_ENV, raising=False)
    reset_plugins()
    yield name
    reset_plugins()


def test_every_builtin_modality_is_registered():
    assert set(BUILTIN_INTERFACES) <= set(MODALITIES), f"missing: {sorted(set(BUILTIN_INTERFACES) - set(MODALITIES))}"


def test_registered_through_the_omg_entry_point(modality):
    spec = get_modality(modality)
    assert spec.name == modality and spec.interface in INTERFACES
    if modality in BUILTIN_INTERFACES:
        assert spec.interface == BUILTIN_INTERFACES[modality]
    (info,) = [info for info in plugin_report() if modality in info.modalities]
    assert info.status == "ok" and info.entry_point == OMG_GROUP[info.name], info
    if modality in BUILTIN_INTERFACES:
        assert (info.package, info.entry_point) == ("omg", f"omg_modalities.{modality}")

    result = CliRunner().invoke(app, ["plugins", "list", "--json"])
    assert result.exit_code == 0, result.output
    (entry,) = [entry for entry in json.loads(result.output) if modality in [m["name"] for m in entry["modalities"]]]
    assert entry["status"] == "ok" and entry["package"] == info.package
    (listed,) = [m for m in entry["modalities"] if m["name"] == modality]
    config = spec.default_config()
    assert listed["interface"] == spec.interface
    assert listed["input_dim"] == spec.input_dim(config)
    assert (listed["dropout"], listed["guidance_scale"]) == (config.dropout, config.guidance_scale)
    if modality in BUILTIN_LISTED:
        input_dim, dropout, guidance, fields = BUILTIN_LISTED[modality]
        assert (listed["input_dim"], listed["dropout"], listed["guidance_scale"]) == (input_dim, dropout, guidance)
        assert {key: listed["config"][key] for key in fields} == fields


@pytest.fixture(scope="module")
def tiny_text_encoder(tmp_path_factory, g1_moves_dir) -> str:
    return str(build_tiny_t5(tmp_path_factory.mktemp("tiny-t5"), g1_moves_captions(g1_moves_dir)))


def test_contract_with_the_default_config(modality, request):
    spec = get_modality(modality)
    config = None
    if modality == "text":  # the shipped MiniLM is what the default names; a tiny T5 keeps the suite fast
        encoder = request.getfixturevalue("tiny_text_encoder")
        config = spec.config_class(encoder=encoder, embed_dim=TINY_WIDTH)
    check_modality(spec, config=config)
