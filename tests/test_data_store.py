"""The dataset directory: manifest and hashes, atomic and resumable builds, shards, splits, derived subsets."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from omg_core.data import (
    BuildOptions,
    DatasetError,
    DatasetIncompleteError,
    DatasetStore,
    Rejection,
    WindowDataset,
    build_dataset,
    ingest,
    split_of,
    subset_dataset,
)
from omg_core.data.store import partial_dir
from omg_core.motion.io import load_motion

CLIPS = ("M_ShortMove14", "M_ShortMove15", "B_HandsUp", "M_ShortMove16", "M_ShortMove12")


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory, g1_moves_dir: Path) -> Path:
    folder = tmp_path_factory.mktemp("src") / "moves"
    folder.mkdir()
    for clip in CLIPS:
        (folder / f"{clip}.csv").symlink_to(g1_moves_dir / f"{clip}.csv")
    return folder


def _options(g1_moves_dir: Path, **overrides) -> BuildOptions:
    fields = {"format": "g1-csv", "captions": g1_moves_dir / "captions.json", "val_fraction": 0.4, "seed": 1}
    return BuildOptions(**{**fields, **overrides})


@pytest.fixture(scope="module")
def built(folder: Path, tmp_path_factory: pytest.TempPathFactory, g1_moves_dir: Path) -> Path:
    out = tmp_path_factory.mktemp("built") / "dataset"
    build_dataset([folder], out, _options(g1_moves_dir))
    return out


def test_manifest_records_sources_options_and_every_file(built: Path, folder: Path, g1_moves_dir: Path) -> None:
    manifest = json.loads((built / "manifest.json").read_text())
    assert manifest["format"] == "omg-dataset" and manifest["complete"] is True
    assert manifest["omg_version"]
    assert manifest["build_options"]["val_fraction"] == 0.4 and manifest["build_options"]["seed"] == 1
    (source,) = manifest["sources"]
    assert source["format"] == "g1-csv" and source["num_files"] == len(CLIPS)
    for clip in CLIPS:
        digest = hashlib.sha256((g1_moves_dir / f"{clip}.csv").read_bytes()).hexdigest()
        assert source["files"][f"{clip}.csv"] == digest
    assert source["captions"]["sha256"] == hashlib.sha256((g1_moves_dir / "captions.json").read_bytes()).hexdigest()
    on_disk = {p.relative_to(built).as_posix() for p in built.rglob("*") if p.is_file()} - {"manifest.json"}
    assert set(manifest["files"]) == on_disk
    for name, record in manifest["files"].items():
        assert record["sha256"] == hashlib.sha256((built / name).read_bytes()).hexdigest()
        assert record["size"] == (built / name).stat().st_size
    assert manifest["robot"]["sha256"] == hashlib.sha256(Path(manifest["robot"]["mjcf"]).read_bytes()).hexdigest()
    assert not partial_dir(built).exists()


def test_shards_are_plain_memory_mapped_npy(built: Path, g1_moves_dir: Path) -> None:
    store = DatasetStore.open(built)
    qpos = np.load(built / "shards" / "qpos-00000.npy", mmap_mode="r", allow_pickle=False)
    assert isinstance(qpos, np.memmap) and qpos.dtype == np.float32 and qpos.shape[1] == 36
    for number, clip in enumerate(store.clip_ids):
        source = load_motion(g1_moves_dir / f"{clip.split('/')[1]}.csv").qpos
        np.testing.assert_array_equal(store.clip_array("qpos", number), source)
        assert store.clip_array("world", clip).shape == (source.shape[0], 125)
    meta = store.clips[0]
    for key in ("id", "source", "split", "fps", "frames", "captions", "category", "modalities", "files"):
        assert key in meta
    assert meta["category"] in {"karate", "bonus"} and len(meta["captions"]) == 2


def test_split_is_a_seeded_hash_of_the_clip(built: Path) -> None:
    store = DatasetStore.open(built)
    for meta in store.clips:
        assert meta["split"] == split_of(meta["group"], 1, 0.4)
    assert set(m["split"] for m in store.clips) == {"train", "val"}  # seed 1 puts clips in both
    assert split_of("moves/B_HandsUp", 1, 0.4) == split_of("moves/B_HandsUp", 1, 0.4)
    fractions = [split_of(f"clip-{i}", 0, 0.2) == "val" for i in range(4000)]
    assert 0.17 < np.mean(fractions) < 0.23
    train, val = WindowDataset(store, "train"), WindowDataset(store, "val")
    assert set(train.get_batch(np.arange(len(train)))["clip"]).isdisjoint(val.get_batch(np.arange(len(val)))["clip"])
    summary = store.summary()
    assert summary["splits"]["train"]["windows"] == len(train) and summary["splits"]["val"]["windows"] == len(val)


def test_a_damaged_or_half_built_dataset_does_not_load(built: Path, tmp_path: Path) -> None:
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(built, copy)
    DatasetStore.open(copy, verify="full")
    shard = copy / "shards" / "world-00000.npy"
    data = bytearray(shard.read_bytes())
    data[-100] ^= 0xFF  # same size, changed content near the end
    shard.write_bytes(bytes(data))
    with pytest.raises(DatasetIncompleteError, match="world-00000.npy: content differs"):
        DatasetStore.open(copy)
    DatasetStore.open(copy, verify="none")  # opt-out stays possible
    shard.write_bytes(bytes(data[:-10]))
    with pytest.raises(DatasetIncompleteError, match="truncated"):
        DatasetStore.open(copy)
    (copy / "manifest.json").unlink()
    with pytest.raises(DatasetIncompleteError, match="no manifest.json"):
        DatasetStore.open(copy)
    with pytest.raises(DatasetError, match="no such dataset"):
        DatasetStore.open(tmp_path / "missing")


def test_a_killed_build_leaves_nothing_loadable_and_resumes_from_its_cache(
    folder: Path, tmp_path: Path, g1_moves_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "resumed"
    real = ingest.prepare_clip
    calls = {"n": 0}

    def dies_on_the_third_clip(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt  # as if the process were killed mid-build
        return real(*args, **kwargs)

    monkeypatch.setattr(ingest, "prepare_clip", dies_on_the_third_clip)
    with pytest.raises(KeyboardInterrupt):
        build_dataset([folder], out, _options(g1_moves_dir))
    assert not out.exists() and partial_dir(out).is_dir()
    with pytest.raises(DatasetError, match="unfinished build"):
        DatasetStore.open(out)
    with pytest.raises(DatasetIncompleteError, match="unfinished build directory"):
        DatasetStore.open(partial_dir(out))

    monkeypatch.setattr(ingest, "prepare_clip", real)
    result = build_dataset([folder], out, _options(g1_moves_dir))
    assert (result.cached, result.processed) == (2, len(CLIPS) - 2)
    assert not partial_dir(out).exists()
    resumed = DatasetStore.open(out, verify="full")
    assert resumed.clip_ids == [f"moves/{c}" for c in sorted(CLIPS)]
    with pytest.raises(DatasetError, match="already exists"):
        build_dataset([folder], out, _options(g1_moves_dir))


def test_same_inputs_give_the_same_dataset_and_overwrite_replaces(
    built: Path, folder: Path, tmp_path: Path, g1_moves_dir: Path
) -> None:
    out = tmp_path / "again"
    build_dataset([folder], out, _options(g1_moves_dir))
    # byte for byte: no timestamp in the manifest, canonical safetensors headers (issue 21)
    files = sorted(path.relative_to(built) for path in built.rglob("*") if path.is_file())
    assert files == sorted(path.relative_to(out) for path in out.rglob("*") if path.is_file())
    for name in files:
        assert (built / name).read_bytes() == (out / name).read_bytes(), name
    result = build_dataset([folder], out, _options(g1_moves_dir, val_fraction=0.0), overwrite=True)
    assert result.summary["splits"]["val"]["clips"] == 0
    assert DatasetStore.open(out).manifest["build_options"]["val_fraction"] == 0.0


def test_many_small_shards_read_the_same_windows(built: Path, folder: Path, tmp_path: Path, g1_moves_dir: Path) -> None:
    out = tmp_path / "sharded"
    build_dataset([folder], out, _options(g1_moves_dir, shard_frames=1024))
    store = DatasetStore.open(out)
    assert store.num_shards >= 2 and len(set(store.clip_shard.tolist())) == store.num_shards
    one, many = WindowDataset(built), WindowDataset(store)
    idx = np.arange(0, len(one), 11)
    a, b = one.get_batch(idx), many.get_batch(idx)
    for key in ("history", "future", "qpos"):
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    assert a["clip"] == b["clip"]


def test_subset_dataset_reports_what_it_removes(built: Path, tmp_path: Path) -> None:
    store = DatasetStore.open(built)
    keep = store.clip_ids[1:4]
    fell = store.clip_ids[0]
    rejection = Rejection(
        fell, "moves", str(built), "sim_fall", f"{fell}: fell at frame 40 (root height 0.18 m)", frame=40
    )
    out = subset_dataset(built, tmp_path / "filtered", keep, rejected=[rejection], step="filter", details={"rule": "x"})
    derived = DatasetStore.open(out, verify="full")
    assert derived.clip_ids == keep
    assert [c["split"] for c in derived.clips] == [store.clips[store.clip_index[c]]["split"] for c in keep]
    report = derived.report()
    assert {(r.clip, r.kind) for r in report.rejected} == {(fell, "sim_fall"), (store.clip_ids[4], "filter")}
    parent = derived.manifest["derived_from"]
    assert parent["step"] == "filter" and parent["removed_clips"] == 2 and parent["details"] == {"rule": "x"}
    for clip in keep:
        np.testing.assert_array_equal(derived.clip_array("qpos", clip), store.clip_array("qpos", clip))
    assert len(derived.segments) == 3
    with pytest.raises(DatasetError, match="no such clips"):
        subset_dataset(built, tmp_path / "bad", ["moves/nope"])
