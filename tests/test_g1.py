"""Tests for omg_core.motion.g1: the G1 embodiment, its shipped MJCF and sidecar, and model loading."""

from __future__ import annotations

import json
import math
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

from omg_core.errors import ConfigError, OMGError
from omg_core.motion import BODY_NAMES, G1, JOINT_NAMES, QPOS_DIM, RobotModelError
from omg_core.motion.g1 import G1_MJCF_ENV, SHIPPED_MJCF

REFERENCE_MODELS = ["g1_29dof.xml", "scene_29dof.xml", "menagerie_g1_29dof_rev_1_0_nomesh.xml"]
SIDECAR = SHIPPED_MJCF.with_suffix(".json")


@pytest.fixture(scope="module")
def g1() -> G1:
    return G1.load()


@pytest.fixture(scope="module")
def reference_model(g1_models_dir: Path) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(g1_models_dir / "g1_29dof.xml"))


@pytest.fixture(scope="module")
def kinematics_table(g1_models_dir: Path) -> dict:
    return json.loads((g1_models_dir / "g1_kinematics.json").read_text())


# --------------------------------------------------------------------------- names and order


def test_names_match_the_published_kinematics_table(kinematics_table: dict) -> None:
    assert list(JOINT_NAMES) == kinematics_table["joint_order"]
    assert list(BODY_NAMES) == kinematics_table["body_order"]
    assert kinematics_table["quat_order"] == "wxyz"
    assert QPOS_DIM == 36 == 7 + len(JOINT_NAMES)


def test_tree_matches_the_published_kinematics_table(g1: G1, kinematics_table: dict) -> None:
    model = g1.mj_model
    for child, parent, axis in zip(
        kinematics_table["child_body_indices"], kinematics_table["parent_body_indices"], kinematics_table["joint_axes"]
    ):
        body = model.body(BODY_NAMES[child])
        assert model.body(int(body.parentid[0])).name == BODY_NAMES[parent]
        np.testing.assert_array_equal(model.jnt_axis[int(body.jntadr[0])], axis)


def test_index_helpers(g1: G1) -> None:
    assert g1.joint_index("left_hip_pitch_joint") == 0
    assert g1.joint_index("right_wrist_yaw_joint") == 28
    assert g1.joint_index("waist_pitch_joint") == 14
    assert g1.body_index("pelvis") == 0
    assert g1.body_index("torso_link") == 15
    assert all(g1.body_index(n) == i for i, n in enumerate(BODY_NAMES))
    with pytest.raises(KeyError, match="left_knee_joint"):
        g1.joint_index("left_knee")  # suggests the close match
    with pytest.raises(KeyError, match="unknown G1 body 'head'"):
        g1.body_index("head")


# --------------------------------------------------------------------------- loading


def test_load_defaults_to_the_shipped_model(g1: G1, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(G1_MJCF_ENV, raising=False)
    assert G1.load().mjcf_path == SHIPPED_MJCF.resolve()
    assert G1.load() is G1.load()  # cached per file


def test_load_uses_the_environment_variable(g1_models_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = g1_models_dir / "menagerie_g1_29dof_rev_1_0_nomesh.xml"
    monkeypatch.setenv(G1_MJCF_ENV, str(target))
    assert G1.load().mjcf_path == target.resolve()
    assert G1.load(SHIPPED_MJCF).mjcf_path == SHIPPED_MJCF.resolve()  # an explicit path wins


@pytest.mark.parametrize("name", REFERENCE_MODELS)
def test_loads_reference_models(g1_models_dir: Path, name: str, g1: G1) -> None:
    robot = G1.load(g1_models_dir / name)
    model = robot.mj_model
    assert (model.nq, model.nv) == (36, 35)
    assert robot.joint_limits.shape == (29, 2) and (robot.joint_limits[:, 0] < robot.joint_limits[:, 1]).all()
    for field in ("effort_limits", "velocity_limits", "kp", "kd", "armature"):
        values = getattr(robot, field)
        assert values.shape == (29,) and np.isfinite(values).all(), field
        assert not values.flags.writeable, field
    np.testing.assert_array_equal(robot.joint_limits, g1.joint_limits)  # same published ranges
    np.testing.assert_array_equal(robot.effort_limits, g1.effort_limits)
    assert 30.0 < robot.total_mass < 40.0
    assert set(robot.param_sources) >= {"joint_limits", "effort_limits", "kp", "kd", "armature"}


def test_parameters_come_from_the_model_or_the_sidecar(g1_models_dir: Path, g1: G1) -> None:
    menagerie = G1.load(g1_models_dir / "menagerie_g1_29dof_rev_1_0_nomesh.xml")
    # The menagerie model states no torque limits and no armature: limits fall back to the sidecar,
    # armature is what that model simulates (zero).
    assert menagerie.param_sources["effort_limits"].startswith(SIDECAR.name)
    np.testing.assert_array_equal(menagerie.armature, np.zeros(29))
    assert g1.param_sources["effort_limits"].endswith("joint actuatorfrcrange")
    assert g1.param_sources["kp"].startswith(SIDECAR.name)


def test_pd_gains_are_read_from_position_actuators(tmp_path: Path) -> None:
    root = ET.parse(SHIPPED_MJCF).getroot()
    actuators = root.find("actuator")
    for motor in list(actuators):
        actuators.remove(motor)
        joint = motor.get("joint")
        kp = 10.0 + JOINT_NAMES.index(joint)
        ET.SubElement(actuators, "position", joint=joint, kp=str(kp), kv=str(kp / 20))
    path = tmp_path / "g1_position.xml"
    ET.ElementTree(root).write(path)
    robot = G1.load(path)
    np.testing.assert_allclose(robot.kp, 10.0 + np.arange(29))
    np.testing.assert_allclose(robot.kd, (10.0 + np.arange(29)) / 20)
    assert robot.param_sources["kp"].endswith("position actuators")


def test_load_errors_name_the_file_and_the_problem(tmp_path: Path) -> None:
    with pytest.raises(RobotModelError, match="not found: .*nowhere.xml"):
        G1.load(tmp_path / "nowhere.xml")

    broken = tmp_path / "broken.xml"
    broken.write_text("<mujoco><worldbody><body></mujoco>")
    with pytest.raises(RobotModelError, match=r"broken\.xml does not compile"):
        G1.load(broken)

    other = tmp_path / "pendulum.xml"
    other.write_text(
        '<mujoco><worldbody><body name="pelvis"><freejoint/><geom size="0.1"/></body></worldbody></mujoco>'
    )
    with pytest.raises(RobotModelError, match=r"pendulum\.xml is not a 29-DoF G1: nq=7, nv=6.*missing joints"):
        G1.load(other)

    renamed = tmp_path / "renamed.xml"
    renamed.write_text(SHIPPED_MJCF.read_text().replace('"left_knee_joint"', '"left_knee"'))
    with pytest.raises(RobotModelError, match=r"renamed\.xml.*missing joints \['left_knee_joint'\]") as info:
        G1.load(renamed)
    assert isinstance(info.value, ConfigError) and isinstance(info.value, OMGError)


def test_shipped_model_needs_no_other_files(tmp_path: Path) -> None:
    copy = tmp_path / "alone" / "g1.xml"
    copy.parent.mkdir()
    shutil.copy(SHIPPED_MJCF, copy)
    model = G1.load(copy).mj_model
    assert model.nmesh == 0 and model.nhfield == 0
    assert mujoco.mjtGeom.mjGEOM_MESH not in set(model.geom_type.tolist())


def test_compile_returns_a_private_model(g1: G1) -> None:
    private = g1.compile()
    assert private is not g1.mj_model
    private.opt.timestep = 0.01
    assert g1.mj_model.opt.timestep == 0.002


# --------------------------------------------------------------------------- robot parameters


def test_shipped_model_uses_the_published_figures(g1: G1, reference_model: mujoco.MjModel) -> None:
    ours = g1.mj_model
    assert [ours.body(i).name for i in range(ours.nbody)] == [reference_model.body(i).name for i in range(31)]
    for field in ("body_pos", "body_quat", "body_mass", "body_ipos", "body_iquat", "body_inertia"):
        np.testing.assert_array_equal(getattr(ours, field), getattr(reference_model, field), err_msg=field)
    for field in ("jnt_axis", "jnt_pos", "jnt_range", "jnt_actfrcrange"):
        np.testing.assert_array_equal(getattr(ours, field), getattr(reference_model, field), err_msg=field)
    np.testing.assert_allclose(g1.total_mass, reference_model.body_subtreemass[1])


def test_effort_and_velocity_limits(g1: G1, g1_models_dir: Path) -> None:
    expected_effort = {"hip_pitch": 88, "hip_roll": 88, "hip_yaw": 88, "knee": 139, "ankle_pitch": 50,
                       "ankle_roll": 50, "waist_yaw": 88, "waist_roll": 50, "waist_pitch": 50, "shoulder_pitch": 25,
                       "shoulder_roll": 25, "shoulder_yaw": 25, "elbow": 25, "wrist_roll": 25, "wrist_pitch": 5,
                       "wrist_yaw": 5}  # fmt: skip
    for i, name in enumerate(JOINT_NAMES):
        base = name.removeprefix("left_").removeprefix("right_").removesuffix("_joint")
        assert g1.effort_limits[i] == expected_effort[base], name
    # The motors' control ranges equal the joints' torque limits.
    model = g1.mj_model
    for a in range(model.nu):
        joint = model.joint(int(model.actuator_trnid[a, 0])).name
        np.testing.assert_array_equal(model.actuator_ctrlrange[a], [-g1.effort_limits[g1.joint_index(joint)],
                                                                     g1.effort_limits[g1.joint_index(joint)]])
    urdf = ET.parse(g1_models_dir / "g1_29dof.urdf").getroot()
    limits = {j.get("name"): j.find("limit") for j in urdf.iter("joint") if j.find("limit") is not None}
    velocity = {name: float(limit.get("velocity")) for name, limit in limits.items()}
    np.testing.assert_array_equal(g1.velocity_limits, [velocity[n] for n in JOINT_NAMES])


def test_pd_gains_follow_the_documented_rule(g1: G1) -> None:
    sidecar = json.loads(SIDECAR.read_text())
    rule = sidecar["pd_gain_rule"]
    omega = 2 * math.pi * rule["natural_frequency_hz"]
    for i, name in enumerate(JOINT_NAMES):
        group = sidecar["motor_groups"][sidecar["joints"][name]["motor_group"]]
        np.testing.assert_allclose(g1.kp[i], group["armature"] * omega**2, rtol=1e-6)
        np.testing.assert_allclose(g1.kd[i], 2 * rule["damping_ratio"] * group["armature"] * omega, rtol=1e-6)
        np.testing.assert_allclose(g1.armature[i], group["armature"])  # the MJCF carries the same armature
        assert name in group["joints"]
    # Bigger motors get bigger gains: knee (7520-22) > hip pitch (7520-14) > elbow (5020).
    assert g1.kp[g1.joint_index("left_knee_joint")] > g1.kp[0] > g1.kp[g1.joint_index("left_elbow_joint")]


# --------------------------------------------------------------------------- feet and standing pose


def test_sole_rectangles_match_the_shipped_sole_boxes(g1: G1) -> None:
    model = g1.mj_model
    for foot in g1.feet:
        box = model.geom(f"{foot.side}_sole")
        assert box.type[0] == mujoco.mjtGeom.mjGEOM_BOX
        assert model.body(int(box.bodyid[0])).name == foot.body == BODY_NAMES[foot.body_index]
        np.testing.assert_array_equal(box.quat, [1, 0, 0, 0])
        center, half = box.pos, box.size
        bottom = center[2] - half[2]
        np.testing.assert_allclose(foot.corners[:, 2], bottom)
        np.testing.assert_allclose(foot.corners[:, :2].min(0), center[:2] - half[:2])
        np.testing.assert_allclose(foot.corners[:, :2].max(0), center[:2] + half[:2])
        np.testing.assert_allclose(model.site(f"{foot.side}_foot").pos, foot.center)
        assert 0.19 < foot.length < 0.23 and 0.06 < foot.width < 0.09  # a G1 foot


def test_sole_height_matches_the_reference_contact_points(g1: G1, reference_model: mujoco.MjModel) -> None:
    # The reference model touches the floor with spheres on its ankle-roll links; their bottoms
    # lie on the same plane as our soles.
    body = reference_model.body("left_ankle_roll_link").id
    spheres = [g for g in range(reference_model.ngeom) if reference_model.geom_bodyid[g] == body
               and reference_model.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE]  # fmt: skip
    bottoms = [reference_model.geom_pos[g][2] - reference_model.geom_size[g][0] for g in spheres]
    np.testing.assert_allclose(bottoms, g1.feet[0].corners[0, 2])


def test_stand_pose_puts_both_soles_on_the_floor(g1: G1) -> None:
    np.testing.assert_allclose(g1.mj_model.key("stand").qpos, g1.stand_qpos)
    corners = g1.sole_points(torch.tensor(g1.stand_qpos))
    assert corners.shape == (2, 4, 3)
    assert corners[..., 2].abs().max() < 2e-3
    # Left foot on the left (+y), toes forward (+x).
    assert (corners[0, :, 1] > 0).all() and (corners[1, :, 1] < 0).all()
    assert (corners[:, :2, 0] > corners[:, 2:, 0]).all()


def test_sole_points_follow_the_feet(g1: G1) -> None:
    qpos = torch.tensor(g1.stand_qpos).repeat(5, 3, 1)
    qpos[..., 0] += torch.arange(5, dtype=torch.float64)[:, None]  # walk the robot along x
    corners = g1.sole_points(qpos)
    assert corners.shape == (5, 3, 2, 4, 3)
    step = torch.tensor([1.0, 0, 0], dtype=torch.float64).expand(3, 2, 4, 3)
    torch.testing.assert_close(corners[1] - corners[0], step)
    # The sole centre is the mean of its corners and coincides with the MJCF's foot site.
    data = mujoco.MjData(g1.mj_model)
    data.qpos[:] = g1.stand_qpos
    mujoco.mj_kinematics(g1.mj_model, data)
    for k, foot in enumerate(g1.feet):
        np.testing.assert_allclose(corners[0, 0, k].mean(0).numpy(), data.site(f"{foot.side}_foot").xpos, atol=1e-12)


def test_standing_in_simulation_rests_on_the_soles(g1: G1) -> None:
    """PD-hold the standing pose for 1 s: the robot stays up, touches the floor only with its soles,
    and the floor carries its weight."""
    model = g1.compile()
    data = mujoco.MjData(model)
    data.qpos[:] = g1.stand_qpos
    mujoco.mj_forward(model, data)
    target = g1.stand_qpos[7:]
    kp, kd = 10 * g1.kp, math.sqrt(10) * g1.kd  # a stiffer hold than the tracking gains
    floor = model.geom("floor").id
    for _ in range(int(1.0 / model.opt.timestep)):
        torque = kp * (target - data.qpos[7:]) - kd * data.qvel[6:]
        data.ctrl[:] = np.clip(torque, -g1.effort_limits, g1.effort_limits)
        mujoco.mj_step(model, data)
    assert abs(data.qpos[2] - g1.stand_qpos[2]) < 0.02
    assert np.linalg.norm(data.qpos[:2]) < 0.05
    touching = set()
    normal_force = 0.0
    force = np.zeros(6)
    for i in range(data.ncon):
        contact = data.contact[i]
        other = contact.geom2 if contact.geom1 == floor else contact.geom1
        touching.add(model.geom(other).name)
        mujoco.mj_contactForce(model, data, i, force)
        normal_force += force[0]
    assert touching == {"left_sole", "right_sole"}
    np.testing.assert_allclose(normal_force, g1.total_mass * -model.opt.gravity[2], rtol=0.05)


def test_inertias_are_physical(g1: G1) -> None:
    model = g1.mj_model
    assert (model.body_mass[1:] > 0).all()
    inertia = model.body_inertia[1:]
    assert (inertia > 0).all()
    # Principal moments of a rigid body satisfy the triangle inequality.
    assert (inertia.sum(1) >= 2 * inertia.max(1) - 1e-12).all()


# --------------------------------------------------------------------------- qpos layout and FK entry points


def test_qpos_layout_round_trip(g1: G1) -> None:
    qpos = np.random.default_rng(0).normal(size=(4, 36))
    np.testing.assert_array_equal(g1.mujoco_to_qpos(g1.qpos_to_mujoco(qpos)), qpos)
    with pytest.raises(ValueError, match=r"\(\.\.\., 36\)"):
        g1.qpos_to_mujoco(np.zeros(35))


def test_qpos_layout_of_a_model_with_another_joint_order(tmp_path: Path) -> None:
    root = ET.parse(SHIPPED_MJCF).getroot()
    torso = next(b for b in root.iter("body") if b.get("name") == "torso_link")
    left_arm = next(b for b in torso if b.get("name") == "left_shoulder_pitch_link")
    torso.remove(left_arm)
    torso.append(left_arm)  # the left arm's joints now come last in MuJoCo's qpos
    path = tmp_path / "reordered.xml"
    ET.ElementTree(root).write(path)
    robot = G1.load(path)
    assert robot.mj_model.joint("left_shoulder_pitch_joint").qposadr[0] == 29
    qpos = np.asarray(robot.stand_qpos).copy()
    qpos[7 + robot.joint_index("left_elbow_joint")] = 1.1
    mj_qpos = robot.qpos_to_mujoco(qpos)
    assert mj_qpos[robot.mj_model.joint("left_elbow_joint").qposadr[0]] == 1.1
    np.testing.assert_array_equal(robot.mujoco_to_qpos(mj_qpos), qpos)
    data = mujoco.MjData(robot.mj_model)
    data.qpos[:] = mj_qpos
    mujoco.mj_kinematics(robot.mj_model, data)
    expected = data.xpos[[robot.mj_model.body(n).id for n in BODY_NAMES]]
    np.testing.assert_allclose(robot.fk(qpos), expected, atol=1e-12)
    np.testing.assert_allclose(robot.fk(qpos), G1.load().fk(qpos), atol=1e-12)  # same robot, same FK


def test_fk_accepts_numpy_and_torch(g1: G1) -> None:
    qpos = np.tile(g1.stand_qpos, (3, 1))
    pos_np = g1.fk(qpos)
    assert isinstance(pos_np, np.ndarray) and pos_np.shape == (3, 30, 3) and pos_np.dtype == np.float64
    pos_t = g1.fk(torch.tensor(qpos))
    np.testing.assert_array_equal(pos_t.numpy(), pos_np)
    pos, quat = g1.fk_full(qpos)
    assert pos.shape == (3, 30, 3) and quat.shape == (3, 30, 4)
    np.testing.assert_allclose(np.linalg.norm(quat, axis=-1), 1.0)
    assert (quat[..., 0] >= 0).all()
