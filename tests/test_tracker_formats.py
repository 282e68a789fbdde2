"""Tracker formats: the HoloMotion clip equals the official exporter's (fixture), CSV layouts round-trip."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from omg_core.cli.main import main
from omg_core.errors import ConfigError, MotionFormatError
from omg_core.motion.io import Motion, load_motion, save_motion
from omg_core.motion.tracker_formats import export_csv, export_holomotion, load_reference

HOLOMOTION = Path(os.environ.get("OMG_SHARED", Path(__file__).resolve().parents[2] / "shared")) / "official" / "holomotion"


def _cases() -> list[dict]:
    path = HOLOMOTION / "holomotion_summary.json"
    return json.loads(path.read_text())["cases"] if path.is_file() else []


@pytest.mark.parametrize("case", _cases(), ids=lambda case: case["name"])
def test_holomotion_export_equals_the_official_exporter(case, tmp_path):
    expected = np.load(HOLOMOTION / case["output_file"], allow_pickle=False)
    expected_meta = json.loads(str(expected["metadata"][0]))
    standard = {"source_reference", "source_fps", "target_fps", "frames", "format", "quat_order", "joint_order",
                "body_order", "source_metadata"}
    extra = {k: v for k, v in expected_meta.items() if k not in standard}  # the caller's metadata (--metadata)
    out = tmp_path / "clip.npz"
    args = ["export", "holomotion", str(HOLOMOTION / case["reference_file"]), "--out", str(out), "--json"]
    args += ["--fps", str(case["target_fps"]), "--metadata", json.dumps(extra)]
    if case.get("reference_fps_arg") is not None:
        args += ["--reference-fps", str(case["reference_fps_arg"])]
    assert main(args) == 0
    got = np.load(out, allow_pickle=False)
    assert sorted(got.files) == sorted(expected.files) == sorted(case["fields"])
    for name, field in case["fields"].items():
        assert got[name].dtype.str == field["dtype"] or got[name].dtype.kind == "U", name
        assert list(got[name].shape) == field["shape"], name
        if got[name].dtype.kind == "f":
            np.testing.assert_allclose(got[name], expected[name], atol=1e-5, rtol=0, err_msg=name)
    assert got["ref_dof_pos"].shape[0] == case["frames"]
    assert list(got["joint_names"]) == list(expected["joint_names"])
    assert list(got["body_names"]) == list(expected["body_names"]) == case["body_names"]
    meta = json.loads(str(got["metadata"][0]))
    assert meta.keys() == expected_meta.keys()
    for key, value in expected_meta.items():
        if key == "source_reference":  # the absolute path of the reference where it was exported
            assert Path(meta[key]).name == Path(value).name and Path(meta[key]).is_absolute()
        else:
            assert meta[key] == value, key
    # xyzw unit quaternions, w in the last column
    np.testing.assert_allclose(np.linalg.norm(got["ref_global_rotation_quat"], axis=-1), 1.0, atol=1e-5)


def test_holomotion_clip_reads_back_as_qpos(tmp_path):
    if not _cases():
        pytest.skip("no fixture")
    case = _cases()[0]
    source = HOLOMOTION / case["reference_file"]
    qpos = np.load(source)["qpos_36"]
    clip = load_reference(HOLOMOTION / case["output_file"])  # the official exporter's file
    assert clip.fps == case["target_fps"] and clip.qpos.shape == (case["frames"], 36)
    # 30 and 50 FPS meet every 0.1 s: source frames 0, 3, 6, ... are clip frames 0, 5, 10, ...
    count = min(qpos[::3].shape[0], clip.qpos[::5].shape[0])
    np.testing.assert_allclose(clip.qpos[::5][:count], qpos[::3][:count], atol=1e-5)
    out = tmp_path / "back.csv"
    assert main(["export", "csv", str(HOLOMOTION / case["output_file"]), "--out", str(out), "--layout", "beyondmimic"]) == 0
    back = load_motion(out, source_fps=30.0, fps=30.0).qpos  # 299 frames at 50 Hz end 1/150 s before 180 at 30
    assert back.shape[0] == qpos.shape[0] - 1
    np.testing.assert_allclose(back[::3], qpos[: back.shape[0]][::3], atol=2e-5)  # exact where 30 and 50 FPS meet


def test_holomotion_of_an_omg_motion_file(tmp_path):
    reference = np.load(HOLOMOTION / _cases()[0]["reference_file"]) if _cases() else pytest.skip("no fixture")
    motion = Motion(qpos=reference["qpos_36"][:61], fps=30.0, meta={"model": "x"})
    source = save_motion(tmp_path / "motion.npz", motion)
    report = export_holomotion(source, tmp_path / "clip.npz")
    clip = np.load(tmp_path / "clip.npz")
    assert report["frames"] == clip["ref_dof_pos"].shape[0] == 101  # 2 s at 50 Hz
    # frames on the 30 FPS grid (every 3rd at 50 Hz ~ every 5th source pair) keep the source values
    np.testing.assert_allclose(clip["ref_dof_pos"][::5], motion.qpos[::3, 7:], atol=1e-6)
    meta = json.loads(str(clip["metadata"][0]))
    assert meta["source_fps"] == 30.0 and "meta" in meta["source_metadata"]


def test_csv_layouts_round_trip(tmp_path):
    if not _cases():
        pytest.skip("no fixture")
    source = HOLOMOTION / _cases()[0]["reference_file"]
    qpos = np.load(source)["qpos_36"]
    for layout, rate in (("g1-moves", 60.0), ("beyondmimic", 30.0)):
        out = tmp_path / f"{layout}.csv"
        assert main(["export", "csv", str(source), "--out", str(out), "--layout", layout, "--json"]) == 0
        table = np.loadtxt(out, delimiter=",")
        assert table.shape[1] == 36
        assert table.shape[0] == round((qpos.shape[0] - 1) / 30.0 * rate) + 1
        np.testing.assert_allclose(np.linalg.norm(table[:, 3:7], axis=1), 1.0, atol=1e-6)
        back = load_motion(out, source_fps=rate, fps=30.0)
        np.testing.assert_allclose(back.qpos, qpos, atol=1e-6)  # xyzw in the file, wxyz again in qpos


def test_bad_inputs_are_clear_errors(tmp_path):
    bad = tmp_path / "bad.npz"
    np.savez(bad, joints=np.zeros((3, 36)))
    with pytest.raises(MotionFormatError, match="no qpos_36, pred_qpos_36 or qpos"):
        load_reference(bad)
    nan = tmp_path / "nan.npz"
    values = np.zeros((4, 36), np.float32)
    values[:, 3] = 1.0
    values[2, 10] = np.nan
    np.savez(nan, qpos_36=values, fps=np.asarray([30.0]))
    with pytest.raises(MotionFormatError, match="non-finite value at frame 2, column 10"):
        load_reference(nan)
    npy = tmp_path / "q.npy"
    np.save(npy, np.tile(values[:1], (5, 1)))
    with pytest.raises(MotionFormatError, match="pass --fps"):
        load_reference(npy)
    assert load_reference(npy, fps=30.0).qpos.shape == (5, 36)
    with pytest.raises(ConfigError, match="unknown CSV layout"):
        export_csv(npy, tmp_path / "x.csv", layout="mocap", reference_fps=30.0)
    with pytest.raises(ConfigError, match=r"\.npz"):
        export_holomotion(npy, tmp_path / "x.csv", reference_fps=30.0)
    assert not (tmp_path / "x.csv").exists()
