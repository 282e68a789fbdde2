"""Source readers: format detection, captions tables, qpos36 .npz folders, sidecars, duplicate clip ids."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from omg_core.data import BuildOptions, DatasetStore, SegmentOptions, SourceError, WindowDataset, build_dataset
from omg_core.data.sidecars import read_captions_file, resample_frames
from omg_core.data.sources import MotionFileSource, detect_source_format, open_source
from omg_core.motion.io import Motion, load_motion, save_motion

CLIP = "M_ShortMove15"  # 408 rows at 60 FPS -> 204 frames


def test_format_detection(tmp_path: Path, g1_moves_dir: Path) -> None:
    assert detect_source_format(g1_moves_dir / f"{CLIP}.csv") == "g1-csv"
    with pytest.raises(SourceError, match="both .csv and .npz"):
        detect_source_format(g1_moves_dir)  # it also holds an FK ground-truth .npz
    csvs = tmp_path / "csvs"
    csvs.mkdir()
    (csvs / f"{CLIP}.csv").symlink_to(g1_moves_dir / f"{CLIP}.csv")
    assert detect_source_format(csvs) == "g1-csv"
    (tmp_path / "lerobot" / "meta").mkdir(parents=True)
    (tmp_path / "lerobot" / "meta" / "info.json").write_text("{}")
    assert detect_source_format(tmp_path / "lerobot") == "lerobot"
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match="no motion files"):
        detect_source_format(tmp_path / "empty")
    with pytest.raises(SourceError, match="no such file"):
        detect_source_format(tmp_path / "missing")


def test_captions_tables(tmp_path: Path, g1_moves_dir: Path) -> None:
    real = read_captions_file(g1_moves_dir / "captions.json")
    assert len(real) == 52 and real[CLIP].category == "karate" and len(real[CLIP].captions) == 2
    simple = tmp_path / "simple.json"
    simple.write_text(json.dumps({"a": "one caption", "b": ["x", " ", "y "], "c": {"caption": "z"}}))
    table = read_captions_file(simple)
    assert (
        table["a"].captions == ("one caption",) and table["b"].captions == ("x", "y") and table["c"].captions == ("z",)
    )
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"a": {"captions": [1, 2]}}))
    with pytest.raises(SourceError, match=r"bad.json: 'a': field 'captions' must be a list of strings"):
        read_captions_file(bad)
    bad.write_text("{not json")
    with pytest.raises(SourceError, match="not valid JSON"):
        read_captions_file(bad)


def test_a_folder_uses_its_own_captions_json(tmp_path: Path, g1_moves_dir: Path) -> None:
    folder = tmp_path / "moves"
    folder.mkdir()
    (folder / f"{CLIP}.csv").symlink_to(g1_moves_dir / f"{CLIP}.csv")
    (folder / "captions.json").write_text(json.dumps({CLIP: {"captions": ["own caption"], "category": "k"}}))
    source = open_source(folder, BuildOptions(format="g1-csv"))
    assert isinstance(source, MotionFileSource)
    (item,) = source.items()
    assert item.clip_id == f"moves/{CLIP}" and item.extra["captions"] == ["own caption"]
    clip = source.load(item)
    assert clip.captions == ("own caption",) and clip.category == "k" and clip.num_frames == 204
    assert clip.meta["source_fps"] == 60.0


def test_qpos_npz_folders_resample_to_the_dataset_rate(tmp_path: Path, g1_moves_dir: Path) -> None:
    native = load_motion(g1_moves_dir / f"{CLIP}.csv", fps=None)  # 60 FPS
    folder = tmp_path / "npz"
    folder.mkdir()
    np.savez(folder / "at60.npz", qpos=native.qpos, fps=np.array(60.0))
    save_motion(folder / "motion30.npz", Motion(qpos=native.qpos[::2], fps=30.0))
    result = build_dataset([folder], tmp_path / "d", BuildOptions(format="qpos-npz", val_fraction=0.0))
    store = DatasetStore.open(result.path)
    assert store.clip_ids == ["npz/at60", "npz/motion30"]
    np.testing.assert_array_equal(store.clip_array("qpos", 0), native.qpos[::2])
    np.testing.assert_array_equal(store.clip_array("qpos", 1), native.qpos[::2])
    assert store.clips[0]["modalities"]["text"] is False
    batch = WindowDataset(store).get_batch([0])
    assert batch["text"] == [""] and not batch["text_mask"][0]


def test_sidecar_phrase_cuts_audio_reference_and_offset_human_reference(
    tmp_path: Path, g1_moves_dir: Path, audio_dir: Path
) -> None:
    folder = tmp_path / "moves"
    folder.mkdir()
    (folder / f"{CLIP}.csv").symlink_to(g1_moves_dir / f"{CLIP}.csv")
    human = np.random.default_rng(0).normal(size=(50, 22, 3)).astype(np.float32)  # 50 frames at 10 FPS = 5 s
    np.save(folder / "human.npy", human)
    sidecar = {
        "audio": {"path": str(audio_dir / "trumpet_loop_90bpm.ogg"), "offset_s": 0.25, "phrase_cuts": [2.6, 5.0]},
        "human_ref": {"path": "human.npy", "fps": 10.0, "offset_s": -1.0},
    }
    (folder / f"{CLIP}.sidecar.json").write_text(json.dumps(sidecar))
    result = build_dataset([folder], tmp_path / "d", BuildOptions(format="g1-csv", val_fraction=0.0))
    store = DatasetStore.open(result.path)
    meta = store.clips[0]
    assert meta["audio_ref"]["path"].endswith("trumpet_loop_90bpm.ogg") and meta["audio_ref"]["offset_s"] == 0.25
    assert "audio" not in meta["modalities"]["signals"]  # a reference, no precomputed features
    assert [(int(s), int(e)) for _, s, e, _ in store.segments] == [(0, 78), (78, 150)]  # cut at 2.6 s and 5.0 s
    assert [(d.start, d.end) for d in store.report().dropped_segments] == [(150, 204)]
    # Motion frame k at 30 FPS is human time k/30 - 1 s: valid from frame 30 to 30 + 49 * 3.
    mask = store.clip_array("human_mask", 0)
    assert mask.sum() == 148 and mask[30] and not mask[29] and mask[177] and not mask[178]
    np.testing.assert_allclose(store.clip_array("human", 0)[30 + 3 * 7], human[7].reshape(66), atol=1e-6)
    assert store.signals == {"human": 66}
    assert result.summary["signals"]["human"] == {"channels": 66, "clips": 1, "frames": 148}


def test_resample_frames_interpolates_and_masks() -> None:
    values = np.arange(10, dtype=np.float64)[:, None]  # (10, 1) at 10 FPS
    out, mask = resample_frames(values, 10.0, 20.0, 25, offset_s=0.0)
    np.testing.assert_allclose(out[:19, 0], np.arange(19) / 2.0)
    assert mask[:19].all() and not mask[19:].any() and not out[19:].any()


def test_segments_can_be_uniform(tmp_path: Path, g1_moves_dir: Path) -> None:
    options = BuildOptions(
        format="g1-csv", val_fraction=0.0, segment=SegmentOptions(mode="uniform", segment_seconds=3.0)
    )
    result = build_dataset([g1_moves_dir / f"{CLIP}.csv"], tmp_path / "d", options)
    store = DatasetStore.open(result.path)
    assert [(int(s), int(e)) for _, s, e, _ in store.segments] == [(0, 90), (90, 180)]
    assert result.summary["windows"] == 2 * 31  # 90 - 60 + 1 future starts per segment


def test_duplicate_clip_ids_are_reported(tmp_path: Path, g1_moves_dir: Path) -> None:
    folders = []
    for parent in ("a", "b"):
        folder = tmp_path / parent / "moves"
        folder.mkdir(parents=True)
        (folder / f"{CLIP}.csv").symlink_to(g1_moves_dir / f"{CLIP}.csv")
        folders.append(folder)
    result = build_dataset(folders, tmp_path / "d", BuildOptions(format="g1-csv", val_fraction=0.0))
    (rejection,) = result.report.rejected
    assert rejection.kind == "duplicate_clip" and str(folders[0]) in rejection.message
    assert result.summary["clips"] == 1
