"""``omg plugins list``: tables and JSON, broken plugins shown not fatal, strict mode, and a real pip install."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from omg_core.cli.main import app, main
from omg_core.plugins import ALLOW_ENV, DENY_ENV, STRICT_ENV, reset_plugins
from omg_core.testing import registered_plugin

REPO_ROOT = Path(__file__).resolve().parents[1]
FIXTURE_DIR = REPO_ROOT / "tests" / "fixtures" / "plugins"


def _load_fixture_site():
    spec = importlib.util.spec_from_file_location("omg_fixture_site", FIXTURE_DIR / "fixture_site.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


fixture_site = _load_fixture_site()
BROKEN_ENTRY_POINTS = sorted(fixture_site.entry_points_of("omg-plugin-broken"))
_BUILD_LEFTOVERS = shutil.ignore_patterns("__pycache__", "*.egg-info", "build")


@pytest.fixture(autouse=True)
def isolated_registry(monkeypatch):
    monkeypatch.delenv(DENY_ENV, raising=False)
    monkeypatch.delenv(STRICT_ENV, raising=False)
    monkeypatch.setenv(ALLOW_ENV, "")
    reset_plugins()
    yield
    reset_plugins()


@pytest.fixture
def installed(tmp_path, monkeypatch):
    """Both fixture distributions discoverable through importlib.metadata; OMG_PLUGINS enables their entry points."""
    site = tmp_path / "site"
    for package in fixture_site.PACKAGES:
        monkeypatch.syspath_prepend(str(fixture_site.write_dist_info(site, package)))
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setenv(ALLOW_ENV, ",".join(["constant", *BROKEN_ENTRY_POINTS]))


def _invoke(*args: str):
    result = CliRunner().invoke(app, list(args))
    assert result.exception is None or isinstance(result.exception, SystemExit), result.output
    return result


def _by_name(listing):
    return {entry["name"]: entry for entry in listing}


def test_help():
    assert "list" in _invoke("plugins", "--help").stdout
    text = _invoke("plugins", "list", "--help").stdout
    assert "--json" in text and "OMG_STRICT_PLUGINS" in text


def test_json_lists_in_process_modalities(monkeypatch):
    monkeypatch.syspath_prepend(str(FIXTURE_DIR / "omg-constant"))
    import omg_plugin_constant

    with registered_plugin(omg_plugin_constant, name="constant-module"):
        result = _invoke("plugins", "list", "--json")
    assert result.exit_code == 0
    (entry,) = [entry for entry in json.loads(result.stdout) if entry["status"] == "ok"]
    assert (entry["name"], entry["package"], entry["version"], entry["error"]) == ("constant-module", None, None, None)
    constant, tag = entry["modalities"]
    assert constant == {
        "name": "constant",
        "interface": "frame",
        "input_dim": 3,
        "dropout": 0.25,
        "guidance_scale": 2.0,
        "config": {
            "kind": "constant", "dropout": 0.25, "guidance_scale": 2.0, "solo_guidance_scale": None, "dim": 3,
            "encoder_dim": 16,
        },
    }
    assert (tag["name"], tag["interface"], tag["input_dim"], tag["dropout"], tag["guidance_scale"]) == (
        "tag",
        "context",
        1,
        0.3,
        3.0,
    )


def test_broken_plugins_are_listed_not_fatal(installed):
    result = _invoke("plugins", "list", "--json")
    assert result.exit_code == 0
    listing = _by_name(json.loads(result.stdout))
    assert listing["constant"]["status"] == "ok"
    assert [m["name"] for m in listing["constant"]["modalities"]] == ["constant", "tag"]
    assert (listing["constant"]["package"], listing["constant"]["version"]) == ("omg-constant", "0.1.0")
    for name in BROKEN_ENTRY_POINTS:
        entry = listing[name]
        assert entry["status"] == "broken" and entry["package"] == "omg-plugin-broken" and entry["error"], entry
        assert entry["modalities"] == []
    assert "ModuleNotFoundError" in listing["broken_import"]["error"]


def test_table_shows_modalities_and_broken_plugins(installed, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")  # rich sizes tables to the terminal
    result = _invoke("plugins", "list")
    assert result.exit_code == 0
    text = result.stdout
    for fragment in ("Modalities", "constant", "tag", "frame", "context", "omg-constant 0.1.0", "Plugins not loaded"):
        assert fragment in text
    for name in BROKEN_ENTRY_POINTS:
        assert name in text
    assert "hook omg_register_modalities raised FileNotFoundError" in text
    assert 'duplicate modality "constant"' in text


def test_disabled_plugins_are_shown_with_the_reason(installed, monkeypatch):
    monkeypatch.setenv(DENY_ENV, "hook_raises")
    listing = _by_name(json.loads(_invoke("plugins", "list", "--json").stdout))
    assert listing["hook_raises"]["status"] == "disabled"
    assert listing["hook_raises"]["error"] == "listed in OMG_DISABLE_PLUGINS"


def test_no_plugins(monkeypatch):
    monkeypatch.setenv(ALLOW_ENV, "")
    listing = json.loads(_invoke("plugins", "list", "--json").stdout)
    assert all(entry["status"] == "disabled" for entry in listing)
    text = _invoke("plugins", "list").stdout
    assert "No modalities registered." in text or "No omg plugins installed" in text


def test_strict_mode_exits_with_one_line_error(installed, monkeypatch, capsys):
    monkeypatch.setenv(STRICT_ENV, "1")
    assert main(["plugins", "list", "--json"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    (line,) = captured.err.strip().splitlines()
    assert line.startswith(
        'error: Error importing plugin "broken_import" from package "omg-plugin-broken": ModuleNotFoundError'
    )


def _run(command: list[str], env: dict[str, str], timeout: float = 300) -> subprocess.CompletedProcess:
    result = subprocess.run(command, capture_output=True, text=True, env=env, timeout=timeout, check=False)
    assert result.returncode == 0, f"{command} failed ({result.returncode}):\n{result.stdout}\n{result.stderr}"
    return result


@pytest.mark.slow  # 18-45 s wall on the shared 2-core hosts (about 10 s of CPU: two setuptools builds, one CLI run)
def test_real_pip_installed_plugins_in_a_venv(tmp_path):
    """pip-install the fixture packages into a fresh venv (offline) and list them with that interpreter."""
    started = time.perf_counter()
    venv = tmp_path / "venv"
    env = {
        key: value for key, value in os.environ.items() if key not in {ALLOW_ENV, DENY_ENV, STRICT_ENV, "PYTHONPATH"}
    }
    env.update(PIP_NO_INDEX="1", PIP_DISABLE_PIP_VERSION_CHECK="1", PYTHONDONTWRITEBYTECODE="1")
    # No pip of its own: the system pip (and its setuptools) install into the venv, offline and fast.
    _run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip", str(venv)], env)
    python = str(venv / "bin" / "python")
    # Build from copies: setuptools writes build/ and *.egg-info next to the sources.
    sources = [
        shutil.copytree(FIXTURE_DIR / package, tmp_path / "src" / package, ignore=_BUILD_LEFTOVERS)
        for package in fixture_site.PACKAGES
    ]
    _run(
        [
            python,
            "-m",
            "pip",
            "install",
            "--no-deps",
            "--no-build-isolation",
            "--no-index",
            "--no-compile",
            "-q",
            *map(str, sources),
        ],
        env,
    )

    # Only the fixture plugins (and not the built-ins) so the check does not depend on other modalities.
    env[ALLOW_ENV] = ",".join(["constant", *BROKEN_ENTRY_POINTS])
    result = _run([python, "-m", "omg_core.cli.main", "plugins", "list", "--json"], env)
    listing = _by_name(json.loads(result.stdout))
    assert listing["constant"]["status"] == "ok"
    assert (listing["constant"]["package"], listing["constant"]["version"]) == ("omg-constant", "0.1.0")
    assert [m["name"] for m in listing["constant"]["modalities"]] == ["constant", "tag"]
    assert {name for name, entry in listing.items() if entry["status"] == "broken"} == set(BROKEN_ENTRY_POINTS)
    assert "skipping broken plugin" not in result.stderr  # shown in the listing, not repeated as warnings

    print(f"venv + pip install + omg plugins list: {time.perf_counter() - started:.1f} s")
