"""kill -9 at random moments of data build, train, export and an atomic writer: nothing lost or half-written.

A few kills each, with fixed seeds (benchmarks/faults.py kill runs many more).
"""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest
import torch
from kill_harness import atomic_writer, data_build, export_onnx, train


def _ok(report) -> None:
    assert report.problems == [], report.to_dict()
    assert report.bytes_lost == 0 and report.survived == report.kills


def test_kill_data_build(tmp_path, g1_moves_dir):
    from conftest import copy_clips

    source = copy_clips(g1_moves_dir, tmp_path / "moves", ("M_ShortMove14", "M_ShortMove15", "B_HandsUp",
                                                           "M_ShortMove16", "B_Fence2"))
    _ok(data_build(tmp_path, source, g1_moves_dir / "captions.json", kills=2, rng=random.Random(1)))


def test_kill_train(tmp_path, rel_dataset):
    _ok(train(tmp_path, rel_dataset, kills=2, rng=random.Random(2)))


def test_kill_export(tmp_path):
    pytest.importorskip("onnxruntime")
    from omg_core.model.denoiser import OMGDenoiser
    from omg_core.model.pretrained import save_pretrained
    from omg_core.motion.normalizer import Normalizer

    torch.manual_seed(0)
    model = save_pretrained(OMGDenoiser("tiny"), tmp_path / "model", normalizer=Normalizer(np.zeros(125), np.ones(125)))
    _ok(export_onnx(tmp_path, Path(model), kills=1, rng=random.Random(3)))


def test_kill_atomic_writer(tmp_path):
    _ok(atomic_writer(tmp_path, kills=6, rng=random.Random(4)))
