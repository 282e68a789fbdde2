"""Motion IO on the real g1-moves clips, synthetic analytic motions, and corrupt files."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from omg_core._version import __version__
from omg_core.errors import ConfigError, MotionFormatError
from omg_core.motion.io import (
    Motion,
    atomic_write,
    detect_format,
    load_motion,
    resample_qpos,
    save_motion,
)
from omg_core.motion.rotations import quat_from_axis_angle, quat_mul
from omg_core.motion.validation import IssueKind, MotionValidationError, ValidationReport

CLIP = "J_ShortDance13_SingleLadies.csv"


def _raw_rows(path: Path) -> np.ndarray:
    """The CSV as numpy reads it (an independent parser), columns reordered to wxyz."""
    rows = np.loadtxt(path, delimiter=",", dtype=np.float64)
    return rows[:, [0, 1, 2, 6, 3, 4, 5, *range(7, 36)]]


@pytest.fixture()
def clip_lines(g1_moves_dir: Path) -> list[str]:
    return (g1_moves_dir / CLIP).read_text().splitlines()


def _identity_qpos(num_frames: int) -> np.ndarray:
    """(T, 36) standing still at the origin with an identity root rotation."""
    qpos = np.zeros((num_frames, 36))
    qpos[:, 3] = 1.0
    return qpos


def _write_lines(path: Path, lines: list[str]) -> Path:
    path.write_text("\n".join(lines) + "\n")
    return path


# --------------------------------------------------------------------------- real data


def test_all_real_clips_load_at_30_fps(g1_moves_csvs: list[Path], g1_moves_dir: Path) -> None:
    manifest = json.loads((g1_moves_dir / "manifest.json").read_text())["clips"]
    for path in g1_moves_csvs:
        motion = load_motion(path)
        source_frames = manifest[path.stem]["frames"]
        assert motion.fps == 30.0
        assert motion.num_frames == (source_frames + 1) // 2, path.name
        assert motion.meta["source"] == {"format": "g1-csv", "path": str(path), "fps": 60.0, "frames": source_frames}
        assert motion.qpos.dtype == np.float32 and motion.qpos.flags.c_contiguous
        np.testing.assert_allclose(np.linalg.norm(motion.root_quat, axis=1), 1.0, atol=1e-6)
        assert motion.duration == pytest.approx(motion.num_frames / 30.0)


def test_60_to_30_is_exactly_every_second_frame(g1_moves_dir: Path) -> None:
    path = g1_moves_dir / CLIP
    raw = _raw_rows(path)
    native = load_motion(path, fps=None)
    assert native.fps == 60.0 and native.num_frames == 842
    # Positions and joints are the file's values; quaternions only renormalized (≤ 1e-6).
    not_quat = [0, 1, 2, *range(7, 36)]
    np.testing.assert_array_equal(native.qpos[:, not_quat], raw[:, not_quat].astype(np.float32))
    np.testing.assert_allclose(native.root_quat, raw[:, 3:7], atol=2e-6)
    motion = load_motion(path, fps=30)
    assert motion.num_frames == 421
    np.testing.assert_array_equal(motion.qpos, native.qpos[::2])


def _analytic_motion(times: np.ndarray) -> np.ndarray:
    """qpos whose positions/joints are linear in t and whose root turns at a constant rate.

    Linear interpolation reproduces the former exactly and slerp the latter, so a
    correct resampler returns this function sampled at the target times.
    """
    t = torch.from_numpy(times)
    qpos = torch.zeros(len(times), 36, dtype=torch.float64)
    qpos[:, 0] = 0.4 * t
    qpos[:, 1] = -0.1 + 0.25 * t
    qpos[:, 2] = 0.78 + 0.05 * t
    x_axis = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    z_axis = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    tilt = quat_from_axis_angle(x_axis, torch.tensor(0.2, dtype=torch.float64))
    turn = quat_from_axis_angle(z_axis.expand(len(times), 3), 2.0 * t)
    qpos[:, 3:7] = quat_mul(turn, tilt.expand(len(times), 4))  # constant angular velocity about z
    qpos[:, 7:] = torch.linspace(-0.5, 0.5, 29, dtype=torch.float64) * t[:, None]
    return qpos.numpy()


def test_50_to_30_interpolates_at_exact_times() -> None:
    source = _analytic_motion(np.arange(51) / 50.0)  # 1 s at 50 FPS
    out = resample_qpos(source, 50.0, 30.0)
    assert out.shape == (31, 36)  # 0 .. 1 s at 30 FPS
    expected = _analytic_motion(np.arange(31) / 30.0)
    # Quaternions may come back as -q (same rotation); compare up to sign.
    sign = np.sign((out[:, 3:7] * expected[:, 3:7]).sum(axis=1, keepdims=True))
    out[:, 3:7] *= sign
    np.testing.assert_allclose(out, expected, atol=1e-12)
    # Picking the nearest frame instead would be off by up to a third of a frame.
    nearest = source[np.round(np.arange(31) * 50 / 30).astype(int)]
    assert np.abs(nearest[:, 0] - expected[:, 0]).max() > 1e-3


def test_upsample_then_downsample_recovers_the_clip(g1_moves_dir: Path) -> None:
    motion = load_motion(g1_moves_dir / CLIP, fps=30)
    up = motion.resample(90.0)
    assert up.num_frames == 3 * (motion.num_frames - 1) + 1
    # Every third 90 FPS frame lands on a 30 FPS frame and must be that frame exactly.
    np.testing.assert_array_equal(up.qpos[::3], motion.qpos)
    back = up.resample(30.0)
    np.testing.assert_array_equal(back.qpos, motion.qpos)
    # In-between frames have unit quaternions and lie between their neighbours.
    np.testing.assert_allclose(np.linalg.norm(up.root_quat, axis=1), 1.0, atol=1e-6)
    lo = np.minimum(motion.qpos[:-1, 7:], motion.qpos[1:, 7:])
    hi = np.maximum(motion.qpos[:-1, 7:], motion.qpos[1:, 7:])
    assert (up.qpos[1::3, 7:][: len(lo)] >= lo - 1e-6).all() and (up.qpos[1::3, 7:][: len(hi)] <= hi + 1e-6).all()


def test_resample_rejects_bad_rates() -> None:
    with pytest.raises(ConfigError, match="positive"):
        resample_qpos(np.zeros((4, 36)), 60.0, 0.0)


# --------------------------------------------------------------------------- npz formats


def test_qpos_npz_with_and_without_fps(tmp_path: Path, g1_moves_dir: Path) -> None:
    qpos60 = _raw_rows(g1_moves_dir / CLIP)
    with_fps = tmp_path / "with_fps.npz"
    np.savez(with_fps, qpos=qpos60, fps=np.float64(60.0))
    assert detect_format(with_fps) == "qpos-npz"
    motion = load_motion(with_fps)
    np.testing.assert_array_equal(motion.qpos, qpos60[::2].astype(np.float32))
    assert motion.meta["source"]["format"] == "qpos-npz"

    no_fps = tmp_path / "no_fps.npz"
    np.savez(no_fps, qpos=qpos60[:100])
    assert load_motion(no_fps).num_frames == 100  # qpos36 default: already 30 FPS
    assert load_motion(no_fps, source_fps=60.0).num_frames == 50
    assert load_motion(no_fps, fps=None, source_fps=60.0).fps == 60.0


def test_motion_npz_round_trip(tmp_path: Path, g1_moves_dir: Path) -> None:
    source = load_motion(g1_moves_dir / CLIP)
    rng = np.random.default_rng(0)
    body_pos = rng.normal(size=(source.num_frames, 30, 3)).astype(np.float32)
    meta = {"text": "a dance", "guidance": {"text": 3.0}, "seed": 0}
    motion = Motion(qpos=source.qpos, fps=30.0, body_pos=body_pos, meta=meta)
    path = save_motion(tmp_path / "out" / "MOTION.npz", motion)
    assert detect_format(path) == "motion-npz"
    assert [p.name for p in path.parent.iterdir()] == ["MOTION.npz"]  # no temp file left behind

    loaded = load_motion(path)
    np.testing.assert_array_equal(loaded.qpos, motion.qpos)
    np.testing.assert_array_equal(loaded.body_pos, body_pos)
    assert loaded.fps == 30.0
    assert loaded.meta == {**meta, "omg_version": __version__}
    assert loaded.source == path
    # The file is plain arrays: numpy reads it with pickling disabled.
    with np.load(path, allow_pickle=False) as archive:
        assert set(archive.files) == {"qpos", "fps", "meta", "body_pos"}
        assert archive["qpos"].dtype == np.float32

    report = ValidationReport()
    at_60 = load_motion(path, fps=60, report=report)
    assert at_60.num_frames == 2 * motion.num_frames - 1 and at_60.body_pos is None
    assert report.of_kind(IssueKind.DROPPED_FIELD)


def test_save_is_atomic_and_checks_meta(tmp_path: Path, g1_moves_dir: Path) -> None:
    motion = load_motion(g1_moves_dir / CLIP)
    path = save_motion(tmp_path / "m.npz", motion)
    before = path.read_bytes()
    bad = Motion(qpos=motion.qpos, fps=30.0, meta={"not_json": object()})
    with pytest.raises(MotionFormatError, match="JSON-serializable"):
        save_motion(path, bad)
    assert path.read_bytes() == before
    with pytest.raises(ConfigError, match=r"\.npz"):
        save_motion(tmp_path / "m.csv", motion)

    # A failure in the middle of writing leaves the old file and no temp file.
    with pytest.raises(RuntimeError), atomic_write(path) as handle:
        handle.write(b"partial")
        raise RuntimeError("disk full")
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["m.npz"]


def test_pickled_npz_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "pickled.npz"
    np.savez(path, qpos=np.array([{"frame": 0}], dtype=object), fps=np.float64(30.0))
    with pytest.raises(MotionFormatError, match="'qpos' cannot be loaded without pickle"):
        load_motion(path)


@pytest.mark.parametrize(
    ("arrays", "match"),
    [
        ({"joint_pos": np.zeros((10, 29))}, r"no 'qpos' array \(found keys: \['joint_pos'\]\)"),
        ({"qpos": np.zeros((10, 35))}, r"'qpos': expected an array of shape \(T, 36\), got \(10, 35\)"),
        ({"qpos": np.zeros((0, 36))}, r"'qpos': 0 frames"),
        ({"qpos": np.full((10, 36), np.nan)}, r"'qpos', frame 0, column 1 \(root_pos_x\): non-finite"),
        ({"qpos": _identity_qpos(10), "fps": np.array([30.0, 60.0])}, "'fps' must be one"),
        ({"qpos": _identity_qpos(10), "fps": np.float64(-1)}, "'fps' must be one"),
        ({"qpos": np.array([["a"] * 36])}, "'qpos' must be numeric"),
    ],
)
def test_bad_qpos_npz(tmp_path: Path, arrays: dict[str, np.ndarray], match: str) -> None:
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(MotionFormatError, match=match) as info:
        load_motion(path)
    assert str(path) in str(info.value)


def test_bad_motion_npz(tmp_path: Path) -> None:
    qpos = _identity_qpos(10).astype(np.float32)
    cases = {
        "no_fps": ({"qpos": qpos, "meta": np.asarray("{}")}, "without 'fps'"),
        "bad_json": ({"qpos": qpos, "fps": np.float64(30), "meta": np.asarray("{oops")}, "not valid JSON"),
        "not_object": ({"qpos": qpos, "fps": np.float64(30), "meta": np.asarray("[1]")}, "JSON object"),
        "body_shape": (
            {"qpos": qpos, "fps": np.float64(30), "meta": np.asarray("{}"), "body_pos": np.zeros((9, 30, 3))},
            r"'body_pos' must have shape \(10, 30, 3\)",
        ),
    }
    for name, (arrays, match) in cases.items():
        path = tmp_path / f"{name}.npz"
        np.savez(path, **arrays)
        with pytest.raises(MotionFormatError, match=match):
            load_motion(path, format="motion-npz")


def test_motion_dataclass_checks_shapes() -> None:
    with pytest.raises(MotionFormatError, match=r"\(T, 36\)"):
        Motion(qpos=np.zeros((5, 35)))
    with pytest.raises(MotionFormatError, match="fps"):
        Motion(qpos=np.zeros((5, 36)), fps=0)
    with pytest.raises(MotionFormatError, match=r"body_pos must have shape \(5, 30, 3\)"):
        Motion(qpos=np.zeros((5, 36)), body_pos=np.zeros((5, 29, 3)))


# --------------------------------------------------------------------------- corrupt CSVs


def test_truncated_csv_names_the_last_line(tmp_path: Path, clip_lines: list[str]) -> None:
    lines = clip_lines[:300]
    lines[-1] = lines[-1][: len(lines[-1]) // 2]  # the writer died mid-row
    path = _write_lines(tmp_path / "truncated.csv", lines)
    with pytest.raises(MotionValidationError, match=r"truncated\.csv: line 300: \d+ fields, expected 36") as info:
        load_motion(path)
    assert info.value.issue.kind == IssueKind.COLUMN_COUNT and info.value.issue.line == 300


def test_csv_with_wrong_column_count(tmp_path: Path, clip_lines: list[str]) -> None:
    path = _write_lines(tmp_path / "wide.csv", [line + ",0.0" for line in clip_lines[:50]])
    with pytest.raises(MotionFormatError, match=r"line 1: 37 fields, expected 36"):
        load_motion(path)
    lines = clip_lines[:50]
    lines[20] = ",".join(lines[20].split(",")[:29])
    with pytest.raises(MotionFormatError, match=r"line 21: 29 fields"):
        load_motion(_write_lines(tmp_path / "row.csv", lines))


def test_csv_nan_row_names_line_and_column(tmp_path: Path, clip_lines: list[str]) -> None:
    lines = clip_lines[:100]
    fields = lines[41].split(",")
    fields[7 + 3] = "nan"  # left knee
    lines[41] = ",".join(fields)
    lines[60] = ",".join(["nan"] * 36)
    with pytest.raises(MotionValidationError) as info:
        load_motion(_write_lines(tmp_path / "nan.csv", lines))
    message = str(info.value)
    assert "nan.csv, line 42 (frame 41), column 11 (left_knee_joint): non-finite value nan" in message
    assert "37 non-finite values in 2 frames" in message
    assert (info.value.issue.line, info.value.issue.column) == (42, "left_knee_joint")


def test_csv_non_numeric_field(tmp_path: Path, clip_lines: list[str]) -> None:
    lines = clip_lines[:10]
    fields = lines[4].split(",")
    fields[5] = "abc"
    lines[4] = ",".join(fields)
    with pytest.raises(MotionFormatError, match=r"line 5, column 6 \(root_quat_z\): 'abc' is not a number"):
        load_motion(_write_lines(tmp_path / "text.csv", lines))


def test_csv_bad_quaternion(tmp_path: Path, clip_lines: list[str]) -> None:
    lines = clip_lines[:100]
    fields = lines[49].split(",")
    fields[3:7] = ["0.5", "0.5", "0.5", "0.9"]  # norm 1.2
    lines[49] = ",".join(fields)
    with pytest.raises(MotionValidationError, match=r"line 50 \(frame 49\), columns 4-7 .*norm 1\.2"):
        load_motion(_write_lines(tmp_path / "quat.csv", lines))

    # Slightly off (e.g. float16 export) is repaired and reported, in source frames.
    lines = clip_lines[:100]
    for index in (10, 11):
        fields = lines[index].split(",")
        fields[3:7] = [f"{float(v) * 1.004:.6f}" for v in fields[3:7]]
        lines[index] = ",".join(fields)
    report = ValidationReport()
    motion = load_motion(_write_lines(tmp_path / "nearly.csv", lines), report=report)
    (issue,) = report.issues
    assert issue.kind == IssueKind.QUATERNION_RENORMALIZED
    assert (issue.frame, issue.frame_end, issue.line) == (10, 11, 11)
    np.testing.assert_allclose(np.linalg.norm(motion.root_quat, axis=1), 1.0, atol=1e-6)


def test_empty_and_unreadable_files(tmp_path: Path) -> None:
    empty = tmp_path / "empty.csv"
    empty.write_bytes(b"")
    with pytest.raises(MotionValidationError, match="empty.csv: empty file") as info:
        load_motion(empty)
    assert info.value.issue.kind == IssueKind.EMPTY_FILE
    blank = tmp_path / "blank.csv"
    blank.write_text("\n  \n\n")
    with pytest.raises(MotionFormatError, match="empty file"):
        load_motion(blank)
    empty_npz = tmp_path / "empty.npz"
    empty_npz.write_bytes(b"")
    with pytest.raises(MotionFormatError, match="empty.npz"):
        load_motion(empty_npz, format="qpos-npz")

    with pytest.raises(MotionValidationError, match="missing.csv: cannot read file") as info:
        load_motion(tmp_path / "missing.csv")
    assert info.value.issue.kind == IssueKind.UNREADABLE
    folder = tmp_path / "folder.csv"
    folder.mkdir()
    with pytest.raises(MotionFormatError, match="folder.csv: cannot read file"):
        load_motion(folder)
    binary = tmp_path / "binary.csv"
    binary.write_bytes(b"0.1,0.2\n\xff\xfe\x00garbage")
    with pytest.raises(MotionFormatError, match=r"binary.csv: line 2: not a text CSV"):
        load_motion(binary)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"this is not a zip archive")
    with pytest.raises(MotionFormatError, match="garbage.npz: not a readable .npz"):
        load_motion(garbage)
    with pytest.raises(MotionFormatError, match="cannot tell the motion format"):
        load_motion(tmp_path / "motion.bvh")
    with pytest.raises(ConfigError, match="unknown motion format"):
        load_motion(empty, format="bvh")  # type: ignore[arg-type]


def test_too_few_frames_counts_frames_after_resampling(tmp_path: Path, clip_lines: list[str]) -> None:
    path = _write_lines(tmp_path / "short.csv", clip_lines[:139])  # 70 frames at 30 FPS
    assert load_motion(path, min_frames=70).num_frames == 70
    with pytest.raises(MotionValidationError, match="short.csv: 70 frames at 30 fps, at least 71 required"):
        load_motion(path, min_frames=71)
