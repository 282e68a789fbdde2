"""Tests for omg_core.motion.features: the 125-D canonical features on real G1 motion."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from omg_core.errors import MotionFormatError
from omg_core.motion import BODY_NAMES, G1, JOINT_NAMES, features
from omg_core.motion import rotations as R

F64 = torch.float64


def read_clip_30fps(path: Path) -> torch.Tensor:
    """A g1-moves CSV (60 FPS, root quaternion xyzw) -> qpos36 (wxyz) at 30 FPS."""
    rows = np.loadtxt(path, delimiter=",", dtype=np.float64)[::2]
    return torch.from_numpy(np.concatenate([rows[:, :3], rows[:, [6, 3, 4, 5]], rows[:, 7:]], axis=1))


@pytest.fixture(scope="module")
def clips(g1_moves_csvs: list[Path]) -> dict[str, torch.Tensor]:
    return {path.stem: read_clip_30fps(path) for path in g1_moves_csvs}


@pytest.fixture(scope="module")
def windows(clips: dict[str, torch.Tensor]) -> torch.Tensor:
    """(W, 70, 36): 10 history + 60 future frames, the paper's training windows, every 2 s of every clip."""
    out = [q[s : s + 70] for q in clips.values() for s in range(0, q.shape[0] - 70, 60)]
    return torch.stack(out)


def yaw_transform(qpos: torch.Tensor, yaw: float, shift: tuple[float, float, float]) -> torch.Tensor:
    """Rigidly rotate a motion about world z and translate it."""
    heading = R.quat_from_yaw(torch.tensor(yaw, dtype=qpos.dtype))
    out = qpos.clone()
    out[..., :3] = R.quat_rotate(heading, qpos[..., :3]) + torch.tensor(shift, dtype=qpos.dtype)
    out[..., 3:7] = R.quat_mul(heading, qpos[..., 3:7])
    return out


# --------------------------------------------------------------------------- layout


def test_channel_layout(g1_models_dir: Path) -> None:
    assert features.FEATURE_DIM == 125
    slices = [features.ROOT_POS, features.ROOT_ROT6D, features.JOINT_POS, features.BODY_POS]
    assert [s.stop - s.start for s in slices] == [3, 6, 29, 87]
    assert [s.start for s in slices[1:]] == [s.stop for s in slices[:-1]] and slices[-1].stop == 125
    names = features.CHANNEL_NAMES
    assert len(names) == len(set(names)) == 125
    assert names[features.JOINT_POS][3] == "joint_dof.left_knee_joint"
    assert names[features.BODY_POS][:3] == tuple(f"body_link_pos_local.left_hip_pitch_link.{a}" for a in "xyz")
    assert features.LINK_NAMES == BODY_NAMES[1:]
    stats = json.loads((g1_models_dir / "stats" / "g1_125d_stats.json").read_text())
    assert stats["feature"] == features.FEATURE_LAYOUT
    assert stats["rotation_representation"] == "rot6d"
    assert len(stats["mean"]) == len(stats["std"]) == features.FEATURE_DIM


def test_channels_hold_what_they_name(clips: dict[str, torch.Tensor]) -> None:
    qpos = clips["M_Move4"][:50]
    x = features.encode(qpos, anchor=0)
    torch.testing.assert_close(x[..., features.JOINT_POS], qpos[..., 7:], rtol=0, atol=0)
    # At the anchor frame the root sits at the origin, facing +x.
    torch.testing.assert_close(x[0, features.ROOT_POS], torch.zeros(3, dtype=F64), rtol=0, atol=1e-15)
    anchor_rot = R.rot6d_to_quat(x[0, features.ROOT_ROT6D])
    assert R.quat_yaw(anchor_rot).abs() < 1e-12
    torch.testing.assert_close(R.quat_tilt_angle(anchor_rot), R.quat_tilt_angle(qpos[0, 3:7]))
    # The waist yaw link sits at the pelvis origin, so its channels equal the root position's.
    links = x[..., features.BODY_POS].reshape(50, 29, 3)
    torch.testing.assert_close(links[:, features.LINK_NAMES.index("waist_yaw_link")], x[:, features.ROOT_POS])


# --------------------------------------------------------------------------- round trip


def test_round_trip_on_every_clip(clips: dict[str, torch.Tensor]) -> None:
    g1 = G1.load()
    assert len(clips) == 52
    for name, qpos in clips.items():
        anchor = 9  # the paper's last history frame
        x = features.encode(qpos, anchor, g1=g1)
        assert x.shape == (qpos.shape[0], 125) and x.dtype == F64
        back = features.decode(x, qpos[anchor])
        assert (back[:, :3] - qpos[:, :3]).abs().max() < 1e-5, name
        quat = R.quat_standardize(R.quat_normalize(qpos[:, 3:7]))
        assert (back[:, 3:7] - quat).abs().max() < 1e-5, name
        assert (back[:, 7:] - qpos[:, 7:]).abs().max() == 0, name
        assert (back[:, 3] >= 0).all()
        bodies = features.decode_body_positions(x, qpos[anchor])
        assert (bodies - g1.fk(qpos)[:, 1:]).abs().max() < 1e-5, name


def test_round_trip_of_batched_windows(windows: torch.Tensor) -> None:
    x = features.encode(windows, anchor=9)
    assert x.shape == windows.shape[:2] + (125,)
    back = features.decode(x, windows[:, 9])
    torch.testing.assert_close(back[..., :3], windows[..., :3], rtol=0, atol=1e-12)
    # The CSV quaternions carry 6 digits (norm 1 ± 1e-6); features hold the normalized rotation.
    expected = R.quat_to_matrix(R.quat_normalize(windows[..., 3:7]))
    assert (R.quat_to_matrix(back[..., 3:7]) - expected).abs().max() < 1e-12


def test_anchor_forms_agree(windows: torch.Tensor) -> None:
    batch = windows[:8]
    by_index = features.encode(batch, anchor=9)
    torch.testing.assert_close(features.encode(batch, anchor=batch[:, 9]), by_index, rtol=0, atol=0)
    torch.testing.assert_close(features.encode(batch, anchor=9 - 70), by_index, rtol=0, atol=0)
    # Any state can anchor a motion, e.g. the current robot state at inference time.
    other = batch[:, 40]
    x = features.encode(batch, anchor=other)
    torch.testing.assert_close(features.decode(x, other)[..., 7:], batch[..., 7:])
    torch.testing.assert_close(features.decode(x, other)[..., :3], batch[..., :3])


def test_float32(windows: torch.Tensor) -> None:
    batch = windows[:16].float()
    x = features.encode(batch, anchor=9)
    assert x.dtype == torch.float32
    back = features.decode(x, batch[:, 9])
    assert back.dtype == torch.float32
    # Measured ~1e-6: float32 keeps the round trip far below a millimetre.
    assert (back[..., :3] - batch[..., :3]).abs().max() < 1e-5
    ref = features.encode(windows[:16], anchor=9)
    assert (x.double() - ref).abs().max() < 1e-5


# --------------------------------------------------------------------------- canonicalization


@pytest.mark.parametrize("yaw,shift", [(0.0, (3.0, -2.0, 0.0)), (2.5, (0.0, 0.0, 0.0)), (-1.3, (10.0, 4.0, 0.3))])
def test_features_ignore_world_placement_and_heading(clips: dict[str, torch.Tensor], yaw: float, shift) -> None:
    qpos = clips["J_Dance17_Shuffle"][:300]
    moved = yaw_transform(qpos, yaw, shift)
    assert (moved[:, :3] - qpos[:, :3]).abs().max() > 0.1
    torch.testing.assert_close(features.encode(moved, 100), features.encode(qpos, 100), rtol=0, atol=1e-12)
    # Decoding with the moved anchor puts the motion back where it was moved to.
    back = features.decode(features.encode(qpos, 100), moved[100])
    torch.testing.assert_close(back[:, :3], moved[:, :3], rtol=0, atol=1e-12)


def test_canonicalization_keeps_tilt(clips: dict[str, torch.Tensor]) -> None:
    """Only yaw is removed: tilting the whole clip changes its features."""
    qpos = clips["J_Dance17_Shuffle"][:100]
    tilt = R.quat_from_axis_angle(torch.tensor([1.0, 0, 0], dtype=F64), torch.tensor(0.2, dtype=F64))
    tilted = qpos.clone()
    tilted[:, :3] = R.quat_rotate(tilt, qpos[:, :3])
    tilted[:, 3:7] = R.quat_mul(tilt, qpos[:, 3:7])
    assert (features.encode(tilted, 0) - features.encode(qpos, 0)).abs().max() > 0.01


def test_point_canonicalization(clips: dict[str, torch.Tensor]) -> None:
    g1 = G1.load()
    qpos = clips["B_AttackKarate"][:120].reshape(2, 60, 36)
    anchor = qpos[:, 9]
    points = g1.fk(qpos)  # (2, 60, 30, 3), e.g. a human reference or VR keypoints
    local = features.canonicalize_points(points, anchor)
    torch.testing.assert_close(features.uncanonicalize_points(local, anchor), points, rtol=0, atol=1e-12)
    # The same transform as the body channels of the motion features.
    x = features.encode(qpos, anchor=9)
    torch.testing.assert_close(local[..., 1:, :].reshape(2, 60, 87), x[..., features.BODY_POS], rtol=0, atol=1e-12)
    p_a, h_a = features.anchor_frame(anchor)
    torch.testing.assert_close(p_a, anchor[:, :3])
    assert h_a[:, 1:3].abs().max() == 0
    # One anchor may serve a batch of point sets (broadcasting).
    shared = features.canonicalize_points(points, anchor[0])
    torch.testing.assert_close(shared[0], local[0])


# --------------------------------------------------------------------------- official statistics


def test_features_resemble_the_official_statistics(windows: torch.Tensor, g1_models_dir: Path) -> None:
    """Loose: the official OMG-Data statistics and our g1-moves features describe the same robot."""
    stats = json.loads((g1_models_dir / "stats" / "g1_125d_stats.json").read_text())
    assert (stats["num_prev_states"], stats["canonical_frame_idx"]) == (10, 9)
    mean, std = np.array(stats["mean"]), np.array(stats["std"])
    x = features.encode(windows, anchor=stats["canonical_frame_idx"]).reshape(-1, 125).numpy()
    ours_mean, ours_std = x.mean(0), x.std(0)
    # The mean body layout is a standing G1 in the canonical frame: same shape, centimetre-level offsets.
    body, ours_body = mean[features.BODY_POS].reshape(29, 3), ours_mean[features.BODY_POS].reshape(29, 3)
    assert np.corrcoef(body.ravel(), ours_body.ravel())[0, 1] > 0.97
    assert np.abs(body - ours_body).max() < 0.1
    for stat_body in (body, ours_body):
        feet = [features.LINK_NAMES.index(f"{side}_ankle_roll_link") for side in ("left", "right")]
        assert (stat_body[feet, 2] < -0.6).all()  # feet ~0.67 m below the pelvis
        assert stat_body[features.LINK_NAMES.index("torso_link"), 2] > 0.03
        lefts = [i for i, n in enumerate(features.LINK_NAMES) if n.startswith("left")]
        rights = [i for i, n in enumerate(features.LINK_NAMES) if n.startswith("right")]
        assert (stat_body[lefts, 1] > 0).all() and (stat_body[rights, 1] < 0).all()
    # Joint angles: similar mean posture and spread.
    assert np.corrcoef(mean[features.JOINT_POS], ours_mean[features.JOINT_POS])[0, 1] > 0.85
    assert 0.5 < np.median(ours_std[features.JOINT_POS] / std[features.JOINT_POS]) < 1.5
    assert 0.7 < np.median(ours_std[features.BODY_POS] / std[features.BODY_POS]) < 1.4
    # Root: near the anchor on average, heading close to the anchor's.
    assert np.abs(ours_mean[features.ROOT_POS]).max() < 0.05 and np.abs(mean[features.ROOT_POS]).max() < 0.05
    diagonal = [features.ROOT_ROT6D.start, features.ROOT_ROT6D.start + 4]  # R00 and R11
    assert (mean[diagonal] > 0.8).all() and (ours_mean[diagonal] > 0.8).all()


def test_rot6d_channels_are_matrix_rows(windows: torch.Tensor) -> None:
    """r̃ = [R[0, :], R[1, :]] (the official codec's convention): a forward-leaning pelvis has R02 > 0."""
    x = features.encode(windows, anchor=9)
    quat = R.quat_normalize(windows[..., 3:7])
    mats = R.quat_to_matrix(R.quat_mul(R.quat_conjugate(R.quat_heading(quat[:, 9:10])), quat))
    torch.testing.assert_close(x[..., 3:6], mats[..., 0, :])
    torch.testing.assert_close(x[..., 6:9], mats[..., 1, :])
    # r̃ and j̃ describe the same pelvis: the hip pitch links hang at a fixed offset in the pelvis frame.
    links = x[..., features.BODY_POS].reshape(x.shape[:-1] + (29, 3))
    pelvis_rot = R.rot6d_to_matrix(x[..., features.ROOT_ROT6D])
    offset = torch.tensor([0.0, 0.064452, -0.1027], dtype=F64)  # left_hip_pitch_link in the pelvis frame
    hip = links[..., features.LINK_NAMES.index("left_hip_pitch_link"), :] - x[..., features.ROOT_POS]
    torch.testing.assert_close(hip, (pelvis_rot @ offset[:, None])[..., 0])
    # The g1-moves performers lean forward: hips behind the pelvis origin, R02 = sin(pitch) > 0.
    assert hip[..., 0].mean() < 0 and x[..., 5].mean() > 0


# --------------------------------------------------------------------------- errors, gradients, robots


def test_invalid_inputs_raise_clear_errors(windows: torch.Tensor) -> None:
    with pytest.raises(MotionFormatError, match=r"qpos must have shape \(\.\.\., T, 36\).*\(70, 35\)"):
        features.encode(windows[0, :, :35], 0)
    with pytest.raises(MotionFormatError, match=r"qpos must have shape"):
        features.encode(windows[0, 0], 0)  # one frame without a time axis
    with pytest.raises(MotionFormatError, match="anchor frame 70 is out of range for a motion of 70 frames"):
        features.encode(windows[0], 70)
    with pytest.raises(MotionFormatError, match="anchor must be a frame index"):
        features.encode(windows[0], 2.0)  # type: ignore[arg-type]
    with pytest.raises(MotionFormatError, match=r"anchor must have shape \(\.\.\., 36\)"):
        features.encode(windows[0], torch.zeros(7, dtype=F64))
    with pytest.raises(MotionFormatError, match=r"features must have shape \(\.\.\., T, 125\)"):
        features.decode(torch.zeros(10, 124, dtype=F64), windows[0, 0])
    with pytest.raises(MotionFormatError, match=r"points must have shape \(\.\.\., T, K, 3\)"):
        features.canonicalize_points(torch.zeros(10, 3, dtype=F64), windows[0, 0])


def test_gradients_flow_through_encode_and_decode(windows: torch.Tensor) -> None:
    qpos = windows[:2, :12].clone().requires_grad_(True)
    x = features.encode(qpos, anchor=9)
    back = features.decode(x, qpos[:, 9])
    (x.square().sum() + back.sum()).backward()
    assert qpos.grad is not None and torch.isfinite(qpos.grad).all()
    assert qpos.grad.abs().sum() > 0


def test_decode_orthonormalizes_network_outputs(windows: torch.Tensor) -> None:
    x = features.encode(windows[:4], anchor=9)
    noisy = x.clone()
    noisy[..., features.ROOT_ROT6D] = noisy[..., features.ROOT_ROT6D] * 1.7 + 0.05  # not a rotation any more
    quat = features.decode(noisy, windows[:4, 9])[..., 3:7]
    torch.testing.assert_close(quat.norm(dim=-1), torch.ones(quat.shape[:-1], dtype=F64))
    assert (quat[..., 0] >= 0).all()


def test_body_channels_follow_the_robot_model(windows: torch.Tensor, g1_models_dir: Path) -> None:
    batch = windows[:4]
    omg = features.encode(batch, 9)
    menagerie = features.encode(batch, 9, g1=G1.load(g1_models_dir / "menagerie_g1_29dof_rev_1_0_nomesh.xml"))
    torch.testing.assert_close(menagerie[..., : features.BODY_POS.start], omg[..., : features.BODY_POS.start])
    diff = (menagerie - omg)[..., features.BODY_POS].reshape(4, 70, 29, 3).norm(dim=-1).amax(dim=(0, 1))
    torso = features.LINK_NAMES.index("torso_link")
    assert 0.005 < diff[torso] < 0.02  # Menagerie's torso origin is 1 cm lower
    legs = [features.LINK_NAMES.index(n) for n in BODY_NAMES[1:13]]
    assert diff[legs].max() < 1e-12


def test_joint_names_in_channel_order() -> None:
    assert tuple(n.removeprefix("joint_dof.") for n in features.CHANNEL_NAMES[features.JOINT_POS]) == JOINT_NAMES
    assert math.isclose(len(features.CHANNEL_NAMES[features.BODY_POS]) / 3, 29)
