"""Batch dict -> Conditions for the trainer, and the small real dataset the train tests share.

The dataset is built with ``omg_core.data.build_dataset`` from four short
g1-moves clips (about 570 windows) with their captions and a human-reference
*proxy* per clip (22 points placed on the G1 itself by
``omg_modalities.human_ref.g1_proxy_human_joints``; there is no paired human
motion here), once per test session (the other ``test_train_*`` modules
import :func:`train_dataset_dir`).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from omg_core.diffusion import HISTORY_KEY
from omg_core.model import Condition, ModelInputError
from omg_core.model.denoiser import OMGDenoiser
from omg_core.motion.normalizer import Normalizer
from omg_core.train.batching import ConditionBuilder, FeatureRenormalizer
from omg_core.plugins import resolve_modalities

SHORT_CLIPS = ("M_ShortMove14", "M_ShortMove15", "B_HandsUp", "M_ShortMove16")
SOURCE_NAME = "g1-moves"
VAL_FRACTION = 0.25


def _split_seed(clips: tuple[str, ...]) -> int:
    """The first split seed that puts some but not all clips in val (the split hashes clip ids)."""
    from omg_core.data import split_of

    for seed in range(1000):
        splits = {split_of(f"{SOURCE_NAME}/{clip}", seed, VAL_FRACTION) for clip in clips}
        if splits == {"train", "val"}:
            return seed
    raise AssertionError("no split seed mixes train and val")


def build_train_dataset(root: Path, g1_moves_dir: Path) -> Path:
    """Build (once) the shared small dataset under ``root``; returns its directory."""
    out = root / "dataset"
    if (out / "manifest.json").exists():
        return out
    from omg_core.data import BuildOptions, build_dataset

    source = root / SOURCE_NAME
    source.mkdir(parents=True, exist_ok=True)
    for clip in SHORT_CLIPS:
        link = source / f"{clip}.csv"
        if not link.exists():
            os.symlink(g1_moves_dir / f"{clip}.csv", link)
        write_human_ref_proxy(link)
    options = BuildOptions(
        format="g1-csv",
        captions=g1_moves_dir / "captions.json",
        val_fraction=VAL_FRACTION,
        seed=_split_seed(SHORT_CLIPS),
    )
    build_dataset([source], out, options)
    return out


def write_human_ref_proxy(csv: Path) -> None:
    """``<clip>.human.npy`` (T, 22, 3) proxy joints at 30 FPS and the ``<clip>.sidecar.json`` naming it."""
    import json

    import numpy as np

    from omg_core.motion.io import load_motion
    from omg_modalities.human_ref import g1_proxy_human_joints

    motion = load_motion(csv)  # 30 FPS
    joints = g1_proxy_human_joints(motion.qpos.astype(np.float64)).astype(np.float32)  # (T, 22, 3)
    np.save(csv.with_suffix(".human.npy"), joints, allow_pickle=False)
    sidecar = {"human_ref": {"path": csv.with_suffix(".human.npy").name, "fps": motion.fps}}
    csv.with_name(f"{csv.stem}.sidecar.json").write_text(json.dumps(sidecar))


@pytest.fixture(scope="session")
def train_dataset_dir(tmp_path_factory, g1_moves_dir) -> Path:
    return build_train_dataset(tmp_path_factory.getbasetemp() / "omg-train-data", g1_moves_dir)


# --------------------------------------------------------------------------- tests


@pytest.fixture(scope="module")
def window_batch(train_dataset_dir):
    from omg_core.data import WindowDataset

    return WindowDataset(train_dataset_dir, split="train").get_batch(list(range(0, 80, 10)))  # 8 windows


def test_shared_dataset_has_both_splits_and_captions(train_dataset_dir):
    from omg_core.data import WindowDataset

    train, val = WindowDataset(train_dataset_dir, "train"), WindowDataset(train_dataset_dir, "val")
    assert len(train) > 300 and len(val) > 50
    batch = train.get_batch([0, len(train) - 1])
    assert all(batch["text"]) and batch["text_mask"].all()
    assert batch["human"].shape == (2, 60, 66) and batch["human_mask"].all()  # the human_ref plugin's signal


def test_history_and_future_become_the_history_condition_and_target(window_batch):
    batch = window_batch
    model = OMGDenoiser("tiny")
    conditions, future = ConditionBuilder(model)(batch, torch.device("cpu"))
    assert set(conditions) == {HISTORY_KEY}
    assert torch.equal(conditions[HISTORY_KEY].value, batch["history"])
    assert conditions[HISTORY_KEY].mask.all() and conditions[HISTORY_KEY].mask.shape == (8,)
    assert torch.equal(future, batch["future"])


def test_frame_tensor_modality_keeps_its_mask_and_missing_one_is_null(window_batch):
    batch = window_batch
    model = OMGDenoiser("tiny", resolve_modalities(["human_ref", "audio"]))
    batch = dict(batch)
    human = torch.randn(8, 60, 66)
    mask = torch.rand(8, 60) > 0.3
    batch["human_ref"], batch["human_ref_mask"] = human, mask
    conditions, _ = ConditionBuilder(model)(batch, torch.device("cpu"))
    assert torch.equal(conditions["human_ref"].value, human)
    assert torch.equal(conditions["human_ref"].mask, mask)
    # audio is not in the batch (and cannot be derived from motion): its null condition, shaped like a real one
    assert conditions["audio"].value.shape == (8, 60, 35)
    assert not conditions["audio"].mask.any()


def test_text_list_is_preprocessed_collated_and_masked(window_batch, tmp_path, g1_moves_dir, monkeypatch):
    from text_fixtures import build_tiny_t5, g1_moves_captions

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    encoder = build_tiny_t5(tmp_path / "t5", g1_moves_captions(g1_moves_dir))
    batch = window_batch
    model = OMGDenoiser("tiny", resolve_modalities([{"kind": "text", "encoder": str(encoder), "embed_dim": 32}]))
    batch = dict(batch)
    texts = list(batch["text"])
    texts[1] = ""  # no caption
    mask = torch.ones(8, dtype=torch.bool)
    mask[2] = False  # a caption the dataset marks invalid
    batch["text"], batch["text_mask"] = texts, mask
    builder = ConditionBuilder(model)
    conditions, _ = builder(batch, torch.device("cpu"))
    text = conditions["text"]
    valid_rows = text.mask.any(dim=1)
    assert valid_rows.tolist() == [True, False, False, True, True, True, True, True]
    spec, config = model.spec("text"), model.modality_configs["text"]
    alone = spec.preprocess(texts[0], config, horizon=60, fps=30.0)
    n = alone.value.shape[1]
    assert torch.equal(text.value[0, :n], alone.value[0])
    # the encoder honours the mask: masked samples get no tokens
    encoded = model.modality_modules["text"](text)
    assert not encoded.mask[1].any() and not encoded.mask[2].any() and encoded.mask[0].any()
    # tokenization is cached per caption
    assert texts[0] in builder._cache["text"]


def test_bad_batches_name_the_key_and_shape(window_batch):
    batch = window_batch
    model = OMGDenoiser("tiny", resolve_modalities(["human_ref"]))
    builder = ConditionBuilder(model)
    with pytest.raises(ModelInputError, match=r"missing 'future'"):
        builder({"history": batch["history"]}, torch.device("cpu"))
    with pytest.raises(ModelInputError, match=r"batch\['history'\]: expected \[B,10,125\], got \[8, 10, 124\]"):
        builder({"history": batch["history"][..., :124], "future": batch["future"]}, torch.device("cpu"))
    bad = dict(batch, human_ref=torch.zeros(8, 60, 66), human_ref_mask=torch.ones(8, 60))
    with pytest.raises(ModelInputError, match=r"human_ref_mask.*bool"):
        builder(bad, torch.device("cpu"))
    bad = dict(batch, human_ref=torch.zeros(5, 60, 66))
    with pytest.raises(ModelInputError, match=r"batch\['human_ref'\]: expected batch-first \[B=8"):
        builder(bad, torch.device("cpu"))


def test_renormalizer_maps_dataset_statistics_to_the_model_statistics():
    generator = torch.Generator().manual_seed(0)
    raw = torch.randn(4, 60, 125, generator=generator) * 3 + 1
    dataset_norm = Normalizer.from_data(raw[:2])
    model_norm = Normalizer.from_data(raw[2:])
    renormalize = FeatureRenormalizer(dataset_norm, model_norm)
    assert not renormalize.is_identity
    assert torch.allclose(renormalize(dataset_norm.normalize(raw)), model_norm.normalize(raw), atol=1e-5)
    assert FeatureRenormalizer(dataset_norm, dataset_norm).is_identity


def test_condition_builder_output_feeds_the_model(window_batch):
    batch = window_batch
    model = OMGDenoiser("tiny", resolve_modalities(["human_ref"]))
    conditions, future = ConditionBuilder(model)(batch, torch.device("cpu"))
    assert isinstance(conditions["human_ref"], Condition)
    out = model(future, torch.zeros(8, dtype=torch.long), conditions)
    assert out.shape == future.shape and torch.isfinite(out).all()
