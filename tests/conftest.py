"""Shared fixtures: paths to the real data in ../shared (never copied into the repo)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

# Small tensors on a shared 2-core host: one intra-op thread per test process is
# several times faster than two (thread hand-off dominates), and CI runs two
# processes with pytest-xdist anyway.
torch.set_num_threads(1)

# AccelerationConfig.auto() (the pipeline's default) would time every backend, ONNX export included, for each
# new model a test builds: tests pin it to PyTorch fp32; tests/test_autotune.py turns it on where it is tested.
os.environ.setdefault("OMG_AUTOTUNE", "0")

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("OMG_SHARED", REPO_ROOT.parent / "shared"))
G1_MOVES = SHARED / "data" / "g1-moves"
G1_MODELS = SHARED / "g1"
AUDIO_DIR = SHARED / "data" / "audio"
HUMAN_DIR = SHARED / "data" / "human"
OFFICIAL_DIR = SHARED / "official"


def _require(path: Path) -> Path:
    if not path.exists():
        pytest.fail(f"real test data missing: {path} (set OMG_SHARED to the shared/ folder)")
    return path


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    return _require(SHARED)


@pytest.fixture(scope="session")
def g1_moves_dir() -> Path:
    return _require(G1_MOVES)


@pytest.fixture(scope="session")
def g1_models_dir() -> Path:
    return _require(G1_MODELS)


@pytest.fixture(scope="session")
def g1_moves_csvs() -> list[Path]:
    files = sorted(_require(G1_MOVES).glob("*.csv"))
    assert len(files) == 52, f"expected the 52 g1-moves clips, found {len(files)}"
    return files


@pytest.fixture(scope="session")
def audio_dir() -> Path:
    return _require(AUDIO_DIR)


@pytest.fixture(scope="session")
def human_dir() -> Path:
    return _require(HUMAN_DIR)


@pytest.fixture(scope="session")
def official_dir() -> Path:
    """Fixtures made by running the official OMG code (README inside)."""
    return _require(OFFICIAL_DIR)
