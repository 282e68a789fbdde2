"""Every command in README.md runs, as written, in a throwaway copy of the repository.

The copy sits next to a ``shared`` link (so ``../shared/data`` resolves as in a
real checkout) and gets its own venv (`omg_core.testing.throwaway_venv`: torch and the
dependencies come from the environment running the tests; pip runs offline, without build
isolation or dependency resolution, since nothing may be downloaded in tests).
``pip install`` segments install into that venv, never into the test
environment; ``omg`` segments run with the venv's ``omg``; the Python block runs
in the venv's interpreter. The one command not run here is the README's test
command itself (that would recurse): CI runs it, and this file checks that
``.ci/run`` takes it from the README.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from omg_core.testing import throwaway_venv

REPO_ROOT = Path(__file__).resolve().parents[1]
README = REPO_ROOT / "README.md"
FENCE = re.compile(r"```(bash|python)\n(.*?)```", re.DOTALL)
_IGNORE_ANYWHERE = shutil.ignore_patterns(".git", "__pycache__", "*.egg-info", "build", ".pytest_cache")
_IGNORE_AT_ROOT = {"runs", "data", "kick.gif", "walk.npz", "kick.npz", "dance.npz", "salsa.npz", "follow.npz",
                   "hands_up_devices.npz", "teleop.npz"}  # what the README's commands write (a developer's leftovers)


def _copy_ignore(directory: str, names: list[str]) -> set[str]:
    ignored = set(_IGNORE_ANYWHERE(directory, names))
    if Path(directory) == REPO_ROOT:
        ignored |= _IGNORE_AT_ROOT & set(names)
    return ignored


def _blocks(kind: str) -> list[str]:
    return [body for lang, body in FENCE.findall(README.read_text(encoding="utf-8")) if lang == kind]


def _commands() -> list[str]:
    lines: list[str] = []
    for body in _blocks("bash"):
        for line in body.splitlines():
            command = line.split(" #", 1)[0].strip() if not line.lstrip().startswith("#") else ""
            if command:
                lines.append(command)
    return lines


def _marked_command(marker: str) -> str:
    text = README.read_text(encoding="utf-8")
    after = text.split(f"<!-- {marker} -->", 1)[1]
    return FENCE.search(after).group(2).strip()


def test_the_readme_has_the_two_setup_commands_and_ci_runs_the_test_one():
    main_command = _marked_command("main-command")
    test_command = _marked_command("test-command")
    assert main_command.startswith("pip install torch==2.13.0 && pip install -e . && omg generate ")
    assert test_command.startswith('pip install torch==2.13.0 && pip install -e ".[dev]" && python -m pytest')
    ci = (REPO_ROOT / ".ci" / "run").read_text(encoding="utf-8")
    assert "test-command" in ci and "README.md" in ci  # .ci/run extracts the command from the README


@pytest.fixture(scope="module")
def sandbox(tmp_path_factory):
    """(repository copy, venv bin dir, environment) shared by the README's commands, in order."""
    shared = Path(os.environ.get("OMG_SHARED", REPO_ROOT.parent / "shared")).resolve()
    if not (shared / "data" / "g1-moves").is_dir():
        pytest.fail(f"the README's commands need the shared data folder; not found at {shared}")
    root = tmp_path_factory.mktemp("readme")
    (root / "shared").symlink_to(shared)
    repo = Path(shutil.copytree(REPO_ROOT, root / "omg", ignore=_copy_ignore, symlinks=True))
    venv = root / "venv"
    throwaway_venv(venv)  # sees the running environment's packages, installs into its own
    env = {**os.environ, "PIP_NO_INDEX": "1", "PIP_DISABLE_PIP_VERSION_CHECK": "1", "HF_HUB_OFFLINE": "1",
           "TRANSFORMERS_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "OMP_NUM_THREADS": "1",
           "PATH": f"{venv / 'bin'}{os.pathsep}{os.environ.get('PATH', '')}", "VIRTUAL_ENV": str(venv)}
    for name in ("OMG_PLUGINS", "OMG_DISABLE_PLUGINS", "PYTHONPATH"):
        env.pop(name, None)
    return repo, venv / "bin", env


def _run_segment(segment: str, repo: Path, bin_dir: Path, env: dict[str, str]) -> subprocess.CompletedProcess:
    argv = shlex.split(segment)
    if argv[:2] == ["pip", "install"]:
        # --without-pip venv: the environment's pip, installing into the venv; offline flags added
        argv = [str(bin_dir / "python"), "-m", "pip", "install", "--no-deps", "--no-build-isolation", *argv[2:]]
    elif argv[0] == "omg":
        argv = [str(bin_dir / "python"), "-m", "omg_core.cli.main", *argv[1:]]
    else:
        raise AssertionError(f"README command segment {segment!r}: this test does not know how to run it")
    return subprocess.run(argv, cwd=repo, env=env, capture_output=True, text=True, timeout=1200)


def test_every_readme_command_runs(sandbox):
    repo, bin_dir, env = sandbox
    test_command = _marked_command("test-command")
    ran = []
    for command in _commands():
        if command == test_command:
            continue  # CI's own command (see the test above)
        for segment in command.split(" && "):
            result = _run_segment(segment, repo, bin_dir, env)
            assert result.returncode == 0, f"README: `{segment}` failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
            ran.append(segment)
    assert any(s.startswith("omg generate --text") for s in ran)
    gif = repo / "kick.gif"
    assert gif.is_file() and gif.read_bytes()[:6] in (b"GIF87a", b"GIF89a")
    assert (repo / "walk.npz").is_file()
    for name in ("kick", "dance", "salsa", "follow", "teleop"):  # one per modality of the shipped model
        assert (repo / f"{name}.npz").is_file(), name
    # the plugin went into the sandbox venv only
    here = subprocess.run([sys.executable, "-m", "pip", "show", "omg-waypoint"], capture_output=True, text=True)
    assert here.returncode != 0, "omg-waypoint must not be installed in the test environment"


def test_the_readme_python_example_runs(sandbox):
    repo, bin_dir, env = sandbox
    (code,) = _blocks("python")
    result = subprocess.run([str(bin_dir / "python"), "-c", code], cwd=repo, env=env, capture_output=True,
                            text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    lines = result.stdout.strip().splitlines()
    assert lines[0] == "(120, 36)" and lines[-1].endswith("(60, 36)")
