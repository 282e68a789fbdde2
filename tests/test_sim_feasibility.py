"""Tracker-free feasibility: inverse dynamics root wrench vs what the feet can supply."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from omg_core.errors import MotionFormatError
from omg_core.motion.io import load_motion
from omg_core.sim.feasibility import (
    FeasibilityConfig,
    calibrate_ground,
    contact_wrench_residual,
    feasibility,
    inverse_dynamics,
    smoothed_derivatives,
)
from omg_core.sim.perturb import edit_envelope, floated, leaned
from omg_core.sim.scene import GRAVITY, build_scene
from omg_core.sim.soles import sole_points_for_qpos

CLIPS = ("B_HandsUp", "J_Dance0_StepTouch", "M_ShortMove14")
SECONDS = 6.0


@pytest.fixture(scope="module")
def scene():
    from omg_core.motion.g1 import G1

    return build_scene(G1.load(), timestep=0.002)


@pytest.fixture(scope="module")
def clips(g1_moves_dir):
    out = {}
    for name in CLIPS:
        motion = load_motion(g1_moves_dir / f"{name}.csv")
        out[name] = motion.qpos[: int(SECONDS * motion.fps)].astype(np.float64)
    return out


def test_static_pose_needs_body_weight_through_the_com(scene, clips):
    qpos = np.repeat(clips["B_HandsUp"][:1], 5, axis=0)
    zeros = np.zeros((5, 35))
    wrench, joint_torque = inverse_dynamics(scene, qpos, zeros, zeros)
    weight = scene.mass * GRAVITY
    np.testing.assert_allclose(wrench[:, :3], np.tile([0.0, 0.0, weight], (5, 1)), atol=1e-6)
    data = mujoco.MjData(scene.model)
    scene.write_state(data, qpos[0])
    mujoco.mj_forward(scene.model, data)
    com = data.subtree_com[scene.root_body_id]
    # The support force acts through the centre of mass: torque about the pelvis = (c - p) x F.
    np.testing.assert_allclose(wrench[0, 3:], np.cross(com - qpos[0, :3], [0.0, 0.0, weight]), atol=1e-6)
    assert np.abs(joint_torque).max() < scene.effort_limits.max()


def test_smoothed_derivatives_of_a_known_motion():
    fps = 30.0
    t = np.arange(90) / fps
    qpos = np.zeros((90, 36))
    qpos[:, 3] = 1.0
    qpos[:, 2] = 0.8 + 0.5 * t**2  # a = 1 m/s²
    qpos[:, 10] = np.sin(t)
    qvel, qacc = smoothed_derivatives(qpos, fps, FeasibilityConfig())
    inner = slice(10, -10)
    np.testing.assert_allclose(qvel[inner, 2], t[inner], atol=1e-6)
    np.testing.assert_allclose(qacc[inner, 2], 1.0, atol=1e-6)
    np.testing.assert_allclose(qacc[inner, 6 + 3], -np.sin(t[inner]), atol=2e-3)


def test_contact_fit_cases(scene, clips):
    qpos = clips["B_HandsUp"][:1]
    points = sole_points_for_qpos(scene.robot, qpos)
    assert points.shape == (1, 2, 4, 3)
    ground = float(points[..., 2].min())
    points[..., 2] = ground  # both feet flat on the floor
    centre = points[0].reshape(-1, 3).mean(axis=0)
    root = centre + np.array([0.0, 0.0, 0.7])
    weight = scene.mass * GRAVITY
    config = FeasibilityConfig()

    def residual(wrench):
        out, count = contact_wrench_residual(wrench[None], root[None], points, ground, config)
        return out[0], int(count[0])

    # Weight through the middle of the support: fully supplied.
    upright = np.array([0, 0, weight, *np.cross(centre - root, [0, 0, weight])])
    res, count = residual(upright)
    assert count == 8 and np.linalg.norm(res) < 1e-6 * weight
    # Pulling the robot down (negative normal force) is impossible.
    res, _ = residual(-upright)
    assert np.linalg.norm(res[:3]) > 0.9 * weight
    # A sideways push within friction (mu = 0.8, along a cone generator) is supplied...
    within = np.array([0.75 * weight, 0.0, weight, 0, 0, 0])
    within[3:] = np.cross(centre - root, within[:3])
    res, _ = residual(within)
    assert np.linalg.norm(res) < 1e-6 * weight
    # ...one beyond it is not: the excess remains.
    sideways = np.array([0.0, 1.5 * weight, weight, 0, 0, 0])
    sideways[3:] = np.cross(centre - root, sideways[:3])
    res, _ = residual(sideways)
    assert np.linalg.norm(res[:3]) > 0.5 * weight
    # Weight acting 40 cm outside the feet: no centre of pressure there.
    outside = centre + np.array([0.0, 0.4, 0.0])
    lean = np.array([0, 0, weight, *np.cross(outside - root, [0, 0, weight])])
    res, _ = residual(lean)
    assert np.linalg.norm(res) > 0.1 * weight
    # No sole on the ground: nothing is supplied.
    res, count = contact_wrench_residual(upright[None], root[None], points + [0, 0, 0.2], ground, config)
    assert count[0] == 0
    np.testing.assert_allclose(res[0], upright)


def test_ground_calibration_is_bounded():
    points = np.zeros((10, 2, 4, 3))
    points[..., 2] = 0.02
    assert calibrate_ground(points, 0.05) == pytest.approx(0.02)
    points[..., 2] = 0.3  # floating as a whole: not calibrated away
    assert calibrate_ground(points, 0.05) == pytest.approx(0.05)


def test_real_clips_score_low_and_edits_score_high(scene, clips):
    fps = 30.0
    scores = {}
    for name, qpos in clips.items():
        real = feasibility(qpos, fps, scene=scene).summary()
        up = feasibility(floated(qpos, fps), fps, scene=scene).summary()
        tilted = feasibility(leaned(qpos, fps), fps, scene=scene).summary()
        scores[name] = (real["score_pct_bw"], up["score_pct_bw"], tilted["score_pct_bw"])
        assert abs(real["ground_height_m"]) <= 0.05
        assert real["frames"] == qpos.shape[0]
    for name, (real, up, tilted) in scores.items():
        assert real < 15.0, (name, scores[name])
        assert up > 2.0 * real and up > 30.0, (name, scores[name])
        assert tilted > 1.5 * real and tilted > 10.0, (name, scores[name])


def test_per_frame_residual_marks_the_floating_segment(scene, clips):
    fps = 30.0
    qpos = floated(clips["J_Dance0_StepTouch"], fps, height_m=0.2)
    report = feasibility(qpos, fps, scene=scene)
    frames = qpos.shape[0]
    residual = report.residual_bw
    assert residual.shape == (frames,) and report.residual_wrench.shape == (frames, 6)
    lifted = edit_envelope(frames, fps) > 0.99  # fully lifted: no foot within 3 cm of the ground
    assert (report.contact_points[lifted] == 0).all()
    # In the air the whole required wrench remains: about one body weight (gravity) or more.
    assert np.median(residual[lifted]) > 0.8
    assert np.median(residual[:20]) < 0.2  # before the edit


def test_bad_inputs(scene):
    with pytest.raises(MotionFormatError, match=r"\(T, 36\)"):
        feasibility(np.zeros((10, 30)), 30.0, scene=scene)
    with pytest.raises(MotionFormatError, match="at least 3 frames"):
        feasibility(np.zeros((2, 36)), 30.0, scene=scene)
    bad = np.zeros((5, 36))
    bad[:, 3] = 1.0
    bad[2, 8] = np.inf
    with pytest.raises(MotionFormatError, match="frame 2, column 8"):
        feasibility(bad, 30.0, scene=scene)
    with pytest.raises(ValueError):
        FeasibilityConfig(friction=0.0)
