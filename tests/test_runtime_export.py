"""`omg export onnx` and the ONNX Runtime step backend (skipped without the onnx extra)."""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest
import torch
from plugin_fixtures import constant_plugin_module
from test_runtime_pipeline import build_checkpoint

from omg_core import OMG
from omg_core.cli.main import main
from omg_core.diffusion import HISTORY_KEY, Guidance
from omg_core.errors import ConfigError
from omg_core.model import Condition
from omg_core.model.denoiser import OMGDenoiser
from omg_core.runtime.acceleration import (
    AccelerationConfig,
    DiTCacheConfig,
    GuidedSampler,
)
from omg_core.testing import registered_plugin

pytest.importorskip("onnx", reason="the onnx extra is not installed (pip install 'omg[onnx]')")
pytest.importorskip("onnxruntime", reason="the onnx extra is not installed (pip install 'omg[onnx]')")
pytest.importorskip("onnxscript", reason="torch's ONNX exporter needs onnxscript (pip install 'omg[onnx]')")

from omg_core.runtime.export import ExportError, OnnxDenoiser, export_onnx
from omg_core.plugins import resolve_modalities

STEPS = 6


@pytest.fixture(scope="module")
def plugin():
    with registered_plugin(constant_plugin_module(), name="omg-constant-runtime-export"):
        yield


@pytest.fixture(scope="module")
def run_dir(plugin, tmp_path_factory, g1_models_dir):
    return build_checkpoint(tmp_path_factory.mktemp("run") / "tiny", g1_models_dir / "stats" / "g1_125d_stats.json")


@pytest.fixture(scope="module")
def cli_export(run_dir, tmp_path_factory):
    """``omg export onnx --json`` of the tiny checkpoint: (file, JSON report). One export per module (seconds)."""
    out = tmp_path_factory.mktemp("onnx") / "tiny.onnx"
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        code = main(["export", "onnx", "--model", str(run_dir), "--out", str(out), "--json"])
    assert code == 0
    return out, json.loads(stdout.getvalue())


@pytest.fixture(scope="module")
def exported(cli_export):
    return cli_export[0]


def test_cli_export_writes_a_verified_file_with_metadata(run_dir, cli_export):
    out, report = cli_export
    assert report["path"] == str(out) and out.is_file() and report["size_bytes"] == out.stat().st_size
    assert report["inputs"] == [
        "x_t", "t", "keys", "values", "bias", "last_history_frame", "film", "gated_keys", "gated_values", "gated_bias"
    ]  # the tag plugin's tokens are gated (0.05): they get the gated cross-attention inputs
    assert report["outputs"] == ["x0_hat", "block_residual"] and report["max_abs_diff_vs_torch"] < 1e-4

    session = OnnxDenoiser(out)
    meta = session.metadata
    assert meta["omg.format"] == "omg-denoiser-onnx" and meta["omg.preset"] == "tiny"
    assert json.loads(meta["omg.dims"]) == {
        "feature_dim": 125, "horizon": 60, "history_len": 10, "hidden_dim": 64, "num_layers": 2,
        "num_heads": 4, "head_dim": 16,
    }
    assert [m["kind"] for m in session.modalities] == ["audio", "tag", "constant"]
    assert meta["omg.source"] == str(run_dir)
    pipe = OMG.from_pretrained(run_dir)
    normalizer = session.normalizer()
    torch.testing.assert_close(normalizer.mean, pipe.normalizer.mean)
    torch.testing.assert_close(normalizer.std, pipe.normalizer.std)


def test_onnxruntime_sampling_matches_pytorch(run_dir, exported, audio_dir):
    pipe = OMG.from_pretrained(run_dir)
    onnx_pipe = OMG.from_pretrained(run_dir, onnx=exported)
    music = str(audio_dir / "trumpet_loop_90bpm.ogg")
    torch_motion = pipe.generate(tag="walk", audio=music, seconds=2.0, seed=2, steps=STEPS)
    onnx_motion = onnx_pipe.generate(tag="walk", audio=music, seconds=2.0, seed=2, steps=STEPS)
    assert "onnxruntime" in onnx_motion.meta["acceleration"]
    np.testing.assert_allclose(onnx_motion.features_normalized, torch_motion.features_normalized, atol=1e-4)

    # batch and token count are dynamic: 3 branches x batch 2, and an unbatched-CFG run
    model = pipe.model
    g = torch.Generator().manual_seed(0)
    conditions = {
        HISTORY_KEY: Condition(torch.randn(2, 10, 125, generator=g), torch.ones(2, dtype=torch.bool)),
        "constant": Condition(torch.randn(2, 60, 3, generator=g), torch.ones(2, 60, dtype=torch.bool)),
        "tag": Condition(torch.randint(0, 4, (2, 1), generator=g), torch.ones(2, dtype=torch.bool)),
    }
    guidance = Guidance.per_modality({"constant": 2.0, "tag": 3.0})
    x_T = torch.randn(2, 60, 125, generator=g)
    reference = GuidedSampler(model).sample(conditions, guidance=guidance, num_inference_steps=STEPS, x_T=x_T)
    for batched in (True, False):
        result = GuidedSampler(model, AccelerationConfig(batched_cfg=batched), onnx=exported).sample(
            conditions, guidance=guidance, num_inference_steps=STEPS, x_T=x_T
        )
        torch.testing.assert_close(result.x0, reference.x0, atol=1e-4, rtol=0)
        assert result.stats.backend_calls == (STEPS if batched else 3 * STEPS)


def test_onnxruntime_with_the_dit_cache_matches_the_pytorch_cache(run_dir, exported):
    pipe = OMG.from_pretrained(run_dir)
    g = torch.Generator().manual_seed(3)
    conditions = {
        HISTORY_KEY: Condition(torch.randn(1, 10, 125, generator=g), torch.ones(1, dtype=torch.bool)),
        "constant": Condition(torch.randn(1, 60, 3, generator=g), torch.ones(1, 60, dtype=torch.bool)),
        "tag": Condition(torch.randint(0, 4, (1, 1), generator=g), torch.ones(1, dtype=torch.bool)),
    }
    x_T = torch.randn(1, 60, 125, generator=g)
    acceleration = AccelerationConfig(dit_cache=DiTCacheConfig())
    guidance = Guidance.global_scale(2.5)
    in_torch = GuidedSampler(pipe.model, acceleration).sample(
        conditions, guidance=guidance, num_inference_steps=50, x_T=x_T
    )
    in_ort = GuidedSampler(pipe.model, acceleration, onnx=exported).sample(
        conditions, guidance=guidance, num_inference_steps=50, x_T=x_T
    )
    assert in_ort.stats.skipped_calls == in_torch.stats.skipped_calls > 0
    assert in_ort.stats.backend_calls == in_torch.stats.backend_calls
    torch.testing.assert_close(in_ort.x0, in_torch.x0, atol=1e-4, rtol=0)


def test_onnx_backend_rejects_mismatches(plugin, run_dir, exported, tmp_path):
    pipe = OMG.from_pretrained(run_dir)
    with pytest.raises(ConfigError, match="cannot be combined with precision='bf16'"):
        GuidedSampler(pipe.model, AccelerationConfig(precision="bf16"), onnx=exported)
    with pytest.raises(ConfigError, match="cannot be combined with cache_context=False, compile"):
        GuidedSampler(pipe.model, AccelerationConfig(cache_context=False, compile=True), onnx=exported)
    with pytest.raises(ExportError, match="the model has"):
        GuidedSampler(OMGDenoiser("S", resolve_modalities(["tag"])), onnx=exported)
    with pytest.raises(ExportError, match="this model's modalities need"):
        GuidedSampler(OMGDenoiser("tiny", resolve_modalities(["tag"])), onnx=exported)  # no frame modality: no film input
    with pytest.raises(ExportError, match="no such ONNX file"):
        OnnxDenoiser(tmp_path / "missing.onnx")
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"not a protobuf")
    with pytest.raises(ExportError, match="cannot load it"):
        OnnxDenoiser(garbage)
    with pytest.raises(ConfigError, match="written as a .onnx file"):
        export_onnx(pipe.model, tmp_path / "model.bin")


def test_cli_export_errors_are_one_line(tmp_path, capsys):
    code = main(["export", "onnx", "--model", str(tmp_path / "nothing"), "--out", str(tmp_path / "x.onnx")])
    captured = capsys.readouterr()
    assert code == 2 and "no such checkpoint directory" in captured.err and "Traceback" not in captured.err


def test_gated_context_exports_and_matches_pytorch(tmp_path):
    """Vision's gated cross-attention reaches the ONNX graph as its own inputs; plans with and without it match."""
    from omg_core.plugins import get_modality

    torch.manual_seed(3)
    model = OMGDenoiser("tiny", resolve_modalities(["vision"])).eval()
    spec = get_modality("vision")
    config = model.modality_configs["vision"]
    path = tmp_path / "vision.onnx"
    report = export_onnx(model, path)
    assert report.inputs[-3:] == ["gated_keys", "gated_values", "gated_bias"] and report.max_abs_diff < 1e-4
    g = torch.Generator().manual_seed(1)
    vision = spec.preprocess(spec.example_input(config, 60, 30.0), config, horizon=60, fps=30.0)
    history = Condition(torch.randn(1, 10, 125, generator=g), torch.ones(1, dtype=torch.bool))
    x_T = torch.randn(1, 60, 125, generator=g)
    for conditions, guidance in (
        ({HISTORY_KEY: history, "vision": vision}, Guidance.global_scale(2.5)),  # null branch: all vision masked
        ({HISTORY_KEY: history}, Guidance.none()),  # no vision in the plan: zero-filled gated inputs
    ):
        reference = GuidedSampler(model).sample(conditions, guidance=guidance, num_inference_steps=STEPS, x_T=x_T)
        result = GuidedSampler(model, onnx=path).sample(conditions, guidance=guidance, num_inference_steps=STEPS, x_T=x_T)
        torch.testing.assert_close(result.x0, reference.x0, atol=1e-4, rtol=0)
