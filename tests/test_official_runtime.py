"""An imported official checkpoint is a normal omg model: CLI import, generate, stream, ONNX, fine-tune, export.

The fixture checkpoint (``../shared/official/checkpoint_tiny_film``) is imported through ``omg import
official`` with a tiny offline T5 of t5-base's width (768) standing in for t5-base as ``--text-encoder``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from test_train_batching import train_dataset_dir  # noqa: F401  (shared session fixture)
from text_fixtures import build_tiny_t5, g1_moves_captions

from omg_core.cli.main import main
from omg_core.model.pretrained import load_pretrained
from omg_core.runtime import OMG
from omg_core.runtime.export import onnx_available

T5_WIDTH = 768


@pytest.fixture(scope="module")
def imported_dir(tmp_path_factory, official_dir: Path, g1_models_dir: Path, g1_moves_dir: Path) -> Path:
    root = tmp_path_factory.mktemp("official")
    t5 = build_tiny_t5(root / "t5-768", g1_moves_captions(g1_moves_dir), width=T5_WIDTH)
    out = root / "imported"
    code = main([
        "import", "official", str(official_dir / "checkpoint_tiny_film" / "sstep=000010.ckpt"), "--out", str(out),
        "--stats", str(g1_models_dir / "stats" / "g1_125d_stats.json"), "--num-heads", "4",
        "--text-encoder", str(t5), "--json",
    ])
    assert code == 0
    return out


def test_import_writes_a_checkpoint_with_the_official_profile(imported_dir: Path, capsys) -> None:
    model, normalizer, config = load_pretrained(imported_dir)
    assert config.sampling_profile == "official" and config.metadata["official"]["global_step"] == 10
    assert sorted(model.modality_names) == ["audio", "human_ref", "text"]
    assert normalizer is not None and not normalizer.has_range
    text = model.modality_configs["text"]
    assert text.null_prompt == "" and text.embed_dim == T5_WIDTH and Path(text.encoder).is_dir()


def test_import_errors_name_the_problem(tmp_path: Path, official_dir: Path, g1_models_dir: Path, capsys) -> None:
    ckpt = official_dir / "checkpoint_tiny_film" / "sstep=000010.ckpt"
    stats = g1_models_dir / "stats" / "g1_125d_stats.json"
    cases = [
        (["--exp", "50m"], "--exp 50m is a 512-wide, 10-layer denoiser"),
        (["--text-encoder", str(tmp_path / "nope")], "not a model directory"),
        (["--bogus", "1"], "unknown option '--bogus'"),
    ]
    for extra, message in cases:
        code = main(["import", "official", str(ckpt), "--out", str(tmp_path / "x"), "--stats", str(stats), "--num-heads", "4", *extra])
        assert code == 2 and message in capsys.readouterr().err, extra
    assert not (tmp_path / "x").exists()
    # A state dict with a mis-shaped and a missing key: both named, nothing written.
    checkpoint = torch.load(ckpt, map_location="cpu", weights_only=True)
    checkpoint["state_dict"]["denoiser.layers.1.ff.0.weight"] = torch.zeros(3, 3)
    del checkpoint["state_dict"]["history_projector.3.bias"]
    broken = tmp_path / "broken.ckpt"
    torch.save(checkpoint, broken)
    code = main(["import", "official", str(broken), "--out", str(tmp_path / "y"), "--stats", str(stats), "--num-heads", "4"])
    err = capsys.readouterr().err
    assert code == 2 and "denoiser.layers.1.ff.0.weight: shape [3, 3], expected [256, 64]" in err
    assert "missing history_projector.3.bias (expected [64])" in err and not (tmp_path / "y").exists()


def test_generate_with_every_modality_and_their_composition(imported_dir: Path, tmp_path: Path, audio_dir: Path, human_dir: Path, capsys) -> None:
    human = human_dir / "mocap_climb_seq_1_joint_positions_f0-2422.npy"
    runs = {
        "text": ["--text", "a karate front kick"],
        "audio": ["--audio", str(audio_dir / "brahms_hungarian_dance_5.ogg")],
        "human_ref": ["--human-ref", str(human), "--human-ref-fps", "120"],
        "all": ["--text", "a dance", "--audio", str(audio_dir / "vibe_ace.ogg"), "--human-ref", str(human),
                "--human-ref-fps", "120", "--guidance", "text=3,audio=1.5,human_ref=2"],
    }
    for name, args in runs.items():
        out = tmp_path / f"{name}.npz"
        code = main(["generate", "--model", str(imported_dir), "--seconds", "2.5", "--steps", "8", "--out", str(out), "--json", *args])
        report = json.loads(capsys.readouterr().out)
        assert code == 0, name
        with np.load(out, allow_pickle=False) as motion:
            qpos = motion["qpos"]
            meta = json.loads(str(motion["meta"]))
        assert qpos.shape == (75, 36) and np.isfinite(qpos).all(), name
        assert meta["sampling_profile"] == "official" and meta["seam_blend_frames"] == 0 and not meta["clip_x0"]
        assert report["frames"] == 75


def test_stream_and_the_omg_profile_on_request(imported_dir: Path) -> None:
    pipe = OMG.from_pretrained(imported_dir)
    chunks = list(pipe.stream(conditions={"text": "walk forward"}, seconds=1.0, steps=4))
    assert sum(chunk.num_executed for chunk in chunks) == 30 and all(np.isfinite(c.executed_qpos).all() for c in chunks)
    ours = OMG.from_pretrained(imported_dir, sampling_profile="omg")
    assert ours.profile.name == "omg" and ours.seam_blend_frames == 8


def test_the_same_seed_gives_the_same_motion(imported_dir: Path) -> None:
    pipe = OMG.from_pretrained(imported_dir)
    a = pipe.generate(text="turn around", seconds=2.0, seed=5, steps=6)
    b = pipe.generate(text="turn around", seconds=2.0, seed=5, steps=6)
    np.testing.assert_array_equal(a.qpos, b.qpos)


@pytest.mark.skipif(not onnx_available()[0], reason="needs the onnx extra (onnx, onnxruntime, onnxscript)")
def test_onnx_export_and_onnxruntime_sampling_on_the_official_architecture(imported_dir: Path, tmp_path: Path, capsys) -> None:
    path = tmp_path / "official.onnx"
    assert main(["export", "onnx", "--model", str(imported_dir), "--out", str(path), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["max_abs_diff_vs_torch"] < 1e-4
    torch_motion = OMG.from_pretrained(imported_dir).generate(text="a dance", seconds=2.0, seed=1, steps=6)
    onnx_motion = OMG.from_pretrained(imported_dir, onnx=path).generate(text="a dance", seconds=2.0, seed=1, steps=6)
    assert np.abs(torch_motion.qpos - onnx_motion.qpos).max() < 1e-3


def test_finetune_a_new_modality_starts_bit_identical(imported_dir: Path, tmp_path: Path, capsys, train_dataset_dir) -> None:  # noqa: F811
    run = tmp_path / "pico"
    code = main([
        "finetune", "--modality", "pico", "--from", str(imported_dir), "--data", str(train_dataset_dir), "--out", str(run),
        "--steps", "2", "--batch-size", "4", "--json", "--set", "precision=fp32", "--set", "lr_schedule.warmup_steps=1",
        "--set", "checkpoint.every=100", "--set", "validation.max_batches=1",
    ])
    summary = json.loads(capsys.readouterr().out)
    assert code == 0
    assert summary["extra"]["finetune"]["added"] and summary["extra"]["finetune"]["step0_max_abs_change"] == 0.0
    tuned, _, config = load_pretrained(run)
    assert "pico" in tuned.modality_names and config.sampling_profile == "official"
    assert config.backbone.block_order == "cross_self"


def test_export_back_loads_strictly_as_the_release_names_it(imported_dir: Path, tmp_path: Path, official_dir: Path, capsys) -> None:
    out = tmp_path / "back.ckpt"
    assert main(["export", "official", str(imported_dir), "--out", str(out), "--json"]) == 0
    written = torch.load(out, map_location="cpu", weights_only=True)
    original = torch.load(official_dir / "checkpoint_tiny_film" / "sstep=000010.ckpt", map_location="cpu", weights_only=True)
    assert list(written["state_dict"]) == list(original["state_dict"])
    assert all(torch.equal(written["state_dict"][k], v) for k, v in original["state_dict"].items())
    assert written["omg_model_architecture"] == original["omg_model_architecture"] and written["global_step"] == 10


@pytest.mark.skipif(not onnx_available()[0], reason="needs the onnx extra (onnx, onnxruntime, onnxscript)")
def test_onnx_in_the_official_abi_reproduces_the_official_denoiser(imported_dir: Path, tmp_path: Path, official_dir: Path, capsys) -> None:
    """--abi official: the release's step inputs and metadata; on the fixture's inputs its output is the official one."""
    import onnxruntime as ort

    path = tmp_path / "step.onnx"
    assert main(["export", "onnx", "--model", str(imported_dir), "--out", str(path), "--abi", "official", "--batch-size", "3", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["tensorrt_blocked_ops"] == [] and report["max_abs_diff_vs_torch"] < 1e-4
    metadata = json.loads(Path(str(path) + ".meta.json").read_text())
    import onnx

    embedded = {p.key: p.value for p in onnx.load(path).metadata_props}
    assert json.loads(embedded["omg_export_metadata"]) == metadata
    assert metadata["format"] == "omg.denoiser_step" and metadata["use_audio"] and metadata["use_human_motion"]
    assert metadata["sample_timestep_map"][:3] == [0, 20, 41] and metadata["text_dim"] == 768
    folder = official_dir / "denoiser_tiny_film"
    spec = json.loads((folder / "denoiser_forward.json").read_text())
    with np.load(folder / "denoiser_forward.npz", allow_pickle=False) as data:
        a = {key: data[key] for key in data.files}
    inputs, case = spec["inputs"], spec["cases"]["no_valid_mask"]
    conditions = case["conditions"]
    feeds = {
        "x": a[inputs["x"]],
        "timesteps": np.repeat(a[case["timesteps"]][:, None], 60, axis=1),
        "valid_mask": np.ones((3, 60), dtype=bool),
        "history_features": a[inputs["history_features"]],
        "text_context": a[conditions["text_context"]],
        "text_mask": a[conditions["text_mask"]],
        "audio_features": a[inputs["audio_features"]],
        "audio_mask": a[conditions["audio_mask"]],
        "human_motion": a[inputs["human_motion"]],
        "human_motion_mask": a[conditions["human_motion_mask"]],
    }
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    pred = session.run(["pred"], {name: feeds[name] for name in report["inputs"]})[0]
    assert np.abs(pred - a[case["output"]]).max() <= 1e-4
