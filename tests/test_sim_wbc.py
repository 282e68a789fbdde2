"""The ``wbc`` whole-body QP tracker: the QP pieces on MuJoCo's model, support geometry, and real execution."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from omg_core.errors import ConfigError
from omg_core.motion.io import load_motion
from omg_core.sim.executor import Executor
from omg_core.sim.trackers import Action, available_trackers, create_tracker
from omg_core.sim.wbc import (
    ContactScheduleConfig,
    QPProblem,
    TaskSet,
    WBCConfig,
    WBCTracker,
    WholeBodyQP,
    contact_schedule,
    solve_qp,
)
from omg_core.sim.wbc.support import clamp_to_polygon, convex_hull, polygon_margin

@pytest.fixture(scope="module")
def robot():
    from omg_core.motion.g1 import G1

    return G1.load()


@pytest.fixture(scope="module")
def executor(robot):
    return Executor(robot)


@pytest.fixture(scope="module")
def standing(executor, robot):
    """A WholeBodyQP on the scene with the robot standing (both soles on the floor) and moving a little."""
    scene = executor.scene
    data = mujoco.MjData(scene.model)
    rng = np.random.default_rng(0)
    scene.write_state(data, np.asarray(robot.stand_qpos), rng.normal(0.0, 0.2, 35))
    qp = WholeBodyQP(scene.model, WBCConfig())
    qp.update(data)
    return qp


def _demanding_problem(qp: WholeBodyQP, com_acc: np.ndarray) -> tuple[QPProblem, dict]:
    """Both feet in contact, a CoM acceleration the feet can only partly supply, joints asked to stay."""
    qacc_des = np.zeros(qp.nv)
    return qp.build([0, 1], qacc_des, com_acc, np.zeros(3), {})


@pytest.fixture(scope="module")
def com_first(executor, robot):
    """The same standing state with a QP that cares about the centre of mass above everything else."""
    scene = executor.scene
    data = mujoco.MjData(scene.model)
    scene.write_state(data, np.asarray(robot.stand_qpos))
    qp = WholeBodyQP(scene.model, WBCConfig(weight_com=1e5, weight_pelvis_rot=1.0, weight_pelvis_z=1.0))
    qp.update(data)
    return qp


def _check_solution(qp: WholeBodyQP, problem: QPProblem, layout: dict, x: np.ndarray, tol: float = 1e-5) -> None:
    """tol (N, N·m): constraint slack allowed; the active-set / interior solvers meet 1e-5, OSQP (ADMM) ~1e-2."""
    qacc, forces, tau = qp.split(x, layout)
    # Dynamics: M q̈ + h = Sᵀ τ + Σ J_iᵀ f_i on all 35 rows (the six floating-base rows are the QP's equality).
    generalized = np.zeros(qp.nv)
    generalized[qp.actuated] = tau
    for point, foot, force in zip(layout["points"], layout["point_foot"], forces, strict=True):
        generalized += qp.point_jacobian(point, int(foot)).T @ force
    np.testing.assert_allclose(qp.M @ qacc + qp.h, generalized, atol=1e-6 * max(1.0, np.abs(generalized).max()))
    # Unilateral normals, friction pyramid inside the model's cone, torque limits.
    assert (forces[:, 2] >= -tol).all()
    mu = qp.mu.min()
    assert (np.abs(forces[:, :2]) <= mu * forces[:, 2:3] + tol).all()
    assert qp.mu.max() <= qp.robot.friction.max() / math.sqrt(2) + 1e-12
    assert (np.abs(tau) <= qp.tau_max + tol).all()


@pytest.mark.parametrize("solver", ["daqp", "proxqp", "osqp"])
def test_qp_solution_satisfies_dynamics_friction_and_torque_limits(standing, solver):
    problem, layout = _demanding_problem(standing, np.array([3.0, -2.0, 1.0]))
    solution = solve_qp(problem, solver)
    assert solution.ok, solver
    _check_solution(standing, problem, layout, solution.x, tol=1e-2 if solver == "osqp" else 1e-5)


def test_friction_cone_binds_when_asked_for_more_than_friction_gives(com_first):
    """A 2 g sideways CoM acceleration needs more tangential force than μ/√2 · mg: the cone must bind."""
    problem, layout = _demanding_problem(com_first, np.array([0.0, 20.0, 0.0]))
    solution = solve_qp(problem)
    assert solution.ok
    _check_solution(com_first, problem, layout, solution.x)
    _, forces, _ = com_first.split(solution.x, layout)
    loaded = forces[:, 2] > 1.0
    ratio = np.abs(forces[loaded, 1]) / (com_first.mu.min() * forces[loaded, 2])
    assert ratio.max() == pytest.approx(1.0, abs=1e-4)  # some contact sits on its friction limit


def test_torque_limits_bind_under_an_impossible_joint_acceleration(executor, robot):
    scene = executor.scene
    data = mujoco.MjData(scene.model)
    scene.write_state(data, np.asarray(robot.stand_qpos))
    standing = WholeBodyQP(scene.model, WBCConfig(joint_limit_horizon_s=None))  # the torque bound alone
    standing.update(data)
    qacc_des = np.zeros(standing.nv)
    qacc_des[standing.actuated[3]] = 5e4  # left knee (a swing leg): far beyond what 139 N·m can do
    problem, layout = standing.build([1], qacc_des, np.zeros(3), np.zeros(3), {})
    solution = solve_qp(problem)
    assert solution.ok
    _check_solution(standing, problem, layout, solution.x)
    _, _, tau = standing.split(solution.x, layout)
    assert abs(tau[3]) == pytest.approx(standing.tau_max[3], rel=1e-4)


def test_task_set_is_weighted_least_squares():
    rng = np.random.default_rng(1)
    A, b, w = rng.normal(size=(5, 3)), rng.normal(size=5), rng.uniform(0.5, 2.0, size=5)
    tasks = TaskSet(3, record=True)
    tasks.add(A, b, w, "task")
    x = rng.normal(size=3)
    value = 0.5 * x @ tasks.P @ x + tasks.q @ x + float(w @ b**2)
    assert value == pytest.approx(float(w @ (A @ x - b) ** 2))
    assert tasks.residuals(x)["task"] == pytest.approx(float(w @ (A @ x - b) ** 2))


def test_unknown_solver_is_a_config_error():
    with pytest.raises(ConfigError, match="unknown QP solver 'nope'"):
        solve_qp(QPProblem(np.eye(1), np.zeros(1), np.zeros((0, 1)), np.zeros(0), np.zeros((0, 1)), np.zeros(0)), "nope")
    with pytest.raises(ConfigError, match="wbc tracker options"):
        WBCTracker(solver="nope")


# ---------------------------------------------------------------- support geometry and contacts


def test_convex_hull_margin_and_clamp():
    square = convex_hull(np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5]], dtype=float))
    assert len(square) == 4
    assert polygon_margin(square, np.array([0.5, 0.5])) == pytest.approx(0.5)
    assert polygon_margin(square, np.array([1.5, 0.5])) == pytest.approx(-0.5)
    clamped = clamp_to_polygon(square, np.array([3.0, 0.5]), 0.1)
    assert polygon_margin(square, clamped) >= 0.0999 and clamped[0] == pytest.approx(0.9)
    inside = np.array([0.4, 0.6])
    np.testing.assert_array_equal(clamp_to_polygon(square, inside, 0.1), inside)


def test_contact_schedule_hysteresis():
    dt, steps = 0.02, 60
    soles = np.zeros((steps, 2, 4, 3))
    height = np.zeros(steps)
    height[20:40] = 0.10  # the right foot swings 10 cm
    height[25] = 0.045  # dips between the thresholds: stays off (hysteresis)
    soles[:, 1, :, 2] = height[:, None]
    soles[:, 0, :, 2] = 0.0
    contact = contact_schedule(soles, dt, ContactScheduleConfig())
    assert contact[:, 0].all()
    assert contact[:19, 1].all() and not contact[20:40, 1].any() and contact[41:, 1].all()


# ---------------------------------------------------------------- execution


def test_wbc_is_a_builtin_tracker_and_takes_options():
    assert "wbc" in available_trackers()
    tracker = create_tracker("wbc", solver="osqp", com_kp=30.0)
    assert isinstance(tracker, WBCTracker) and tracker.config.solver == "osqp"
    with pytest.raises(ConfigError):
        create_tracker("wbc", no_such_option=1)


def test_standing_robot_stands_for_ten_seconds(executor, robot):
    qpos = np.repeat(np.asarray(robot.stand_qpos)[None], 301, axis=0)  # 10 s at 30 FPS
    result = executor.run(qpos, 30.0, "wbc")
    assert result.kept and not result.fallen
    drift = np.abs(result.qpos[:, :3] - result.reference_qpos[:, :3]).max()
    assert drift < 0.03, f"pelvis moved {drift:.3f} m while standing"
    stats = result.extra["tracker"]
    assert stats["qp_failures"] == 0 and stats["steps"] == 500


def test_floating_reference_is_not_followed_into_the_air(executor, robot):
    """The reference rises 30 cm off the floor: the robot stays on its feet, standing, instead of jumping."""
    frames = 121
    qpos = np.repeat(np.asarray(robot.stand_qpos)[None], frames, axis=0)
    qpos[:, 2] += np.clip(np.arange(frames) / 30.0 - 0.5, 0.0, 1.0) * 0.3
    result = executor.run(qpos, 30.0, "wbc")
    assert result.kept
    start = result.qpos[0, 2]
    assert result.qpos[:, 2].max() < start + 0.03
    assert result.reference_qpos[:, 2].max() > start + 0.25


def test_wbc_keeps_a_real_clip_that_pd_drops(executor, g1_moves_dir):
    motion = load_motion(g1_moves_dir / "B_HandsUp.csv")
    qpos = motion.qpos[: int(4.0 * motion.fps) + 1]
    pd_result = executor.run(qpos, motion.fps, "pd")
    wbc_result = executor.run(qpos, motion.fps, "wbc")
    assert not pd_result.kept and pd_result.fallen
    assert wbc_result.kept
    assert wbc_result.torque_saturation_share is not None and wbc_result.summary()["tracker_stats"]["steps"] > 0


def test_impedance_action_reaches_the_actuators(executor, robot):
    """τ = τ_ff + kp (q_des − q) + kd (q̇_des − q̇), clipped to the command's effort limits."""
    scene = executor.scene
    q_des = np.asarray(robot.stand_qpos)[7:] + 0.1
    limits = np.full(29, 3.0)
    action = Action.impedance(q_des, np.zeros(29), np.full(29, 0.5), kp=np.full(29, 10.0), kd=np.zeros(29),
                              effort_limits=limits)
    scene.set_impedance(action.kp, action.kd, action.velocities, action.feedforward, action.effort_limits)
    data = mujoco.MjData(scene.model)
    scene.write_state(data, np.asarray(robot.stand_qpos))
    data.ctrl[:] = action.values
    mujoco.mj_forward(scene.model, data)
    np.testing.assert_allclose(data.actuator_force, np.clip(0.5 + 10.0 * 0.1, -3.0, 3.0), atol=1e-9)
    scene.set_actuator_mode("targets")
    np.testing.assert_allclose(scene.model.actuator_forcerange[:, 1], scene.effort_limits)
    with pytest.raises(ValueError, match="only applies to kind 'impedance'"):
        Action("targets", q_des, kp=np.ones(29))


def test_joint_range_bounds_hold_on_the_solution(executor, robot):
    """A joint at its range, moving out and asked to keep going, is braked: q + q̇T + ½q̈T² stays inside."""
    scene = executor.scene
    data = mujoco.MjData(scene.model)
    qpos = np.asarray(robot.stand_qpos).copy()
    knee = 3  # left knee
    upper = scene.model.jnt_range[scene.model.actuator_trnid[knee, 0], 1]
    qpos[7 + knee] = upper - 0.01
    qvel = np.zeros(35)
    qvel[6 + knee] = 0.5  # rad/s outward
    scene.write_state(data, qpos, qvel)
    qp = WholeBodyQP(scene.model, WBCConfig())
    qp.update(data)
    qacc_des = np.zeros(qp.nv)
    qacc_des[qp.actuated[knee]] = 500.0
    problem, layout = qp.build([1], qacc_des, np.zeros(3), np.zeros(3), {})
    solution = solve_qp(problem)
    assert solution.ok
    qacc, _, _ = qp.split(solution.x, layout)
    horizon = qp.config.joint_limit_horizon_s
    predicted = qpos[7 + knee] + qvel[6 + knee] * horizon + 0.5 * qacc[qp.actuated[knee]] * horizon**2
    assert predicted <= upper + 1e-6
    unbounded = WholeBodyQP(scene.model, WBCConfig(joint_limit_horizon_s=None))
    unbounded.update(data)
    problem, layout = unbounded.build([1], qacc_des, np.zeros(3), np.zeros(3), {})
    free = unbounded.split(solve_qp(problem).x, layout)[0]
    assert free[qp.actuated[knee]] > qacc[qp.actuated[knee]] + 10.0  # the bound is what held it


def test_capture_point_balance_option_runs(executor, robot):
    qpos = np.repeat(np.asarray(robot.stand_qpos)[None], 61, axis=0)
    assert executor.run(qpos, 30.0, WBCTracker(balance="dcm")).kept
