"""The ``human_ref`` modality: contract, loaders, the G1 proxy, canonicalization, a tiny model end to end.

Real data: g1-moves clips (for the G1 -> 22-joint proxy) and the holosoma
Mixamo climbing mocap (a real human, 53 joints, ~120 FPS) from ../shared.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from omg_core.diffusion import HISTORY_KEY, CosineSchedule, DDIMScheduler, Guidance, ddim_sample, x0_mse
from omg_core.model import Condition
from omg_core.model.denoiser import OMGDenoiser
from omg_core.model.pretrained import load_pretrained, save_pretrained
from omg_core.motion import features
from omg_core.motion.g1 import G1
from omg_core.motion.io import read_g1_csv
from omg_core.motion.normalizer import Normalizer
from omg_core.motion.rotations import quat_from_yaw, quat_mul, quat_rotate, quat_tilt_angle
from omg_core.plugins import (
    ALLOW_ENV,
    DENY_ENV,
    STRICT_ENV,
    ConditionError,
    get_modality,
    reset_plugins,
)
from omg_core.testing import check_modality
from omg_modalities.human_ref import (
    MIXAMO_JOINT_NAMES,
    SMPL_JOINT_NAMES,
    HumanRefConfig,
    HumanReference,
    HumanRefSpec,
    bone_lengths,
    g1_proxy_human_joints,
    human_ref_features,
    human_ref_joints,
    load_human_reference,
    mixamo_to_smpl_joints,
    resample_positions,
    y_up_to_z_up,
)
from omg_core.plugins import resolve_modalities

FPS = 30.0
H = 60
MIXAMO_FILE = "mocap_climb_seq_1_joint_positions_f0-2422.npy"
J = {name: index for index, name in enumerate(SMPL_JOINT_NAMES)}


@pytest.fixture()
def human_ref_registry(monkeypatch):
    """The registry with only the installed ``human_ref`` entry point loaded (others may be mid-development)."""
    monkeypatch.setenv(ALLOW_ENV, "human_ref")
    monkeypatch.delenv(DENY_ENV, raising=False)
    monkeypatch.delenv(STRICT_ENV, raising=False)
    reset_plugins()
    yield
    reset_plugins()


@pytest.fixture(scope="module")
def spec() -> HumanRefSpec:
    return HumanRefSpec()


@pytest.fixture(scope="module")
def g1() -> G1:
    return G1.load()


@pytest.fixture(scope="module")
def salsa(g1_moves_dir) -> torch.Tensor:
    """A real dance clip with turns, 30 FPS qpos (T, 36) float64."""
    return torch.as_tensor(read_g1_csv(g1_moves_dir / "J_Dance2_Salsa.csv").qpos, dtype=torch.float64)


@pytest.fixture(scope="module")
def mixamo(human_dir) -> HumanReference:
    return load_human_reference(human_dir / MIXAMO_FILE, fps=120.0)


def _yaw_move(qpos: torch.Tensor, yaw: float, shift: tuple[float, float, float]) -> torch.Tensor:
    """Rotate a whole motion about world z by ``yaw`` (about the origin) and translate it by ``shift``."""
    turn = quat_from_yaw(torch.tensor(yaw, dtype=qpos.dtype))
    moved = qpos.clone()
    moved[..., :3] = quat_rotate(turn.expand(qpos.shape[:-1] + (4,)), qpos[..., :3]) + torch.tensor(
        shift, dtype=qpos.dtype
    )
    moved[..., 3:7] = quat_mul(turn.expand(qpos.shape[:-1] + (4,)), qpos[..., 3:7])
    return moved


# ----------------------------------------------------------------- contract and registration


def test_contract_with_a_small_config(spec):  # the default config: tests/test_modality_contracts.py
    check_modality(
        spec, config=HumanRefConfig(encoder_dim=24, encoder_layers=3, adapter="adaln"), hidden_dim=48, num_layers=3
    )


def test_config_defaults_are_the_papers():
    config = HumanRefConfig()
    assert (config.kind, config.dropout, config.guidance_scale, config.adapter) == ("human_ref", 0.5, 2.0, "film")
    assert HumanRefSpec().input_dim(config) == 66
    with pytest.raises(ValueError, match="dropout"):
        HumanRefConfig(dropout=-0.1)
    with pytest.raises(ValueError, match="extra"):
        HumanRefConfig(num_joints=24)


# ----------------------------------------------------------------- the G1 proxy on real clips


def test_g1_proxy_is_anatomical_on_real_clips(g1_moves_dir, g1):
    for clip in ("B_HandsUp", "J_Dance2_Salsa", "B_AttackKarate"):
        qpos = torch.as_tensor(read_g1_csv(g1_moves_dir / f"{clip}.csv").qpos, dtype=torch.float64)
        joints = g1_proxy_human_joints(qpos, g1)  # (T, 22, 3)
        assert joints.shape == (qpos.shape[0], 22, 3)
        assert torch.equal(joints[:, J["pelvis"]], qpos[:, :3])  # the pelvis is the floating base
        # Standing upright (pelvis high, pelvis and torso within 15° of vertical, both feet down): the head
        # 0.38-0.5 m above the pelvis (the G1's head, not a human's 0.6 m), then neck, spine, hips, knees,
        # ankles in descending order.
        feet = joints[..., [J["left_foot"], J["right_foot"]], 2]  # (T, 2)
        assert feet.min() > -0.05 and feet.min() < 0.03  # on the floor
        _, body_quat = g1.fk_full(qpos)
        torso_tilt = quat_tilt_angle(body_quat[:, g1.body_index("torso_link")])
        standing = (
            (qpos[:, 2] > 0.7)
            & (quat_tilt_angle(qpos[:, 3:7]) < math.radians(15))
            & (torso_tilt < math.radians(15))
            & (feet.max(dim=-1).values < 0.06)
        )
        assert standing.sum() > 0.2 * qpos.shape[0], clip
        z = joints[standing][..., 2]  # (N, 22)
        head_height = z[:, J["head"]] - z[:, J["pelvis"]]
        assert head_height.min() > 0.38 and head_height.max() < 0.5, clip
        for upper, lower in (
            ("head", "neck"),
            ("neck", "spine3"),
            ("spine3", "spine2"),
            ("spine2", "spine1"),
            ("spine1", "pelvis"),
            ("pelvis", "left_hip"),
            ("left_hip", "left_knee"),
            ("left_knee", "left_ankle"),
            ("right_knee", "right_ankle"),
        ):
            assert (z[:, J[upper]] > z[:, J[lower]]).all(), (clip, upper, lower)
        # Left joints on the robot's left: positive y in the pelvis frame (hips) and torso frame (upper body).
        for frame_body, sides in (("pelvis", ("hip",)), ("torso_link", ("collar", "shoulder"))):
            origin = joints[:, J["pelvis"]] if frame_body == "pelvis" else g1.fk(qpos)[:, g1.body_index("torso_link")]
            inverse = body_quat[:, None, g1.body_index(frame_body)] * torch.tensor(
                [1.0, -1.0, -1.0, -1.0], dtype=qpos.dtype
            )
            local = quat_rotate(inverse.expand(-1, 22, -1), joints - origin[:, None])  # (T, 22, 3)
            for side in sides:
                assert (local[:, J[f"left_{side}"], 1] > 0.03).all() and (local[:, J[f"right_{side}"], 1] < -0.03).all()
        # Near-rigid bones (the hips' offset chain moves the knee points by a few mm), left = right.
        lengths = bone_lengths(joints.numpy())  # (T, 21)
        assert lengths.std(axis=0).max() < 0.01, clip
        parent = {name: SMPL_JOINT_NAMES.index(name) - 1 for name in SMPL_JOINT_NAMES[1:]}
        median = np.median(lengths, axis=0)
        for side in ("knee", "ankle", "elbow", "wrist", "foot", "shoulder", "collar"):
            tolerance = 0.015 if side == "knee" else 0.005  # hip_pitch -> knee spans the hip roll/yaw offsets
            assert median[parent[f"left_{side}"]] == pytest.approx(median[parent[f"right_{side}"]], abs=tolerance)
        # The wrists end the arms: upper arm and forearm as long as the G1's (0.19 m and 0.18 m).
        upper_arm = lengths[:, parent["left_elbow"]]
        forearm = lengths[:, parent["left_wrist"]]
        assert np.allclose(upper_arm, 0.19, atol=0.01) and np.allclose(forearm, 0.185, atol=0.01)


def test_g1_proxy_numpy_and_batched(salsa, g1):
    window = salsa[:8]
    batched = g1_proxy_human_joints(window.reshape(2, 4, 36), g1)  # (8, 36) -> (2, 4, 36)
    assert batched.shape == (2, 4, 22, 3)
    assert torch.allclose(batched.reshape(8, 22, 3), g1_proxy_human_joints(window, g1))  # (2,4,22,3) -> (8,22,3)
    as_numpy = g1_proxy_human_joints(window.numpy(), g1)
    assert isinstance(as_numpy, np.ndarray) and np.allclose(as_numpy, g1_proxy_human_joints(window, g1).numpy())


# ----------------------------------------------------------------- canonicalization


def test_features_are_invariant_to_moving_and_turning_the_clip(salsa, g1, spec):
    config = spec.default_config()
    anchor_index = 300
    moved = _yaw_move(salsa, yaw=2.3, shift=(4.0, -7.5, 0.0))
    outputs = []
    for qpos in (salsa, moved):
        joints = g1_proxy_human_joints(qpos[anchor_index + 1 : anchor_index + 1 + H], g1)
        reference = HumanReference(joints=joints.numpy(), fps=FPS, anchor_qpos=qpos[anchor_index].numpy())
        outputs.append(spec.preprocess(reference, config, horizon=H, fps=FPS).value)
    assert not torch.allclose(g1_proxy_human_joints(moved[:1], g1), g1_proxy_human_joints(salsa[:1], g1))
    assert torch.allclose(outputs[0], outputs[1], atol=1e-5)
    # The canonical frame: the anchor's pelvis at the origin, x along its heading.
    at_anchor = human_ref_features(
        g1_proxy_human_joints(salsa[anchor_index : anchor_index + 1], g1), salsa[anchor_index]
    )
    pelvis = at_anchor.reshape(22, 3)[J["pelvis"]]  # (1, 66) -> (22, 3)
    assert torch.allclose(pelvis, torch.zeros(3, dtype=pelvis.dtype), atol=1e-9)
    left = at_anchor.reshape(22, 3)[J["left_hip"]] - at_anchor.reshape(22, 3)[J["right_hip"]]
    assert abs(float(left[0])) < 0.03 and float(left[1]) > 0.1  # hips across y: the robot faces +x


def test_features_use_the_motion_features_transform(salsa, g1):
    """Same frame as the 125-D motion features: FK links canonicalized by human_ref and by features.encode agree."""
    qpos = salsa[200:270]
    encoded = features.encode(qpos, anchor=9, g1=g1)  # (70, 125)
    links = encoded[:, features.BODY_POS].reshape(70, 29, 3)  # (70, 87) -> (70, 29, 3)
    joints = g1_proxy_human_joints(qpos, g1)
    canonical = human_ref_features(joints, qpos[9]).reshape(70, 22, 3)  # (70, 66) -> (70, 22, 3)
    for joint, link in (("left_knee", "left_knee_link"), ("right_wrist", "right_wrist_yaw_link")):
        assert torch.allclose(canonical[:, J[joint]], links[:, g1.body_index(link) - 1], atol=1e-9)
    assert torch.allclose(human_ref_joints(human_ref_features(joints, qpos[9]), qpos[9]), joints, atol=1e-9)


def test_align_to_anchor_ignores_where_the_human_was(mixamo, salsa, spec):
    config = spec.default_config()
    anchor = salsa[400].numpy()
    turn = quat_from_yaw(torch.tensor(-1.1, dtype=torch.float64))
    joints = torch.as_tensor(mixamo.joints[:240], dtype=torch.float64)
    elsewhere = quat_rotate(turn.expand(240, 22, 4), joints) + torch.tensor([10.0, 3.0, 0.0], dtype=torch.float64)
    values = []
    for points in (joints, elsewhere):
        reference = HumanReference(points.numpy(), fps=120.0, anchor_qpos=anchor, align_to_anchor=True)
        values.append(spec.preprocess(reference, config, horizon=H, fps=FPS).value)
    assert torch.allclose(values[0], values[1], atol=1e-5)
    first = values[0][0, 0].reshape(22, 3)  # (66,) -> (22, 3)
    # The human's pelvis on the anchor's (x, y), heights kept; the hips across the canonical y axis.
    assert torch.allclose(first[J["pelvis"], :2], torch.zeros(2), atol=1e-5)
    assert float(first[J["pelvis"], 2]) == pytest.approx(mixamo.joints[0, 0, 2] - anchor[2], abs=1e-5)
    hips = first[J["left_hip"]] - first[J["right_hip"]]
    assert abs(float(hips[0])) < 0.05 and float(hips[1]) > 0.15


# ----------------------------------------------------------------- loaders and resampling


def test_mixamo_mocap_maps_to_plausible_smpl_joints(mixamo, human_dir):
    raw = np.load(human_dir / MIXAMO_FILE, allow_pickle=False)
    assert raw.shape == (2423, 53, 3) and len(MIXAMO_JOINT_NAMES) == 53
    assert mixamo.joints.shape == (2423, 22, 3) and mixamo.fps == 120.0
    index = {name: i for i, name in enumerate(MIXAMO_JOINT_NAMES)}
    assert np.array_equal(mixamo.joints[:, J["left_wrist"]], raw[:, index["LeftHand"]])
    assert np.allclose(mixamo.joints[:, J["spine2"]], (raw[:, index["Spine"]] + raw[:, index["Spine1"]]) / 2)
    lengths = np.median(bone_lengths(mixamo.joints), axis=0)  # (21,)
    parent = {name: SMPL_JOINT_NAMES.index(name) - 1 for name in SMPL_JOINT_NAMES[1:]}
    for bone, (low, high) in {
        "left_knee": (0.33, 0.5),
        "left_ankle": (0.35, 0.5),
        "left_elbow": (0.22, 0.35),
        "left_wrist": (0.2, 0.3),
        "left_hip": (0.06, 0.15),
    }.items():
        assert low < lengths[parent[bone]] < high, bone
        assert lengths[parent[bone]] == pytest.approx(lengths[parent[bone.replace("left", "right")]], abs=0.01)
    torso = mixamo.joints[:, J["head"]] - mixamo.joints[:, J["pelvis"]]
    assert 0.55 < np.median(np.linalg.norm(torso, axis=-1)) < 0.8
    assert np.median(mixamo.joints[:, J["pelvis"], 2]) > 0.8  # metres, z up
    assert (mixamo.joints[:, J["head"], 2] > mixamo.joints[:, J["left_ankle"], 2]).mean() > 0.95


def test_resampling_to_30_fps(mixamo):
    at_30 = mixamo.resampled(30.0)
    assert at_30.num_frames == 606 and at_30.fps == 30.0  # 2423 frames at 120 FPS span 20.18 s
    assert np.allclose(at_30.joints, mixamo.joints[::4], atol=1e-6)  # integer ratio: every 4th frame
    at_50 = resample_positions(mixamo.joints[:13].astype(np.float64), 120.0, 50.0)  # 0.1 s -> 6 frames
    assert at_50.shape == (6, 22, 3)
    # frame 1 of 50 FPS is t = 0.02 s = source frame 2.4: 60 % of the way from frame 2 to 3
    assert np.allclose(at_50[1], 0.6 * mixamo.joints[2] + 0.4 * mixamo.joints[3], atol=1e-6)
    # preprocess resamples the same way
    window, valid = mixamo.window(H, FPS)
    assert valid.all() and np.allclose(window, mixamo.joints[: 4 * H : 4], atol=1e-6)


def test_preprocess_masks_frames_past_the_end_and_slides_with_start_time(mixamo, salsa, spec):
    config = spec.default_config()
    anchor = salsa[100].numpy()
    short = HumanReference(mixamo.joints[:81], fps=120.0, anchor_qpos=anchor)  # 0.667 s -> 21 frames at 30 FPS
    condition = spec.preprocess(short, config, horizon=H, fps=FPS)
    assert condition.value.shape == (1, H, 66) and condition.mask.shape == (1, H)
    assert condition.mask[0, :21].all() and not condition.mask[0, 21:].any()
    assert torch.count_nonzero(condition.value[0, 21:]) == 0
    later = spec.preprocess(dataclasses.replace(mixamo.with_anchor(anchor), start_time=1.0), config, horizon=H, fps=FPS)
    expected = human_ref_features(
        torch.as_tensor(mixamo.joints[120 : 120 + 4 * H : 4], dtype=torch.float64), torch.as_tensor(anchor)
    )
    assert torch.allclose(later.value[0], expected.float(), atol=1e-5)
    with pytest.raises(ConditionError, match="past the end"):
        spec.preprocess(HumanReference(mixamo.joints, 120.0, anchor, start_time=25.0), config, horizon=H, fps=FPS)


def test_amass_style_npz_with_y_up(mixamo, tmp_path, salsa, spec):
    # SMPL's y-up frame: z-up (x, y, z) is y-up (x, z, -y).
    smplx_like = np.concatenate([mixamo.joints[:200], np.zeros((200, 33, 3), np.float32)], axis=1)  # (T, 55, 3)
    y_up = np.stack([smplx_like[..., 0], smplx_like[..., 2], -smplx_like[..., 1]], axis=-1)
    assert np.allclose(y_up_to_z_up(y_up), smplx_like, atol=1e-6)
    path = tmp_path / "amass_joints.npz"
    np.savez(path, Jtr=y_up, mocap_framerate=np.array(120.0), betas=np.zeros(16))
    loaded = load_human_reference(path, up_axis="y")
    assert loaded.fps == 120.0 and np.allclose(loaded.joints, mixamo.joints[:200], atol=1e-5)
    with pytest.raises(ConditionError, match="up_axis='y'"):
        load_human_reference(path)  # stored y-up, read as z-up
    # by name, with another spelling of the frame rate and an fps override
    named = tmp_path / "named.npz"
    names = np.array(list(reversed(SMPL_JOINT_NAMES)))
    np.savez(named, joints=mixamo.joints[:50, ::-1], joint_names=names, fps=np.array(60.0))
    assert (
        np.allclose(load_human_reference(named).joints, mixamo.joints[:50]) and load_human_reference(named).fps == 60.0
    )
    assert load_human_reference(named, fps=120.0).fps == 120.0
    # the mapping form of preprocess reads files too
    condition = spec.preprocess(
        {"path": path, "up_axis": "y", "anchor_qpos": salsa[0].numpy()}, spec.default_config(), horizon=H, fps=FPS
    )
    assert int(condition.mask.sum()) == 50  # 199 frames at 120 FPS span 1.66 s: 50 frames at 30 FPS


def test_mixamo_rig_by_name_in_npz(human_dir, tmp_path, mixamo):
    raw = np.load(human_dir / MIXAMO_FILE, allow_pickle=False)[:40]
    path = tmp_path / "mixamo.npz"
    np.savez(path, positions=raw * 100.0, joint_names=np.array(MIXAMO_JOINT_NAMES), fps=np.array(120.0))
    with pytest.raises(ConditionError, match="unit_scale=0.01"):
        load_human_reference(path)  # centimetres
    assert np.allclose(load_human_reference(path, unit_scale=0.01).joints, mixamo.joints[:40], atol=1e-5)
    assert np.allclose(mixamo_to_smpl_joints(raw), mixamo.joints[:40])


# ----------------------------------------------------------------- bad input


def test_bad_inputs_give_clear_errors(tmp_path, salsa, mixamo, spec):
    config = spec.default_config()
    anchor = salsa[0].numpy()
    with pytest.raises(ConditionError, match=r"expected \(T, 22, 3\).*got shape \(10, 21, 3\)"):
        HumanReference(np.zeros((10, 21, 3)), fps=30.0)
    bad = mixamo.joints[:20].copy()
    bad[5, 3, 1] = np.nan
    with pytest.raises(ConditionError, match="non-finite value at frame 5"):
        HumanReference(bad, fps=30.0)
    with pytest.raises(ConditionError, match="fps: must be finite and > 0"):
        HumanReference(mixamo.joints[:5], fps=0.0)
    with pytest.raises(ConditionError, match="anchor_qpos is missing"):
        spec.preprocess(HumanReference(mixamo.joints[:5], fps=30.0), config, horizon=H, fps=FPS)
    with pytest.raises(ConditionError, match=r"anchor_qpos: expected .*\(36,\).*got shape \(35,\)"):
        HumanReference(mixamo.joints[:5], fps=30.0, anchor_qpos=np.zeros(35))
    with pytest.raises(ConditionError, match="root quaternion"):
        HumanReference(mixamo.joints[:5], fps=30.0, anchor_qpos=np.zeros(36))
    with pytest.raises(ConditionError, match="without an anchor"):
        spec.preprocess(str(tmp_path / "clip.npz"), config, horizon=H, fps=FPS)
    with pytest.raises(ConditionError, match="unknown input keys"):
        spec.preprocess({"joints": mixamo.joints[:5], "anchor": anchor}, config, horizon=H, fps=FPS)
    with pytest.raises(ConditionError, match="expected a HumanReference"):
        spec.preprocess(42, config, horizon=H, fps=FPS)

    npy = tmp_path / "joints.npy"
    np.save(npy, mixamo.joints[:10])
    with pytest.raises(ConditionError, match="holds no frame rate; pass fps="):
        load_human_reference(npy)
    amass = tmp_path / "amass.npz"
    np.savez(amass, poses=np.zeros((10, 156)), trans=np.zeros((10, 3)), mocap_framerate=np.array(120.0))
    with pytest.raises(ConditionError, match="SMPL body model"):
        load_human_reference(amass)
    no_fps = tmp_path / "no_fps.npz"
    np.savez(no_fps, joints=mixamo.joints[:10])
    with pytest.raises(ConditionError, match="no frame rate"):
        load_human_reference(no_fps)
    few = tmp_path / "few.npz"
    np.savez(few, joints=np.zeros((10, 17, 3)), fps=np.array(30.0))
    with pytest.raises(ConditionError, match=r"at least the 22 SMPL body joints.*\(10, 17, 3\)"):
        load_human_reference(few)
    text = tmp_path / "clip.bvh"
    text.write_text("HIERARCHY")
    with pytest.raises(ConditionError, match="unsupported file type"):
        load_human_reference(text)
    with pytest.raises(ConditionError, match="no such file"):
        load_human_reference(tmp_path / "missing.npz")
    broken = tmp_path / "broken.npz"
    broken.write_bytes(b"PK\x03\x04 not a zip")
    with pytest.raises(ConditionError, match="unreadable"):
        load_human_reference(broken)


# ----------------------------------------------------------------- a tiny model end to end


def _batch(salsa: torch.Tensor, g1: G1, spec: HumanRefSpec, normalizer: Normalizer, starts: list[int]):
    """Real G1 windows (10 history + 60 future) and their proxy human references, as model inputs."""
    config = spec.default_config()
    history, future, references = [], [], []
    for start in starts:
        qpos = salsa[start : start + 10 + H]
        encoded = normalizer.normalize(features.encode(qpos, anchor=9, g1=g1)).float()  # (70, 125)
        history.append(encoded[:10])
        future.append(encoded[10:])
        joints = g1_proxy_human_joints(qpos[10:], g1).numpy()
        references.append(
            spec.preprocess(HumanReference(joints, FPS, anchor_qpos=qpos[9].numpy()), config, horizon=H, fps=FPS)
        )
    batch = len(starts)
    conditions = {
        HISTORY_KEY: Condition(torch.stack(history), torch.ones(batch, dtype=torch.bool)),
        "human_ref": spec.collate(references),
    }
    return torch.stack(future), conditions


def test_tiny_model_trains_one_step_generates_and_round_trips(human_ref_registry, salsa, g1, g1_models_dir, tmp_path):
    torch.manual_seed(0)
    spec = get_modality("human_ref")
    normalizer = Normalizer.from_official_stats(g1_models_dir / "stats" / "g1_125d_stats.json")
    x0, conditions = _batch(salsa, g1, spec, normalizer, [120, 480])
    model = OMGDenoiser("tiny", resolve_modalities(["human_ref"]))
    schedule = CosineSchedule()
    generator = torch.Generator().manual_seed(0)
    t = schedule.sample_timesteps(2, generator)
    x_t = schedule.add_noise(x0, torch.randn(x0.shape, generator=generator), t)

    adapter = model.modality_modules["human_ref"].adapter
    assert torch.count_nonzero(adapter.fc2.weight) == 0  # zero-init: no effect yet
    optimizer = torch.optim.AdamW(model.optimizer_groups(weight_decay=0.01), lr=1e-3)
    loss = x0_mse(model(x_t, t, conditions), x0)
    assert torch.isfinite(loss)
    loss.backward()
    optimizer.step()
    assert torch.count_nonzero(adapter.fc2.weight) > 0

    model.eval()
    null = {HISTORY_KEY: conditions[HISTORY_KEY], **model.null_conditions(2)}
    with torch.no_grad():
        assert not torch.allclose(model(x_t, t, conditions), model(x_t, t, null))  # the reference now conditions
    sample = ddim_sample(
        model,
        (2, H, 125),
        DDIMScheduler(schedule),
        guidance=Guidance.per_modality({"human_ref": spec.default_config().guidance_scale}),
        conditions=conditions,
        num_inference_steps=5,
        generator=torch.Generator().manual_seed(1),
    )
    assert sample.shape == (2, H, 125) and torch.isfinite(sample).all()

    checkpoint = save_pretrained(model, tmp_path / "run", normalizer=normalizer)
    assert (checkpoint / "modalities" / "human_ref.safetensors").is_file()
    loaded, _, stored = load_pretrained(checkpoint)
    assert stored.modalities == [spec.default_config()]
    with torch.no_grad():
        assert torch.equal(model(x_t, t, conditions), loaded(x_t, t, conditions))
