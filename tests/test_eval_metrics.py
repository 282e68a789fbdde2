"""Known answers for the shared evaluation metrics (paper app/exp_details, "Shared Evaluation Metrics")."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from omg_core.errors import ConfigError, MotionFormatError
from omg_core.eval import metrics as M
from omg_core.motion.g1 import BODY_NAMES, G1
from omg_core.motion.io import load_motion

FPS = 30.0


@pytest.fixture(scope="module")
def g1() -> G1:
    return G1.load()


@pytest.fixture(scope="module")
def clip(g1_moves_dir) -> np.ndarray:
    return load_motion(g1_moves_dir / "B_HandsUp.csv").qpos[:90].astype(np.float64)  # 3 s at 30 FPS


def _bodies(batch: int = 3, frames: int = 20, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(batch, frames, 30, 3))


# ----------------------------------------------------------------------------- reconstruction


def test_identical_motions_have_zero_error():
    bodies = _bodies()
    for metric in (M.g_mpjpe, M.mpjpe, M.ee_error, M.e_vel, M.e_acc):
        assert metric(bodies, bodies) == 0.0
        assert metric(bodies[0], bodies[0]) == 0.0  # one sequence (T, J, 3) works too


def test_constant_offset_is_global_error_only():
    ref = _bodies()
    pred = ref + np.array([0.03, -0.04, 0.0])  # 5 cm everywhere
    assert M.g_mpjpe(pred, ref) == pytest.approx(50.0)
    assert M.ee_error(pred, ref) == pytest.approx(50.0)
    assert M.mpjpe(pred, ref) == pytest.approx(0.0, abs=1e-9)
    assert M.e_vel(pred, ref) == pytest.approx(0.0, abs=1e-9)
    assert M.e_acc(pred, ref) == pytest.approx(0.0, abs=1e-9)


def test_batch_pools_every_term_like_the_papers_sums():
    ref = np.zeros((2, 10, 30, 3))
    pred = ref.copy()
    pred[0, :, :, 0] = 0.010  # sequence 0: 10 mm everywhere
    pred[1, :, :5, 0] = 0.040  # sequence 1: 40 mm on 5 of 30 bodies
    expected = 1000 * (0.010 * 300 + 0.040 * 50) / 600  # 1/(BTJ) Σ ‖·‖
    assert M.g_mpjpe(pred, ref) == pytest.approx(expected)
    # The same pooled value as the frames of both sequences concatenated into one.
    assert M.g_mpjpe(pred, ref) == pytest.approx(M.g_mpjpe(pred.reshape(20, 30, 3), ref.reshape(20, 30, 3)))


def test_root_relative_error_and_end_effectors():
    ref = np.zeros((4, 30, 3))
    moved = ref.copy()
    moved[:, 0, 2] = 0.029  # only the pelvis moves: every other body is 29 mm off relative to it
    assert M.mpjpe(moved, ref) == pytest.approx(29.0 * 29 / 30)
    assert M.g_mpjpe(moved, ref) == pytest.approx(29.0 / 30)
    hand = BODY_NAMES.index("left_wrist_yaw_link")
    moved = ref.copy()
    moved[:, hand, 0] = 0.1  # one hand 100 mm off: a fifth of the five end effectors
    assert M.ee_error(moved, ref) == pytest.approx(20.0)
    assert set(M.END_EFFECTOR_BODIES) == {
        "left_wrist_yaw_link", "right_wrist_yaw_link", "left_ankle_roll_link", "right_ankle_roll_link", "torso_link",
    }


def test_velocity_and_acceleration_errors_in_mm_per_frame():
    ref = np.zeros((10, 2, 3))
    pred = ref.copy()
    pred[:, :, 0] = 0.002 * np.arange(10)[:, None]  # drifts 2 mm per frame
    assert M.e_vel(pred, ref) == pytest.approx(2.0)
    assert M.e_acc(pred, ref) == pytest.approx(0.0, abs=1e-9)
    pred[:, :, 0] = 0.001 * np.arange(10)[:, None] ** 2  # second difference 2 mm/frame²
    assert M.e_acc(pred, ref) == pytest.approx(2.0)
    assert np.isnan(M.e_acc(pred[:2], ref[:2]))


def test_nonfinite_frames_are_left_out_and_shapes_checked():
    ref = _bodies(1)[0]
    pred = ref + 0.001
    pred[5] = np.nan
    assert M.g_mpjpe(pred, ref) == pytest.approx(1000.0 * np.sqrt(3) * 0.001)
    assert np.isnan(M.g_mpjpe(np.full_like(ref, np.nan), ref))
    with pytest.raises(MotionFormatError, match="equal shape"):
        M.g_mpjpe(ref, ref[:, :10])
    with pytest.raises(MotionFormatError, match=r"\(T, J, 3\)"):
        M.jerk(np.zeros((10, 3)), FPS)


def test_multi_draw_metrics_known_answers():
    """Two windows, three draws: each draw is the reference with every non-root body moved by a known offset."""
    ref = np.zeros((2, 4, 30, 3))
    draws = np.repeat(ref[:, None], 3, axis=1)  # (2, 3, 4, 30, 3)
    for k, offset_mm in enumerate((10.0, 30.0, 50.0)):
        draws[0, k, :, 1:, 0] = offset_mm / 1000  # window 0: draws 10, 30, 50 mm off along x
    draws[1, 0, :, 1:, 1] = 0.020  # window 1: +20 mm along y, -20 mm along y,
    draws[1, 1, :, 1:, 1] = -0.020
    draws[1, 2, -1, 1:, 2] = 0.060  # ... and one draw exact but in its last frame, 60 mm off there
    share = 29 / 30  # the pelvis is the root: root-relative, its own error is 0
    values = M.multi_draw_metrics(draws, ref)
    # Window 1's best draw over the horizon is the third (60 mm / 4 frames), at the last frame one of the others.
    assert values["best_of_k_mpjpe_mm"] == pytest.approx(share * (10.0 + 15.0) / 2)
    assert values["best_of_k_final_mm"] == pytest.approx(share * (10.0 + 20.0) / 2)
    # Means: window 0's draws average to 30 mm; window 1's +y and -y cancel, the last-frame 60 mm is a third.
    assert values["mean_of_k_mpjpe_mm"] == pytest.approx((30.0 * share + (20.0 * share) / 4) / 2)
    per_draw = [10.0, 30.0, 50.0, 20.0, 20.0, 60.0 / 4]
    assert values["draws_mpjpe_mm"] == pytest.approx(share * np.mean(per_draw))
    # APD: window 0's ordered pairs are 20, 40, 20 mm apart (x2); window 1's: 40 mm, and the third draw sits
    # 20 mm from the other two except in its last frame (sqrt(20^2 + 60^2) mm there).
    far = (3 * 20.0 + np.hypot(20.0, 60.0)) / 4
    expected = share * (2 * (20.0 + 40.0 + 20.0) + 2 * (40.0 + far + far)) / 12
    assert values["apd_mm"] == pytest.approx(expected)


def test_multi_draw_metrics_shapes_and_nonfinite_draws():
    ref = _bodies(2)
    draws = np.stack([ref, ref + 0.01], axis=1)  # (2, 2, T, 30, 3)
    draws[0, 1] = np.nan  # window 0's second draw diverged: left out of its means
    values = M.multi_draw_metrics(draws, ref)
    assert values["best_of_k_mpjpe_mm"] == 0.0 and values["mean_of_k_mpjpe_mm"] == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(MotionFormatError, match=r"\(B, K, T, J, 3\)"):
        M.multi_draw_metrics(ref, ref)
    with pytest.raises(ConfigError, match="at least 2 draws"):
        M.multi_draw_metrics(ref[:, None], ref)


# ----------------------------------------------------------------------------- physical plausibility


def test_jerk_of_a_cubic_is_its_third_derivative():
    t = np.arange(40) / FPS
    positions = np.zeros((2, 40, 1, 3))
    positions[0, :, 0, 2] = 2.0 * t**3  # d³/dt³ = 12 m/s³
    positions[1, :, 0, 0] = -0.5 * t**3 + t**2 + t  # d³/dt³ = -3 m/s³ (norm 3)
    assert M.jerk(positions[:1], FPS) == pytest.approx(12.0, rel=1e-6)
    assert M.jerk(positions, FPS) == pytest.approx(7.5, rel=1e-6)  # pooled over both
    assert np.isnan(M.jerk(positions[:, :3], FPS))
    with pytest.raises(ConfigError):
        M.jerk(positions, 0.0)


def _soles(frames: int = 12) -> np.ndarray:
    soles = np.zeros((frames, 2, 4, 3))
    soles[..., 0] = np.array([0.14, 0.14, -0.07, -0.07])
    soles[:, 1, :, 1] = -0.2
    return soles


def test_planted_feet_do_not_slide_and_a_dragged_foot_does():
    soles = _soles()
    assert M.contact_sliding(soles, FPS) == 0.0  # both feet planted
    dragged = soles.copy()
    dragged[:, 0, :, 0] += 0.01 * np.arange(12)[:, None]  # left foot dragged 1 cm/frame along the floor
    assert M.contact_sliding(dragged, FPS) == pytest.approx(0.5 * 0.01 * FPS)  # mean over both feet's steps
    dragged[:, 1, :, 2] = 0.2  # right foot lifted: only the dragged foot's steps remain
    assert M.contact_sliding(dragged, FPS) == pytest.approx(0.3)
    # The slide speed is the fastest sole point: a heel swinging about the planted toe counts in full.
    pivot = soles.copy()
    pivot[:, 0, 2:, 1] += 0.005 * np.arange(12)[:, None]  # heel corners move 5 mm/frame sideways
    pivot[:, 1, :, 2] = 0.2
    assert M.contact_sliding(pivot, FPS) == pytest.approx(0.15)


def test_contact_needs_height_and_slow_vertical_motion():
    soles = _soles(6)
    soles[:, :, :, 2] = np.array([0.2, 0.1, 0.02, 0.015, 0.012, 0.01])[:, None, None]  # landing feet
    soles[:, :, :, 0] += 0.02 * np.arange(6)[:, None, None]  # and sliding 2 cm/frame
    steps = M.contact_steps(soles, FPS)
    # Steps 2->3 .. 4->5 are low and slow (<= 0.15 m/s vertical); 1->2 passes 8 cm in a frame (2.4 m/s).
    np.testing.assert_array_equal(steps[:, 0], [False, False, True, True, True])
    config = M.ContactConfig(vertical_speed_threshold_m_per_s=0.1)
    np.testing.assert_array_equal(M.contact_steps(soles, FPS, config)[:, 0], [False, False, False, True, True])
    assert M.contact_sliding(soles, FPS) == pytest.approx(0.6)
    heights = M.foot_contacts(soles, height_threshold_m=0.025)
    np.testing.assert_array_equal(heights[:, 0], [False, False, True, True, True, True])


def test_contact_sliding_of_a_real_clip(g1, clip):
    soles = g1.sole_points(torch.as_tensor(clip)).numpy()  # (T, 2, 4, 3)
    value = M.contact_sliding(soles, FPS)
    assert 0.0 < value < 1.0  # real mocap slides a little, far below walking speed
    batched = M.contact_sliding(np.stack([soles, soles]), FPS)
    assert batched == pytest.approx(value)


# ----------------------------------------------------------------------------- execution failures


def _standing(g1: G1, frames: int = 40) -> np.ndarray:
    return np.repeat(np.array(g1.stand_qpos, dtype=np.float64)[None], frames, axis=0)


def test_a_falling_motion_has_fallen(g1):
    standing = _standing(g1)
    assert not M.sequence_fallen(standing)
    falling = standing.copy()
    falling[:, 2] = np.concatenate([np.linspace(0.79, 0.12, 20), np.full(20, 0.12)])  # drops and lies
    assert M.sequence_fallen(falling)
    brief = standing.copy()
    brief[10:15, 2] = 0.1  # 5 frames below 0.2 m: shorter than the 10-frame rule
    assert not M.sequence_fallen(brief)
    tilted = standing.copy()
    tilted[:, 3:7] = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0]  # 90° roll: θ > 85°
    assert M.sequence_fallen(tilted)
    diverged = standing.copy()
    diverged[30:] = np.nan
    assert M.sequence_fallen(diverged)
    assert M.fall_rate(np.stack([standing, falling, brief, tilted])) == pytest.approx(0.5)


def test_joint_limit_rate_on_an_edited_clip(g1, clip):
    limits = g1.joint_limits
    assert M.joint_limit_rate(clip[None], limits) == 0.0  # the real clip stays inside the ranges
    knee = 7 + g1.joint_index("left_knee_joint")
    over = clip.copy()
    over[40, knee] = limits[knee - 7, 1] + 2e-4  # one frame, one joint, 2e-4 rad past the upper limit
    within_eps = clip.copy()
    within_eps[40, knee] = limits[knee - 7, 1] + 5e-5  # past the limit but within ε = 1e-4
    under = clip.copy()
    under[10:12, 7] = limits[0, 0] - 0.3
    assert M.joint_limit_violated(over, limits)
    assert not M.joint_limit_violated(within_eps, limits)
    assert M.joint_limit_rate(np.stack([clip, over, within_eps, under]), limits) == pytest.approx(0.5)
    assert M.joint_limit_rate(np.stack([clip, within_eps]), limits, eps=1e-5) == pytest.approx(0.5)
    with pytest.raises(ConfigError, match=r"\(29, 2\)"):
        M.joint_limit_rate(clip[None], limits[:10])


# ----------------------------------------------------------------------------- Fréchet distance


def test_frechet_distance_known_answers():
    rng = np.random.default_rng(0)
    features = rng.normal(size=(200, 8))
    assert M.frechet_distance(features, features) == pytest.approx(0.0, abs=1e-9)
    shift = np.arange(8) * 0.1
    assert M.frechet_distance(features, features + shift) == pytest.approx(float(shift @ shift), rel=1e-9)
    # Diagonal Gaussians: ‖μ_r − μ_g‖² + Σ (σ_r − σ_g)².
    mu_r, mu_g = np.zeros(3), np.array([1.0, 0.0, 2.0])
    sigma_r, sigma_g = np.diag([1.0, 4.0, 9.0]), np.diag([4.0, 4.0, 1.0])
    expected = 5.0 + (1 - 2) ** 2 + 0.0 + (3 - 1) ** 2
    assert M.frechet_distance_from_stats(mu_r, sigma_r, mu_g, sigma_g) == pytest.approx(expected)


def test_frechet_distance_with_fewer_samples_than_dimensions():
    rng = np.random.default_rng(1)
    few = rng.normal(size=(16, 64))  # rank-deficient covariance
    assert M.frechet_distance(few, few) == pytest.approx(0.0, abs=1e-8)
    assert M.frechet_distance(few, few + 1.0) == pytest.approx(64.0, rel=1e-8)
    with pytest.raises(ConfigError, match="at least 2 samples"):
        M.frechet_distance(few[:1], few)


def test_sim_tracking_metrics_agree_with_the_shared_definitions():
    from omg_core.sim import metrics as sim_metrics

    pred, ref = _bodies(1, 25, seed=3)[0], _bodies(1, 25, seed=4)[0]
    for name in ("g_mpjpe", "mpjpe", "e_vel", "e_acc"):
        assert getattr(sim_metrics, name)(pred, ref) == pytest.approx(getattr(M, name)(pred, ref))
    assert sim_metrics.jerk(pred, FPS) == pytest.approx(M.jerk(pred, FPS))
