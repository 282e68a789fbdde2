"""Fall / joint-limit / non-finite screening (paper's rule) on real g1-moves clips and edits of them."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from omg_core.errors import MotionFormatError
from omg_core.motion.io import load_motion
from omg_core.motion.rotations import quat_from_axis_angle, quat_mul
from omg_core.sim.falls import (
    FallCriteria,
    fall_frames,
    first_persistent_run,
    joint_limit_excess,
    nonfinite_frames,
    root_height,
    root_tilt_deg,
    screen,
)


@pytest.fixture(scope="module")
def clip(g1_moves_dir):
    """B_HandsUp at 30 FPS (221 frames), float64."""
    return load_motion(g1_moves_dir / "B_HandsUp.csv").qpos.astype(np.float64)


@pytest.fixture(scope="module")
def joint_limits():
    from omg_core.motion.g1 import G1

    return np.asarray(G1.load().joint_limits, dtype=np.float64)


def _tilt(qpos: np.ndarray, start: int, degrees: float, axis=(1.0, 0.0, 0.0)) -> np.ndarray:
    """Rotate the root of frames >= start by ``degrees`` about a world axis."""
    edited = qpos.copy()
    rotation = quat_from_axis_angle(torch.tensor(axis, dtype=torch.float64), torch.tensor(np.radians(degrees)))
    quats = torch.from_numpy(edited[start:, 3:7])
    edited[start:, 3:7] = quat_mul(rotation.expand_as(quats), quats).numpy()
    return edited


def test_real_clips_pass_kinematically(g1_moves_csvs):
    # The references themselves are upright: no clip has a single fall frame.
    for path in g1_moves_csvs[::5]:
        result = screen(load_motion(path).qpos)
        assert result.kept, path.name
        assert result.num_fall_frames == 0, path.name


def test_standing_pose_held_is_kept(clip, joint_limits):
    standing = np.repeat(clip[:1], 120, axis=0)  # 4 s of the first frame
    result = screen(standing, joint_limits)
    assert result.kept and result.reason is None
    assert not result.fall.any()
    assert result.fall_start is None and result.reject_frame is None
    np.testing.assert_allclose(result.height_m, clip[0, 2])
    assert result.tilt_deg.max() < 30.0


def test_root_dropped_is_rejected_at_the_right_frame(clip):
    edited = clip.copy()
    edited[60:, 2] = 0.15  # below the 0.20 m floor of the rule
    result = screen(edited)
    assert not result.kept and result.reason == "fall"
    assert result.fall_start == 60
    assert result.reject_frame == 60 + 10 - 1
    assert result.fall[60:].all() and not result.fall[:60].any()


def test_root_tipped_is_rejected(clip):
    edited = _tilt(clip, 100, 100.0)  # tipped past 85°
    result = screen(edited)
    assert result.reason == "fall" and result.fall_start == 100
    assert result.tilt_deg[100:].min() > 85.0


def test_low_and_tilted_rule():
    base = np.zeros((3, 36))
    base[:, 3] = 1.0
    base[:, 2] = [0.30, 0.30, 0.50]
    tilts = [70.0, 50.0, 70.0]
    for frame, degrees in enumerate(tilts):
        q = quat_from_axis_angle(torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), torch.tensor(np.radians(degrees)))
        base[frame, 3:7] = q.numpy()
    np.testing.assert_allclose(root_tilt_deg(base), tilts, atol=1e-9)
    # h=0.30 & 70° falls; h=0.30 & 50° does not; h=0.50 & 70° does not.
    assert fall_frames(base).tolist() == [True, False, False]


def test_short_fall_is_not_rejected(clip):
    edited = clip.copy()
    edited[50:59, 2] = 0.1  # 9 frames: one short of the rule
    result = screen(edited)
    assert result.kept and result.num_fall_frames == 9 and result.fall_start is None
    edited[50:60, 2] = 0.1  # 10 frames
    assert screen(edited).reject_frame == 59


def test_nonfinite_is_rejected(clip):
    edited = clip.copy()
    edited[30, 12] = np.nan
    edited[31, 2] = np.inf
    result = screen(edited)
    assert not result.kept and result.reason == "non_finite"
    assert result.nonfinite_frame == 30 and result.reject_frame == 30
    assert nonfinite_frames(edited).nonzero()[0].tolist() == [30, 31]
    assert not result.fall[30:32].any()  # non-finite frames are not counted as falls


def test_joint_limit_violation_detected(clip, joint_limits):
    edited = clip.copy()
    joint = 3  # left knee
    edited[20, 7 + joint] = joint_limits[joint, 1] + 1e-3
    edited[40, 7 + joint] = joint_limits[joint, 0] - 5e-5  # within eps: reported as excess, not flagged
    excess = joint_limit_excess(edited, joint_limits)
    assert excess.shape == (clip.shape[0], 29)
    assert excess[20, joint] == pytest.approx(1e-3)
    assert excess[40, joint] == pytest.approx(5e-5)
    reported = screen(edited, joint_limits)
    assert reported.kept and reported.joint_limit_frame == 20
    strict = screen(edited, joint_limits, FallCriteria(reject_joint_limits=True))
    assert not strict.kept and strict.reason == "joint_limit" and strict.reject_frame == 20


def test_earliest_reason_wins(clip, joint_limits):
    edited = clip.copy()
    edited[10:, 2] = 0.1  # fall certain at frame 19
    edited[15, 9] = np.nan  # non-finite at 15 comes first
    assert screen(edited).reason == "non_finite"
    edited[15, 9] = 0.0
    assert screen(edited).reason == "fall"


def test_ground_height_shifts_heights(clip):
    criteria = FallCriteria(ground_height_m=0.7)
    assert (root_height(clip, 0.7) < 0.2).all()
    assert screen(clip, criteria=criteria).reason == "fall"


def test_first_persistent_run():
    flags = np.array([0, 1, 1, 0, 1, 1, 1, 1, 0], dtype=bool)
    assert first_persistent_run(flags, 2) == 1
    assert first_persistent_run(flags, 3) == 4
    assert first_persistent_run(flags, 5) is None
    assert first_persistent_run(np.ones(4, dtype=bool), 4) == 0
    assert first_persistent_run(np.zeros(0, dtype=bool), 1) is None
    with pytest.raises(ValueError):
        first_persistent_run(flags, 0)


def test_bad_inputs():
    with pytest.raises(MotionFormatError, match=r"\(T, 36\)"):
        screen(np.zeros((5, 35)))
    with pytest.raises(ValueError, match="joint_limits"):
        joint_limit_excess(np.zeros((2, 36)), np.zeros((28, 2)))
    with pytest.raises(ValueError, match="low_height_m"):
        FallCriteria(height_min_m=0.4, low_height_m=0.3)
    with pytest.raises(ValueError):
        FallCriteria(persist_frame=3)  # misspelt field: extra="forbid"
