"""``omg motion info`` on real clips and broken files, through the real CLI entry point."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import typer

from omg_core.cli.main import app, main
from omg_core.motion.g1 import G1, JOINT_NAMES
from omg_core.motion.io import Motion, load_motion, save_motion

CLIP = "B_HandsUp.csv"  # 442 frames at 60 FPS, standing with arm motion


def _run_json(capsys: pytest.CaptureFixture[str], *args: str) -> dict:
    code = main(["motion", "info", *args, "--json"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    return json.loads(captured.out)


def test_info_json_on_a_real_clip(capsys: pytest.CaptureFixture[str], g1_moves_dir: Path) -> None:
    path = g1_moves_dir / CLIP
    summary = _run_json(capsys, str(path))
    motion = load_motion(path)
    assert (summary["format"], summary["frames"], summary["fps"]) == ("g1-csv", 221, 30.0)
    assert (summary["source_frames"], summary["source_fps"]) == (442, 60.0)
    assert summary["duration_s"] == pytest.approx(221 / 30)
    assert summary["robot"] == str(G1.load().mjcf_path)

    joints = summary["joints"]
    assert [joint["name"] for joint in joints] == list(JOINT_NAMES)
    np.testing.assert_allclose([j["min"] for j in joints], motion.joint_pos.min(axis=0), rtol=1e-6)
    np.testing.assert_allclose([j["max"] for j in joints], motion.joint_pos.max(axis=0), rtol=1e-6)
    np.testing.assert_allclose([[j["lower"], j["upper"]] for j in joints], G1.load().joint_limits)
    assert summary["limit_violations"] == {"joints": 0, "frames": 0, "per_joint": {}}

    root = summary["root_height"]
    assert root["min"] == pytest.approx(float(motion.root_pos[:, 2].min()), abs=1e-6)
    assert root["min"] <= root["mean"] <= root["max"]
    # Standing on the floor: both soles within a few cm of z = 0, ankles ~5 cm above.
    for side in ("left", "right"):
        foot = summary["feet"][side]
        assert foot["body"] == f"{side}_ankle_roll_link"
        assert -0.03 < foot["sole_height"]["min"] <= foot["sole_height"]["max"] < 0.03
        assert 0.02 < foot["link_height"]["mean"] < 0.1
    assert summary["validation"]["clean"] is True
    assert summary["validation"]["issues"] == []


@pytest.mark.parametrize(("rows", "too_short"), [(3, True), (118, True), (119, False)])
def test_info_says_when_a_clip_is_too_short_for_a_training_window(
    capsys: pytest.CaptureFixture[str], g1_moves_dir: Path, tmp_path: Path, rows: int, too_short: bool
) -> None:
    """60 FPS rows -> frames at the 30 FPS training rate; a window needs its 60 future frames (history is clamped)."""
    lines = (g1_moves_dir / CLIP).read_text().splitlines()[:rows]
    path = tmp_path / "short.csv"
    path.write_text("\n".join(lines) + "\n")
    issues = _run_json(capsys, str(path))["validation"]["issues"]
    short = [issue for issue in issues if issue["kind"] == "too_few_frames"]
    if not too_short:  # 119 rows at 60 FPS = 60 frames at 30 FPS: exactly one window
        assert short == []
        return
    assert len(short) == 1 and short[0]["severity"] == "warning"
    assert "too short for one training window" in short[0]["message"]
    assert "at least 60 frames at 30 fps" in short[0]["message"]
    main(["motion", "info", str(path)])
    assert "too_few_frames" in capsys.readouterr().out


def test_native_rate_and_another_robot(
    capsys: pytest.CaptureFixture[str], g1_moves_dir: Path, g1_models_dir: Path
) -> None:
    path = g1_moves_dir / CLIP
    menagerie = g1_models_dir / "menagerie_g1_29dof_rev_1_0_nomesh.xml"
    summary = _run_json(capsys, str(path), "--fps", "0", "--robot", str(menagerie))
    assert (summary["frames"], summary["fps"]) == (442, 60.0)
    assert summary["robot"] == str(menagerie.resolve())
    summary_50 = _run_json(capsys, str(path), "--fps", "50")
    assert summary_50["frames"] == int((442 - 1) * 50 / 60) + 1


def test_limit_violations_are_counted_and_shown(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, tmp_path: Path, g1_moves_dir: Path
) -> None:
    motion = load_motion(g1_moves_dir / CLIP)
    qpos = motion.qpos.copy()
    knee = JOINT_NAMES.index("right_knee_joint")
    upper = G1.load().joint_limits[knee, 1]
    qpos[50:60, 7 + knee] = upper + 0.3
    qpos[10:12, 3:7] *= 1.003  # slightly non-unit: renormalized, noted
    path = tmp_path / "bad_knee.npz"
    np.savez(path, qpos=qpos, fps=np.float64(30.0))

    summary = _run_json(capsys, str(path))
    assert summary["format"] == "qpos-npz"
    assert summary["limit_violations"] == {"joints": 1, "frames": 10, "per_joint": {"right_knee_joint": 10}}
    knee_row = summary["joints"][knee]
    assert knee_row["violation_frames"] == 10 and knee_row["max_excess"] == pytest.approx(0.3, abs=1e-6)
    kinds = [issue["kind"] for issue in summary["validation"]["issues"]]
    assert kinds == ["quaternion_renormalized", "joint_limit"]
    assert summary["validation"]["clean"] is False

    monkeypatch.setenv("COLUMNS", "200")
    assert main(["motion", "info", str(path)]) == 0
    table = capsys.readouterr().out
    assert "right_knee_joint" in table and "Validation issues" in table and "joint_limit" in table
    assert "1 joints, 10 joint-frames" in table
    assert "221 at 30 fps" in table


def test_motion_npz_body_pos_is_checked_against_fk(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, g1_moves_dir: Path
) -> None:
    motion = load_motion(g1_moves_dir / CLIP)
    body_pos = G1.load().fk(motion.qpos.astype(np.float64))
    path = save_motion(tmp_path / "MOTION.npz", Motion(qpos=motion.qpos, fps=30.0, body_pos=body_pos))
    summary = _run_json(capsys, str(path))
    assert summary["format"] == "motion-npz"
    assert summary["body_pos_fk_error_m"] < 1e-5
    shifted = save_motion(tmp_path / "SHIFTED.npz", Motion(qpos=motion.qpos, fps=30.0, body_pos=body_pos + 0.01))
    assert _run_json(capsys, str(shifted))["body_pos_fk_error_m"] == pytest.approx(0.01, abs=1e-5)


def test_broken_files_give_one_line_errors(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, g1_moves_dir: Path
) -> None:
    lines = (g1_moves_dir / CLIP).read_text().splitlines()[:40]
    lines[-1] = lines[-1][:30]
    truncated = tmp_path / "truncated.csv"
    truncated.write_text("\n".join(lines))
    assert main(["motion", "info", str(truncated)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "truncated.csv: line 40" in err and "expected 36" in err
    assert "Traceback" not in err and err.count("\n") == 1

    empty = tmp_path / "empty.csv"
    empty.write_text("")
    assert main(["motion", "info", str(empty)]) == 2
    assert "empty file" in capsys.readouterr().err

    assert main(["motion", "info", str(g1_moves_dir / CLIP), "--format", "bvh"]) == 2
    assert "--format must be one of g1-csv, qpos-npz, motion-npz" in capsys.readouterr().err
    assert main(["motion", "info", str(g1_moves_dir / CLIP), "--source-fps", "0"]) == 2
    assert "--source-fps must be a positive" in capsys.readouterr().err
    assert main(["motion", "info", str(g1_moves_dir / CLIP), "--robot", str(tmp_path / "none.xml")]) == 2
    assert "none.xml" in capsys.readouterr().err


def test_every_option_has_help() -> None:
    command = typer.main.get_command(app)
    info_command = command.commands["motion"].commands["info"]  # type: ignore[attr-defined]
    names = set()
    for param in info_command.params:
        assert getattr(param, "help", None), f"{param.name} has no help text"
        names.add(param.opts[0])
    assert {"--json", "--robot", "--fps", "--source-fps", "--format"} <= names
    assert info_command.help
