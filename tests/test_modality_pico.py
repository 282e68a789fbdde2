"""The ``pico`` modality: contract, the G1 proxy devices, canonicalization, the orientation chart, loaders,
and a tiny model that gains the modality by fine-tuning (zero-init FiLM).

Real data: g1-moves clips from ../shared (the proxy devices are computed from them by FK, since no
recorded Pico data paired with G1 motion exists here).
"""

from __future__ import annotations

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
from omg_core.motion.rotations import (
    quat_conjugate,
    quat_from_axis_angle,
    quat_from_yaw,
    quat_mul,
    quat_rotate,
    quat_slerp,
    quat_to_axis_angle,
)
from omg_core.plugins import (
    ALLOW_ENV,
    DENY_ENV,
    STRICT_ENV,
    ConditionError,
    get_modality,
    reset_plugins,
)
from omg_core.testing import check_modality
from omg_modalities.pico import (
    OPENXR_TO_OMG,
    PICO_DEVICES,
    PicoConfig,
    PicoKeypoints,
    PicoSpec,
    g1_proxy_pico_keypoints,
    load_pico_keypoints,
    pico_features,
    pico_poses,
    yaw_tilt,
)

FPS = 30.0
H = 60


@pytest.fixture()
def pico_registry(monkeypatch):
    """The registry with only the installed ``pico`` entry point loaded (others may be mid-development)."""
    monkeypatch.setenv(ALLOW_ENV, "pico")
    monkeypatch.delenv(DENY_ENV, raising=False)
    monkeypatch.delenv(STRICT_ENV, raising=False)
    reset_plugins()
    yield
    reset_plugins()


@pytest.fixture(scope="module")
def spec() -> PicoSpec:
    return PicoSpec()


@pytest.fixture(scope="module")
def g1() -> G1:
    return G1.load()


@pytest.fixture(scope="module")
def salsa(g1_moves_dir) -> torch.Tensor:
    """A real dance clip with turns, 30 FPS qpos (T, 36) float64."""
    return torch.as_tensor(read_g1_csv(g1_moves_dir / "J_Dance2_Salsa.csv").qpos, dtype=torch.float64)


def _same_rotation(a: torch.Tensor, b: torch.Tensor, atol: float) -> bool:
    """q and -q are the same rotation."""
    return bool(torch.minimum((a - b).abs().amax(-1), (a + b).abs().amax(-1)).max() < atol)


def _yaw_move(qpos: torch.Tensor, yaw: float, shift: tuple[float, float, float]) -> torch.Tensor:
    """Rotate a whole motion about world z by ``yaw`` (about the origin) and translate it by ``shift``."""
    turn = quat_from_yaw(torch.tensor(yaw, dtype=qpos.dtype)).expand(qpos.shape[:-1] + (4,))
    moved = qpos.clone()
    moved[..., :3] = quat_rotate(turn, qpos[..., :3]) + torch.tensor(shift, dtype=qpos.dtype)
    moved[..., 3:7] = quat_mul(turn, qpos[..., 3:7])
    return moved


def _windows(qpos: torch.Tensor, g1: G1, every: int = 10):
    """Proxy device poses of every 2 s window (anchor = frame before it): positions, quats (N, 60, 3, ...), anchors."""
    positions, quaternions = g1_proxy_pico_keypoints(qpos, g1)
    anchors = torch.arange(9, qpos.shape[0] - H, every)
    index = anchors[:, None] + torch.arange(1, H + 1)[None]  # (N, 60)
    return positions[index], quaternions[index], qpos[anchors]


# ----------------------------------------------------------------- contract and registration


def test_contract_with_a_small_config(spec):  # the default config: tests/test_modality_contracts.py
    check_modality(
        spec, config=PicoConfig(encoder_dim=16, encoder_layers=1, adapter="adaln"), hidden_dim=48, num_layers=3
    )


def test_config_defaults():
    config = PicoConfig()
    assert (config.kind, config.dropout, config.guidance_scale, config.adapter) == ("pico", 0.1, 2.0, "film")
    assert PicoSpec().input_dim(config) == 18
    with pytest.raises(ValueError, match="guidance_scale"):
        PicoConfig(guidance_scale=-1.0)
    with pytest.raises(ValueError, match="extra"):
        PicoConfig(devices=4)


# ----------------------------------------------------------------- the G1 proxy devices on real clips


def test_g1_proxy_devices_sit_on_head_and_palms(g1_moves_dir, g1):
    for clip in ("B_HandsUp", "J_Dance2_Salsa"):
        qpos = torch.as_tensor(read_g1_csv(g1_moves_dir / f"{clip}.csv").qpos, dtype=torch.float64)
        positions, quaternions = g1_proxy_pico_keypoints(qpos, g1)
        assert positions.shape == (qpos.shape[0], 3, 3) and quaternions.shape == (qpos.shape[0], 3, 4)
        body_pos, body_quat = g1.fk_full(qpos)
        torso = g1.body_index("torso_link")
        # The headset: 0.375 m up the torso, with its orientation; 0.38-0.5 m over the pelvis when upright.
        assert _same_rotation(quaternions[:, 0], body_quat[:, torso], 1e-12)
        assert torch.allclose(
            (positions[:, 0] - body_pos[:, torso]).norm(dim=-1),
            torch.full((qpos.shape[0],), 0.3751, dtype=torch.float64),
            atol=1e-4,
        )
        upright = qpos[:, 2] > 0.78
        head_height = positions[upright, 0, 2] - qpos[upright, 2]
        assert head_height.min() > 0.38 and head_height.max() < 0.5, clip
        for device, side in ((1, "left"), (2, "right")):
            wrist = g1.body_index(f"{side}_wrist_yaw_link")
            assert _same_rotation(quaternions[:, device], body_quat[:, wrist], 1e-12)
            # the palm is 10 cm out along the hand (the wrist frame's x axis), past the wrist
            along = quat_rotate(quat_conjugate(body_quat[:, wrist]), positions[:, device] - body_pos[:, wrist])
            assert torch.allclose(
                along, torch.tensor([0.10, 0.0, 0.0], dtype=torch.float64).expand_as(along), atol=1e-9
            )
            # ... and within reach: shoulder -> palm at most upper arm + forearm + 0.1 m
            shoulder = body_pos[:, g1.body_index(f"{side}_shoulder_roll_link")]
            assert (positions[:, device] - shoulder).norm(dim=-1).max() < 0.19 + 0.185 + 0.10 + 0.01
            # on its own side of the torso in the torso frame... unless crossed over; in most frames
            local = quat_rotate(quat_conjugate(body_quat[:, torso]), positions[:, device] - body_pos[:, torso])
            sign = 1.0 if side == "left" else -1.0
            assert (sign * local[:, 1] > 0).float().mean() > 0.9, (clip, side)


def test_devices_order_and_numpy(salsa, g1):
    assert PICO_DEVICES == ("head", "left_hand", "right_hand")
    positions, quaternions = g1_proxy_pico_keypoints(salsa[:6].numpy(), g1)
    assert isinstance(positions, np.ndarray) and positions.shape == (6, 3, 3) and quaternions.shape == (6, 3, 4)
    batched, _ = g1_proxy_pico_keypoints(salsa[:6].reshape(2, 3, 36), g1)  # (6, 36) -> (2, 3, 36)
    assert np.allclose(batched.reshape(6, 3, 3).numpy(), positions)  # (2, 3, 3, 3) -> (6, 3, 3)


# ----------------------------------------------------------------- canonicalization and the orientation chart


def test_features_are_invariant_to_moving_and_turning_the_clip(salsa, g1, spec):
    config = spec.default_config()
    anchor_index = 500
    values = []
    for qpos in (salsa, _yaw_move(salsa, yaw=-2.8, shift=(-3.0, 12.0, 0.0))):
        positions, quaternions = g1_proxy_pico_keypoints(qpos[anchor_index + 1 : anchor_index + 1 + H], g1)
        keypoints = PicoKeypoints(
            positions.numpy(), quaternions.numpy(), np.arange(H) / FPS, anchor_qpos=qpos[anchor_index].numpy()
        )
        values.append(spec.preprocess(keypoints, config, horizon=H, fps=FPS).value)
    assert values[0].shape == (1, H, 18)
    assert torch.allclose(values[0], values[1], atol=1e-5)
    # the canonical positions are the motion features' own: the palms match canonical wrist links + 10 cm
    qpos = salsa[anchor_index - 9 : anchor_index + 1 + H]
    encoded = features.encode(qpos, anchor=9, g1=g1)[10:]  # (60, 125)
    head = encoded[:, features.BODY_POS].reshape(H, 29, 3)[
        :, g1.body_index("torso_link") - 1
    ]  # (60, 87) -> (60, 29, 3)
    canonical_head = values[0][0].reshape(H, 3, 6)[:, 0, :3].double()  # (60, 18) -> (60, 3, 6)
    assert ((canonical_head - head).norm(dim=-1) - 0.3751).abs().max() < 1e-3


def test_round_trip_and_continuity_on_real_windows(salsa, g1):
    positions, quaternions, anchors = _windows(salsa, g1)
    values = pico_features(positions, quaternions, anchors)  # (N, 60, 18)
    assert values.shape == (anchors.shape[0], H, 18)
    back_positions, back_quaternions = pico_poses(values, anchors)
    assert torch.allclose(back_positions, positions, atol=1e-9)
    assert _same_rotation(back_quaternions, quaternions, 1e-9)
    # The chart's point: across the spins of this dance, yaw + tilt changes by no more than ~2x what the
    # devices turn per frame, where the principal rotation vector jumps by up to 2π.
    orientation = values.reshape(-1, H, 3, 6)[..., 3:]  # (N, 60, 18) -> (N, 60, 3, 6) -> [yaw, tilt_x, tilt_y]
    chart_steps = (orientation[:, 1:] - orientation[:, :-1]).norm(dim=-1)
    turns = quat_to_axis_angle(quat_mul(quat_conjugate(quaternions[:, :-1]), quaternions[:, 1:])).norm(dim=-1)
    heading = features.anchor_frame(anchors)[1][:, None, None].expand_as(quaternions)
    rotvec = quat_to_axis_angle(quat_mul(quat_conjugate(heading), quaternions))
    rotvec_steps = (rotvec[:, 1:] - rotvec[:, :-1]).norm(dim=-1)
    assert turns.max() < 1.1
    assert chart_steps.max() < 2.5
    assert rotvec_steps.max() > math.pi  # the flip the chart avoids
    assert orientation[..., 0].abs().max() > math.pi  # some device turns past 180°: yaw unwrapped through it
    assert orientation[..., 1:].norm(dim=-1).max() < math.radians(160)  # tilt far from its 180° singularity


def test_yaw_is_unwrapped_through_180_degrees():
    yaw = torch.linspace(2.5, 4.0, 16, dtype=torch.float64)  # 143° -> 229°
    tilt = quat_from_axis_angle(
        torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), torch.tensor(0.4, dtype=torch.float64)
    )
    quats = quat_mul(quat_from_yaw(yaw), tilt.expand(16, 4))[:, None]  # (16, 1, 4): one device
    values = yaw_tilt(quats)[:, 0]  # (16, 3)
    assert torch.allclose(values[:, 0], yaw, atol=1e-9)
    assert torch.allclose(values[:, 1:], torch.tensor([0.0, 0.4], dtype=torch.float64).expand(16, 2), atol=1e-9)


# ----------------------------------------------------------------- loaders, clocks and conventions


def _recording(salsa: torch.Tensor, g1: G1, start: int, frames: int) -> np.ndarray:
    positions, quaternions = g1_proxy_pico_keypoints(salsa[start : start + frames], g1)
    return torch.cat([positions, quaternions], dim=-1).numpy()  # (T, 3, 7)


def test_npz_with_fps_and_resampling(salsa, g1, tmp_path, spec):
    # "recorded" at 90 FPS: the 30 FPS proxy upsampled by slerp / linear interpolation, then read back at 30 FPS
    keypoints = _recording(salsa, g1, 300, 41)
    fine = np.linspace(0, 40, 121)  # 90 FPS over the same 4/3 s
    lower = np.minimum(np.floor(fine).astype(int), 39)
    weight = torch.as_tensor(fine - lower)
    upsampled_positions = (1 - weight[:, None, None]) * torch.as_tensor(keypoints[lower, :, :3]) + weight[
        :, None, None
    ] * torch.as_tensor(keypoints[lower + 1, :, :3])
    upsampled_quats = quat_slerp(
        torch.as_tensor(keypoints[lower, :, 3:]),
        torch.as_tensor(keypoints[lower + 1, :, 3:]),
        weight[:, None].expand(-1, 3),
    )
    path = tmp_path / "session.npz"
    np.savez(path, keypoints=torch.cat([upsampled_positions, upsampled_quats], -1).numpy(), fps=np.array(90.0))
    loaded = load_pico_keypoints(path)
    assert loaded.num_frames == 121 and loaded.duration == pytest.approx(4 / 3)
    positions, quaternions, valid = loaded.with_anchor(salsa[299].numpy()).window(H, FPS)
    assert valid.sum() == 41 and not valid[41:].any()
    assert np.allclose(positions[:41], keypoints[:, :, :3], atol=1e-9)
    assert _same_rotation(torch.as_tensor(quaternions[:41]), torch.as_tensor(keypoints[:, :, 3:]), 1e-9)
    condition = spec.preprocess(
        {"path": path, "anchor_qpos": salsa[299].numpy()}, spec.default_config(), horizon=H, fps=FPS
    )
    direct = pico_features(torch.as_tensor(keypoints[:, :, :3]), torch.as_tensor(keypoints[:, :, 3:]), salsa[299])
    assert torch.allclose(condition.value[0, :41], direct.float(), atol=1e-5)
    assert condition.mask[0, :41].all() and not condition.mask[0, 41:].any()


def test_irregular_timestamps_and_start_time(salsa, g1, tmp_path, spec):
    keypoints = _recording(salsa, g1, 600, 90)  # 3 s at 30 FPS
    jitter = np.random.default_rng(0).uniform(-0.004, 0.004, 90)
    timestamps = 1000.0 + np.arange(90) / FPS + jitter  # a headset clock, jittered samples
    path = tmp_path / "jittered.npz"
    np.savez(path, keypoints=keypoints, timestamps=timestamps)
    recording = load_pico_keypoints(path).with_anchor(salsa[599].numpy(), start_time=1001.25)
    positions, _, valid = recording.window(H, FPS)
    assert valid.sum() == 52  # the last sample is at 1002.967 s (± 4 ms): 1001.25 + 51.5 / 30
    times = 1001.25 + np.arange(52) / FPS
    expected = np.stack(
        [np.stack([np.interp(times, timestamps, keypoints[:, d, a]) for a in range(3)], -1) for d in range(3)], 1
    )  # (52, 3, 3)
    assert np.allclose(positions[:52], expected, atol=1e-9)
    assert spec.preprocess(recording, spec.default_config(), horizon=H, fps=FPS).mask.sum() == 52


def test_openxr_convention(salsa, g1, tmp_path):
    keypoints = _recording(salsa, g1, 100, 30)
    basis = torch.as_tensor(OPENXR_TO_OMG)
    # OMG -> OpenXR: p_xr = Mᵀ p, R_xr = Mᵀ R M
    positions_xr = torch.as_tensor(keypoints[..., :3]) @ basis  # row vectors: (Mᵀ p)ᵀ = pᵀ M
    q_basis = torch.as_tensor([0.5, 0.5, -0.5, -0.5], dtype=torch.float64)  # M as a quaternion
    assert torch.allclose(
        quat_rotate(q_basis, torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)),
        torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64),
    )  # OpenXR forward (-z) = OMG x
    quats = torch.as_tensor(keypoints[..., 3:])
    quats_xr = quat_mul(quat_mul(quat_conjugate(q_basis).expand_as(quats), quats), q_basis.expand_as(quats))
    path = tmp_path / "openxr.npz"
    np.savez(path, keypoints=torch.cat([positions_xr, quats_xr], -1).numpy(), fps=np.array(30.0))
    loaded = load_pico_keypoints(path, convention="openxr")
    assert np.allclose(loaded.positions, keypoints[..., :3], atol=1e-12)
    assert _same_rotation(torch.as_tensor(loaded.quaternions), quats, 1e-12)
    # the headset (y up in OpenXR) is z up in OMG
    assert np.allclose(positions_xr[:, 0, 1].numpy(), keypoints[:, 0, 2])


# ----------------------------------------------------------------- bad input


def test_bad_inputs_give_clear_errors(salsa, g1, tmp_path, spec):
    config = spec.default_config()
    keypoints = _recording(salsa, g1, 0, 10)
    anchor = salsa[0].numpy()
    with pytest.raises(ConditionError, match=r"expected \(T, 3, 7\).*got shape \(10, 3, 6\)"):
        PicoKeypoints.from_array(keypoints[..., :6], fps=30.0)
    with pytest.raises(ConditionError, match=r"quaternions: expected \(10, 3, 4\)"):
        PicoKeypoints(keypoints[..., :3], keypoints[:, :2, 3:], np.arange(10) / 30)
    bad = keypoints.copy()
    bad[4, 2, 1] = np.inf
    with pytest.raises(ConditionError, match="positions: non-finite value at frame 4, device 'right_hand'"):
        PicoKeypoints.from_array(bad, fps=30.0)
    bad = keypoints.copy()
    bad[7, 1, 3:] = 0.0
    with pytest.raises(ConditionError, match="zero quaternion at frame 7, device 'left_hand'"):
        PicoKeypoints.from_array(bad, fps=30.0)
    times = np.arange(10) / 30
    times[6] = times[5]
    with pytest.raises(ConditionError, match="strictly increasing; frame 6"):
        PicoKeypoints.from_array(keypoints, timestamps=times)
    with pytest.raises(ConditionError, match="give fps= or timestamps="):
        PicoKeypoints.from_array(keypoints)
    with pytest.raises(ConditionError, match=r"times: expected \(10,\)"):
        PicoKeypoints.from_array(keypoints, timestamps=np.arange(9) / 30)
    with pytest.raises(ConditionError, match="anchor_qpos is missing"):
        spec.preprocess(PicoKeypoints.from_array(keypoints, fps=30.0), config, horizon=H, fps=FPS)
    with pytest.raises(ConditionError, match=r"anchor_qpos: expected .*\(36,\).*got shape \(7,\)"):
        PicoKeypoints.from_array(keypoints, fps=30.0, anchor_qpos=anchor[:7])
    with pytest.raises(ConditionError, match="unknown input keys"):
        spec.preprocess(
            {"keypoints": keypoints, "fps": 30.0, "anchor_qpos": anchor, "hz": 90}, config, horizon=H, fps=FPS
        )
    with pytest.raises(ConditionError, match="convention must be"):
        spec.preprocess(
            {"keypoints": keypoints, "fps": 30.0, "anchor_qpos": anchor, "convention": "unity"},
            config,
            horizon=H,
            fps=FPS,
        )
    with pytest.raises(ConditionError, match="start_time"):
        spec.preprocess(
            PicoKeypoints.from_array(keypoints, fps=30.0, anchor_qpos=anchor, start_time=5.0),
            config,
            horizon=H,
            fps=FPS,
        )
    with pytest.raises(ConditionError, match="without an anchor"):
        spec.preprocess(tmp_path / "session.npz", config, horizon=H, fps=FPS)

    missing = tmp_path / "missing_key.npz"
    np.savez(missing, poses=keypoints, fps=np.array(30.0))
    with pytest.raises(ConditionError, match=r"missing key 'keypoints'.*found \['fps', 'poses'\]"):
        load_pico_keypoints(missing)
    no_clock = tmp_path / "no_clock.npz"
    np.savez(no_clock, keypoints=keypoints)
    with pytest.raises(ConditionError, match="no clock"):
        load_pico_keypoints(no_clock)
    wrong = tmp_path / "wrong.npz"
    np.savez(wrong, keypoints=keypoints.reshape(10, 21), fps=np.array(30.0))
    with pytest.raises(ConditionError, match=r"'keypoints' must be \(T, 3, 7\)"):
        load_pico_keypoints(wrong)
    text = tmp_path / "session.json"
    text.write_text("{}")
    with pytest.raises(ConditionError, match="expected .npz"):
        load_pico_keypoints(text)


# ----------------------------------------------------------------- fine-tuning a tiny model for pico


def test_tiny_model_gains_pico_by_finetuning_trains_generates_and_round_trips(
    pico_registry, salsa, g1, g1_models_dir, tmp_path
):
    torch.manual_seed(0)
    spec = get_modality("pico")
    config = spec.default_config()
    normalizer = Normalizer.from_official_stats(g1_models_dir / "stats" / "g1_125d_stats.json")
    history, future, keypoints = [], [], []
    for start in (150, 650):
        qpos = salsa[start : start + 10 + H]
        encoded = normalizer.normalize(features.encode(qpos, anchor=9, g1=g1)).float()  # (70, 125)
        history.append(encoded[:10])
        future.append(encoded[10:])
        positions, quaternions = g1_proxy_pico_keypoints(qpos[10:], g1)
        recording = PicoKeypoints(
            positions.numpy(), quaternions.numpy(), np.arange(H) / FPS, anchor_qpos=qpos[9].numpy()
        )
        keypoints.append(spec.preprocess(recording, config, horizon=H, fps=FPS))
    x0 = torch.stack(future)
    history_condition = Condition(torch.stack(history), torch.ones(2, dtype=torch.bool))
    conditions = {HISTORY_KEY: history_condition, "pico": spec.collate(keypoints)}
    schedule = CosineSchedule()
    generator = torch.Generator().manual_seed(0)
    t = schedule.sample_timesteps(2, generator)
    x_t = schedule.add_noise(x0, torch.randn(x0.shape, generator=generator), t)

    # A "pretrained" model without pico gains it: the zero-init FiLM leaves its output bit-identical.
    model = OMGDenoiser("tiny").eval()
    with torch.no_grad():
        before = model(x_t, t, {HISTORY_KEY: history_condition})
    model.add_modality(get_modality("pico"))
    with torch.no_grad():
        assert torch.equal(model(x_t, t, conditions), before)

    model.train()
    optimizer = torch.optim.AdamW(model.optimizer_groups(weight_decay=0.01), lr=1e-3)
    loss = x0_mse(model(x_t, t, conditions), x0)
    assert torch.isfinite(loss)
    loss.backward()
    optimizer.step()
    model.eval()
    with torch.no_grad():
        null = {HISTORY_KEY: history_condition, **model.null_conditions(2)}
        assert not torch.allclose(model(x_t, t, conditions), model(x_t, t, null))  # pico now conditions the output
    sample = ddim_sample(
        model,
        (2, H, 125),
        DDIMScheduler(schedule),
        guidance=Guidance.per_modality({"pico": config.guidance_scale}),
        conditions=conditions,
        num_inference_steps=5,
        generator=torch.Generator().manual_seed(1),
    )
    assert sample.shape == (2, H, 125) and torch.isfinite(sample).all()

    checkpoint = save_pretrained(model, tmp_path / "run", normalizer=normalizer)
    assert (checkpoint / "modalities" / "pico.safetensors").is_file()
    loaded, _, stored = load_pretrained(checkpoint)
    assert stored.modalities == [config]
    with torch.no_grad():
        assert torch.equal(model(x_t, t, conditions), loaded(x_t, t, conditions))
