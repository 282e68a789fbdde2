"""The layer contracts of ``[tool.importlinter]`` in pyproject.toml hold, and a broken one fails the run.

``lint-imports`` analyses this checkout (not an installed copy): it runs with the
repository root as its working directory, which import-linter puts first on the
path. Function-level imports count like module-level ones, so an import moved
into a function to hide a cycle still breaks the contract.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

pytest.importorskip("importlinter", reason="import-linter is part of the dev extra (pip install -e '.[dev]')")

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("omg_core", "omg_modalities", "omg_trackers")
_RUN = (
    "import sys\n"
    "from importlinter.cli import lint_imports\n"
    "sys.exit(lint_imports(config_filename=sys.argv[1], no_cache=True, no_logo=True))\n"
)


def _lint(root: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", _RUN, str(root / "pyproject.toml")],
        cwd=root,
        env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(root), "HOME": str(root)},
        capture_output=True,
        text=True,
        timeout=600,
    )


def _config() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["importlinter"]


def _contract(name_start: str) -> dict:
    matches = [c for c in _config()["contracts"] if c["name"].startswith(name_start)]
    assert len(matches) == 1, f"expected one contract named {name_start!r}..., found {len(matches)}"
    return matches[0]


def test_the_import_contracts_are_kept():
    result = _lint(REPO)
    assert result.returncode == 0, f"lint-imports found a broken contract:\n{result.stdout}\n{result.stderr}"
    assert "0 broken" in result.stdout


def test_the_contracts_the_design_promises_are_declared():
    names = [contract["name"] for contract in _config()["contracts"]]
    for promise in (
        "omg_core never imports the first-party plugins",
        "diffusion never imports the model",
        "the model never imports diffusion",
        "the denoiser (an nn.Module) never asks the global plugin registry",
        "the plugin contract",
        "motion (the G1 motion space) imports no learning code",
        "sim imports neither eval nor data",
        "runtime does not import the CLI",
        "a modality or tracker plugin imports no eval internals",
        "omg_core layers",
        "no import cycles",
    ):
        assert any(name.startswith(promise) for name in names), f"no contract {promise!r} in pyproject.toml"


def test_every_subpackage_of_omg_core_has_a_layer():
    """A new sub-package cannot dodge the layering: it must be placed in the layers contract."""
    layered = {name.strip() for layer in _contract("omg_core layers")["layers"] for name in layer.split("|")}
    subpackages = {f"omg_core.{path.parent.name}" for path in (REPO / "omg_core").glob("*/__init__.py")}
    assert subpackages - {"omg_core.assets"} <= layered, f"not in the layers contract: {sorted(subpackages - layered)}"


def _copy_tree(tmp_path: Path) -> Path:
    root = tmp_path / "repo"
    root.mkdir()
    shutil.copy(REPO / "pyproject.toml", root / "pyproject.toml")
    for package in PACKAGES:
        shutil.copytree(REPO / package, root / package, ignore=shutil.ignore_patterns("__pycache__", "assets"))
    return root


def test_a_broken_contract_fails_the_run(tmp_path):
    """The check can fail: a function-level import of the model from diffusion, and a sim -> eval cycle."""
    root = _copy_tree(tmp_path)
    (root / "omg_core" / "diffusion" / "leak.py").write_text(
        "def hidden():\n    from omg_core.model.denoiser import OMGDenoiser  # inside a function: still an import\n\n"
        "    return OMGDenoiser\n",
        encoding="utf-8",
    )
    (root / "omg_core" / "sim" / "leak.py").write_text("from omg_core.eval import metrics\n", encoding="utf-8")
    result = _lint(root)
    assert result.returncode == 1, result.stdout + result.stderr
    out = " ".join(result.stdout.split())  # rich wraps long lines
    assert "diffusion never imports the model BROKEN" in out
    assert "omg_core.diffusion.leak -> omg_core.model.denoiser" in out
    assert "sim imports neither eval nor data" in out and "omg_core.sim.leak -> omg_core.eval.metrics" in out
    assert "no import cycles between sibling packages or modules BROKEN" in out
