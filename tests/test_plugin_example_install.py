"""plugins_example/omg-waypoint really installs as a separate package and OMG finds it through its entry point.

Installed into a throwaway venv (`omg_core.testing.throwaway_venv`: it sees the running environment's omg and torch), never
into the test environment: other tests count the first-party plugins.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from omg_core.testing import throwaway_venv

REPO_ROOT = Path(__file__).resolve().parents[1]
PACKAGE = REPO_ROOT / "plugins_example" / "omg-waypoint"


def test_pip_install_makes_omg_plugins_list_show_waypoint(tmp_path):
    # a copy: building in place would leave build/ and *.egg-info in the repository
    source = shutil.copytree(PACKAGE, tmp_path / "omg-waypoint", ignore=shutil.ignore_patterns("__pycache__", "build"))
    venv = tmp_path / "venv"
    python = throwaway_venv(venv)  # sees the running environment's packages, installs into its own
    env = {**os.environ, "PIP_NO_INDEX": "1", "PIP_DISABLE_PIP_VERSION_CHECK": "1", "HF_HUB_OFFLINE": "1"}
    env.pop("OMG_PLUGINS", None)
    env.pop("OMG_DISABLE_PLUGINS", None)
    # --without-pip: pip and a current setuptools come from the environment (a venv bundles an old setuptools).
    # Offline: no index, no build isolation, no dependency resolution.
    install = subprocess.run(
        [str(python), "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--no-index", str(source)],
        capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path,
    )
    assert install.returncode == 0, install.stdout + install.stderr
    listed = subprocess.run(
        [str(python), "-m", "omg_core.cli.main", "plugins", "list", "--json"],
        capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path,
    )
    assert listed.returncode == 0, listed.stderr
    plugins = {entry["name"]: entry for entry in json.loads(listed.stdout)}
    waypoint = plugins["waypoint"]
    assert waypoint["status"] == "ok", waypoint["error"]
    assert waypoint["package"] == "omg-waypoint" and waypoint["version"] == "0.1.0"
    assert waypoint["entry_point"].startswith("omg_waypoint")
    (modality,) = waypoint["modalities"]
    assert (modality["name"], modality["interface"], modality["input_dim"]) == ("waypoint", "frame", 5)
    assert {"text", "audio", "human_ref", "pico", "vision"} <= set(plugins)  # the built-ins still load beside it
    # the package went into the venv only
    here = subprocess.run([sys.executable, "-m", "pip", "show", "omg-waypoint"], capture_output=True, text=True, env=env)
    assert here.returncode != 0, "omg-waypoint must not be installed in the test environment"
