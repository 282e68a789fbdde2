"""Recorded signals in datasets (omg_core.plugins.signals): older datasets, non-resampled signals, bad sidecars."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from test_train_batching import train_dataset_dir  # noqa: F401  (shared session fixture)

from omg_core.data import BuildOptions, DatasetStore, WindowDataset, build_dataset
from omg_core.data.manifest import manifest_digest
from omg_core.data.store import file_record
from omg_core.testing import registered_plugin

sys.path.insert(0, str(Path(__file__).resolve().parent))
import imu_plugin  # noqa: E402


def _as_before_signals(dataset: Path, out: Path) -> Path:
    """A copy of ``dataset`` as omg wrote it before recorded signals: no manifest ``signals``, ``*_frames`` flags."""
    shutil.copytree(dataset, out)
    manifest = json.loads((out / "manifest.json").read_text())
    clips = json.loads((out / "clips.json").read_text())
    for clip in clips:
        signals = clip["modalities"].pop("signals")
        clip["modalities"].update({"audio_frames": 0, "audio_ref": False, "human_frames": signals["human"]["frames"]})
    (out / "clips.json").write_text(json.dumps(clips))
    del manifest["signals"]
    manifest["files"]["clips.json"] = file_record(out / "clips.json")
    manifest["digest"] = manifest_digest(manifest)
    (out / "manifest.json").write_text(json.dumps(manifest))
    return out


def test_a_dataset_from_before_signals_reads_the_same(train_dataset_dir, tmp_path):  # noqa: F811
    old = DatasetStore.open(_as_before_signals(train_dataset_dir, tmp_path / "old"))
    new = DatasetStore.open(train_dataset_dir)
    assert "signals" not in old.manifest and old.signals == new.signals == {"human": 66}  # widths from the headers
    assert old.summary()["signals"] == new.summary()["signals"]
    a, b = WindowDataset(old).get_batch([0, 9, 40]), WindowDataset(new).get_batch([0, 9, 40])
    assert set(a) == set(b)
    for key in ("human", "human_mask", "future"):
        np.testing.assert_array_equal(a[key].numpy(), b[key].numpy())


def test_an_edited_signal_record_is_refused(train_dataset_dir, tmp_path):  # noqa: F811
    from omg_core.data.errors import DatasetError

    out = tmp_path / "edited"
    shutil.copytree(train_dataset_dir, out)
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["shard_kinds"].append("gamepad")  # a kind neither described nor paired with a mask
    manifest["digest"] = manifest_digest(manifest)
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="shard kind 'gamepad'"):
        DatasetStore.open(out)


@pytest.fixture
def imu():
    with registered_plugin(imu_plugin, name="imu-signals-test"):
        yield


def _source(tmp_path: Path, g1_moves_dir: Path, clip: str = "B_HandsUp") -> Path:
    folder = tmp_path / "moves"
    folder.mkdir()
    (folder / f"{clip}.csv").symlink_to(g1_moves_dir / f"{clip}.csv")
    return folder


def test_a_sidecar_naming_a_signal_nobody_stores_rejects_the_clip(imu, tmp_path, g1_moves_dir):
    from omg_core.data.errors import ClipRejected
    from omg_core.data.sources import open_source

    folder = _source(tmp_path, g1_moves_dir)
    np.save(folder / "glove.npy", np.zeros((100, 6), dtype=np.float32))
    (folder / "B_HandsUp.sidecar.json").write_text(json.dumps({"signals": {"glove": {"path": "glove.npy"}}}))
    reader = open_source(folder, BuildOptions(format="g1-csv"))
    (item,) = reader.items()
    with pytest.raises(ClipRejected, match=r"signals.glove: no installed modality stores a signal 'glove'.*imu"):
        reader.load(item)


def test_signal_file_problems_are_named(imu, tmp_path, g1_moves_dir):
    folder = _source(tmp_path, g1_moves_dir)
    values = np.zeros((300, 6), dtype=np.float32)
    values[7, 2] = np.nan
    np.save(folder / "B_HandsUp.imu.npy", values)
    from omg_core.data.sources import open_source

    reader = open_source(folder, BuildOptions(format="g1-csv"))
    (item,) = reader.items()
    assert str(folder / "B_HandsUp.imu.npy") in {str(p) for p in item.files}  # hashed into the clip's cache key
    from omg_core.data.errors import ClipRejected

    with pytest.raises(ClipRejected, match=r"signal 'imu': non-finite value at frame 7"):
        reader.load(item)


class _LeRobotImuSpec(imu_plugin.ImuSpec):
    """The test IMU, read from a LeRobot column of its own."""

    signals = (imu_plugin.SignalSpec("imu", 6, lerobot_column="observation.wrist_imu", lerobot_mask_column="imu.valid"),)


class _LeRobotImuPlugin:
    @imu_plugin.hookimpl
    def omg_register_modalities(self, register):
        register(_LeRobotImuSpec())


def test_a_plugin_signal_comes_from_its_lerobot_column(tmp_path, g1_moves_dir):
    import pyarrow as pa
    import pyarrow.parquet as pq
    from test_data_lerobot import _fixed, write_lerobot

    from omg_core.motion.io import load_motion

    qpos = load_motion(g1_moves_dir / "B_HandsUp.csv", fps=60.0).qpos  # a 60 FPS episode, built at 30 FPS
    readings = imu_plugin.derived_imu(qpos, 60.0)
    valid = np.arange(len(qpos)) < 200
    root = write_lerobot(tmp_path / "root", [{"qpos": qpos, "tasks": [""] * len(qpos), "dataset": "g1", "source_id": "a"}],
                         fps=60)
    data = root / "data" / "chunk-000" / "file-000.parquet"
    official = ["omg.audio.feature", "omg.condition.has_audio", "omg.humanref.motion", "omg.condition.has_humanref"]
    table = pq.read_table(data).drop_columns(official).append_column("observation.wrist_imu", _fixed(readings, 6))
    pq.write_table(table.append_column("imu.valid", pa.array(valid)), data)
    info = json.loads((root / "meta" / "info.json").read_text())
    for column in official:
        info["features"].pop(column, None)
    info["features"]["observation.wrist_imu"] = {"dtype": "float32", "shape": [6], "names": None}
    (root / "meta" / "info.json").write_text(json.dumps(info))

    with registered_plugin(_LeRobotImuPlugin(), name="imu-lerobot-test"):
        store = DatasetStore.open(build_dataset([root], tmp_path / "ds", BuildOptions(val_fraction=0.0)).path)
    assert store.signals == {"imu": 6}
    stored, mask = store.clip_array("imu", 0), store.clip_array("imu_mask", 0)
    assert mask[:100].all() and not mask[100:].any()  # 200 valid rows at 60 FPS: 100 frames at 30 FPS
    np.testing.assert_allclose(stored[:100], readings[:200:2], rtol=1e-5, atol=1e-5)  # frame k = row 2k
