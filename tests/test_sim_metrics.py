"""Shared evaluation metrics (paper app/exp_details) and the `omg track` report on a real clip."""

from __future__ import annotations

import numpy as np
import pytest

from omg_core.motion.io import load_motion
from omg_core.sim.metrics import (
    contact_sliding,
    e_acc,
    e_vel,
    foot_contacts,
    g_mpjpe,
    jerk,
    mpjpe,
    tracking_metrics,
)


@pytest.fixture(scope="module")
def robot():
    from omg_core.motion.g1 import G1

    return G1.load()


def _random_bodies(frames: int = 20, joints: int = 30, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(frames, joints, 3))


def test_identical_motion_has_zero_error():
    bodies = _random_bodies()
    for metric in (g_mpjpe, mpjpe, e_vel, e_acc):
        assert metric(bodies, bodies) == 0.0


def test_constant_offset_is_global_error_only():
    ref = _random_bodies()
    pred = ref + np.array([0.03, -0.04, 0.0])  # 5 cm everywhere
    assert g_mpjpe(pred, ref) == pytest.approx(50.0)
    assert mpjpe(pred, ref) == pytest.approx(0.0, abs=1e-9)
    assert e_vel(pred, ref) == pytest.approx(0.0, abs=1e-9)


def test_velocity_and_acceleration_errors():
    ref = np.zeros((10, 2, 3))
    pred = np.zeros((10, 2, 3))
    pred[:, :, 0] = 0.002 * np.arange(10)[:, None]  # drifts 2 mm per frame
    assert e_vel(pred, ref) == pytest.approx(2.0)
    assert e_acc(pred, ref) == pytest.approx(0.0, abs=1e-9)
    pred[:, :, 0] = 0.001 * np.arange(10)[:, None] ** 2  # second difference 2 mm/frame²
    assert e_acc(pred, ref) == pytest.approx(2.0)
    # Root-relative: moving the pelvis alone changes every other body's relative position.
    moved = ref.copy()
    moved[:, 0, 2] = 0.01
    assert mpjpe(moved, ref) == pytest.approx(10.0 / 2)  # pelvis term 0, other body 10 mm


def test_jerk_of_a_cubic():
    fps = 30.0
    t = np.arange(40) / fps
    positions = np.zeros((40, 1, 3))
    positions[:, 0, 2] = 2.0 * t**3  # third derivative 12 m/s³
    assert jerk(positions, fps) == pytest.approx(12.0, rel=1e-6)
    assert np.isnan(jerk(positions[:3], fps))


def test_contact_sliding():
    fps = 30.0
    frames = 10
    soles = np.zeros((frames, 2, 4, 3))
    soles[..., 0] = np.array([0.0, 0.1, 0.0, 0.1])  # a 10 cm sole, both feet
    soles[:, 0, :, 0] += 0.01 * np.arange(frames)[:, None]  # left foot slides 1 cm/frame on the ground
    soles[:, 1, :, 2] = 0.2  # right foot in the air: not a contact
    contacts = foot_contacts(soles)
    assert contacts[:, 0].all() and not contacts[:, 1].any()
    assert contact_sliding(soles, fps) == pytest.approx(0.01 * fps)
    soles[:, 0, :, 2] = 0.2
    assert np.isnan(contact_sliding(soles, fps))  # no contact at all


def test_nonfinite_frames_are_skipped():
    ref = _random_bodies()
    pred = ref + 0.001
    pred[5] = np.nan
    assert g_mpjpe(pred, ref) == pytest.approx(1000.0 * np.sqrt(3) * 0.001)
    assert np.isnan(g_mpjpe(np.full_like(ref, np.nan), ref))


def test_tracking_metrics_keys_and_shape_check():
    bodies = _random_bodies()
    metrics = tracking_metrics(bodies, bodies, 30.0)
    assert metrics["g_mpjpe_mm"] == 0.0 and metrics["mpjpe_mm"] == 0.0
    assert metrics["jerk_m_per_s3"] == metrics["reference_jerk_m_per_s3"]
    with pytest.raises(ValueError, match="equal shape"):
        g_mpjpe(bodies, bodies[:, :10])


def test_report_on_a_real_clip(robot, g1_moves_dir):
    from omg_core.sim.executor import Executor
    from omg_core.sim.report import body_positions, tracking_report

    motion = load_motion(g1_moves_dir / "B_HandsUp.csv")
    qpos = motion.qpos[:46]  # 1.5 s
    bodies = body_positions(robot, qpos)
    assert bodies.shape == (46, 30, 3)
    executor = Executor(robot)
    result = executor.run(qpos, motion.fps, root_assist=0.5)
    report = tracking_report(result, robot)
    metrics = report["metrics"]
    assert metrics["g_mpjpe_mm"] > 0 and metrics["mpjpe_mm"] > 0
    # Same start: the error grows from zero, so it stays well below a body length.
    assert metrics["mpjpe_mm"] < 300
    assert metrics["c_slide_m_per_s"] is not None and metrics["reference_c_slide_m_per_s"] is not None
    assert report["kept"] == result.kept and report["frames"] == 46
