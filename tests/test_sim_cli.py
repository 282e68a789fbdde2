"""`omg track` and `omg render` end to end on real g1-moves data."""

from __future__ import annotations

import json

import numpy as np
import pytest

from omg_core.cli.main import main
from omg_core.motion.io import Motion, load_motion, save_motion


@pytest.fixture(scope="module")
def short_motion(g1_moves_dir, tmp_path_factory):
    """The first 2 s of a real clip as an OMG MOTION.npz."""
    motion = load_motion(g1_moves_dir / "M_ShortMove14.csv")
    path = tmp_path_factory.mktemp("motion") / "short.npz"
    save_motion(path, Motion(qpos=motion.qpos[:61], fps=motion.fps, meta={"source": "M_ShortMove14"}))
    return path


def _run_json(capsys, argv):
    code = main(argv)
    captured = capsys.readouterr()
    assert code == 0, captured.err
    return json.loads(captured.out)


def test_track_json_on_a_motion_npz(capsys, short_motion, tmp_path):
    out = tmp_path / "executed.npz"
    report = _run_json(capsys, ["track", str(short_motion), "--json", "--feasibility", "--out", str(out)])
    assert report["frames"] == 61 and report["fps"] == 30.0
    assert isinstance(report["kept"], bool) and report["tracker"] == "wbc"  # the default tracker
    metrics = report["metrics"]
    for key in (
        "mpjpe_mm",
        "g_mpjpe_mm",
        "e_vel_mm_per_frame",
        "e_acc_mm_per_frame2",
        "jerk_m_per_s3",
        "c_slide_m_per_s",
    ):
        assert metrics[key] is not None and metrics[key] >= 0, key
    assert report["feasibility"]["frames"] == 61
    executed = load_motion(out)
    assert executed.qpos.shape == (61, 36)
    assert executed.meta["omg_track"]["kept"] == report["kept"]


def test_track_csv_with_root_assist(capsys, g1_moves_dir, tmp_path):
    csv = tmp_path / "short.csv"
    csv.write_text("".join((g1_moves_dir / "M_ShortMove14.csv").read_text().splitlines(keepends=True)[:121]))
    report = _run_json(capsys, ["track", str(csv), "--json", "--root-assist", "0.2"])
    assert report["frames"] == 61  # 121 rows at 60 FPS -> 2 s at 30 FPS
    assert report["root_assist"]["fraction"] == 0.2
    assert 0 < report["assist_force_max_bw"] <= 0.2 + 1e-6


def test_track_table_output(capsys, short_motion):
    assert main(["track", str(short_motion)]) == 0
    text = capsys.readouterr().out
    for word in ("verdict", "MPJPE", "g-MPJPE", "E_vel", "E_acc", "jerk", "c-slide", "joint limits"):
        assert word in text


def test_track_errors_are_one_line(capsys, tmp_path):
    missing = tmp_path / "nope.npz"
    assert main(["track", str(missing)]) == 2
    assert "nope.npz" in capsys.readouterr().err
    bad = tmp_path / "bad.npz"
    np.savez(bad, qpos=np.zeros((5, 30)))
    assert main(["track", str(bad)]) == 2
    assert "36" in capsys.readouterr().err


def test_track_unknown_tracker(capsys, short_motion):
    assert main(["track", str(short_motion), "--tracker", "nope"]) == 2
    assert "unknown tracker" in capsys.readouterr().err


@pytest.mark.render
def test_render_png(capsys, short_motion, tmp_path):
    from omg_core.sim.render import RenderError, available_backend

    try:
        available_backend()
    except RenderError as exc:
        pytest.skip(f"no OpenGL backend: {exc}")
    out = tmp_path / "side.png"
    argv = ["render", str(short_motion), "--out", str(out), "--width", "80", "--height", "60", "--side-by-side"]
    summary = _run_json(capsys, [*argv, "--json"])
    import imageio.v3 as iio

    assert iio.imread(out).shape == (60, 160, 3)
    assert summary["bytes"] == out.stat().st_size and isinstance(summary["kept"], bool)


def test_render_rejects_bad_options(capsys, short_motion, tmp_path):
    assert main(["render", str(short_motion), "--out", str(tmp_path / "x.avi")]) == 2
    assert ".gif" in capsys.readouterr().err
    assert main(["render", str(short_motion), "--out", str(tmp_path / "x.gif"), "--side-by-side", "--overlay"]) == 2
    assert "one of" in capsys.readouterr().err
