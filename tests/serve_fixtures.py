"""Shared pieces of the ``omg serve`` tests: a tiny text/audio/human_ref checkpoint and a bounded server."""

from __future__ import annotations

import os
import contextlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from text_fixtures import TINY_WIDTH, build_tiny_t5, g1_moves_captions

from omg_core import OMG
from omg_core.model.denoiser import OMGDenoiser
from omg_core.motion.normalizer import Normalizer
from omg_core.serve.planner import PipelinePlanner, Planner, ServeConfig
from omg_core.serve.server import PlanServer
from omg_core.plugins import resolve_modalities
from omg_core.model.pretrained import save_pretrained

OFFICIAL = Path(os.environ.get("OMG_SHARED", Path(__file__).resolve().parents[2] / "shared")) / "official"
STEPS = 2  # DDIM steps of test plans: the production sampler, cheap


def build_serve_checkpoint(directory: Path, t5_dir: Path, stats_path: Path) -> Path:
    """A random-init tiny OMGDenoiser with text (tiny T5), audio and human_ref, saved as a checkpoint."""
    from omg_modalities.text import TextConfig

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = OMGDenoiser("tiny", resolve_modalities([TextConfig(encoder=str(t5_dir), embed_dim=TINY_WIDTH), "audio", "human_ref"]))
        generator = torch.Generator().manual_seed(3)
        with torch.no_grad():  # non-zero adapters so every condition changes the plan
            for module in model.modality_modules.values():
                for param in module.parameters():
                    param.add_(0.05 * torch.randn(param.shape, generator=generator))
    save_pretrained(model, directory, normalizer=Normalizer.from_official_stats(stats_path))
    return directory


@pytest.fixture(scope="module")
def serve_pipe(tmp_path_factory, g1_moves_dir, g1_models_dir, monkeypatch_module) -> OMG:
    t5 = build_tiny_t5(tmp_path_factory.mktemp("tiny-t5"), g1_moves_captions(g1_moves_dir))
    run = build_serve_checkpoint(
        tmp_path_factory.mktemp("serve") / "tiny", t5, g1_models_dir / "stats" / "g1_125d_stats.json"
    )
    return OMG.from_pretrained(run)


@pytest.fixture(scope="module")
def monkeypatch_module():
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("HF_HUB_OFFLINE", "1")
        patch.setenv("TRANSFORMERS_OFFLINE", "1")
        yield patch


@pytest.fixture(scope="module")
def planner(serve_pipe) -> PipelinePlanner:
    return PipelinePlanner(serve_pipe, steps=STEPS)


@contextlib.contextmanager
def running_server(planner: Planner, **config) -> Iterator[PlanServer]:
    """A PlanServer on a free loopback port, stopped and closed on exit."""
    config.setdefault("bind", "tcp://127.0.0.1:0")
    config.setdefault("steps", STEPS)
    server = PlanServer(planner, ServeConfig(**config)).start()
    try:
        yield server
    finally:
        server.close()


def stand_history(pipe: OMG, frames: int = 10) -> np.ndarray:
    return np.repeat(np.asarray(pipe.robot.stand_qpos, dtype=np.float32)[None], frames, axis=0)
