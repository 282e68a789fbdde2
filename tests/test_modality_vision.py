"""The vision modality: contract, preprocessing, the target-square scene and torso camera, and training.

Rendering tests need a headless OpenGL backend (EGL or OSMesa) and are skipped with the
reason when there is none. They render the published G1 mesh model from ../shared/g1,
and real g1-moves poses from ../shared/data/g1-moves.
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from pydantic import ValidationError

from omg_core.diffusion import HISTORY_KEY, DDIMScheduler, Guidance, ddim_sample, x0_mse
from omg_core.errors import ConfigError, MotionFormatError
from omg_core.model import Condition, ModelInputError, drop
from omg_core.model.denoiser import OMGDenoiser
from omg_core.model.pretrained import load_pretrained, save_pretrained
from omg_core.motion.rotations import quat_from_yaw, quat_mul, quat_yaw
from omg_core.plugins import ConditionError
from omg_core.testing import check_modality
from omg_modalities.vision import (
    VisionConfig,
    VisionInput,
    VisionSpec,
    build_vision_scene,
    render_egocentric,
    sample_targets,
)
from omg_modalities.vision.camera import VisionRenderError, available_backend
from omg_modalities.vision.encoder import patchify
from omg_modalities.vision.scene import TargetSquare, VisionSceneConfig
from omg_modalities.vision.spec import example_image
from omg_core.plugins import resolve_modalities

H, L, F = 60, 10, 125
STAND = np.array([0.0, 0.0, 0.793, 1.0, 0.0, 0.0, 0.0] + [0.0] * 29)  # pelvis height of the G1 MJCF's home pose


def _preprocess(raw, config: VisionConfig | None = None) -> Condition:
    spec = VisionSpec()
    return spec.preprocess(raw, config or spec.default_config(), horizon=H, fps=30.0)


def _facing(yaw: float, base: np.ndarray = STAND) -> np.ndarray:
    qpos = base.copy()
    qpos[3:7] = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
    return qpos


def _color_classes(image: np.ndarray) -> np.ndarray:
    """(S, S) int: 0 yellow, 1 blue, 2 red, -1 anything else (by hue; the floor and robot are unsaturated)."""
    hsv = np.asarray(Image.fromarray(image).convert("HSV")).astype(np.int64)
    hue, saturation, value = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    vivid = (saturation > 120) & (value > 60)
    classes = np.full(image.shape[:2], -1)
    classes[vivid & (hue >= 20) & (hue <= 55)] = 0
    classes[vivid & (hue >= 140) & (hue <= 185)] = 1
    classes[vivid & ((hue <= 15) | (hue >= 240))] = 2
    return classes


COLOR_INDEX = {"yellow": 0, "blue": 1, "red": 2}


# --------------------------------------------------------------------------- contract and registration


def test_contract_small_config_without_transformer():  # the default config: tests/test_modality_contracts.py
    config = VisionConfig(patch_size=16, embed_dim=16, depth=0, num_heads=2, commands=("left", "right"))
    check_modality(VisionSpec(), config=config, hidden_dim=48, num_layers=3)


def test_plugin_import_does_not_load_mujoco():
    # The registry imports every plugin at startup; MuJoCo and OpenGL load only when a scene is built.
    code = "import sys, omg_modalities.vision; assert 'mujoco' not in sys.modules, 'mujoco imported'"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == 0, result.stderr


def test_paper_defaults_64_patch_tokens_one_command_token_gate_005():
    config = VisionConfig()
    assert (config.image_size, config.patch_size, config.num_patches, config.num_tokens) == (64, 8, 64, 65)
    module = VisionSpec().build_module(config, hidden_dim=64, num_layers=2)
    assert module.adapter.gate.item() == pytest.approx(0.05, rel=1e-6)
    out = module(_preprocess(VisionInput(example_image(64), "red")))
    assert tuple(out.tokens.shape) == (1, 65, 64) and out.mask.all()


def test_config_rejects_inconsistent_geometry_and_commands():
    with pytest.raises(ValidationError, match="patch_size 7 must divide image_size 64"):
        VisionConfig(patch_size=7)
    with pytest.raises(ValidationError, match="num_heads 3 must divide embed_dim 128"):
        VisionConfig(num_heads=3)
    with pytest.raises(ValidationError, match="unique"):
        VisionConfig(commands=("red", "red"))
    with pytest.raises(ValidationError, match="lowercase name"):
        VisionConfig(commands=("Red",))
    with pytest.raises(ValidationError, match="extra"):
        VisionConfig(colour="red")


# --------------------------------------------------------------------------- preprocessing


def test_uint8_float_png_tuple_and_mapping_inputs_agree(tmp_path):
    pixels = example_image(64)
    png = tmp_path / "frame.png"
    Image.fromarray(pixels).save(png)
    reference = _preprocess(VisionInput(pixels, "blue"))
    assert tuple(reference.value.shape) == (1, 3, 64, 64) and reference.value.dtype == torch.float32
    assert reference.mask.tolist() == [True] and reference.extra["command"].tolist() == [1]
    assert torch.equal(reference.value[0].permute(1, 2, 0), torch.from_numpy(pixels).float() / 255.0)
    for raw in (
        VisionInput(pixels.astype(np.float64) / 255.0, "blue"),
        VisionInput(str(png), "blue"),
        (png, " Blue "),
        {"image": torch.from_numpy(pixels), "command": "blue"},
    ):
        condition = _preprocess(raw)
        assert torch.allclose(condition.value, reference.value, atol=1e-6), type(raw)
        assert torch.equal(condition.extra["command"], reference.extra["command"])


def test_rgba_and_greyscale_files_are_converted_to_rgb(tmp_path):
    pixels = example_image(64)
    rgba = np.concatenate([pixels, np.full((64, 64, 1), 128, np.uint8)], axis=2)
    Image.fromarray(rgba, mode="RGBA").save(tmp_path / "rgba.png")
    Image.fromarray(pixels[..., 0], mode="L").save(tmp_path / "grey.png")
    assert torch.equal(_preprocess((tmp_path / "rgba.png", "red")).value, _preprocess((pixels, "red")).value)
    grey = _preprocess((tmp_path / "grey.png", "red")).value[0]
    assert torch.equal(grey[0], grey[1]) and torch.equal(grey[1], grey[2])


def test_resize_option_accepts_other_sizes():
    config = VisionConfig(resize=True)
    big = np.full((96, 128, 3), 200, dtype=np.uint8)
    big[:, :64] = 10  # left half dark
    value = _preprocess((big, "yellow"), config).value[0]
    assert tuple(value.shape) == (3, 64, 64) and float(value.min()) >= 0.0 and float(value.max()) <= 1.0
    assert value[:, :, :28].max() < 0.1 and value[:, :, 36:].min() > 0.7  # the layout survives resizing


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        (
            (np.zeros((32, 32, 3), np.uint8), "red"),
            r"expected an RGB image of shape \(64, 64, 3\), got \(32, 32, 3\).*resize=True",
        ),
        ((np.zeros((3, 64, 64), np.uint8), "red"), "channels-first"),
        ((np.zeros((64, 64, 4), np.uint8), "red"), "RGBA"),
        ((np.zeros((64, 64), np.uint8), "red"), r"got \(64, 64\)"),
        (
            (np.full((64, 64, 3), 255.0), "red"),
            r"float pixels must lie in \[0, 1\], got range \[255, 255\].*divide by 255",
        ),
        ((np.full((64, 64, 3), -0.5), "red"), r"got range \[-0.5, -0.5\]"),
        ((np.zeros((64, 64, 3), np.int64), "red"), "expected dtype uint8"),
        ((np.zeros((64, 64, 3), bool), "red"), "expected dtype uint8"),
        ((example_image(64), "green"), r"unknown command 'green'; expected one of \['yellow', 'blue', 'red'\]"),
        ((example_image(64), 2), "as a str, got int"),
        ({"image": example_image(64)}, "exactly the keys 'image' and 'command'"),
        (example_image(64), "expected VisionInput"),
        (([1, 2, 3], "red"), "expected an image array or an image file path, got list"),
    ],
)
def test_bad_inputs_raise_condition_errors(raw, message):
    with pytest.raises(ConditionError, match=message):
        _preprocess(raw)


def test_non_finite_pixel_is_located():
    image = np.zeros((64, 64, 3), np.float32)
    image[5, 7, 2] = np.nan
    with pytest.raises(ConditionError, match="non-finite pixel at row 5, column 7, channel 2"):
        _preprocess((image, "red"))


def test_missing_and_unreadable_files(tmp_path):
    with pytest.raises(ConditionError, match="no such image file"):
        _preprocess((tmp_path / "absent.png", "red"))
    (tmp_path / "notes.png").write_text("not an image")
    with pytest.raises(ConditionError, match="notes.png: cannot read as an image"):
        _preprocess((tmp_path / "notes.png", "red"))


# --------------------------------------------------------------------------- encoder


def test_patchify_is_row_major_over_the_grid():
    images = torch.arange(2 * 3 * 16 * 16, dtype=torch.float32).view(2, 3, 16, 16)  # [B,3,S,S]
    patches = patchify(images, 8)
    assert tuple(patches.shape) == (2, 4, 3 * 8 * 8)
    for index, (row, col) in enumerate([(0, 0), (0, 1), (1, 0), (1, 1)]):
        expected = images[:, :, row * 8 : row * 8 + 8, col * 8 : col * 8 + 8].reshape(2, -1)  # [B,3,p,p] -> [B,3p²]
        assert torch.equal(patches[:, index], expected)


def test_encoder_uses_image_and_command_and_ignores_masked_samples():
    torch.manual_seed(0)
    spec, config = VisionSpec(), VisionConfig()
    encoder = spec.build_encoder(config, 64).eval()
    image = example_image(64)
    batch = spec.collate(
        [_preprocess((image, "yellow")), _preprocess((image, "red")), _preprocess((image[::-1], "red"))]
    )
    with torch.no_grad():
        tokens = encoder(batch).tokens
    assert not torch.allclose(tokens[0], tokens[1])  # the command token reaches every token (transformer mixing)
    assert not torch.allclose(tokens[1, :64], tokens[2, :64])  # so does the picture
    garbage = Condition(
        value=torch.full((1, 3, 64, 64), float("nan")), mask=torch.zeros(1, dtype=torch.bool),
        extra={"command": torch.tensor([99])},
    )
    with torch.no_grad():
        masked = encoder(garbage)
    assert not masked.mask.any() and torch.isfinite(masked.tokens).all()


def test_encoder_rejects_malformed_conditions():
    encoder = VisionSpec().build_encoder(VisionConfig(), 64)
    good = _preprocess((example_image(64), "red"))
    with pytest.raises(ModelInputError, match=r"command ids must lie in \[0, 2\], got \[3\]"):
        encoder(Condition(good.value, good.mask, {"command": torch.tensor([3])}))
    with pytest.raises(ModelInputError, match="no extra\\['command'\\]"):
        encoder(Condition(good.value, good.mask))
    with pytest.raises(ModelInputError, match=r"expected float images \[B,3,64,64\]"):
        encoder(Condition(good.value[:, :, :32], good.mask, good.extra))


# --------------------------------------------------------------------------- scene layout (no OpenGL needed)


def test_layouts_are_seeded_adjacent_and_in_range():
    config = VisionSceneConfig()
    canonical = sample_targets(config)
    assert [square.name for square in canonical] == ["yellow", "blue", "red"]
    assert [square.center for square in canonical] == [(2.0, 0.5), (2.0, 0.0), (2.0, -0.5)]
    layouts = [sample_targets(config, seed) for seed in range(12)]
    assert sample_targets(config, 3) == layouts[3]
    assert len({tuple(square.name for square in layout) for layout in layouts}) > 1  # colour order varies
    assert len({layout[0].center for layout in layouts}) == 12
    for layout in layouts:
        assert sorted(square.name for square in layout) == ["blue", "red", "yellow"]
        xs = {square.center[0] for square in layout}
        assert len(xs) == 1 and 1.5 <= xs.pop() <= 2.5
        ys = [square.center[1] for square in layout]
        assert np.allclose(np.diff(ys), -0.5)  # adjacent, left to right
        assert -0.3 <= ys[1] <= 0.3


def test_target_contains_is_the_success_test():
    square = TargetSquare("red", (0.9, 0.1, 0.1), center=(2.0, -0.5), size=0.5)
    assert square.contains((2.2, -0.3)) is True and square.contains([1.7, -0.5]) is False
    assert square.contains(np.array([[2.0, -0.5], [2.0, 0.0]])).tolist() == [True, False]
    with pytest.raises(ConfigError, match="expected positions"):
        square.contains([1.0, 2.0, 3.0])


def test_scene_config_and_builder_errors(tmp_path):
    with pytest.raises(ValidationError, match="unknown target colours"):
        VisionSceneConfig(colors=("green",))
    with pytest.raises(ValidationError, match="low <= high"):
        VisionSceneConfig(distance_m=(3.0, 2.0))
    with pytest.raises(ConfigError, match="seed"):
        sample_targets(VisionSceneConfig(), seed=-1)
    with pytest.raises(ConfigError, match="G1 MJCF not found"):
        build_vision_scene(tmp_path / "absent.xml")
    with pytest.raises(ConfigError, match="no body 'camera_mast'"):
        build_vision_scene(config=VisionSceneConfig(camera_body="camera_mast"))


def test_camera_rides_on_the_torso_and_poses_map_like_g1_fk(g1_moves_dir):
    import mujoco

    from omg_core.motion.g1 import G1

    g1 = G1.load()
    scene = build_vision_scene(g1)
    assert scene.model.nq == 36 and scene.mjcf_path == Path(g1.mjcf_path)
    qpos = _real_poses(g1_moves_dir / "J_Dance18_TikTok.csv", [300])[0]
    qpos[:3] += [0.4, -0.2, 0.0]
    qpos[7 + g1.joint_index("waist_pitch_joint")] = 0.3
    data = mujoco.MjData(scene.model)
    scene.write_qpos(data, qpos)
    mujoco.mj_kinematics(scene.model, data)
    mujoco.mj_camlight(scene.model, data)
    torso = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_BODY, "torso_link")
    body_pos = g1.fk(qpos)  # (30, 3) from the core's FK: the scene maps qpos36 joints by name like G1 does
    for index, name in enumerate(g1.body_names):
        body = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_BODY, name)
        assert np.allclose(data.xpos[body], body_pos[index], atol=1e-6), name
    torso_rotation = data.xmat[torso].reshape(3, 3)
    expected = data.xpos[torso] + torso_rotation @ np.asarray(scene.config.camera_pos_m)
    assert np.allclose(data.cam_xpos[scene.camera_id], expected, atol=1e-9)
    view = -data.cam_xmat[scene.camera_id].reshape(3, 3)[:, 2]  # cameras look along their -z
    local = torso_rotation.T @ view
    assert local[1] == pytest.approx(0.0, abs=1e-9)
    assert math.degrees(math.atan2(-local[2], local[0])) == pytest.approx(scene.config.camera_pitch_deg)


def test_no_opengl_backend_is_a_clear_error():
    # A fresh interpreter: once a process has picked a PyOpenGL platform it cannot switch, so an
    # earlier rendering test in the same worker would change the message for OSMesa.
    code = """
import ctypes.util, os
os.environ.pop("MUJOCO_GL", None); os.environ.pop("PYOPENGL_PLATFORM", None)
ctypes.util.find_library = lambda name: None
from omg_modalities.vision.camera import VisionRenderError, available_backend
for backend in (None, "glfw"):
    try:
        available_backend() if backend is None else available_backend(backend)
    except VisionRenderError as exc:
        print(exc)
"""
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert result.returncode == 0, result.stderr
    first, second = result.stdout.strip().splitlines()
    assert re.search("no headless OpenGL backend.*libEGL not found.*libOSMesa not found", first), first
    assert "unknown OpenGL backend 'glfw'" in second


# --------------------------------------------------------------------------- rendering (needs EGL / OSMesa)


def _require_opengl() -> None:
    try:
        available_backend()
    except VisionRenderError as exc:
        pytest.skip(f"no headless OpenGL backend: {exc}")


@pytest.fixture(scope="module")
def scene():
    _require_opengl()
    built = build_vision_scene()  # the shipped G1; canonical layout: yellow, blue, red left to right
    yield built
    built.close()


@pytest.mark.render
def test_render_is_headless_uint8_and_deterministic(scene, tmp_path):
    image = render_egocentric(STAND, scene)
    assert image.shape == (64, 64, 3) and image.dtype == np.uint8
    assert np.array_equal(image, render_egocentric(STAND, scene))
    frames = render_egocentric(np.stack([STAND, _facing(math.pi)]), scene)
    assert frames.shape == (2, 64, 64, 3) and np.array_equal(frames[0], image)
    # One frame to look at: the squares across the middle, the floor, the robot's hands at the bottom.
    Image.fromarray(image).resize((256, 256), Image.NEAREST).save(tmp_path / "egocentric.png")
    classes = _color_classes(image)
    for color, index in COLOR_INDEX.items():
        assert (classes == index).sum() >= 20, f"{color} square not visible"
    # Left to right in the image as in the world (yellow on the robot's left).
    centroids = [np.argwhere(classes == COLOR_INDEX[name])[:, 1].mean() for name in ("yellow", "blue", "red")]
    assert centroids[0] < centroids[1] < centroids[2]
    assert (_color_classes(frames[1]) >= 0).sum() == 0  # facing away: no target in view


@pytest.mark.render
@pytest.mark.parametrize("color", ["yellow", "blue", "red"])
def test_the_faced_square_dominates_the_image_centre(scene, color):
    target = scene.target(color)
    image = render_egocentric(_facing(math.atan2(target.center[1], target.center[0])), scene)
    centre = _color_classes(image)[:, 24:40]  # the middle quarter of the columns
    counts = [(centre == COLOR_INDEX[name]).sum() for name in ("yellow", "blue", "red")]
    assert counts[COLOR_INDEX[color]] >= 40 and counts[COLOR_INDEX[color]] > 3 * max(
        count for name, count in zip(("yellow", "blue", "red"), counts) if name != color
    ), counts


@pytest.mark.render
def test_render_rejects_bad_poses(scene):
    with pytest.raises(MotionFormatError, match=r"expected qpos36 of shape \(36,\) or \(T, 36\), got \(35,\)"):
        render_egocentric(STAND[:35], scene)
    bad = np.stack([STAND, STAND])
    bad[1, 9] = np.nan
    with pytest.raises(MotionFormatError, match="non-finite value at frame 1, column 9"):
        render_egocentric(bad, scene)
    zero_quat = STAND.copy()
    zero_quat[3:7] = 0.0
    with pytest.raises(MotionFormatError, match="root quaternion"):
        render_egocentric(zero_quat, scene)


@pytest.mark.slow  # the mesh model takes seconds to compile and upload to a software renderer
@pytest.mark.render
def test_published_mesh_model_renders_the_same_task(g1_models_dir):
    _require_opengl()
    with build_vision_scene(g1_models_dir / "scene_29dof.xml") as mesh_scene:
        classes = _color_classes(render_egocentric(STAND, mesh_scene))
    centroids = [np.argwhere(classes == COLOR_INDEX[name])[:, 1].mean() for name in ("yellow", "blue", "red")]
    assert centroids[0] < centroids[1] < centroids[2]


def _clip_qpos(csv: Path, rows: int) -> np.ndarray:
    """The first ``rows`` frames of a g1-moves clip (60 FPS, root quaternion xyzw) as qpos36 (wxyz)."""
    data = np.loadtxt(csv, delimiter=",", max_rows=rows)
    qpos = data.copy()
    qpos[:, 3:7] = data[:, [6, 3, 4, 5]]  # xyzw -> wxyz
    return qpos


def _at_origin_facing_x(qpos: np.ndarray) -> np.ndarray:
    """Poses (N, 36) moved to the origin and turned to face +x (where the scene's squares lie ahead)."""
    out = qpos.copy()
    quat = torch.from_numpy(out[:, 3:7])
    out[:, 3:7] = quat_mul(quat_from_yaw(-quat_yaw(quat)), quat).numpy()  # heading -> 0
    out[:, :2] = 0.0
    return out


def _real_poses(csv: Path, frames: list[int]) -> np.ndarray:
    return _at_origin_facing_x(_clip_qpos(csv, max(frames) + 1)[frames])


@pytest.mark.render
def test_real_g1_moves_poses_render_and_preprocess_from_png(scene, g1_moves_dir, tmp_path):
    poses = _real_poses(g1_moves_dir / "J_Dance18_TikTok.csv", [0, 120, 240])
    frames = render_egocentric(poses, scene)
    assert frames.shape == (3, 64, 64, 3)
    assert not np.array_equal(frames[0], frames[2])  # the head moves with the dance
    spec, config = VisionSpec(), VisionConfig()
    conditions = []
    for index, frame in enumerate(frames):
        path = tmp_path / f"frame{index}.png"
        Image.fromarray(frame).save(path)
        from_file = spec.preprocess(VisionInput(path, "blue"), config, horizon=H, fps=30.0)
        from_array = spec.preprocess(VisionInput(frame, "blue"), config, horizon=H, fps=30.0)
        assert torch.equal(from_file.value, from_array.value)
        conditions.append(from_file)
    batch = spec.collate(conditions)
    assert tuple(batch.value.shape) == (3, 3, 64, 64) and batch.extra["command"].tolist() == [1, 1, 1]


# --------------------------------------------------------------------------- a tiny model trains and generates


@pytest.fixture(scope="module")
def motion_windows(g1_moves_dir, g1_models_dir) -> tuple[np.ndarray, torch.Tensor]:
    """Four real 10 + 60 frame windows at 30 FPS: qpos (4, 70, 36) and normalized 125-D features (4, 70, 125)."""
    from omg_core.motion import features
    from omg_core.motion.normalizer import Normalizer

    starts = [0, 90, 180, 270]
    qpos30 = _clip_qpos(g1_moves_dir / "J_Dance18_TikTok.csv", 2 * (starts[-1] + L + H))[::2]  # 60 -> 30 FPS
    windows = np.stack([qpos30[start : start + L + H] for start in starts])  # [4,70,36]
    encoded = features.encode(torch.from_numpy(windows), anchor=L - 1)  # anchor: the last history frame
    normalizer = Normalizer.from_official_stats(g1_models_dir / "stats" / "g1_125d_stats.json")
    return windows, normalizer.normalize(encoded).float()


def _images(source: str, request, windows: np.ndarray) -> list[np.ndarray]:
    if source == "synthetic":
        base = example_image(64)
        return [base, base[:, ::-1].copy(), np.roll(base, 8, axis=0), base[::-1].copy()]
    # What the torso camera sees at each window's planning time (its last history frame).
    scene = request.getfixturevalue("scene")
    return list(render_egocentric(_at_origin_facing_x(windows[:, L - 1]), scene))


def _batch(
    images: list[np.ndarray], commands: list[str], motion: torch.Tensor
) -> tuple[dict[str, Condition], torch.Tensor]:
    """Conditions {history [B,10,125], vision} and the clean future x0 [B,60,125] of real motion windows."""
    spec, config = VisionSpec(), VisionConfig()
    vision = spec.collate(
        [spec.preprocess((image, command), config, horizon=H, fps=30.0) for image, command in zip(images, commands)]
    )
    batch = len(images)
    history = Condition(motion[:batch, :L], torch.ones(batch, dtype=torch.bool))
    return {HISTORY_KEY: history, "vision": vision}, motion[:batch, L:]


@pytest.mark.parametrize("source", ["synthetic", pytest.param("rendered", marks=pytest.mark.render)])
def test_tiny_model_trains_one_step_and_generates(source, request, motion_windows):
    windows, motion = motion_windows
    images = _images(source, request, windows)
    torch.manual_seed(0)
    model = OMGDenoiser("tiny", resolve_modalities(["vision"]))
    conditions, x0 = _batch(images, ["yellow", "blue", "red", "blue"], motion)
    scheduler = DDIMScheduler()
    optimizer = torch.optim.AdamW(model.optimizer_groups(weight_decay=0.01), lr=1e-3)
    vision_before = {name: p.detach().clone() for name, p in model.modality_modules["vision"].named_parameters()}

    model.train()
    generator = torch.Generator().manual_seed(1)
    dropped = model.apply_modality_dropout(conditions, generator)
    t = torch.randint(0, scheduler.num_train_timesteps, (x0.shape[0],), generator=generator)
    noise = torch.randn(x0.shape, generator=generator)
    loss = x0_mse(model(scheduler.add_noise(x0, noise, t), t, dropped), x0)
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    assert torch.isfinite(loss)
    vision_after = dict(model.modality_modules["vision"].named_parameters())
    changed = {name for name, p in vision_after.items() if not torch.equal(p, vision_before[name])}
    assert {"adapter.gate", "encoder.patch_embed.weight", "encoder.command_embed.weight"} <= changed

    model.eval()
    samples = {}
    for guidance in (Guidance.global_scale(2.5), Guidance.per_modality({"vision": 2.5})):
        samples[repr(guidance)] = ddim_sample(
            model, (x0.shape[0], H, F), scheduler, guidance=guidance, conditions=conditions,
            num_inference_steps=5, generator=torch.Generator().manual_seed(2),
        )
    for sample in samples.values():
        assert tuple(sample.shape) == (4, H, F) and torch.isfinite(sample).all()
    # The same noise with a different command gives a different motion: the condition reaches the samples.
    swapped, _ = _batch(images, ["red", "red", "yellow", "yellow"], motion)
    other = ddim_sample(
        model, (x0.shape[0], H, F), scheduler, guidance=Guidance.global_scale(2.5), conditions=swapped,
        num_inference_steps=5, generator=torch.Generator().manual_seed(2),
    )
    assert not torch.allclose(other, samples[repr(Guidance.global_scale(2.5))])


def test_dropped_vision_equals_no_vision(motion_windows):
    windows, motion = motion_windows
    torch.manual_seed(0)
    model = OMGDenoiser("tiny", resolve_modalities(["vision"])).eval()
    conditions, x0 = _batch(_images("synthetic", None, windows), ["yellow", "blue", "red", "blue"], motion)
    t = torch.full((4,), 500)
    keep = torch.tensor([True, False, True, False])
    with torch.no_grad():
        dropped = model(x0, t, {**conditions, "vision": drop(conditions["vision"], keep)})
        absent = model(x0, t, {HISTORY_KEY: conditions[HISTORY_KEY]})
        full = model(x0, t, conditions)
    assert torch.allclose(dropped[~keep], absent[~keep], atol=1e-6)
    assert not torch.allclose(full[keep], absent[keep])  # gate 0.05: vision is active from the start


def test_save_and_load_pretrained_gives_identical_outputs(tmp_path, motion_windows):
    windows, motion = motion_windows
    torch.manual_seed(0)
    config = VisionConfig(depth=1, embed_dim=64, commands=("yellow", "blue", "red"))
    model = OMGDenoiser("tiny", resolve_modalities([config])).eval()
    generator = torch.Generator().manual_seed(3)
    with torch.no_grad():  # as if trained: move the vision weights off their init
        for parameter in model.modality_modules["vision"].parameters():
            parameter.add_(0.05 * torch.randn(parameter.shape, generator=generator))
    directory = save_pretrained(model, tmp_path / "run")
    assert (directory / "modalities" / "vision.safetensors").is_file()
    loaded, _, checkpoint = load_pretrained(directory)
    assert checkpoint.modalities == [config]
    conditions, x0 = _batch(_images("synthetic", None, windows), ["red", "blue", "yellow", "red"], motion)
    t = torch.tensor([0, 250, 500, 999])
    with torch.no_grad():
        assert torch.equal(model(x0, t, conditions), loaded(x0, t, conditions))
    gates = [m.modality_modules["vision"].adapter.gate for m in (model, loaded)]
    assert torch.equal(gates[0], gates[1])


def test_from_cli_reads_image_colon_command(tmp_path):
    from PIL import Image

    from omg_core.plugins.spec import ConditionError
    from omg_modalities.vision import VisionConfig
    from omg_modalities.vision.spec import VisionSpec

    spec, config = VisionSpec(), VisionConfig()
    frame = tmp_path / "frame.png"
    Image.fromarray(np.full((config.image_size, config.image_size, 3), 128, dtype=np.uint8)).save(frame)
    raw = spec.from_cli(f"{frame}:red")
    condition = spec.preprocess(raw, config, horizon=60, fps=30.0)
    assert condition.value.shape == (1, 3, config.image_size, config.image_size) and bool(condition.mask.all())
    with pytest.raises(ConditionError, match="expected IMAGE:COMMAND"):
        spec.from_cli(str(frame))
    with pytest.raises(ConditionError, match="no image file"):
        spec.from_cli(f"{tmp_path / 'missing.png'}:red")
    with pytest.raises(ConditionError, match="unknown command"):
        spec.preprocess(spec.from_cli(f"{frame}:purple"), config, horizon=60, fps=30.0)
