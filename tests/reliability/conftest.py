"""Shared pieces of the reliability suite (issue 21): a small real dataset, CLI runners, damage helpers.

Every test here reproduces one way a user (careless or hostile) could lose data,
hang the machine or make omg read what it should not, and checks the promise
in docs/reliability.md: a one-line error with exit status 2 (130 when
interrupted), no traceback, nothing already written lost or half-written.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SHORT_CLIPS = ("M_ShortMove14", "M_ShortMove15", "B_HandsUp")


def copy_clips(g1_moves_dir: Path, folder: Path, clips: tuple[str, ...] = SHORT_CLIPS) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for clip in clips:
        shutil.copy(g1_moves_dir / f"{clip}.csv", folder / f"{clip}.csv")
    return folder


def build_args(source: Path, out: Path, g1_moves_dir: Path, *extra: str) -> list[str]:
    return ["data", "build", str(source), "--out", str(out), "--captions", str(g1_moves_dir / "captions.json"),
            "--val-fraction", "0.3", "--seed", "3", *extra]


@pytest.fixture(scope="session")
def rel_source(tmp_path_factory, g1_moves_dir) -> Path:
    return copy_clips(g1_moves_dir, tmp_path_factory.mktemp("rel") / "moves")


@pytest.fixture(scope="session")
def rel_dataset(tmp_path_factory, rel_source, g1_moves_dir) -> Path:
    """A real 3-clip dataset, built once per session (do not modify it: copy it first)."""
    from omg_core.cli.main import main

    out = tmp_path_factory.mktemp("rel-data") / "dataset"
    assert main(build_args(rel_source, out, g1_moves_dir)) == 0
    return out


@pytest.fixture
def dataset_copy(rel_dataset, tmp_path) -> Path:
    target = tmp_path / "dataset"
    shutil.copytree(rel_dataset, target)
    return target


@pytest.fixture
def cli(capsys) -> Callable[..., tuple[int, str, str]]:
    """Run ``omg ARGS`` in this process: (exit status, stdout, stderr)."""
    from omg_core.cli.main import main

    def run(*args: str) -> tuple[int, str, str]:
        code = main([str(arg) for arg in args])
        captured = capsys.readouterr()
        return code, captured.out, captured.err

    return run


def assert_user_error(code: int, err: str, *needles: str, status: int = 2) -> None:
    """Exit ``status``, one ``error:`` line on stderr naming ``needles``, no traceback."""
    assert code == status, err
    assert "Traceback" not in err, err
    errors = [line for line in err.splitlines() if line.startswith(("error:", "interrupted:"))]
    assert len(errors) == 1, err
    for needle in needles:
        assert needle in errors[0], f"{needle!r} not in {errors[0]!r}"


def omg_env(**extra: str) -> dict[str, str]:
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    env.pop("OMG_DEBUG", None)
    return {**env, **extra}


def omg_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "omg_core.cli.main", *[str(a) for a in args]]


def run_omg(*args: str, timeout: float = 300, **env: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        omg_command(*args), env=omg_env(**env), capture_output=True, text=True, timeout=timeout, check=False
    )


def tree_bytes(root: Path) -> dict[str, bytes]:
    """Every file below ``root`` (relative path -> bytes)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def flip_bit(path: Path, offset_from_end: int = 100) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) - offset_from_end] ^= 0x10
    path.write_bytes(bytes(data))


TRAIN_ARGS = ("--preset", "tiny", "--batch-size", "4", "--set", "logging.progress=false", "--set", "precision=fp32",
              "--set", "validation.max_batches=1", "--set", "lr_schedule.warmup_steps=2")
