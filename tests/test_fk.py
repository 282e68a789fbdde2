"""Tests for omg_core.motion.fk: batched torch FK against MuJoCo on real G1 motion."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

from omg_core.motion import (
    BODY_NAMES,
    G1,
    JOINT_NAMES,
    ForwardKinematics,
    RobotModelError,
)
from omg_core.motion.g1 import SHIPPED_MJCF

MODELS = ["shipped", "g1_29dof.xml", "scene_29dof.xml", "menagerie_g1_29dof_rev_1_0_nomesh.xml"]
CLIPS = ["J_ShortDance13_SingleLadies", "M_Move4", "B_AttackKarate", "J_Dance5_Hype"]


def read_clip(path: Path) -> np.ndarray:
    """A g1-moves CSV (60 FPS, root quaternion xyzw) -> qpos36 rows (wxyz)."""
    rows = np.loadtxt(path, delimiter=",", dtype=np.float64)
    return np.concatenate([rows[:, :3], rows[:, [6, 3, 4, 5]], rows[:, 7:]], axis=1)


@pytest.fixture(scope="module")
def motion(g1_moves_dir: Path) -> np.ndarray:
    """Real motion: every 4th frame of a few dance and karate clips (~1.3k frames)."""
    return np.concatenate([read_clip(g1_moves_dir / f"{c}.csv")[::4] for c in CLIPS])


def model_path(name: str, g1_models_dir: Path) -> Path:
    return SHIPPED_MJCF if name == "shipped" else g1_models_dir / name


def mujoco_fk(model: mujoco.MjModel, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame mj_kinematics: xpos (N, 30, 3) and xquat (N, 30, 4) of the FK bodies.

    qpos36 columns are placed by joint name, so models that order their joints differently work.
    """
    data = mujoco.MjData(model)
    ids = [model.body(n).id for n in BODY_NAMES]
    free = int(model.jnt_qposadr[model.body(BODY_NAMES[0]).jntadr[0]])
    columns = list(range(free, free + 7)) + [int(model.joint(n).qposadr[0]) for n in JOINT_NAMES]
    pos = np.empty((len(qpos), len(ids), 3))
    quat = np.empty((len(qpos), len(ids), 4))
    for i, q in enumerate(qpos):
        data.qpos[columns] = q
        mujoco.mj_kinematics(model, data)
        pos[i] = data.xpos[ids]
        quat[i] = data.xquat[ids]
    return pos, quat


def quat_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.minimum(np.abs(a - b).max(-1), np.abs(a + b).max(-1))


@pytest.mark.parametrize("name", MODELS)
def test_matches_mujoco_on_real_motion(name: str, g1_models_dir: Path, motion: np.ndarray) -> None:
    robot = G1.load(model_path(name, g1_models_dir))
    ref_pos, ref_quat = mujoco_fk(robot.mj_model, motion)
    pos, quat = robot.fk_full(torch.from_numpy(motion))
    assert pos.dtype == torch.float64
    assert np.abs(pos.numpy() - ref_pos).max() < 1e-10
    assert quat_distance(quat.numpy(), ref_quat).max() < 1e-10
    torch.testing.assert_close(robot.fk(torch.from_numpy(motion)), pos, rtol=0, atol=0)


def test_matches_mujoco_on_random_poses(motion: np.ndarray) -> None:
    """Whole joint ranges, any root orientation, non-normalized root quaternions."""
    robot = G1.load()
    rng = np.random.default_rng(0)
    lo, hi = robot.joint_limits.T
    qpos = np.concatenate(
        [rng.normal(size=(500, 3)), rng.normal(size=(500, 4)) * 1.7, rng.uniform(lo, hi, size=(500, 29))], axis=1
    )
    ref_pos, ref_quat = mujoco_fk(robot.mj_model, qpos)  # MuJoCo normalizes the quaternion too
    pos, quat = robot.fk_full(torch.from_numpy(qpos))
    assert np.abs(pos.numpy() - ref_pos).max() < 1e-10
    assert quat_distance(quat.numpy(), ref_quat).max() < 1e-10


def test_reproduces_the_g1_moves_training_npz(g1_moves_dir: Path, g1_models_dir: Path) -> None:
    """The clip's FK ground truth was made with the Menagerie model, at 60 FPS, from CSV rows 0..N-1."""
    qpos = read_clip(g1_moves_dir / "J_ShortDance13_SingleLadies.csv")
    with np.load(g1_moves_dir / "J_ShortDance13_SingleLadies_training.npz", allow_pickle=False) as npz:
        fps = float(npz["fps"][0])
        body_pos = npz["body_pos_w"].astype(np.float64)
        body_quat = npz["body_quat_w"].astype(np.float64)
        joint_pos = npz["joint_pos"].astype(np.float64)
    assert fps == 60.0
    num = body_pos.shape[0]
    assert num == qpos.shape[0] - 1  # one frame fewer: its velocities are finite differences
    np.testing.assert_allclose(joint_pos, qpos[:num, 7:], atol=1e-5)  # row i of the CSV is frame i
    robot = G1.load(g1_models_dir / "menagerie_g1_29dof_rev_1_0_nomesh.xml")
    pos, quat = robot.fk_full(torch.from_numpy(qpos[:num]))
    assert np.abs(pos.numpy() - body_pos).max() < 1e-5
    assert quat_distance(quat.numpy(), body_quat).max() < 1e-5
    # The OMG model puts the torso 1 cm lower than Menagerie: the data is model-specific.
    omg = G1.load(g1_models_dir / "g1_29dof.xml").fk(torch.from_numpy(qpos[:num])).numpy()
    torso = BODY_NAMES.index("torso_link")
    assert 0.005 < np.abs(omg[:, torso] - body_pos[:, torso]).max() < 0.02


def test_shipped_model_equals_the_reference_kinematics(g1_models_dir: Path, motion: np.ndarray) -> None:
    ours = G1.load().fk(torch.from_numpy(motion))
    reference = G1.load(g1_models_dir / "g1_29dof.xml").fk(torch.from_numpy(motion))
    assert (ours - reference).abs().max() < 1e-12


def test_float32(motion: np.ndarray) -> None:
    robot = G1.load()
    ref_pos, ref_quat = mujoco_fk(robot.mj_model, motion)
    pos, quat = robot.fk_full(torch.from_numpy(motion).float())
    assert pos.dtype == quat.dtype == torch.float32
    # Measured: ~1e-6 m; float32 cannot promise the float64 tolerance everywhere.
    assert np.abs(pos.double().numpy() - ref_pos).max() < 5e-6
    assert quat_distance(quat.double().numpy(), ref_quat).max() < 5e-6


def test_batch_shapes_and_chunking(motion: np.ndarray) -> None:
    robot = G1.load()
    flat = torch.from_numpy(motion[:240])
    expected = robot.fk(flat)
    assert robot.fk(flat[0]).shape == (30, 3)
    torch.testing.assert_close(robot.fk(flat[0]), expected[0], rtol=0, atol=0)
    batched = robot.fk(flat.reshape(4, 6, 10, 36))
    assert batched.shape == (4, 6, 10, 30, 3)
    torch.testing.assert_close(batched.reshape(240, 30, 3), expected, rtol=0, atol=0)
    assert robot.fk(flat[:0]).shape == (0, 30, 3)
    pos, rot = robot.kinematics.transforms(flat[:0].reshape(0, 5, 36))
    assert pos.shape == (0, 5, 30, 3) and rot.shape == (0, 5, 30, 3, 3)
    small_chunks = ForwardKinematics.from_mjmodel(robot.mj_model, BODY_NAMES, JOINT_NAMES, chunk_size=7)
    torch.testing.assert_close(small_chunks(flat), expected, rtol=0, atol=0)
    torch.testing.assert_close(small_chunks.poses(flat)[1], robot.kinematics.poses(flat)[1], rtol=0, atol=0)


def test_rotation_matrices_are_orthonormal(motion: np.ndarray) -> None:
    _, rot = G1.load().kinematics.transforms(torch.from_numpy(motion[:100]))
    eye = torch.eye(3, dtype=torch.float64).expand_as(rot)
    torch.testing.assert_close(rot.transpose(-1, -2) @ rot, eye)
    torch.testing.assert_close(torch.linalg.det(rot), torch.ones(rot.shape[:-2], dtype=torch.float64))


def test_gradients(motion: np.ndarray) -> None:
    robot = G1.load()
    qpos = torch.from_numpy(motion[:1]).clone().requires_grad_(True)
    ends = [BODY_NAMES.index(n) for n in ("left_ankle_roll_link", "right_wrist_yaw_link", "torso_link")]
    # Checked on end effectors and the torso (their Jacobians involve every joint on the way).
    assert torch.autograd.gradcheck(lambda q: robot.fk(q)[..., ends, :], (qpos,))
    assert torch.autograd.gradcheck(lambda q: robot.kinematics.transforms(q)[1][..., ends, :, :], (qpos,))
    qpos = torch.from_numpy(motion[:2]).clone().requires_grad_(True)
    # A translation of the root moves every body by the same amount: d(sum of x)/d(root x) = 30.
    pos = robot.fk(qpos)
    (grad,) = torch.autograd.grad(pos[..., 0].sum(), qpos)
    torch.testing.assert_close(grad[:, 0], torch.full((2,), 30.0, dtype=torch.float64))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_follows_the_input_device(motion: np.ndarray) -> None:
    robot = G1.load()
    qpos = torch.from_numpy(motion[:512])
    on_gpu = robot.fk(qpos.cuda())
    assert on_gpu.device.type == "cuda"
    assert (on_gpu.cpu() - robot.fk(qpos)).abs().max() < 1e-10


def test_input_validation() -> None:
    fk = G1.load().kinematics
    with pytest.raises(ValueError, match=r"\(\.\.\., 36\)"):
        fk(torch.zeros(4, 35, dtype=torch.float64))
    with pytest.raises(TypeError, match="floating-point"):
        fk(torch.zeros(4, 36, dtype=torch.int64))
    with pytest.raises(TypeError, match="torch.Tensor"):
        fk(np.zeros((4, 36)))  # type: ignore[arg-type]


# --------------------------------------------------------------------------- any MJCF with this tree


def _edited_model(edit) -> mujoco.MjModel:
    root = ET.parse(SHIPPED_MJCF).getroot()
    edit({b.get("name"): b for b in root.iter("body")}, {j.get("name"): j for j in root.iter("joint")})
    return mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))


def test_general_trees_match_mujoco(motion: np.ndarray) -> None:
    """Off-origin hinge anchors, oblique axes, flipped axes, rotated bodies and welded intermediate bodies."""

    def edit(bodies: dict, joints: dict) -> None:
        joints["left_knee_joint"].set("pos", "0.01 -0.02 0.03")
        joints["right_elbow_joint"].set("pos", "0.02 0.01 0")
        joints["waist_roll_joint"].set("axis", "0.9 0.3 -0.2")
        joints["right_hip_yaw_joint"].set("axis", "0 0 -1")
        joints["left_wrist_pitch_joint"].set("axis", "0 -1 0")
        bodies["left_elbow_link"].set("quat", "0.9 0.1 -0.3 0.2")
        torso = bodies["torso_link"]
        shoulder = bodies["left_shoulder_pitch_link"]
        torso.remove(shoulder)
        mount = ET.SubElement(torso, "body", name="left_shoulder_mount", pos="0.01 0.05 0.1", quat="0.95 0.2 0.1 0.2")
        ET.SubElement(mount, "inertial", pos="0 0 0", mass="0.1", diaginertia="1e-4 1e-4 1e-4")
        mount.append(shoulder)

    model = _edited_model(edit)
    fk = ForwardKinematics.from_mjmodel(model, BODY_NAMES, JOINT_NAMES, source="edited")
    assert fk.num_tree_bodies == 30  # the welded mount joins the tree
    rng = np.random.default_rng(1)
    qpos = motion[:300].copy()
    qpos[:, 7:] += rng.normal(scale=0.3, size=(300, 29))
    ref_pos, ref_quat = mujoco_fk(model, qpos)
    pos, quat = fk.poses(torch.from_numpy(qpos))
    assert np.abs(pos.numpy() - ref_pos).max() < 1e-10
    assert quat_distance(quat.numpy(), ref_quat).max() < 1e-10


def test_unsupported_trees_are_rejected() -> None:
    def ball(bodies: dict, joints: dict) -> None:
        joints["left_knee_joint"].set("type", "ball")
        del joints["left_knee_joint"].attrib["range"]

    with pytest.raises(RobotModelError, match="'left_knee_link' must have a single hinge joint"):
        ForwardKinematics.from_mjmodel(_edited_model(ball), BODY_NAMES, JOINT_NAMES, source="ball.xml")

    model = mujoco.MjModel.from_xml_path(str(SHIPPED_MJCF))
    with pytest.raises(RobotModelError, match=r"model.xml: missing bodies \['head_link'\]"):
        ForwardKinematics.from_mjmodel(model, [*BODY_NAMES, "head_link"], JOINT_NAMES, source="model.xml")
    with pytest.raises(RobotModelError, match="not one of the expected joints"):
        ForwardKinematics.from_mjmodel(model, BODY_NAMES, JOINT_NAMES[:-1])

    fixed_base = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body name="a"><joint name="j" axis="0 0 1"/><geom size="0.1"/></body></worldbody></mujoco>'
    )
    with pytest.raises(RobotModelError, match="root body 'a' needs exactly one free joint"):
        ForwardKinematics.from_mjmodel(fixed_base, ["a"], ["j"])


# --------------------------------------------------------------------------- the fast (no-autograd) path


def _both_paths(fk: ForwardKinematics, qpos: torch.Tensor) -> tuple[tuple[torch.Tensor, ...], tuple[torch.Tensor, ...]]:
    """(positions, rotations) from the in-place no-autograd path and from the differentiable path."""
    fast = (fk.positions(qpos), *fk.transforms(qpos))
    tracked = qpos.clone().requires_grad_(True)
    slow = tuple(t.detach() for t in (fk.positions(tracked), *fk.transforms(tracked)))
    return fast, slow


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_fast_path_equals_the_differentiable_path(motion: np.ndarray, dtype: torch.dtype) -> None:
    """The no-autograd path (in place, skipped columns, chunked) computes what autograd differentiates."""
    robot = G1.load()
    qpos = torch.from_numpy(motion[::3]).to(dtype)
    fast, slow = _both_paths(robot.kinematics, qpos)
    tolerance = 1e-14 if dtype == torch.float64 else 2e-6
    for a, b in zip(fast, slow):
        assert a.shape == b.shape and a.dtype == b.dtype == dtype
        assert (a - b).abs().max() < tolerance
    chunked = ForwardKinematics.from_mjmodel(robot.mj_model, BODY_NAMES, JOINT_NAMES, chunk_size=100)
    for a, b in zip(_both_paths(chunked, qpos)[0], fast):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_fast_path_on_general_trees(motion: np.ndarray) -> None:
    """Anchored, oblique and flipped joints, rotated bodies: both paths agree and match MuJoCo."""

    def edit(bodies: dict, joints: dict) -> None:
        joints["left_knee_joint"].set("pos", "0.01 -0.02 0.03")
        joints["left_ankle_pitch_joint"].set("axis", "0.3 0.9 0.1")
        joints["right_shoulder_roll_joint"].set("axis", "-1 0 0")
        bodies["right_wrist_roll_link"].set("quat", "0.8 0.3 0.1 -0.5")
        bodies["left_hip_roll_link"].set("quat", "0.97 0 0 0.25")

    model = _edited_model(edit)
    fk = ForwardKinematics.from_mjmodel(model, BODY_NAMES, JOINT_NAMES, source="edited")
    qpos = motion[:200].copy()
    qpos[:, 7:] += np.random.default_rng(2).normal(scale=0.3, size=(200, 29))
    ref_pos, _ = mujoco_fk(model, qpos)
    fast, slow = _both_paths(fk, torch.from_numpy(qpos))
    assert np.abs(fast[0].numpy() - ref_pos).max() < 1e-10
    for a, b in zip(fast, slow):
        assert (a - b).abs().max() < 1e-14


def test_g1_kernel_count() -> None:
    """Frame choices keep the G1's FK to few kernels (each costs a pass over the batch).

    Hinge frames are turned about their axes so that parent-to-child rotations are permutations
    (free) wherever the geometry allows, and frame columns that nothing reads are skipped.
    Measured: 180 kernels for the 30 body positions (211 before those choices).
    """
    fk = G1.load().kinematics
    qpos = torch.zeros(64, 36, dtype=torch.float64)
    qpos[:, 3] = 1.0
    fk(qpos)
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        fk(qpos)
    ops = ("mul", "add", "add_", "addcmul", "addcmul_", "copy_", "sin", "cos", "index_select", "zero_")
    kernels = sum(event.count for event in prof.key_averages() if event.key in {f"aten::{op}" for op in ops})
    assert 100 < kernels <= 185
