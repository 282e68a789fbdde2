"""``wbc``: a whole-body controller that tracks a kinematic G1 reference in MuJoCo (no training, no download).

Each control step (50 Hz) it solves one task-space inverse-dynamics QP
(:mod:`omg_core.sim.wbc.qp`) on MuJoCo's model of the robot in its current
state — mass matrix (``mj_fullM``), bias forces (``qfrc_bias`` minus passive
forces), the sole-corner and foot Jacobians — for accelerations, contact
forces and torques that

- respect the floating-base equations of motion, the G1's torque limits,
  unilateral normal forces and linearized friction cones (μ from the model);
- keep the feet the reference has on the ground (and that are on the
  ground) from accelerating, with forces at their four sole corners (so the
  centre of pressure stays on the sole);
- track, in order of weight: the pelvis orientation and height, the centre
  of mass, the joint angles (feed-forward ``q̈_ref`` + PD), and damp the
  angular momentum toward the reference's; with small force / torque / q̈
  regularization.

**The reference is re-anchored to the robot's feet.** Targets for the pelvis
and the centre of mass are the reference's *relative to its stance feet*,
moved onto the robot's stance feet (position and heading, low-passed): a
robot that slipped 5 cm does not lunge back to where the reference stands,
and a reference that floats is not followed into the air.

**Command.** The QP's torques go out as the G1's low-level motor command
(:meth:`omg_core.sim.trackers.Action.impedance`): feed-forward torque plus
the robot's joint PD toward the reference, so that the 500 Hz physics
between two QP updates still has joint feedback (``command="impedance"``
puts the PD around the QP's own accelerations integrated over the step
instead, ``command="torques"`` holds the plain torques; ``docs/physics.md``
has the three measured).
"""

from __future__ import annotations

import math
import time as _time
from typing import TYPE_CHECKING, Any, Literal

import mujoco
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from omg_core.errors import ConfigError
from omg_core.sim.trackers import Action
from omg_core.sim.wbc.plan import ContactScheduleConfig, ReferencePlan, build_plan
from omg_core.sim.wbc.qp import SOLVERS, QPProblem, QPSolution, TaskSet, skew, solve_qp
from omg_core.sim.wbc.robot import NUM_JOINTS, RobotIndex
from omg_core.sim.wbc.support import clamp_to_polygon, convex_hull, polygon_margin

if TYPE_CHECKING:
    from omg_core.sim.reference import Reference

__all__ = ["WBCConfig", "WBCTracker", "WholeBodyQP"]

# Joint groups in qpos36 joint order: 12 leg joints, 3 waist joints, 14 arm joints.
LEGS = slice(0, 12)
WAIST = slice(12, 15)
ARMS = slice(15, 29)


class WBCConfig(BaseModel):
    """Gains (1/s², 1/s), weights and options of the whole-body controller."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    solver: Literal["daqp", "proxqp", "osqp"] = Field("daqp", description="QP solver (through qpsolvers)")
    command: Literal["impedance", "impedance_reference", "torques"] = Field(
        "impedance_reference",
        description="impedance_reference: τ_ff + the robot's joint PD toward the reference; impedance: τ_ff + joint "
        "PD around the QP's motion; torques: τ held for the step (docs/physics.md has all three measured)",
    )
    contacts: ContactScheduleConfig = Field(default_factory=ContactScheduleConfig)
    robot_contact_height_m: float = Field(
        0.03, gt=0.0, description="a reference contact is used only when the robot's foot is this close to the floor"
    )
    liftoff_capture_margin_m: float | None = Field(
        0.03, description="lift a loaded foot only when the capture point is over the other sole (+margin); None: off"
    )
    balance: Literal["com_pd", "dcm"] = Field(
        "com_pd", description="horizontal CoM law: PD toward the target, or a capture-point controller (CoP on the feet)"
    )
    dcm_gain: float = Field(2.0, ge=0.0, description="capture-point feedback gain k (1/s)")
    dcm_cop_margin_m: float = Field(0.01, ge=0.0, description="desired CoP this far inside the support polygon")
    com_support_margin_m: float | None = Field(
        0.02, description="keep the CoM target this far inside the robot's support polygon; None: no clamp"
    )
    corner_contact_height_m: float = Field(
        0.05,
        gt=0.0,
        description="a sole corner of a contact foot pushes only when it is this close to the floor (a tilted "
        "stance foot is pressed flat by the floor, so a generous bound measured better than a tight one)",
    )
    joint_limit_horizon_s: float | None = Field(
        0.1, gt=0.0, description="keep joints in range over this horizon (acceleration bounds); None: no bounds"
    )
    joint_limit_acc_cap: float = Field(
        100.0, gt=0.0, description="the joint-range bounds never demand more braking than this (rad/s²)"
    )
    friction_scale: float = Field(1.0, gt=0.0, le=1.0, description="multiplies the model's μ (1: as modelled)")
    torque_margin: float = Field(0.95, gt=0.0, le=1.0, description="QP torque limit = margin × effort limit")
    smoothing_window_s: float = Field(0.2, ge=0.0, description="Savitzky-Golay window of the reference derivatives")
    # task gains
    joint_kp: float = Field(100.0, ge=0.0)
    joint_kd: float = Field(20.0, ge=0.0)
    pelvis_rot_kp: float = Field(150.0, ge=0.0)
    pelvis_rot_kd: float = Field(25.0, ge=0.0)
    pelvis_pos_kp: float = Field(60.0, ge=0.0)
    pelvis_pos_kd: float = Field(15.0, ge=0.0)
    com_kp: float = Field(40.0, ge=0.0)
    com_kd: float = Field(12.0, ge=0.0)
    angmom_kd: float = Field(5.0, ge=0.0, description="angular momentum error decay rate (1/s)")
    foot_kd: float = Field(20.0, ge=0.0, description="contact feet: a_des = -foot_kd * v_foot")
    foot_flat_kp: float = Field(50.0, ge=0.0, description="contact feet: angular acceleration toward a flat sole")
    # task weights
    weight_legs: float = Field(1.0, ge=0.0)
    weight_stance_legs: float = Field(0.05, ge=0.0, description="joint task of legs whose foot is in contact")
    weight_waist: float = Field(2.0, ge=0.0)
    weight_arms: float = Field(2.0, ge=0.0)
    weight_pelvis_rot: float = Field(20.0, ge=0.0)
    weight_pelvis_z: float = Field(10.0, ge=0.0)
    weight_pelvis_xy: float = Field(1.0, ge=0.0)
    weight_com: float = Field(20.0, ge=0.0)
    weight_angmom: float = Field(0.5, ge=0.0)
    swing_kp: float = Field(100.0, ge=0.0)
    swing_kd: float = Field(20.0, ge=0.0)
    weight_swing: float = Field(5.0, ge=0.0, description="swing feet toward the reference's (re-anchored) feet")
    weight_swing_rot: float = Field(1.0, ge=0.0)
    weight_foot_flat: float = Field(20.0, ge=0.0, description="turning a foot that stands on an edge flat")
    weight_contact: float = Field(1e3, ge=0.0, description="contact feet's zero-acceleration task")
    weight_force: float = Field(1e-6, ge=0.0, description="on (f / body weight)²... per N²")
    weight_torque: float = Field(1e-2, ge=0.0, description="on (τ / effort limit)²")
    weight_qacc: float = Field(1e-5, ge=0.0)
    # re-anchoring and command
    anchor_reference: bool = Field(True, description="move pelvis / CoM targets onto the robot's stance feet")
    anchor_time_constant_s: float = Field(0.2, gt=0.0, description="low-pass of the re-anchored targets")


class WholeBodyQP:
    """Builds and solves the QP of one control step for a robot in a scene.

    Call :meth:`update` with the robot's state in ``data`` (positions and
    velocities; the derived quantities are recomputed in a private copy),
    then :meth:`build` with the task targets and :meth:`solve`.
    """

    def __init__(self, model: mujoco.MjModel, config: WBCConfig) -> None:
        self.model = model
        self.config = config
        self.robot = RobotIndex.from_model(model)
        self.data = mujoco.MjData(model)
        nv = self.robot.nv
        self.nv = nv
        self.M = np.zeros((nv, nv))
        self.h = np.zeros(nv)
        self._jacp = np.zeros((3, nv))
        self._jacr = np.zeros((3, nv))
        self._jacp_dot = np.zeros((3, nv))
        self._jacr_dot = np.zeros((3, nv))
        robot = self.robot
        self.actuated = robot.joint_dof  # (29,) columns of the joints in q̈
        self.floating = np.arange(robot.root_dof, robot.root_dof + 6)
        self.mu = robot.friction * config.friction_scale / math.sqrt(2.0)  # inscribed pyramid per foot
        self.tau_max = robot.effort * config.torque_margin
        self.record = False  # diagnostics: keep the last build's tasks (layout["tasks"])

    # ------------------------------------------------------------------ state
    def update(self, data: mujoco.MjData) -> None:
        """Copy the state of ``data`` and compute M, h, CoM, momentum and foot kinematics."""
        model, own = self.model, self.data
        own.qpos[:] = data.qpos
        own.qvel[:] = data.qvel
        mujoco.mj_kinematics(model, own)
        mujoco.mj_comPos(model, own)
        mujoco.mj_crb(model, own)
        mujoco.mj_comVel(model, own)
        mujoco.mj_passive(model, own)
        mujoco.mj_rne(model, own, 0, own.qfrc_bias)
        mujoco.mj_subtreeVel(model, own)
        mujoco.mj_fullM(model, own, self.M)
        self.h[:] = own.qfrc_bias - own.qfrc_passive

    @property
    def com(self) -> np.ndarray:
        return self.data.subtree_com[self.robot.root_body]

    @property
    def com_vel(self) -> np.ndarray:
        return self.data.subtree_linvel[self.robot.root_body]

    @property
    def angmom(self) -> np.ndarray:
        return self.data.subtree_angmom[self.robot.root_body]

    def sole_points(self) -> np.ndarray:
        return self.robot.sole_points(self.data)

    def foot_jacobian(self, foot: int, point: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(6, nv) Jacobian [linear; angular] (world) of ``point`` on the foot (default: the body origin)
        and its bias acceleration J̇ q̇ (6,)."""
        body = int(self.robot.foot_bodies[foot])
        point = self.data.xpos[body] if point is None else point
        mujoco.mj_jac(self.model, self.data, self._jacp, self._jacr, point, body)
        mujoco.mj_jacDot(self.model, self.data, self._jacp_dot, self._jacr_dot, point, body)
        jac = np.vstack([self._jacp, self._jacr])
        bias = np.concatenate([self._jacp_dot @ self.data.qvel, self._jacr_dot @ self.data.qvel])
        return jac, bias

    def point_jacobian(self, point: np.ndarray, foot: int) -> np.ndarray:
        body = int(self.robot.foot_bodies[foot])
        mujoco.mj_jac(self.model, self.data, self._jacp, None, point, body)
        return self._jacp.copy()

    # ------------------------------------------------------------------ problem
    def build(
        self,
        feet: list[int],
        qacc_des: np.ndarray,
        com_acc_des: np.ndarray,
        angmom_rate_des: np.ndarray,
        swing_acc_des: dict[int, np.ndarray] | None = None,
        corners: np.ndarray | None = None,
        hard_contacts: bool = True,
    ) -> tuple[QPProblem, dict[str, Any]]:
        """The QP for contact ``feet`` (0 left, 1 right) and the task targets.

        qacc_des: (nv,) desired accelerations; the root rows are the pelvis task (the tracker
            sets pelvis xy / z / orientation targets there), the joint rows the joint task.
        com_acc_des, angmom_rate_des: (3,) centroidal targets (m/s², N·m).
        swing_acc_des: per swing foot, its desired 6D acceleration (a task of weight ``weight_swing``).
        corners: (2, 4) bool, the sole corners that may push (default: all four of each contact foot).
        hard_contacts: contact feet's accelerations as equalities (else a task of weight ``weight_contact``).
        Returns the problem and its layout (``points``: (n_c, 3) contact points, ``n_f``: force count).
        """
        config, nv = self.config, self.nv
        points, point_jacs, point_foot = [], [], []
        soles = self.sole_points()
        robot = self.robot
        for foot in feet:
            for index, corner in enumerate(soles[foot]):
                if corners is not None and not corners[foot, index]:
                    continue
                points.append(corner)
                point_jacs.append(self.point_jacobian(corner, foot))
                point_foot.append(foot)
        n_c = len(points)
        n_f = 3 * n_c
        size = nv + n_f
        mass = robot.mass
        Jc = np.vstack(point_jacs) if n_c else np.zeros((0, nv))  # (3 n_c, nv)

        # Equations of motion: [M | −J_cᵀ] x = −h; root rows are equalities, joint rows define τ.
        eom = np.hstack([self.M, -Jc.T])  # (nv, size)
        torque_rows = eom[self.actuated]  # τ = torque_rows @ x + h_a
        h_a = self.h[self.actuated]

        tasks = TaskSet(size, record=self.record)
        weights = np.zeros(NUM_JOINTS)
        weights[LEGS], weights[WAIST], weights[ARMS] = config.weight_legs, config.weight_waist, config.weight_arms
        for foot in feet:
            # A stance leg's joints follow from the pelvis and the foot on the floor: tracking the reference's
            # angles too would fight both whenever the robot stands where the reference does not.
            weights[6 * foot : 6 * foot + 6] = config.weight_stance_legs
        tasks.add_rows(self.actuated, qacc_des[self.actuated], weights, "joints")
        root = self.floating
        tasks.add_rows(root[:2], qacc_des[root[:2]], config.weight_pelvis_xy, "pelvis_xy")
        tasks.add_rows(root[2:3], qacc_des[root[2:3]], config.weight_pelvis_z, "pelvis_z")
        tasks.add_rows(root[3:], qacc_des[root[3:]], config.weight_pelvis_rot, "pelvis_rot")
        if n_c:
            # Centroidal dynamics are linear in f: m c̈ = Σ f + m g, k̇ = Σ (p − c) × f.
            sum_f = np.zeros((3, size))
            moment = np.zeros((3, size))
            com = self.com
            for i, point in enumerate(points):
                sum_f[:, nv + 3 * i : nv + 3 * i + 3] = np.eye(3)
                moment[:, nv + 3 * i : nv + 3 * i + 3] = skew(point - com)
            tasks.add(sum_f / mass, com_acc_des - robot.gravity, config.weight_com, "com")
            tasks.add(moment / mass, angmom_rate_des / mass, config.weight_angmom, "angmom")
            tasks.add_rows(np.arange(nv, size), np.zeros(n_f), config.weight_force, "force")
        tasks.add(torque_rows / self.tau_max[:, None], -h_a / self.tau_max, config.weight_torque, "torque")
        tasks.add_rows(np.arange(nv), np.zeros(nv), config.weight_qacc, "qacc")

        # Contact feet do not accelerate: equalities (hard_contacts) or a heavily weighted task. A foot
        # standing on three or more sole corners is held in 6D; one on an edge or a corner only at the
        # centre of its corners on the floor, and a softer task turns it flat (it may roll on that edge).
        contact_rows, contact_rhs = [], []
        for foot in feet:
            active = soles[foot] if corners is None else soles[foot][corners[foot]]
            flat_error = _tilt_error(self.data.xmat[robot.foot_bodies[foot]].reshape(3, 3))
            if len(active) >= 3:
                jac, bias = self.foot_jacobian(foot)
                velocity = jac @ self.data.qvel
                target = -config.foot_kd * velocity
                target[3:] += config.foot_flat_kp * flat_error
                contact_rows.append(np.hstack([jac, np.zeros((6, n_f))]))
                contact_rhs.append(target - bias)
            else:
                jac, bias = self.foot_jacobian(foot, active.mean(axis=0))
                velocity = jac @ self.data.qvel
                contact_rows.append(np.hstack([jac[:3], np.zeros((3, n_f))]))
                contact_rhs.append(-config.foot_kd * velocity[:3] - bias[:3])
                target = config.foot_flat_kp * flat_error - config.foot_kd * velocity[3:]
                tasks.add(np.hstack([jac[3:], np.zeros((3, n_f))]), target - bias[3:], config.weight_foot_flat, "foot_flat")
        if not hard_contacts:
            for rows, rhs in zip(contact_rows, contact_rhs, strict=True):
                tasks.add(rows, rhs, config.weight_contact, "contact")
            contact_rows, contact_rhs = [], []
        for foot, target in (swing_acc_des or {}).items():
            jac, bias = self.foot_jacobian(foot)
            weight = np.array([config.weight_swing] * 3 + [config.weight_swing_rot] * 3)
            tasks.add(np.hstack([jac, np.zeros((6, n_f))]), target - bias, weight, "swing")
        # Equality: the floating-base rows of the equations of motion.
        A = np.vstack([eom[root], *contact_rows])
        b = np.concatenate([-self.h[root], *contact_rhs])

        # Inequalities: torque limits, then per contact point 4 friction-pyramid faces and f_z >= 0.
        G_rows = [torque_rows, -torque_rows]
        h_rows = [self.tau_max - h_a, self.tau_max + h_a]
        if config.joint_limit_horizon_s is not None:
            # Joint ranges: q + q̇ T + ½ q̈ T² stays inside [lower, upper] over the horizon T (MuJoCo's limits are
            # soft: reached, they push with forces the QP does not know about). A joint already past its limit
            # may not accelerate further out; bounds never ask for more than the reference-free maximum.
            horizon = config.joint_limit_horizon_s
            q = self.data.qpos[robot.joint_qpos]
            qd = self.data.qvel[robot.joint_dof]
            lower, upper = robot.joint_range[:, 0], robot.joint_range[:, 1]
            upper_acc = 2.0 * (upper - q - qd * horizon) / horizon**2
            lower_acc = 2.0 * (lower - q - qd * horizon) / horizon**2
            cap = config.joint_limit_acc_cap  # braking demanded of a joint heading out is bounded (feasibility)
            upper_acc = np.maximum(upper_acc, -cap)
            lower_acc = np.minimum(lower_acc, cap)
            crossed = upper_acc < lower_acc  # moving too fast to stop inside: brake, as hard as allowed
            upper_acc[crossed] = lower_acc[crossed] = 0.5 * (upper_acc[crossed] + lower_acc[crossed])
            select = np.zeros((NUM_JOINTS, size))
            select[np.arange(NUM_JOINTS), self.actuated] = 1.0
            G_rows += [select, -select]
            h_rows += [upper_acc, -lower_acc]
        if n_c:
            friction = np.zeros((5 * n_c, size))
            for i, foot in enumerate(point_foot):
                mu = self.mu[foot]
                col = nv + 3 * i
                rows = friction[5 * i : 5 * i + 5]
                rows[0, col], rows[0, col + 2] = 1.0, -mu
                rows[1, col], rows[1, col + 2] = -1.0, -mu
                rows[2, col + 1], rows[2, col + 2] = 1.0, -mu
                rows[3, col + 1], rows[3, col + 2] = -1.0, -mu
                rows[4, col + 2] = -1.0
            G_rows.append(friction)
            h_rows.append(np.zeros(5 * n_c))
        problem = QPProblem(P=tasks.P, q=tasks.q, A=A, b=b, G=np.vstack(G_rows), h=np.concatenate(h_rows))
        layout = {
            "points": np.asarray(points).reshape(n_c, 3),
            "point_foot": np.asarray(point_foot, dtype=np.int64),
            "n_f": n_f,
            "torque_rows": torque_rows,
            "h_a": h_a,
            "tasks": tasks if self.record else None,
        }
        return problem, layout

    def solve(self, problem: QPProblem) -> QPSolution:
        return solve_qp(problem, self.config.solver)

    def split(self, x: np.ndarray, layout: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q̈ (nv,), f (n_c, 3), τ (29,)) of a solution."""
        nv = self.nv
        qacc = x[:nv]
        forces = x[nv:].reshape(-1, 3)
        tau = layout["torque_rows"] @ x + layout["h_a"]
        return qacc, forces, tau


def _rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """(3,) world rotation vector from ``current`` to ``target`` (both (3, 3) body-to-world)."""
    delta = target @ current.T
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, delta.reshape(9))
    error = np.empty(3)
    mujoco.mju_quat2Vel(error, quat, 1.0)
    return error


def _tilt_error(rotation: np.ndarray) -> np.ndarray:
    """(3,) world rotation vector that turns the body's z axis onto world +z (heading kept)."""
    up = rotation[:, 2]
    axis = np.cross(up, np.array([0.0, 0.0, 1.0]))
    sin = float(np.linalg.norm(axis))
    if sin < 1e-9:
        return np.zeros(3)
    angle = math.atan2(sin, float(up[2]))
    return axis * (angle / sin)


class WBCTracker:
    """The ``wbc`` tracker (see the module docstring). Options are :class:`WBCConfig` fields."""

    name = "wbc"

    def __init__(self, config: WBCConfig | None = None, **options: Any) -> None:
        if config is not None and options:
            raise ConfigError("WBCTracker: give a WBCConfig or keyword options, not both")
        try:
            self.config = config or WBCConfig(**options)
        except ValueError as exc:
            raise ConfigError(f"wbc tracker options: {exc}") from exc
        if self.config.solver not in SOLVERS:
            raise ConfigError(f"unknown QP solver {self.config.solver!r}")
        self._qp: WholeBodyQP | None = None
        self._model: mujoco.MjModel | None = None
        self._plan: ReferencePlan | None = None
        self._stats: dict[str, float] = {}
        self.trace: list[dict[str, Any]] | None = None  # set to [] to record every step (diagnostics)
        # (29,) joint targets that replace the reference's in the joint task (set per step by a wrapping tracker).
        self.joint_targets: np.ndarray | None = None

    # ------------------------------------------------------------------ Tracker protocol
    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, reference: Reference) -> None:
        if self._qp is None or self._model is not model:
            self._qp = WholeBodyQP(model, self.config)
            self._model = model
        dt = reference.grid_dt or 0.02
        self._dt = dt
        self._plan = build_plan(
            model, self._qp.robot, reference, dt, self.config.contacts, self.config.smoothing_window_s
        )
        self._offsets: dict[str, np.ndarray] = {}
        self._offset_rates: dict[str, np.ndarray] = {}
        self._com_clamped = False
        self._stats = {"steps": 0, "qp_failures": 0, "qp_time_s": 0.0, "contact_steps": 0, "flight_steps": 0}

    def act(self, model: mujoco.MjModel, data: mujoco.MjData, reference: Reference, time: float) -> Action:
        qp, plan, config = self._qp, self._plan, self.config
        if qp is None or plan is None:
            raise ConfigError("WBCTracker.act called before reset")
        robot = qp.robot
        k = plan.index(time)
        qp.update(data)
        soles = qp.sole_points()
        grounded = soles[:, :, 2] < config.robot_contact_height_m  # (2, 4) robot sole corners on the floor
        planned = plan.contact[k] if plan.contact[k].any() else np.ones(2, dtype=bool)  # reference flight: stay put
        feet = [foot for foot in (0, 1) if planned[foot] and grounded[foot].any()]
        support = list(feet)  # the feet the robot should balance on
        if config.liftoff_capture_margin_m is not None and len(feet) == 1:
            # Lift a loaded foot only once the robot can balance on the other one: its capture point
            # (the CoM plus velocity / ω) over that sole. Until then it stays a contact (the robot steps
            # late) while the CoM target moves over the stance foot.
            other = 1 - feet[0]
            if grounded[other].any() and not self._capturable(qp, soles[feet[0]]):
                feet = sorted([*feet, other])
                self._stats["delayed_liftoff_steps"] = self._stats.get("delayed_liftoff_steps", 0) + 1
        ref_pelvis, ref_com = plan.qpos[k, :3], plan.com[k]
        stance_shift = self._anchor(feet, support, soles, plan.soles[k], {"pelvis": ref_pelvis, "com": ref_com})

        q, v = qp.data.qpos, qp.data.qvel
        ref_q, ref_v, ref_a = plan.qpos[k], plan.qvel[k], plan.qacc[k]
        qacc_des = np.zeros(qp.nv)
        joints_q, joints_v = q[robot.joint_qpos], v[robot.joint_dof]
        if self.joint_targets is None:
            qacc_des[robot.joint_dof] = (
                ref_a[6:] + config.joint_kp * (ref_q[7:] - joints_q) + config.joint_kd * (ref_v[6:] - joints_v)
            )
        else:  # another tracker's joint targets (e.g. a learned policy's) as the posture task
            qacc_des[robot.joint_dof] = config.joint_kp * (self.joint_targets - joints_q) - config.joint_kd * joints_v
        # Pelvis and CoM: the reference's, placed on the robot's support (see _anchor).
        root_q = q[robot.root_qpos : robot.root_qpos + 7]
        root_v = v[robot.root_dof : robot.root_dof + 6]
        target_pos = ref_pelvis + self._offsets["pelvis"]
        lin = robot.root_dof
        qacc_des[lin : lin + 3] = (
            ref_a[:3]
            + config.pelvis_pos_kp * (target_pos - root_q[:3])
            + config.pelvis_pos_kd * (ref_v[:3] + self._offset_rates["pelvis"] - root_v[:3])
        )
        error = np.empty(3)
        mujoco.mju_subQuat(error, ref_q[3:7], root_q[3:7])  # pelvis-frame rotation vector
        qacc_des[lin + 3 : lin + 6] = (
            ref_a[3:6] + config.pelvis_rot_kp * error + config.pelvis_rot_kd * (ref_v[3:6] - root_v[3:6])
        )
        com_target = ref_com + self._offsets["com"]
        com_vel_target = plan.com_vel[k] + self._offset_rates["com"]
        com_acc_ff = plan.com_acc[k].copy()
        if self._com_clamped:
            # The reference's CoM is past the robot's support: hold the target on its edge.
            com_vel_target[:2] = 0.0
            com_acc_ff[:2] = 0.0
        com_acc_des = com_acc_ff + config.com_kp * (com_target - qp.com) + config.com_kd * (com_vel_target - qp.com_vel)
        if config.balance == "dcm" and support:
            com_acc_des[:2] = self._dcm_acceleration(qp, soles[support], com_target, com_vel_target, com_acc_ff)
        angmom_rate_des = config.angmom_kd * (plan.angmom[k] - qp.angmom)
        swing = {}
        if config.weight_swing > 0:
            for foot in (0, 1):
                if foot in feet:
                    continue
                jac, _ = qp.foot_jacobian(foot)
                velocity = jac @ v
                body = robot.foot_bodies[foot]
                position = qp.data.xpos[body]
                target = plan.foot_pos[k, foot] + stance_shift
                acc = np.empty(6)
                acc[:3] = (
                    plan.foot_acc[k, foot]
                    + config.swing_kp * (target - position)
                    + config.swing_kd * (plan.foot_vel[k, foot] - velocity[:3])
                )
                target_rot = plan.foot_rot[k, foot]
                rot_err = _rotation_error(target_rot, qp.data.xmat[body].reshape(3, 3))
                acc[3:] = config.swing_kp * rot_err - config.swing_kd * velocity[3:]
                swing[foot] = acc
        begin = _time.perf_counter()
        corners = soles[:, :, 2] < config.corner_contact_height_m  # (2, 4) corners that can push
        for foot in feet:
            if not corners[foot].any():
                corners[foot, np.argmin(soles[foot, :, 2])] = True
        problem, layout = qp.build(feet, qacc_des, com_acc_des, angmom_rate_des, swing, corners=corners)
        solution = qp.solve(problem)
        if not solution.ok and feet:
            # Torque limits and friction cannot hold the feet still: find the least-bad motion instead.
            self._stats["soft_contact_steps"] = self._stats.get("soft_contact_steps", 0) + 1
            problem, layout = qp.build(
                feet, qacc_des, com_acc_des, angmom_rate_des, swing, corners=corners, hard_contacts=False
            )
            solution = qp.solve(problem)
        self._stats["qp_time_s"] += _time.perf_counter() - begin
        self._stats["steps"] += 1
        self._stats["contact_steps" if feet else "flight_steps"] += 1
        if not solution.ok:
            self._stats["qp_failures"] += 1
            # Fall back to the robot's own joint PD on the reference (what the pd tracker does).
            return Action.impedance(ref_q[7:], ref_v[6:])
        qacc, forces, tau = qp.split(solution.x, layout)
        joint_acc = qacc[robot.joint_dof]
        if self.trace is not None:
            self.trace.append(
                {
                    "time": time,
                    "feet": list(feet),
                    "ref_contact": plan.contact[k].tolist(),
                    "sole_height": soles[:, :, 2].min(axis=1).tolist(),
                    "forces": forces.copy(),
                    "tau": tau.copy(),
                    "com_err": (com_target - qp.com).tolist(),
                    "pelvis_err": (target_pos - root_q[:3]).tolist(),
                    "rot_err": error.tolist(),
                    "anchor": self._offsets["com"].tolist(),
                    "qacc": qacc.copy(),
                    "qvel": v.copy(),
                    "com_target": com_target.copy(),
                    "com_acc_des": com_acc_des.copy(),
                    "com_acc_qp": forces.sum(axis=0) / robot.mass + robot.gravity,
                    "rot_des": qacc_des[lin + 3 : lin + 6].copy(),
                    "corners": corners.copy(),
                    "com": qp.com.copy(),
                }
            )
        if config.command == "torques":
            return Action.torques(tau)
        dt = self._dt
        if config.command == "impedance_reference":
            # PD toward the reference itself (half a step ahead), the QP's torques as feed-forward.
            k_next = plan.index(time + dt / 2)
            return Action.impedance(plan.qpos[k_next, 7:], plan.qvel[k_next, 6:], tau)
        # PD around the QP's motion over the step, evaluated at its midpoint.
        q_mid = joints_q + joints_v * (dt / 2) + joint_acc * (dt * dt / 8)
        v_mid = joints_v + joint_acc * (dt / 2)
        return Action.impedance(q_mid, v_mid, tau)  # the robot's own joint gains

    def summary(self) -> dict[str, Any]:
        """Per-run statistics (QP solve time, failures, contact / flight steps)."""
        stats = dict(self._stats)
        steps = max(stats.get("steps", 0), 1)
        stats["qp_time_ms_mean"] = 1000.0 * stats.get("qp_time_s", 0.0) / steps
        stats["solver"] = self.config.solver
        return stats

    # ------------------------------------------------------------------ helpers
    def _dcm_acceleration(
        self,
        qp: WholeBodyQP,
        support_soles: np.ndarray,
        com_target: np.ndarray,
        com_vel_target: np.ndarray,
        com_acc_ff: np.ndarray,
    ) -> np.ndarray:
        """(2,) horizontal CoM acceleration of a capture-point (DCM) controller with its CoP kept on the feet.

        ξ = c + ċ / ω; the desired centre of pressure ``p = ξ_ref − ξ̇_ref / ω + (1 + k / ω)(ξ − ξ_ref)``
        is clamped into the support polygon, and ``c̈ = ω² (c − p)``: the linear-inverted-pendulum law,
        so the CoM task never asks for a CoP the feet cannot give.
        """
        config = self.config
        com, vel = qp.com, qp.com_vel
        height = max(float(com[2] - support_soles[..., 2].mean()), 0.2)
        omega = math.sqrt(-float(qp.robot.gravity[2]) / height)
        xi = com[:2] + vel[:2] / omega
        xi_ref = com_target[:2] + com_vel_target[:2] / omega
        xi_ref_rate = com_vel_target[:2] + com_acc_ff[:2] / omega
        polygon = convex_hull(support_soles.reshape(-1, 3))
        # A reference capture point past the robot's feet (it stepped elsewhere) is not one to follow.
        clamped = clamp_to_polygon(polygon, xi_ref, config.com_support_margin_m or 0.0)
        if np.linalg.norm(clamped - xi_ref) > 1e-4:
            xi_ref, xi_ref_rate = clamped, np.zeros(2)
        cop = xi_ref - xi_ref_rate / omega + (1.0 + config.dcm_gain / omega) * (xi - xi_ref)
        cop = clamp_to_polygon(polygon, cop, config.dcm_cop_margin_m)
        return omega * omega * (com[:2] - cop)

    def _capturable(self, qp: WholeBodyQP, sole: np.ndarray) -> bool:
        """Whether the instantaneous capture point is over the sole ``sole`` (4, 3), within the margin."""
        com, vel = qp.com, qp.com_vel
        height = max(float(com[2] - sole[:, 2].mean()), 0.1)
        omega = math.sqrt(-float(qp.robot.gravity[2]) / height)
        capture = com[:2] + vel[:2] / omega
        return polygon_margin(convex_hull(sole), capture) >= -float(self.config.liftoff_capture_margin_m or 0.0)

    def _anchor(
        self,
        feet: list[int],
        support: list[int],
        soles: np.ndarray,
        ref_soles: np.ndarray,
        points: dict[str, np.ndarray],
    ) -> np.ndarray:
        """Update the low-passed offsets that put reference ``points`` on the robot's support; returns the
        stance shift (robot stance sole centre − reference's) for swing-foot targets.

        Single support: the offset of the stance foot. Double support: a point keeps its place along and
        across the line between the two feet (the robot's feet may stand wider or narrower than the
        reference's), so a CoM the reference has over one foot is targeted over the robot's same foot.
        """
        if not self._offsets:
            self._offsets = {name: np.zeros(3) for name in points}
            self._offset_rates = {name: np.zeros(3) for name in points}
            self._stance_shift = np.zeros(3)
        self._com_clamped = False
        if not self.config.anchor_reference or not feet:
            for rate in self._offset_rates.values():
                rate[:] = 0.0
            return self._stance_shift  # flight, or anchoring off: hold
        robot_centre = soles.mean(axis=1)  # (2, 3) sole centres
        ref_centre = ref_soles.mean(axis=1)
        alpha = min(1.0, self._dt / self.config.anchor_time_constant_s)
        if len(feet) == 1:
            shift = robot_centre[feet[0]] - ref_centre[feet[0]]
            targets = {name: shift for name in points}
        else:
            r0, r1 = ref_centre[0], ref_centre[1]
            p0, p1 = robot_centre[0], robot_centre[1]
            axis = (r1 - r0)[:2]
            length2 = float(axis @ axis)
            vertical = float(np.mean(robot_centre[:, 2] - ref_centre[:, 2]))
            shift = np.append((p0 + p1 - r0 - r1)[:2] / 2, vertical)
            targets = {}
            for name, point in points.items():
                if length2 < 1e-4:  # feet together: a plain shift
                    targets[name] = shift
                    continue
                along = float(np.clip(((point - r0)[:2] @ axis) / length2, -0.5, 1.5))
                across = (point - r0)[:2] - along * axis
                mapped = p0[:2] + along * (p1 - p0)[:2] + across
                targets[name] = np.append(mapped - point[:2], vertical)
        margin = self.config.com_support_margin_m
        if margin is not None and support and "com" in points:
            # The CoM target stays over the feet the robot balances on (a missed or shorter step would
            # otherwise leave it past them); the low-pass below makes the weight shift gradual.
            polygon = convex_hull(soles[support].reshape(-1, 3))
            mapped = points["com"] + targets["com"]
            clamped = clamp_to_polygon(polygon, mapped[:2], margin)
            self._com_clamped = bool(np.linalg.norm(clamped - mapped[:2]) > 1e-4)
            targets["com"] = np.append(clamped - points["com"][:2], targets["com"][2])
            if "pelvis" in targets:
                # The pelvis goes where the CoM goes (else its task pulls the CoM back off the feet).
                targets["pelvis"] = targets["pelvis"] + np.append(clamped - mapped[:2], 0.0)
        for name, target in targets.items():
            step = alpha * (target - self._offsets[name])
            self._offsets[name] += step
            self._offset_rates[name] = step / self._dt
        self._stance_shift += alpha * (shift - self._stance_shift)
        return self._stance_shift

