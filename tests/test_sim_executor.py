"""MuJoCo executor: PD tracking at 50 Hz x 10 substeps, initialization, root assist, trackers, divergence."""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np
import pytest
import torch

from omg_core.errors import ConfigError, MotionFormatError, PluginError
from omg_core.motion.io import load_motion
from omg_core.motion.rotations import quat_from_axis_angle, quat_mul
from omg_core.sim.executor import Executor, ExecutorConfig, RootAssistConfig, execute, ground_clearance
from omg_core.sim.trackers import (
    DEFAULT_ACTION_CLIP,
    Action,
    PDTracker,
    available_trackers,
    create_tracker,
    register_tracker,
    unregister_tracker,
)

SECONDS = 1.5


@pytest.fixture(scope="module")
def robot():
    from omg_core.motion.g1 import G1

    return G1.load()


@pytest.fixture(scope="module")
def executor(robot):
    return Executor(robot)


@pytest.fixture(scope="module")
def clip(g1_moves_dir):
    """The first 2 s of a real clip at 30 FPS."""
    motion = load_motion(g1_moves_dir / "M_ShortMove14.csv")
    return motion.qpos[: int(SECONDS * motion.fps) + 1].astype(np.float64), motion.fps


def _tilted(qpos: np.ndarray, degrees: float) -> np.ndarray:
    edited = qpos.copy()
    rotation = quat_from_axis_angle(
        torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64), torch.tensor(np.radians(degrees))
    )
    quats = torch.from_numpy(edited[:, 3:7])
    edited[:, 3:7] = quat_mul(rotation.expand_as(quats), quats).numpy()
    return edited


def test_result_layout_and_timing(executor, clip):
    qpos, fps = clip
    result = executor.run(qpos, fps)
    frames = qpos.shape[0]
    assert result.qpos.shape == (frames, 36) and result.qpos.dtype == np.float32
    assert result.reference_qpos.shape == (frames, 36)
    assert result.assist_wrench.shape == (frames, 6) and not result.assist_wrench.any()
    assert result.fall_flags.shape == (frames,) and result.joint_limit_flags.shape == (frames,)
    assert result.fps == fps and result.tracker == "pd"
    # 50 Hz control x 10 substeps of 2 ms, until the last reference frame.
    assert executor.scene.timestep == pytest.approx(0.002)
    assert result.physics_steps == int(np.ceil((frames - 1) / fps * 50 - 1e-9)) * 10
    assert result.sim_time_s == pytest.approx(result.physics_steps * 0.002)
    assert result.wall_time_s > 0 and result.realtime_factor > 0
    # Starts exactly at the (ground-shifted) first reference frame.
    np.testing.assert_allclose(result.qpos[0], result.reference_qpos[0], atol=1e-6)
    np.testing.assert_allclose(result.reference_qpos[:, 2] - qpos[:, 2], result.ground_offset_m, atol=1e-6)
    assert abs(result.ground_offset_m) < 0.05
    summary = result.summary()
    assert summary["frames"] == frames and summary["kept"] == result.kept
    assert set(summary) >= {
        "fall_frame",
        "joint_limit_violated",
        "nonfinite",
        "assist_force_mean_bw",
        "realtime_factor",
    }


def test_initial_velocity_is_the_reference_finite_difference(executor, clip):
    qpos, fps = clip
    seen = {}

    @dataclass
    class Probe:
        name: str = field(default="probe", init=False)

        def reset(self, model, data, reference):
            seen["qvel"] = executor.scene.read_qvel(data)
            seen["reference"] = reference.qvel[0].copy()

        def act(self, model, data, reference, time):
            return Action.targets(reference.qpos_at(time)[7:])

    executor.run(qpos[:10], fps, Probe())
    np.testing.assert_allclose(seen["qvel"], seen["reference"])
    # Forward difference of the joints at frame 0.
    np.testing.assert_allclose(seen["qvel"][6:], (qpos[1, 7:] - qpos[0, 7:]) * fps, rtol=1e-6, atol=1e-9)


def test_deterministic(executor, clip):
    qpos, fps = clip
    first = executor.run(qpos, fps)
    second = executor.run(qpos, fps)
    np.testing.assert_array_equal(first.qpos, second.qpos)


def test_pd_law_runs_inside_mujoco(executor):
    # The actuators implement tau = Kp (q_des - q) - Kd qdot, clipped to the effort limits.
    scene = executor.scene
    model = scene.model
    data = mujoco.MjData(model)
    scene.set_actuator_mode("targets")
    data.qpos[scene.joint_qpos_adr] = 0.1
    data.qvel[scene.joint_dof_adr] = 0.5
    data.ctrl[:] = 0.2
    mujoco.mj_forward(model, data)
    expected = np.clip(scene.kp * (0.2 - 0.1) - scene.kd * 0.5, -scene.effort_limits, scene.effort_limits)
    np.testing.assert_allclose(data.actuator_force, expected, rtol=1e-9, atol=1e-9)
    data.ctrl[:] = 1e6  # saturates
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.actuator_force, scene.effort_limits)


def test_tipped_start_falls_and_is_rejected(executor, clip):
    qpos, fps = clip
    result = executor.run(_tilted(qpos, 75.0), fps)
    assert not result.kept and result.screen.reason == "fall"
    assert result.fall_frame is not None and result.fall_frame < qpos.shape[0] - 10
    assert result.qpos[-1, 2] < 0.35  # lying on the floor


def test_stop_on_reject_matches_full_run(robot, clip):
    qpos, fps = clip
    tipped = _tilted(qpos, 75.0)
    full = Executor(robot).run(tipped, fps)
    early = Executor(robot, ExecutorConfig(stop_on_reject=True)).run(tipped, fps)
    assert early.stopped_frame is not None and early.physics_steps < full.physics_steps
    assert early.simulated_frames == early.stopped_frame and full.simulated_frames == full.num_frames
    assert early.screen.reason == full.screen.reason == "fall"
    assert early.fall_frame == full.fall_frame
    np.testing.assert_array_equal(early.qpos[: early.stopped_frame], full.qpos[: early.stopped_frame])


def test_root_assist_is_bounded_and_reported(executor, clip):
    qpos, fps = clip
    for fraction in (0.05, 0.3):
        result = executor.run(qpos, fps, root_assist=fraction)
        force = result.assist_force_fraction
        assert force.max() <= fraction * (1 + 1e-6)
        assert force.mean() > 0
        torque = np.linalg.norm(result.assist_wrench[:, 3:], axis=1)
        assert torque.max() <= fraction * result.weight_n * 0.5 * (1 + 1e-6)
        assert result.summary()["root_assist"]["fraction"] == fraction
    # Full-strength assist holds a standing pose upright.
    standing = np.repeat(qpos[:1], 60, axis=0)
    held = executor.run(standing, fps, root_assist=RootAssistConfig(fraction=1.0))
    assert held.kept
    assert abs(held.qpos[-1, 2] - held.reference_qpos[-1, 2]) < 0.1
    with pytest.raises(ConfigError, match="root assist"):
        executor.run(qpos, fps, root_assist=1.5)


def test_diverging_simulation_is_non_finite(executor, clip, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo logs its instability warning to ./MUJOCO_LOG.TXT
    qpos, fps = clip

    @dataclass
    class Exploding:
        name: str = field(default="exploding", init=False)

        def reset(self, model, data, reference):
            return None

        def act(self, model, data, reference, time):
            if time >= 0.5:
                data.qvel[:] = 1e30  # a blown-up state, as an unstable controller produces
            return Action.targets(reference.qpos_at(time)[7:])

    result = executor.run(qpos, fps, Exploding())
    assert not result.kept and result.screen.reason == "non_finite"
    assert result.nonfinite and result.diverged_frame is not None
    assert 14 <= result.diverged_frame <= 17  # 0.5 s at 30 FPS, give or take one control step
    assert np.isnan(result.qpos[result.diverged_frame :]).all()
    assert np.isfinite(result.qpos[: result.diverged_frame]).all()

    @dataclass
    class NanTracker:
        name: str = field(default="nan", init=False)

        def reset(self, model, data, reference):
            return None

        def act(self, model, data, reference, time):
            return Action.targets(np.full(29, np.nan))

    assert executor.run(qpos, fps, NanTracker()).screen.reason == "non_finite"


def test_torque_tracker_and_registry(executor, clip):
    qpos, fps = clip

    @dataclass
    class Limp:
        name: str = field(default="limp", init=False)
        torque: float = 0.0

        def reset(self, model, data, reference):
            return None

        def act(self, model, data, reference, time):
            return Action.torques(np.full(29, self.torque))

    register_tracker("limp", Limp)
    try:
        assert "limp" in available_trackers() and "pd" in available_trackers()
        with pytest.raises(PluginError, match="already registered"):
            register_tracker("limp", Limp)
        result = executor.run(qpos, fps, "limp", tracker_options={"torque": 0.0})
        assert not result.kept  # no joint torque: the robot collapses
        assert result.tracker == "limp"
        with pytest.raises(ConfigError, match="invalid options"):
            create_tracker("limp", stiffness=3)
    finally:
        unregister_tracker("limp")
    assert "limp" not in available_trackers()
    # The PD tracker works again after a torque tracker switched the actuators.
    assert executor.scene.actuator_mode == "torques"
    again = executor.run(qpos, fps)
    np.testing.assert_array_equal(again.qpos, executor.run(qpos, fps).qpos)
    assert executor.scene.actuator_mode == "targets"
    with pytest.raises(ConfigError, match="unknown tracker"):
        create_tracker("no_such_tracker")
    with pytest.raises(PluginError, match="lowercase identifier"):
        register_tracker("Bad Name", Limp)


def test_plugin_tracker_through_the_hook(executor, clip):
    from omg_core.plugins import hookimpl, register_plugin, unregister_plugin

    qpos, fps = clip

    class PlainPlugin:
        @hookimpl
        def omg_register_trackers(self, register):
            register("lookahead_pd", lambda lookahead_s=0.05: PDTracker(lookahead_s=lookahead_s))

    register_plugin(PlainPlugin(), name="test-sim-trackers")
    try:
        assert "lookahead_pd" in available_trackers()
        result = executor.run(qpos, fps, "lookahead_pd")
        assert result.qpos.shape == (qpos.shape[0], 36)
        plain = executor.run(qpos, fps, "pd")
        assert not np.array_equal(result.qpos, plain.qpos)  # the lookahead changed the targets
    finally:
        unregister_plugin("test-sim-trackers")
    assert "lookahead_pd" not in available_trackers()


def test_normalized_actions_are_clipped():
    default = np.linspace(-0.5, 0.5, 29)
    raw = np.zeros(29)
    raw[0], raw[1] = 25.0, -12.0
    action = Action.from_normalized(raw, default, 0.25)
    assert DEFAULT_ACTION_CLIP == 10.0
    assert action.kind == "targets"
    assert action.values[0] == pytest.approx(default[0] + 0.25 * 10.0)
    assert action.values[1] == pytest.approx(default[1] - 0.25 * 10.0)
    np.testing.assert_allclose(action.values[2:], default[2:])
    with pytest.raises(ValueError, match=r"\(29,\)"):
        Action.targets(np.zeros(28))


def test_ground_offset_modes(robot, clip):
    qpos, fps = clip
    raised = qpos.copy()
    raised[:, 2] += 0.1
    executor = Executor(robot)
    first = executor.run(raised, fps)
    assert first.ground_offset_m == pytest.approx(executor.run(qpos, fps).ground_offset_m - 0.1, abs=1e-6)
    data = mujoco.MjData(executor.scene.model)
    executor.scene.write_state(data, first.reference_qpos[0].astype(np.float64))
    mujoco.mj_kinematics(executor.scene.model, data)
    assert abs(ground_clearance(executor.scene, data)) < 1e-4  # the shifted reference touches the floor
    kept_as_is = Executor(robot, ExecutorConfig(ground_offset="none")).run(raised, fps)
    assert kept_as_is.ground_offset_m == 0.0
    fixed = Executor(robot, ExecutorConfig(ground_offset=-0.02)).run(qpos, fps)
    assert fixed.ground_offset_m == pytest.approx(-0.02)


def test_bad_inputs(executor, robot):
    with pytest.raises(MotionFormatError, match=r"\(T, 36\)"):
        executor.run(np.zeros((10, 30)), 30.0)
    bad = np.zeros((10, 36))
    bad[:, 3] = 1.0
    bad[4, 20] = np.nan
    with pytest.raises(MotionFormatError, match="frame 4, column 20"):
        execute(bad, 30.0, robot, config=ExecutorConfig(ground_offset="none"))
    with pytest.raises(ValueError):
        ExecutorConfig(control_substeps=0)
    with pytest.raises(ValueError):
        ExecutorConfig(controlhz=50)


def test_a_run_continues_from_another_runs_final_state(robot, clip):
    """Two runs chained through ``initial_state`` are the one continuous run (what closed-loop streaming does)."""
    qpos, fps = clip
    executor = Executor(robot, ExecutorConfig(ground_offset="none"))
    whole = executor.run(qpos, fps, "pd")
    split = 15  # 0.5 s at 30 FPS: a control-step boundary at 50 Hz
    first = executor.run(qpos[: split + 1], fps, "pd")
    second = executor.run(qpos[split:], fps, "pd", initial_state=first.extra["final_state"])
    np.testing.assert_allclose(first.qpos, whole.qpos[: split + 1], atol=1e-6)
    np.testing.assert_allclose(second.qpos, whole.qpos[split:], atol=1e-5)
    with pytest.raises(ConfigError, match="initial_state: expected"):
        executor.run(qpos, fps, "pd", initial_state=np.zeros(3))
