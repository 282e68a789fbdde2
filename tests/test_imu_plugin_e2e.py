"""A third-party modality with its own *recorded* signal goes through the whole loop (issue 17).

The plugin (:mod:`imu_plugin`, defined only in the test suite) declares a 6-D
left-wrist IMU signal. For four real g1-moves clips, IMU recordings (a derived
stand-in: what an ideal IMU on the G1's wrist reads) are written the three ways
a user can give them: ``<clip>.imu.npy`` next to the clip, a ``--modality-data
imu=DIR`` folder, and a ``<clip>.sidecar.json`` entry at another rate (100 Hz).
Then ``omg data build`` -> ``omg finetune --modality imu`` -> ``omg eval --task
imu`` -> ``omg generate --imu FILE``, and the generated motion responds to the
signal. Nothing in omg_core names the modality.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest
from test_train_batching import SHORT_CLIPS, SOURCE_NAME, VAL_FRACTION, _split_seed

from omg_core.cli.main import main
from omg_core.motion.io import load_motion
from omg_core.testing import check_modality, registered_plugin

sys.path.insert(0, str(Path(__file__).resolve().parent))
import imu_plugin  # noqa: E402  (the plugin lives next to this test)

FAST = [
    "--set", "precision=fp32", "--set", "logging.every=1", "--set", "validation.max_batches=1",
    "--set", "lr_schedule.warmup_steps=1", "--set", "checkpoint.every=100", "--batch-size", "8",
]
CONVENTION, FOLDER, SIDECAR = SHORT_CLIPS[0], SHORT_CLIPS[1], SHORT_CLIPS[3]


@pytest.fixture(scope="module")
def imu():
    with registered_plugin(imu_plugin, name="imu-test-plugin") as info:
        yield info


@pytest.fixture(scope="module")
def recorded(imu, tmp_path_factory, g1_moves_dir):
    """A source folder of four real clips with IMU recordings, and the dataset ``omg data build`` makes of it."""
    root = tmp_path_factory.mktemp("imu-e2e")
    source, folder = root / SOURCE_NAME, root / "imu-recordings"
    source.mkdir()
    folder.mkdir()
    for clip in SHORT_CLIPS:
        link = source / f"{clip}.csv"
        os.symlink(g1_moves_dir / f"{clip}.csv", link)
        if clip == SIDECAR:  # a 100 Hz recording named by the sidecar
            motion = load_motion(link, fps=100.0)
            np.save(source / f"{clip}.wrist.npy", imu_plugin.derived_imu(motion.qpos, 100.0))
            (source / f"{clip}.sidecar.json").write_text(
                json.dumps({"signals": {"imu": {"path": f"{clip}.wrist.npy", "fps": 100.0}}})
            )
            continue
        motion = load_motion(link, fps=None)  # the file's own 60 Hz: the convention's rate
        readings = imu_plugin.derived_imu(motion.qpos, motion.fps)
        target = folder / f"{clip}.npy" if clip == FOLDER else source / f"{clip}.imu.npy"
        np.save(target, readings)
    out = root / "dataset"
    code = main([
        "data", "build", str(source), "--out", str(out), "--format", "g1-csv", "--modality-data", f"imu={folder}",
        "--val-fraction", str(VAL_FRACTION), "--seed", str(_split_seed(SHORT_CLIPS)), "--json",
    ])
    assert code == 0
    return {"root": root, "source": source, "folder": folder, "dataset": out}


def test_the_plugin_passes_the_modality_contract(imu):
    check_modality(imu_plugin.ImuSpec())


def test_data_build_stores_and_batches_the_recorded_signal(recorded):
    from omg_core.data import DatasetStore, WindowDataset

    store = DatasetStore.open(recorded["dataset"])
    assert store.signals == {"imu": 6}
    assert store.manifest["signals"]["imu"]["channels"] == 6
    summary = store.summary()["signals"]["imu"]
    assert summary["clips"] == 4 and summary["channels"] == 6
    # the convention file is at 60 Hz: dataset frame k (30 FPS) is file frame 2k, exactly
    file = np.load(recorded["source"] / f"{CONVENTION}.imu.npy")
    stored = store.clip_array("imu", f"{SOURCE_NAME}/{CONVENTION}")
    mask = store.clip_array("imu_mask", f"{SOURCE_NAME}/{CONVENTION}")
    assert mask.all() and stored.shape == (len(mask), 6)
    np.testing.assert_allclose(stored, file[::2][: len(stored)], rtol=1e-5, atol=1e-5)
    # the --modality-data folder and the 100 Hz sidecar entry cover their clips too
    for clip in (FOLDER, SIDECAR):
        assert store.clip_array("imu_mask", f"{SOURCE_NAME}/{clip}").mean() > 0.95
    clips = {c["id"]: c for c in store.clips}
    assert clips[f"{SOURCE_NAME}/{SIDECAR}"]["sidecars"]["signals"]["imu"]["fps"] == 100.0

    batch = WindowDataset(recorded["dataset"], "train").get_batch([0, 7, 50])
    assert batch["imu"].shape == (3, 60, 6) and batch["imu_mask"].shape == (3, 60)


def test_a_malformed_recording_rejects_its_clip_with_the_reason(imu, tmp_path, g1_moves_dir):
    from omg_core.data import BuildOptions, build_dataset

    source = tmp_path / "moves"
    source.mkdir()
    for clip in SHORT_CLIPS:
        os.symlink(g1_moves_dir / f"{clip}.csv", source / f"{clip}.csv")
    np.save(source / f"{SHORT_CLIPS[2]}.imu.npy", np.zeros((50, 5), dtype=np.float32))  # 5 channels, not 6
    result = build_dataset([source], tmp_path / "ds", BuildOptions(format="g1-csv", val_fraction=0.0))
    rejected = {r.clip: r for r in result.report.rejected}
    assert list(rejected) == [f"moves/{SHORT_CLIPS[2]}"]
    assert "signal 'imu'" in rejected[f"moves/{SHORT_CLIPS[2]}"].message
    assert "(T, 6)" in rejected[f"moves/{SHORT_CLIPS[2]}"].message


def test_modality_data_names_an_installed_modality(imu, tmp_path, g1_moves_dir, capsys):
    code = main(["data", "build", str(g1_moves_dir / "B_HandsUp.csv"), "--out", str(tmp_path / "x"),
                 "--modality-data", f"gamepad={tmp_path}"])
    assert code != 0
    assert "gamepad" in capsys.readouterr().err


@pytest.fixture(scope="module")
def tuned(recorded):
    base, tuned = recorded["root"] / "base", recorded["root"] / "tuned"
    data = str(recorded["dataset"])
    assert main(["train", "--data", data, "--out", str(base), "--preset", "tiny", "--steps", "2", *FAST]) == 0
    code = main(["finetune", "--modality", "imu", "--from", str(base), "--data", data, "--out", str(tuned),
                 "--steps", "20", "--lr", "3e-3", "--json", *FAST])
    assert code == 0
    return tuned


def test_finetune_trains_on_the_recorded_signal(tuned, capsys):
    from omg_core.model.pretrained import load_pretrained

    model, _, _ = load_pretrained(tuned)
    assert model.modality_names == ["imu"]
    assert float(model.modality_modules["imu"].adapter.fc2.weight.detach().abs().max()) > 0  # the adapter trained


def test_eval_task_imu_runs_the_plugins_task(tuned, recorded, capsys):
    capsys.readouterr()
    code = main(["eval", "--model", str(tuned), "--data", str(recorded["dataset"]), "--task", "imu", "--split", "train",
                 "--num-samples", "3", "--steps", "2", "--no-sim", "--json"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    payload = json.loads(captured.out)
    keys = [column["key"] for column in payload["columns"]]
    assert keys[0] == "imu_error" and "mpjpe_mm" in keys and "jerk" in keys
    assert np.isfinite(payload["metrics"]["imu_error"]) and np.isfinite(payload["baseline"]["metrics"]["imu_error"])
    # the real windows read (nearly) their own recording; a generated 2-step motion does not
    assert payload["reference"]["imu_error"] < payload["metrics"]["imu_error"]
    assert payload["details"]["num_samples"] == 3


def test_eval_lists_the_registered_tasks_for_an_unknown_one(imu, recorded, capsys):
    code = main(["eval", "--model", "x", "--data", str(recorded["dataset"]), "--task", "imuu"])
    assert code != 0
    err = capsys.readouterr().err
    assert "imuu" in err and "imu" in err and "rollout" in err


def test_generate_with_an_imu_file_responds_to_the_signal(tuned, recorded, tmp_path, capsys):
    from omg_core.runtime.pipeline import OMG

    moves = {clip: load_motion(recorded["source"] / f"{clip}.csv") for clip in (CONVENTION, SHORT_CLIPS[2])}
    files = {}
    for clip, motion in moves.items():
        files[clip] = tmp_path / f"{clip}.imu.npy"
        np.save(files[clip], imu_plugin.derived_imu(motion.qpos[:60], motion.fps))  # 30 FPS readings
    out = tmp_path / "wrist.npz"
    capsys.readouterr()
    code = main(["generate", "--model", str(tuned), "--imu", str(files[CONVENTION]), "--out", str(out),
                 "--seconds", "2", "--steps", "3", "--json"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    summary = json.loads(captured.out)
    assert list(summary["conditions"]) == ["imu"] and summary["frames"] == 60

    pipe = OMG.from_pretrained(tuned)
    one = pipe.generate(imu=imu_plugin.load_imu(files[CONVENTION]), seconds=2, steps=3, seed=0).qpos
    other = pipe.generate(imu=imu_plugin.load_imu(files[SHORT_CLIPS[2]]), seconds=2, steps=3, seed=0).qpos
    without = pipe.generate(seconds=2, steps=3, seed=0).qpos
    written = np.load(out)["qpos"]
    np.testing.assert_allclose(written, one, atol=1e-5)  # the CLI and the API agree
    assert np.isfinite(one).all()
    assert float(np.abs(one - other).max()) > 1e-4  # another recording, another motion
    assert float(np.abs(one - without).max()) > 1e-4  # and not the unconditioned one
