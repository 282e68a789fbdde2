"""Validation checks on real g1-moves clips and on deliberately broken copies of them."""

from __future__ import annotations

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

from omg_core.errors import MotionFormatError
from omg_core.motion.g1 import JOINT_NAMES
from omg_core.motion.io import load_motion
from omg_core.motion.validation import (
    LIMIT_TOLERANCE,
    IssueKind,
    MotionValidationError,
    Severity,
    ValidationReport,
    check_finite,
    check_joint_limits,
    check_min_frames,
    check_num_columns,
    normalize_root_quaternions,
    qpos_column_names,
    resolve_joint_limits,
    validate_qpos,
)


@pytest.fixture(scope="module")
def joint_limits(g1_models_dir: Path) -> np.ndarray:
    """(29, 2) limits of the reference MJCF, read with MuJoCo (independent of our G1 class)."""
    model = mujoco.MjModel.from_xml_path(str(g1_models_dir / "g1_29dof.xml"))
    names = [model.joint(i).name for i in range(1, model.njnt)]  # joint 0 is the free root
    assert names == list(JOINT_NAMES)
    return np.array(model.jnt_range[1:], dtype=np.float64)


@pytest.fixture(scope="module")
def dance_qpos(g1_moves_dir: Path) -> np.ndarray:
    """A real clip at its native 60 FPS, (T, 36) wxyz float64."""
    return load_motion(g1_moves_dir / "J_ShortDance13_SingleLadies.csv", fps=None).qpos.astype(np.float64)


def test_joint_names_match_the_published_kinematics(g1_models_dir: Path) -> None:
    kinematics = json.loads((g1_models_dir / "g1_kinematics.json").read_text())
    assert list(JOINT_NAMES) == kinematics["joint_order"]
    names = qpos_column_names()
    assert len(names) == 36
    assert names[3:7] == ("root_quat_w", "root_quat_x", "root_quat_y", "root_quat_z")
    assert qpos_column_names(quat_order="xyzw")[3:7] == ("root_quat_x", "root_quat_y", "root_quat_z", "root_quat_w")
    assert names[7 + 3] == "left_knee_joint"


def test_real_clips_are_clean(g1_moves_csvs: list[Path], joint_limits: np.ndarray) -> None:
    for path in g1_moves_csvs[::6]:
        motion = load_motion(path, fps=None)
        _, report = validate_qpos(motion.qpos, source=path, joint_limits=joint_limits, fps=motion.fps)
        assert report.clean, (path.name, report.to_dict())


def test_real_rounding_at_a_limit_is_tolerated_but_visible(g1_moves_dir: Path, joint_limits: np.ndarray) -> None:
    # B_LongDance's left elbow sits 8e-6 rad below its limit for two frames: print rounding, not a violation.
    qpos = load_motion(g1_moves_dir / "B_LongDance.csv", fps=None).qpos.astype(np.float64)
    _, default = check_joint_limits(qpos, joint_limits)
    assert default == []
    _, strict = check_joint_limits(qpos, joint_limits, tolerance=0.0)
    assert [v.joint for v in strict] == ["left_elbow_joint"]
    assert (strict[0].first_frame, strict[0].last_frame, strict[0].num_frames) == (6354, 6355, 2)
    assert 0 < strict[0].max_excess < LIMIT_TOLERANCE


def test_joint_limit_violation_reports_joint_frames_and_excess(
    dance_qpos: np.ndarray, joint_limits: np.ndarray
) -> None:
    qpos = dance_qpos.copy()
    knee = JOINT_NAMES.index("right_knee_joint")
    upper = joint_limits[knee, 1]
    qpos[100:121, 7 + knee] = upper + np.linspace(0.05, 0.25, 21)  # frames 100..120, worst at 120
    qpos[300, 7 + 0] = joint_limits[0, 0] - 0.1  # left hip pitch below its lower limit
    report = ValidationReport(source="clip")
    clamped, violations = check_joint_limits(qpos, joint_limits, report=report, clamp=True)

    by_joint = {v.joint: v for v in violations}
    assert set(by_joint) == {"right_knee_joint", "left_hip_pitch_joint"}
    knee_violation = by_joint["right_knee_joint"]
    assert (knee_violation.first_frame, knee_violation.last_frame, knee_violation.num_frames) == (100, 120, 21)
    assert knee_violation.worst_frame == 120
    assert knee_violation.max_excess == pytest.approx(0.25)
    assert by_joint["left_hip_pitch_joint"].max_excess == pytest.approx(0.1)

    limit_issues = report.of_kind(IssueKind.JOINT_LIMIT)
    assert [issue.column for issue in limit_issues] == ["left_hip_pitch_joint", "right_knee_joint"]
    knee_issue = limit_issues[1]
    assert (knee_issue.frame, knee_issue.frame_end, knee_issue.count) == (100, 120, 21)
    assert "frames 100-120" in knee_issue.message and "above" in knee_issue.message
    assert "below" in limit_issues[0].message
    assert report.of_kind(IssueKind.JOINT_CLAMPED)[0].severity == Severity.INFO
    assert not report.clean

    # Clamping moves exactly the violating values onto the limits and nothing else.
    joints = clamped[:, 7:]
    assert (joints >= joint_limits[:, 0]).all() and (joints <= joint_limits[:, 1]).all()
    np.testing.assert_array_equal(clamped[100:121, 7 + knee], upper)
    untouched = np.ones(qpos.shape, dtype=bool)
    untouched[100:121, 7 + knee] = False
    untouched[300, 7] = False
    np.testing.assert_array_equal(clamped[untouched], qpos[untouched])
    # The input is not modified in place.
    assert qpos[120, 7 + knee] == pytest.approx(upper + 0.25)


def test_joint_limits_accept_a_robot_like_object(joint_limits: np.ndarray) -> None:
    class Robot:
        def __init__(self) -> None:
            self.joint_limits = joint_limits
            self.joint_names = [f"j{i}" for i in range(29)]

    limits, names = resolve_joint_limits(Robot())
    np.testing.assert_array_equal(limits, joint_limits)
    assert names[0] == "j0"
    joints = np.zeros((5, 29))
    joints[2, 4] = 5.0
    _, violations = check_joint_limits(joints, Robot())
    assert [(v.joint, v.first_frame) for v in violations] == [("j4", 2)]
    with pytest.raises(ValueError, match=r"\(29, 2\)"):
        resolve_joint_limits(np.zeros((28, 2)))
    with pytest.raises(ValueError, match="left_hip_roll_joint"):
        resolve_joint_limits(np.array([[0.0, 1.0]] + [[1.0, -1.0]] * 28))


def test_non_finite_values_name_frame_and_column(dance_qpos: np.ndarray) -> None:
    qpos = dance_qpos.copy()
    column = 7 + JOINT_NAMES.index("waist_yaw_joint")
    qpos[42, column] = np.nan
    qpos[43, 2] = np.inf
    with pytest.raises(MotionValidationError) as info:
        check_finite(qpos, source="clip.npz", column_names=qpos_column_names())
    message = str(info.value)
    assert "clip.npz" in message and "frame 42" in message and f"column {column + 1} (waist_yaw_joint)" in message
    assert "2 non-finite values in 2 frames" in message
    assert info.value.issue.kind == IssueKind.NON_FINITE
    assert (info.value.issue.frame, info.value.issue.column) == (42, "waist_yaw_joint")
    assert isinstance(info.value, MotionFormatError)
    # With a frame -> line map, the file line is named too.
    with pytest.raises(MotionFormatError, match=r"line 44 \(frame 42\)"):
        check_finite(qpos, source="clip.csv", lines=np.arange(qpos.shape[0]) + 2)


def test_quaternions_near_unit_are_renormalized_and_noted(dance_qpos: np.ndarray) -> None:
    qpos = dance_qpos.copy()
    qpos[10:15, 3:7] *= 1.005  # |‖q‖−1| = 5e-3: within the 1e-2 tolerance
    report = ValidationReport()
    fixed = normalize_root_quaternions(qpos, report=report)
    np.testing.assert_allclose(np.linalg.norm(fixed[10:15, 3:7], axis=1), 1.0, atol=1e-12)
    # Frames already unit to float32 precision are returned bit for bit.
    np.testing.assert_array_equal(fixed[15:], qpos[15:])
    np.testing.assert_allclose(np.linalg.norm(fixed[:, 3:7], axis=1), 1.0, atol=1e-6)
    # Direction is kept: the renormalized quaternion is the original one rescaled.
    np.testing.assert_allclose(
        fixed[10:15, 3:7],
        dance_qpos[10:15, 3:7] / np.linalg.norm(dance_qpos[10:15, 3:7], axis=1, keepdims=True),
        atol=1e-12,
    )
    (issue,) = report.issues
    assert issue.kind == IssueKind.QUATERNION_RENORMALIZED and issue.severity == Severity.INFO
    assert (issue.frame, issue.frame_end, issue.count) == (10, 14, 5)
    assert issue.value == pytest.approx(0.005, rel=1e-3)
    assert report.clean  # infos only


def test_rounding_level_quaternion_error_is_silent(dance_qpos: np.ndarray) -> None:
    # The CSV's 6-decimal quaternions are off unit norm by ~1e-6: renormalize without a note.
    report = ValidationReport()
    normalize_root_quaternions(dance_qpos, report=report)
    assert len(report) == 0


def test_bad_quaternion_is_fatal_and_named(dance_qpos: np.ndarray) -> None:
    qpos = dance_qpos.copy()
    qpos[77, 3:7] = [0.0, 0.0, 0.0, 0.0]
    qpos[80, 3:7] *= 1.5
    with pytest.raises(MotionValidationError) as info:
        normalize_root_quaternions(qpos, source="clip")
    message = str(info.value)
    assert "clip, frame 77" in message and "root_quat_w" in message and "norm 0" in message
    assert "(2 such frames)" in message
    assert (info.value.issue.frame, info.value.issue.frame_end) == (77, 80)


def test_shape_and_frame_count_checks() -> None:
    with pytest.raises(MotionFormatError, match=r"\(T, 36\), got \(10, 35\)"):
        check_num_columns(np.zeros((10, 35)), source="x.npz")
    with pytest.raises(MotionFormatError, match=r"\(T, 36\), got \(36,\)"):
        check_num_columns(np.zeros(36))
    check_min_frames(70, min_frames=70)
    with pytest.raises(MotionValidationError, match="69 frames at 30 fps, at least 70 required") as info:
        check_min_frames(69, min_frames=70, fps=30.0, source="clip")
    assert info.value.issue.kind == IssueKind.TOO_FEW_FRAMES
    with pytest.raises(MotionValidationError) as info:
        check_min_frames(0, min_frames=1)
    assert info.value.issue.kind == IssueKind.EMPTY_FILE


def test_validate_qpos_runs_everything_and_reports_json(dance_qpos: np.ndarray, joint_limits: np.ndarray) -> None:
    qpos = dance_qpos.copy()
    qpos[5, 3:7] *= 0.995
    qpos[200:210, 7 + 18] = joint_limits[18, 1] + 0.2  # left elbow
    fixed, report = validate_qpos(qpos, source="clip", joint_limits=joint_limits, clamp=True)
    kinds = [issue.kind for issue in report]
    assert kinds == [IssueKind.QUATERNION_RENORMALIZED, IssueKind.JOINT_LIMIT, IssueKind.JOINT_CLAMPED]
    assert fixed[205, 7 + 18] == pytest.approx(joint_limits[18, 1])
    payload = json.loads(json.dumps(report.to_dict()))
    assert payload["source"] == "clip" and payload["clean"] is False and payload["num_warnings"] == 1
    assert payload["issues"][1] == {
        "kind": "joint_limit",
        "severity": "warning",
        "message": report.issues[1].message,
        "frame": 200,
        "frame_end": 209,
        "column": "left_elbow_joint",
        "value": pytest.approx(0.2),
        "count": 10,
    }
    with pytest.raises(MotionValidationError, match="at least 2000 required"):
        validate_qpos(qpos, min_frames=2000)
