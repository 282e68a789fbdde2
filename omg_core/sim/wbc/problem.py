"""One control step's QP of the whole-body controller, built from MuJoCo's model in the robot's current state.

:class:`WholeBodyQP` copies the state into its own ``MjData``, computes the
mass matrix, bias and passive forces, CoM, momentum and foot Jacobians, and
assembles the problem of :mod:`omg_core.sim.wbc.qp` for given task targets;
:mod:`omg_core.sim.wbc.tracker` decides the targets.
"""

from __future__ import annotations

import math
from typing import Any

import mujoco
import numpy as np

from omg_core.sim.wbc.config import WBCConfig
from omg_core.sim.wbc.qp import QPProblem, QPSolution, TaskSet, skew, solve_qp
from omg_core.sim.wbc.robot import NUM_JOINTS, RobotIndex

__all__ = ["WholeBodyQP", "tilt_error", "rotation_error", "LEGS", "WAIST", "ARMS"]

# Joint groups in qpos36 joint order: 12 leg joints, 3 waist joints, 14 arm joints.
LEGS = slice(0, 12)
WAIST = slice(12, 15)
ARMS = slice(15, 29)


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
            flat_error = tilt_error(self.data.xmat[robot.foot_bodies[foot]].reshape(3, 3))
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


def rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """(3,) world rotation vector from ``current`` to ``target`` (both (3, 3) body-to-world)."""
    delta = target @ current.T
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, delta.reshape(9))
    error = np.empty(3)
    mujoco.mju_quat2Vel(error, quat, 1.0)
    return error


def tilt_error(rotation: np.ndarray) -> np.ndarray:
    """(3,) world rotation vector that turns the body's z axis onto world +z (heading kept)."""
    up = rotation[:, 2]
    axis = np.cross(up, np.array([0.0, 0.0, 1.0]))
    sin = float(np.linalg.norm(axis))
    if sin < 1e-9:
        return np.zeros(3)
    angle = math.atan2(sin, float(up[2]))
    return axis * (angle / sin)
