"""The OMG-Data reader against a small LeRobotDataset v3 root written here (pyarrow) from real g1-moves clips.

Episodes carry real motion; audio features are the paper's 35-D features of a
real recording; the human reference is the FK-derived 22-joint proxy of the
same motion (stand-ins: there is no paired data, see ../shared/data/README.md).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from omg_core.data import BuildOptions, DatasetStore, SourceError, WindowDataset, build_dataset
from omg_core.data.lerobot import LeRobotSource
from omg_core.motion.g1 import G1
from omg_core.motion.io import load_motion

FPS = 30


def _fixed(values: np.ndarray, width: int) -> pa.FixedSizeListArray:
    flat = pa.array(np.ascontiguousarray(values, dtype=np.float32).reshape(-1), type=pa.float32())
    return pa.FixedSizeListArray.from_arrays(flat, width)


def write_lerobot(root: Path, episodes: list[dict], *, version: str = "v3.0", fps: int = FPS) -> Path:
    """A LeRobot v3 root: meta/info.json, meta/tasks.parquet, meta/episodes/..., data/chunk-000/file-XXX.parquet."""
    tasks: dict[str, int] = {}
    files: dict[int, list[dict]] = {}
    episode_rows = []
    index = 0
    for number, episode in enumerate(episodes):
        qpos = episode["qpos"]
        frames = qpos.shape[0]
        task_ids = np.array([tasks.setdefault(t, len(tasks)) for t in episode["tasks"]], dtype=np.int64)
        timestamps = episode.get("timestamp", np.arange(frames, dtype=np.float32) / fps)
        frame_index = episode.get("frame_index", np.arange(frames, dtype=np.int64))
        rows = {
            "observation.state": qpos,
            "action": np.concatenate([qpos[1:], qpos[-1:]]),
            "timestamp": np.asarray(timestamps, dtype=np.float32),
            "frame_index": np.asarray(frame_index, dtype=np.int64),
            "episode_index": np.full(frames, number, dtype=np.int64),
            "index": np.arange(index, index + frames, dtype=np.int64),
            "task_index": task_ids,
            "omg.condition.has_text": np.array([bool(t) for t in episode["tasks"]]),
            "omg.audio.feature": episode.get("audio", np.zeros((frames, 35), np.float32)),
            "omg.condition.has_audio": episode.get("audio_mask", np.zeros(frames, bool)),
            "omg.humanref.motion": episode.get("human", np.zeros((frames, 66), np.float32)),
            "omg.condition.has_humanref": episode.get("human_mask", np.zeros(frames, bool)),
        }
        if "drop_rows" in episode:  # rows lost from the data file; the episodes table still counts them
            rows = {key: np.delete(value, episode["drop_rows"], axis=0) for key, value in rows.items()}
        files.setdefault(episode.get("file", 0), []).append(rows)
        episode_rows.append(
            {
                "episode_index": number,
                "tasks": sorted({t for t in episode["tasks"] if t}),
                "length": episode.get("length", frames),
                "dataset_from_index": index,
                "dataset_to_index": index + frames,
                "omg/dataset": episode["dataset"],
                "omg/source_id": episode["source_id"],
                "omg/split": "train",
                "omg/segment_index": 0,
            }
        )
        index += frames
    for file_number, parts in files.items():
        columns = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
        table = pa.table(
            {
                key: _fixed(value, value.shape[1]) if value.ndim == 2 else pa.array(value)
                for key, value in columns.items()
            }
        )
        path = root / "data" / "chunk-000" / f"file-{file_number:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
    meta = root / "meta"
    (meta / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(episode_rows), meta / "episodes" / "chunk-000" / "file-000.parquet")
    ordered = sorted(tasks.items(), key=lambda item: item[1])
    pq.write_table(
        pa.table({"task_index": [i for _, i in ordered], "task": [t for t, _ in ordered]}), meta / "tasks.parquet"
    )
    features = {
        "observation.state": {"dtype": "float32", "shape": [36], "names": None},
        "action": {"dtype": "float32", "shape": [36], "names": None},
        "omg.audio.feature": {"dtype": "float32", "shape": [35], "names": None},
        "omg.humanref.motion": {"dtype": "float32", "shape": [66], "names": None},
    }
    info = {
        "codebase_version": version,
        "robot_type": "unitree_g1",
        "fps": fps,
        "total_episodes": len(episodes),
        "total_frames": index,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "features": features,
        "splits": {"train": f"0:{len(episodes)}"},
    }
    (meta / "info.json").write_text(json.dumps(info))
    return root


@pytest.fixture(scope="module")
def real(g1_moves_dir: Path, audio_dir: Path) -> dict:
    from omg_modalities.audio.features import extract_features
    from omg_modalities.audio.io import read_audio
    from omg_modalities.human_ref.proxy import g1_proxy_human_joints

    motions = {
        name: load_motion(g1_moves_dir / f"{name}.csv").qpos for name in ("M_ShortMove14", "M_ShortMove15", "B_HandsUp")
    }
    signal, rate = read_audio(audio_dir / "vibe_ace.ogg")
    audio = extract_features(signal, rate, fps=FPS)
    joints = g1_proxy_human_joints(motions["M_ShortMove14"].astype(np.float64), G1.load()).astype(np.float32)
    return {"motions": motions, "audio": audio, "joints": joints}


@pytest.fixture(scope="module")
def lerobot_root(tmp_path_factory: pytest.TempPathFactory, real: dict) -> Path:
    motions = real["motions"]
    first = motions["M_ShortMove14"]
    frames = first.shape[0]
    audio_mask = np.arange(frames) < 150
    episodes = [
        {
            "qpos": first,
            "tasks": ["a karate punch"] * 100 + ["a karate bow"] * (frames - 100),
            "audio": np.where(audio_mask[:, None], real["audio"][:frames], 0.0),
            "audio_mask": audio_mask,
            "human": real["joints"].reshape(frames, 66),
            "human_mask": np.ones(frames, bool),
            "dataset": "kungfu",
            "source_id": "seq-A",
        },
        {"qpos": motions["M_ShortMove15"], "tasks": ["a short move"] * 204, "dataset": "kungfu", "source_id": "seq-A"},
        {"qpos": motions["B_HandsUp"], "tasks": [""] * 221, "dataset": "bonus", "source_id": "hands", "file": 1},
    ]
    return write_lerobot(tmp_path_factory.mktemp("lerobot") / "OMG-Data", episodes)


@pytest.fixture(scope="module")
def built(lerobot_root: Path, tmp_path_factory: pytest.TempPathFactory) -> DatasetStore:
    out = tmp_path_factory.mktemp("built") / "dataset"
    result = build_dataset([lerobot_root], out, BuildOptions(format="lerobot", val_fraction=0.0))
    assert result.report.rejected == []
    return DatasetStore.open(out)


def test_episodes_become_clips_with_their_motion(built: DatasetStore, real: dict) -> None:
    assert built.clip_ids == [f"OMG-Data/episode_{i:06d}" for i in range(3)]
    for number, name in enumerate(("M_ShortMove14", "M_ShortMove15", "B_HandsUp")):
        np.testing.assert_array_equal(built.clip_array("qpos", number), real["motions"][name])
    assert built.source_names == ["bonus", "kungfu"]
    assert [c["group"] for c in built.clips] == ["kungfu/seq-A", "kungfu/seq-A", "bonus/hands"]
    assert built.clips[0]["meta"]["source_id"] == "seq-A" and built.clips[0]["meta"]["source_split"] == "train"
    (identity,) = built.manifest["sources"]
    assert identity["format"] == "lerobot" and identity["codebase_version"] == "v3.0"
    assert {"meta/info.json", "meta/tasks.parquet", "data/chunk-000/file-001.parquet"} <= set(identity["files"])


def test_task_runs_are_text_segments(built: DatasetStore) -> None:
    rows = [(int(c), int(s), int(e), built.caption_sets[k] if k >= 0 else None) for c, s, e, k in built.segments]
    assert rows == [
        (0, 0, 100, ["a karate punch"]),
        (0, 100, 197, ["a karate bow"]),
        (1, 0, 204, ["a short move"]),
        (2, 0, 221, None),
    ]
    dataset = WindowDataset(built)
    batch = dataset.get_batch(np.arange(len(dataset)))
    hands = [b for b, clip in enumerate(batch["clip"]) if clip.endswith("000002")]
    assert not batch["text_mask"][hands].any() and {batch["text"][b] for b in hands} == {""}


def test_frame_aligned_audio_and_human_reference(built: DatasetStore, real: dict) -> None:
    from omg_core.model.conditioning import Condition
    from omg_core.plugins import get_modality
    from omg_core.plugins.spec import MotionWindow
    from omg_modalities.human_ref.canonical import human_ref_features

    dataset = WindowDataset(built)
    batch = dataset.get_batch(np.arange(len(dataset)))
    spec = get_modality("human_ref")  # the stored world-frame joints become its canonical condition
    window = MotionWindow(batch["qpos"], batch["anchor_qpos"], history_len=10, fps=30.0)
    human_ref = spec.from_signals({"human": Condition(batch["human"], batch["human_mask"])}, window, spec.default_config())
    joints = torch.from_numpy(real["joints"].astype(np.float64))
    for b, clip in enumerate(batch["clip"]):
        future = np.arange(batch["start"][b].item() + 10, batch["start"][b].item() + 70)
        if clip.endswith("000000"):
            np.testing.assert_array_equal(batch["audio_mask"][b].numpy(), future < 150)
            valid = future < 150
            np.testing.assert_array_equal(batch["audio"][b].numpy()[valid], real["audio"][future[valid]])
            expected = human_ref_features(joints[future], batch["anchor_qpos"][b].double())
            assert (human_ref.value[b].double() - expected).abs().max().item() < 1e-5
        else:
            assert not batch["audio_mask"][b].any() and not batch["human_mask"][b].any()
    summary = built.summary()["signals"]
    assert summary["audio"] == {"channels": 35, "clips": 1, "frames": 150}
    assert summary["human"] == {"channels": 66, "clips": 1, "frames": 197}


def test_broken_episodes_are_rejected_with_reasons(tmp_path: Path, real: dict) -> None:
    good = real["motions"]["M_ShortMove15"]
    frames = good.shape[0]
    gap = np.arange(frames, dtype=np.float32) / FPS
    gap[120:] += 3.0 / FPS  # three frames missing before frame 120
    skipped = np.arange(frames, dtype=np.int64)
    skipped[50:] += 1
    nan_state = good.copy()
    nan_state[77, 12] = np.nan
    bad_quat = good.copy()
    bad_quat[33, 3:7] *= 1.5
    base = {"tasks": ["a move"] * frames, "dataset": "d", "source_id": "s"}
    episodes = [
        {**base, "qpos": good},
        {**base, "qpos": good, "timestamp": gap},
        {**base, "qpos": good, "frame_index": skipped},
        {**base, "qpos": good, "length": frames + 5},
        {**base, "qpos": nan_state},
        {**base, "qpos": bad_quat},
        {**base, "qpos": good[:40], "tasks": ["a move"] * 40},
        {**base, "qpos": good, "drop_rows": [60, 61, 62]},
    ]
    root = write_lerobot(tmp_path / "broken", episodes)
    result = build_dataset([root], tmp_path / "out", BuildOptions(format="lerobot", val_fraction=0.0))
    by_episode = {int(r.clip.rsplit("_", 1)[1]): r for r in result.report.rejected}
    assert sorted(by_episode) == [1, 2, 3, 4, 5, 6, 7]
    assert by_episode[1].kind == "timestamp_gap" and by_episode[1].frame == 120 and "missing" in by_episode[1].message
    assert by_episode[2].kind == "missing_frames" and by_episode[2].frame == 50
    assert by_episode[3].kind == "missing_frames" and f"says length {frames + 5}" in by_episode[3].message
    assert by_episode[4].kind == "non_finite" and by_episode[4].frame == 77 and by_episode[4].column
    assert by_episode[5].kind == "non_unit_quaternion" and by_episode[5].frame == 33
    assert by_episode[6].kind == "too_few_frames"
    assert by_episode[7].kind == "missing_frames" and f"{frames - 3} frame rows" in by_episode[7].message
    assert all("episode_index=" in r.path for r in result.report.rejected)
    assert DatasetStore.open(result.path).clip_ids == ["broken/episode_000000"]


def test_a_corrupt_data_file_rejects_only_its_episodes(tmp_path: Path, real: dict) -> None:
    base = {"tasks": ["x"] * 204, "dataset": "d", "source_id": "s", "qpos": real["motions"]["M_ShortMove15"]}
    root = write_lerobot(tmp_path / "root", [{**base, "file": 0}, {**base, "file": 1}])
    damaged = root / "data" / "chunk-000" / "file-001.parquet"
    damaged.write_bytes(damaged.read_bytes()[: damaged.stat().st_size // 2])
    result = build_dataset([root], tmp_path / "out", BuildOptions(format="lerobot", val_fraction=0.0))
    (rejection,) = result.report.rejected
    assert rejection.clip == "root/episode_000001" and rejection.kind == "unreadable"
    assert "file-001.parquet: not a readable parquet file" in rejection.message
    assert result.summary["clips"] == 1


def test_source_level_problems_are_errors(tmp_path: Path, real: dict) -> None:
    episode = {"qpos": real["motions"]["M_ShortMove15"], "tasks": ["x"] * 204, "dataset": "d", "source_id": "s"}
    old = write_lerobot(tmp_path / "v2", [episode], version="v2.1")
    with pytest.raises(SourceError, match="only the LeRobotDataset v3 layout"):
        LeRobotSource(old, BuildOptions())
    other_rate = write_lerobot(tmp_path / "rate", [episode], fps=60)
    with pytest.raises(SourceError, match="--fps 60"):
        LeRobotSource(other_rate, BuildOptions())
    no_tasks = write_lerobot(tmp_path / "notasks", [episode])
    (no_tasks / "meta" / "tasks.parquet").unlink()
    with pytest.raises(SourceError, match="tasks.parquet"):
        LeRobotSource(no_tasks, BuildOptions())
    wrong = write_lerobot(tmp_path / "wrong", [episode])
    info = json.loads((wrong / "meta" / "info.json").read_text())
    info["features"]["observation.state"]["shape"] = [35]
    (wrong / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(SourceError, match=r"shape is \[35\], expected \[36\]"):
        LeRobotSource(wrong, BuildOptions())
