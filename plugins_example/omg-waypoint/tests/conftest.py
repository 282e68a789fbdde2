"""Run the plugin's tests without installing it: its src/ goes on sys.path, and it is registered in-process."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
import torch

PACKAGE_ROOT = Path(__file__).resolve().parents[1]
SRC = PACKAGE_ROOT / "src"
if str(SRC) not in sys.path:
    sys.path.insert(0, str(SRC))

torch.set_num_threads(1)  # small tensors: one intra-op thread is fastest on a shared host

# The OMG repository keeps its test data in ../shared next to the checkout; OMG_SHARED overrides it.
SHARED = Path(os.environ.get("OMG_SHARED", PACKAGE_ROOT.parents[2] / "shared"))


@pytest.fixture(scope="session")
def g1_moves_dir() -> Path:
    path = SHARED / "data" / "g1-moves"
    if not path.is_dir():
        pytest.fail(f"real test data missing: {path} (set OMG_SHARED to the shared/ folder)")
    return path
