"""Training windows from a built dataset: the batch contract, exact features, modalities, captions, loaders.

The dataset is built from three short real g1-moves clips. One of them gets a
sidecar with text spans, precomputed audio features (the paper's 35-D features
of a real recording, ``omg_modalities.audio``) and a human reference: the
22-joint human *proxy* computed by FK from the clip itself (there is no paired
human motion; see ../shared/data/README.md).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, Subset

from omg_core.data import BuildOptions, WindowDataset, build_dataset, collate_windows
from omg_core.motion import features
from omg_core.motion.g1 import G1
from omg_core.motion.io import load_motion

CLIPS = ("M_ShortMove14", "M_ShortMove15", "B_HandsUp")
ANNOTATED = "M_ShortMove14"  # 393 rows at 60 FPS -> 197 frames
AUDIO_FRAMES = 150


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory, g1_moves_dir: Path, audio_dir: Path) -> dict:
    from omg_modalities.audio.features import extract_features
    from omg_modalities.audio.io import read_audio
    from omg_modalities.human_ref.proxy import g1_proxy_human_joints

    folder = tmp_path_factory.mktemp("src") / "moves"
    folder.mkdir()
    for clip in CLIPS:
        (folder / f"{clip}.csv").symlink_to(g1_moves_dir / f"{clip}.csv")
    native = load_motion(g1_moves_dir / f"{ANNOTATED}.csv", fps=None)  # 60 FPS
    joints = g1_proxy_human_joints(native.qpos.astype(np.float64), G1.load()).astype(np.float32)  # (T60, 22, 3)
    np.save(folder / f"{ANNOTATED}.human.npy", joints)
    signal, rate = read_audio(audio_dir / "brahms_hungarian_dance_5.ogg")
    audio = extract_features(signal, rate, fps=30.0)[:AUDIO_FRAMES]  # (150, 35)
    np.save(folder / f"{ANNOTATED}.audio.npy", audio)
    sidecar = {
        "text": [
            {"start": 0.0, "end": 3.0, "captions": ["step forward", "walk ahead", "advance"]},
            {"start": 4.0, "end": 6.5, "caption": "a karate kick"},
        ],
        "audio": {
            "path": str(audio_dir / "brahms_hungarian_dance_5.ogg"),
            "offset_s": 1.5,
            "features": f"{ANNOTATED}.audio.npy",
        },
        "human_ref": {"path": f"{ANNOTATED}.human.npy", "fps": 60.0},
    }
    (folder / f"{ANNOTATED}.sidecar.json").write_text(json.dumps(sidecar))
    return {"folder": folder, "joints60": joints, "audio": audio}


@pytest.fixture(scope="module")
def dataset_dir(source: dict, tmp_path_factory: pytest.TempPathFactory, g1_moves_dir: Path) -> Path:
    out = tmp_path_factory.mktemp("built") / "dataset"
    options = BuildOptions(format="g1-csv", captions=g1_moves_dir / "captions.json", val_fraction=0.0)
    build_dataset([source["folder"]], out, options)
    return out


@pytest.fixture(scope="module")
def dataset(dataset_dir: Path) -> WindowDataset:
    return WindowDataset(dataset_dir, split="train")


def _all(dataset: WindowDataset) -> dict:
    return dataset.get_batch(np.arange(len(dataset)))


def test_batch_contract(dataset: WindowDataset) -> None:
    batch = dataset.get_batch([0, 7, len(dataset) - 1, 3, 100])
    expected = {
        "history": ((5, 10, 125), torch.float32),
        "future": ((5, 60, 125), torch.float32),
        "qpos": ((5, 70, 36), torch.float32),
        "anchor_qpos": ((5, 36), torch.float32),
        "text_mask": ((5,), torch.bool),
        "audio": ((5, 60, 35), torch.float32),
        "audio_mask": ((5, 60), torch.bool),
        "human": ((5, 60, 66), torch.float32),  # the human_ref plugin's recorded signal, world frame
        "human_mask": ((5, 60), torch.bool),
        "start": ((5,), torch.int64),
    }
    for key, (shape, dtype) in expected.items():
        assert tuple(batch[key].shape) == shape and batch[key].dtype == dtype, key
    for key in ("text", "clip", "source"):
        assert isinstance(batch[key], list) and len(batch[key]) == 5 and all(isinstance(v, str) for v in batch[key])
    assert set(batch) == set(expected) | {"text", "clip", "source"}
    torch.testing.assert_close(batch["anchor_qpos"], batch["qpos"][:, 9], rtol=0, atol=0)
    assert batch["source"] == ["moves"] * 5


def test_features_are_normalized_encode_of_the_raw_window(dataset: WindowDataset, g1_moves_dir: Path) -> None:
    rng = np.random.default_rng(0)
    idx = rng.choice(len(dataset), 48, replace=False)
    batch = dataset.get_batch(idx)
    motion = torch.cat([batch["history"], batch["future"]], dim=1)  # (B, 70, 125)
    expected = features.encode(batch["qpos"].double(), 9, G1.load())
    restored = dataset.normalizer.denormalize(motion).double()
    assert (restored - expected).abs().max().item() < 3e-5
    sources = {clip: load_motion(g1_moves_dir / f"{clip}.csv").qpos for clip in CLIPS}
    _, _, segment = dataset.locate(idx)
    for b, (clip, start) in enumerate(zip(batch["clip"], batch["start"].tolist())):
        first = int(dataset.store.segments[segment[b], 1])
        frames = np.maximum(np.arange(start, start + 70), first)  # history clamped at the segment's start
        window = sources[clip.split("/")[1]][frames]
        np.testing.assert_array_equal(batch["qpos"][b].numpy(), window)
    raw = WindowDataset(dataset.store, normalize=False).get_batch(idx)
    unnormalized = torch.cat([raw["history"], raw["future"]], dim=1).double()
    assert (unnormalized - expected).abs().max().item() < 3e-5
    assert abs(motion.mean().item()) < 0.5  # normalized: roughly centred


def test_windows_are_exhaustive_and_never_cross_a_segment(dataset: WindowDataset) -> None:
    store = dataset.store
    segments = store.segments
    expected = int(sum(max(0, end - start - 59) for _, start, end, _ in segments))  # future starts
    assert len(dataset) == expected
    batch = _all(dataset)
    pairs = list(zip(batch["clip"], batch["start"].tolist()))
    assert len(set(pairs)) == len(pairs)
    for clip, start in pairs:
        number = store.clip_index[clip]
        future = start + 10
        inside = [(s, e) for c, s, e, _ in segments if c == number and s <= future and future + 60 <= e]
        assert inside, (clip, start)
    # The annotated clip: spans [0, 90) and [120, 195); the 30- and 2-frame gaps are dropped.
    annotated = store.clip_index[f"moves/{ANNOTATED}"]
    assert [(int(s), int(e)) for c, s, e, _ in segments if c == annotated] == [(0, 90), (120, 195)]
    report = store.report()
    dropped = [(d.start, d.end) for d in report.dropped_segments if d.clip == f"moves/{ANNOTATED}"]
    assert dropped == [(90, 120), (195, 197)]


def test_captions_follow_segments_and_are_chosen_deterministically(dataset: WindowDataset, g1_moves_dir: Path) -> None:
    captions = json.loads((g1_moves_dir / "captions.json").read_text())
    batch = _all(dataset)
    first_span = {"step forward", "walk ahead", "advance"}
    seen: set[str] = set()
    for clip, start, text, mask in zip(batch["clip"], batch["start"].tolist(), batch["text"], batch["text_mask"]):
        name = clip.split("/")[1]
        assert bool(mask) and text
        if name == ANNOTATED:
            if start + 70 <= 90:
                assert text in first_span
                seen.add(text)
            else:
                assert start + 10 >= 120 and text == "a karate kick"
        else:
            assert text in captions[name]["captions"]
    assert seen == first_span  # every caption of a segment gets used
    again = _all(dataset)
    assert again["text"] == batch["text"]
    dataset.set_epoch(1)
    try:
        assert _all(dataset)["text"] != batch["text"]
    finally:
        dataset.set_epoch(0)
    drawn = [
        WindowDataset(dataset.store, generator=torch.Generator().manual_seed(3)).get_batch(np.arange(40))["text"]
        for _ in range(2)
    ]
    assert drawn[0] == drawn[1]


def test_audio_and_human_ref_are_aligned_with_the_future(dataset: WindowDataset, source: dict) -> None:
    from omg_core.model.conditioning import Condition
    from omg_core.plugins import get_modality
    from omg_core.plugins.spec import MotionWindow
    from omg_modalities.human_ref.canonical import human_ref_features

    batch = _all(dataset)
    spec = get_modality("human_ref")  # the stored world-frame joints become its canonical condition
    window = MotionWindow(batch["qpos"], batch["anchor_qpos"], history_len=10, fps=30.0)
    human_ref = spec.from_signals(
        {"human": Condition(batch["human"], batch["human_mask"])}, window, spec.default_config()
    )
    joints30 = torch.from_numpy(source["joints60"][::2].astype(np.float64))  # 60 -> 30 FPS lands on every 2nd frame
    audio = source["audio"]
    annotated = [b for b, clip in enumerate(batch["clip"]) if clip.endswith(ANNOTATED)]
    others = [b for b, clip in enumerate(batch["clip"]) if not clip.endswith(ANNOTATED)]
    assert annotated and others
    for b in annotated:
        future = np.arange(batch["start"][b].item() + 10, batch["start"][b].item() + 70)
        valid = future < AUDIO_FRAMES
        np.testing.assert_array_equal(batch["audio_mask"][b].numpy(), valid)
        np.testing.assert_allclose(batch["audio"][b].numpy()[valid], audio[future[valid]], rtol=0, atol=0)
        assert not batch["audio"][b].numpy()[~valid].any()
        assert batch["human_mask"][b].all() and human_ref.mask[b].all()
        assert (batch["human"][b].double() - joints30[future].reshape(60, 66)).abs().max().item() < 1e-5
        expected = human_ref_features(joints30[future], batch["anchor_qpos"][b].double())
        assert (human_ref.value[b].double() - expected).abs().max().item() < 1e-5
    assert not batch["audio_mask"][others].any() and not batch["human_mask"][others].any()
    assert not batch["audio"][others].any() and not batch["human"][others].any()
    assert not human_ref.value[others].any()


def test_single_items_collate_to_the_batch(dataset: WindowDataset) -> None:
    idx = [5, 60, 211]
    batched = dataset.get_batch(idx)
    items = [dataset[i] for i in idx]
    assert isinstance(items[0]["text"], str) and items[0]["history"].shape == (10, 125)
    stacked = collate_windows(items)
    for key, value in batched.items():
        if isinstance(value, torch.Tensor):
            torch.testing.assert_close(stacked[key], value, rtol=0, atol=0)
        else:
            assert stacked[key] == value
    assert collate_windows(batched) == batched
    with pytest.raises(IndexError, match="out of range"):
        dataset.get_batch([len(dataset)])


def test_dataloader_with_workers_and_subsets(dataset: WindowDataset) -> None:
    order = list(range(0, len(dataset), 7))
    loader = DataLoader(dataset, batch_size=16, sampler=order, num_workers=2, collate_fn=dataset.collate)
    batches = list(loader)
    assert sum(len(b["clip"]) for b in batches) == len(order)
    reference = dataset.get_batch(order[:16])
    torch.testing.assert_close(batches[0]["future"], reference["future"], rtol=0, atol=0)
    assert batches[0]["text"] == reference["text"]

    subset = Subset(dataset, order)
    through = next(iter(DataLoader(subset, batch_size=16, collate_fn=collate_windows)))
    torch.testing.assert_close(through["history"], reference["history"], rtol=0, atol=0)
    shuffled = next(iter(dataset.loader(batch_size=32, shuffle=True)))
    assert shuffled["future"].shape == (32, 60, 125)


def test_normalizer_holds_the_statistics_of_every_training_window(dataset: WindowDataset) -> None:
    qpos = _all(dataset)["qpos"].double()  # (N, 70, 36)
    encoded = features.encode(qpos, 9, G1.load()).reshape(-1, 125)  # (N * 70, 125)
    normalizer = dataset.normalizer
    np.testing.assert_allclose(normalizer.mean.numpy(), encoded.mean(0).numpy(), atol=2e-5)
    np.testing.assert_allclose(normalizer.raw_std.numpy(), encoded.std(0, unbiased=False).numpy(), atol=2e-5)
    assert normalizer.count == encoded.shape[0]
    # ... and their range, which generation clips each step's x0 to (clip_x0)
    np.testing.assert_allclose(normalizer.low.numpy(), encoded.min(0).values.numpy(), atol=2e-5)
    np.testing.assert_allclose(normalizer.high.numpy(), encoded.max(0).values.numpy(), atol=2e-5)

    # A normalizer of the same data without its range (an older checkpoint) gets exactly that range back.
    from omg_core.data.errors import DatasetError
    from omg_core.data.windows import normalizer_with_data_range
    from omg_core.motion.normalizer import Normalizer

    bare = Normalizer(normalizer.mean, normalizer.raw_std, count=normalizer.count)
    restored = normalizer_with_data_range(bare, dataset.store)
    torch.testing.assert_close(restored.low, normalizer.low, rtol=0, atol=0)
    torch.testing.assert_close(restored.high, normalizer.high, rtol=0, atol=0)
    with pytest.raises(DatasetError, match="not the data this normalizer was computed from"):
        normalizer_with_data_range(Normalizer(normalizer.mean + 0.01, normalizer.raw_std), dataset.store)
    assert dataset.store.manifest["normalizer"] == {"split": "train", "windows": len(dataset), "frames": len(encoded)}
