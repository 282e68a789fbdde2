"""An imported official checkpoint computes what the official denoiser computes, case by case (≤ 1e-4).

Fixtures: ``../shared/official/checkpoint_tiny_film`` (a checkpoint written by the official training
stack) and ``denoiser_tiny_film`` (its denoiser's outputs on real windows). Every case of the fixture is
run through our production path: the import, our backbone, and the text / audio / human_ref plugins'
own encoders and adapters on the fixture's raw inputs.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from omg_core.conditioning import Condition, drop
from omg_core.motion.normalizer import Normalizer
from omg_core.official import export_official, import_official
from official_fixtures import load_table, text_condition, use_table

TOL = 1e-4


@pytest.fixture(scope="module")
def fixture(official_dir: Path) -> dict:
    folder = official_dir / "denoiser_tiny_film"
    spec = json.loads((folder / "denoiser_forward.json").read_text())
    with np.load(folder / "denoiser_forward.npz", allow_pickle=False) as data:
        arrays = {key: data[key] for key in data.files}
    return {"spec": spec, "arrays": arrays, "table": load_table(folder / "text_table.npz")}


@pytest.fixture(scope="module")
def imported(official_dir: Path, g1_models_dir: Path):
    ckpt = official_dir / "checkpoint_tiny_film" / "sstep=000010.ckpt"
    summary = json.loads((official_dir / "checkpoint_tiny_film" / "checkpoint_summary.json").read_text())
    heads = summary["tiny_config"]["denoiser"]["num_heads"] if "tiny_config" in summary else 4
    return import_official(ckpt, stats=g1_models_dir / "stats" / "g1_125d_stats.json", num_heads=heads)


def _conditions(imported, fixture) -> tuple[dict[str, Condition], dict]:
    a = fixture["arrays"]
    inputs = fixture["spec"]["inputs"]
    model = imported.model
    encoder = use_table(model, fixture["table"])
    normalizer: Normalizer = imported.normalizer
    valid = torch.from_numpy(a[inputs["valid_mask"]])
    history = normalizer.normalize(torch.from_numpy(a[inputs["history_features"]]))
    batch = history.shape[0]
    conditions = {
        "history": Condition(history, torch.ones(batch, dtype=torch.bool)),
        "text": text_condition(encoder, inputs["caption"], a[inputs["has_text"]]),
        "audio": Condition(
            torch.from_numpy(a[inputs["audio_features"]]), torch.from_numpy(a[inputs["mask.has_audio"]]) & valid
        ),
        "human_ref": Condition(
            torch.from_numpy(a[inputs["human_motion"]]), torch.from_numpy(a[inputs["mask.has_human_motion"]]) & valid
        ),
    }
    return conditions, {"valid": valid, "x": torch.from_numpy(a[inputs["x"]])}


def _case_conditions(name: str, conditions: dict[str, Condition]) -> dict[str, Condition] | None:
    """Our conditions for an official case (None: the history-free case, run on the backbone)."""
    batch = conditions["history"].batch_size
    off = torch.zeros(batch, dtype=torch.bool)
    keep = {
        "full": ("text", "audio", "human_ref"),
        "per_frame_timesteps": ("text", "audio", "human_ref"),
        "no_valid_mask": ("text", "audio", "human_ref"),
        "null": (),
        "text_branch": ("text",),
        "audio_branch": ("audio",),
        "human_branch": ("human_ref",),
    }
    if name in keep:
        return {
            key: condition if key == "history" or key in keep[name] else drop(condition, off)
            for key, condition in conditions.items()
        }
    if name == "no_frame_keys":  # only text and history keys: no frame modality at all
        return {key: conditions[key] for key in ("history", "text")}
    if name == "history_only":
        return {"history": conditions["history"]}
    if name == "empty_conditions":
        return None
    raise KeyError(name)


def test_every_fixture_case_matches(imported, fixture) -> None:
    a, spec = fixture["arrays"], fixture["spec"]
    conditions, extra = _conditions(imported, fixture)
    model = imported.model
    cases = spec["cases"]
    assert set(cases) >= {
        "full", "null", "text_branch", "audio_branch", "human_branch", "no_frame_keys", "history_only",
        "empty_conditions", "per_frame_timesteps", "no_valid_mask",
    }
    worst = {}
    with torch.no_grad():
        for name, case in cases.items():
            t = torch.from_numpy(a[case["timesteps"]])
            valid = None if case["valid_mask"] is None else torch.from_numpy(a[case["valid_mask"]])
            ours = _case_conditions(name, conditions)
            if ours is None:
                backbone = model.backbone
                cache = backbone.encode_context(None, batch_size=extra["x"].shape[0])
                out = backbone.denoise(extra["x"], t, cache, frame_valid=valid)
            else:
                out = model(extra["x"], t, ours, frame_valid=valid)
            expected = a[case["output"]]
            worst[name] = float(np.abs(out.numpy() - expected).max())
    assert max(worst.values()) <= TOL, worst


def test_intermediates_match(imported, fixture) -> None:
    a, spec = fixture["arrays"], fixture["spec"]
    conditions, _ = _conditions(imported, fixture)
    model = imported.model
    inter = spec["intermediates"]
    with torch.no_grad():
        normalized = conditions["history"].value
        assert np.abs(normalized.numpy() - a[inter["history_features_norm"]]).max() <= 1e-5
        projector = model.backbone.history_mlp[:4](normalized)  # the release's history_projector
        assert np.abs(projector.numpy() - a[inter["history_projector_out"]]).max() <= TOL
        audio = model.modality_modules["audio"].encoder(conditions["audio"])
        assert np.abs(audio.numpy() - a[inter["audio_embedder_out"]]).max() <= TOL
        human = model.modality_modules["human_ref"].encoder(conditions["human_ref"])
        assert np.abs(human.numpy() - a[inter["human_motion_embedder_out"]]).max() <= TOL


def test_import_reads_the_architecture_and_counts(imported, official_dir: Path) -> None:
    summary = json.loads((official_dir / "checkpoint_tiny_film" / "checkpoint_summary.json").read_text())
    assert imported.model.num_parameters() == summary["num_parameters"]
    cfg = imported.config
    assert cfg.sampling_profile == "official" and cfg.feature_codec == "official-rot6d-rows"
    assert sorted(m.kind for m in cfg.modalities) == ["audio", "human_ref", "text"]
    assert cfg.backbone.qk_norm == "l2" and cfg.backbone.block_order == "cross_self"
    assert imported.report["tensors_imported"] == len(summary["state_dict"])


def test_export_round_trip_is_exact(imported, official_dir: Path, tmp_path: Path) -> None:
    source = official_dir / "checkpoint_tiny_film" / "sstep=000010.ckpt"
    out = export_official(imported.model, tmp_path / "sstep=000010.ckpt", global_step=10)
    original = torch.load(source, map_location="cpu", weights_only=True)
    written = torch.load(out, map_location="cpu", weights_only=True)
    assert list(written["state_dict"]) == list(original["state_dict"])
    for key, tensor in original["state_dict"].items():
        assert torch.equal(written["state_dict"][key], tensor), key
    assert written["omg_model_architecture"] == original["omg_model_architecture"]
    with np.load(official_dir / "checkpoint_tiny_film" / "state_dict.npz", allow_pickle=False) as plain:
        assert set(plain.files) == set(written["state_dict"])


def test_a_t5_trained_checkpoints_frozen_encoder_keys_are_dropped(official_dir: Path, g1_models_dir: Path, tmp_path: Path, imported) -> None:
    """A real T5-trained checkpoint also holds the frozen t5-base as text_encoder.* (100 keys): dropped on purpose.

    The text plugin loads the same t5-base from --text-encoder (the release never trains it: requires_grad off), so
    copying 134 M frozen values into our checkpoint would only duplicate it. The tensors here are zero-stride views
    of one zero (their names and shapes are the release's; their storage is a single value).
    """
    folder = official_dir / "checkpoint_tiny_film"
    listed = json.loads((folder / "t5_base_text_encoder_keys.json").read_text())["keys"]
    checkpoint = torch.load(folder / "sstep=000010.ckpt", map_location="cpu", weights_only=True)
    for key, shape in listed.items():
        checkpoint["state_dict"][key] = torch.zeros(()).expand(shape)
    path = tmp_path / "with_t5.ckpt"
    torch.save(checkpoint, path)
    stats = g1_models_dir / "stats" / "g1_125d_stats.json"
    result = import_official(path, stats=stats, num_heads=4)
    assert result.report["dropped_frozen_encoder_tensors"] == len(listed) == 100
    for (key, a), b in zip(result.model.state_dict().items(), imported.model.state_dict().values()):
        assert torch.equal(a, b), key
    checkpoint["state_dict"]["denoiser.surprise.weight"] = torch.zeros(2)
    torch.save(checkpoint, path)
    with pytest.raises(Exception, match=r"unexpected denoiser\.surprise\.weight \[2\]"):
        import_official(path, stats=stats, num_heads=4)
