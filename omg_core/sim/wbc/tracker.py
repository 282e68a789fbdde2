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
the robot's joint PD around the QP's accelerations integrated to the middle
of the control step, so that the 500 Hz physics between two QP updates
still has joint feedback (``command="impedance_reference"`` puts the PD
toward the reference instead, ``command="torques"`` holds the plain
torques; ``docs/physics.md`` has the three measured).
"""

from __future__ import annotations

import math
import time as _time
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from omg_core.errors import ConfigError
from omg_core.sim.action import Action
from omg_core.sim.wbc.config import WBCConfig
from omg_core.sim.wbc.plan import ReferencePlan, build_plan
from omg_core.sim.wbc.problem import WholeBodyQP, rotation_error
from omg_core.sim.wbc.qp import SOLVERS
from omg_core.sim.wbc.robot import NUM_JOINTS
from omg_core.sim.wbc.support import clamp_to_polygon, convex_hull, polygon_margin

if TYPE_CHECKING:
    from omg_core.sim.reference import Reference

__all__ = ["WBCConfig", "WBCTracker", "WholeBodyQP"]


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
        k = plan.index(time)
        qp.update(data)
        soles = qp.sole_points()
        feet, support = self._contacts(qp, plan, k, soles)
        stance_shift = self._anchor(
            feet, support, soles, plan.soles[k], {"pelvis": plan.qpos[k, :3], "com": plan.com[k]}
        )
        qacc_des = self._posture_targets(qp, plan, k)
        com_acc_des = self._com_target(qp, plan, k, soles, support)
        angmom_rate_des = config.angmom_kd * (plan.angmom[k] - qp.angmom)
        swing = self._swing_targets(qp, plan, k, feet, stance_shift)
        corners = soles[:, :, 2] < config.corner_contact_height_m  # (2, 4) corners that can push
        for foot in feet:
            if not corners[foot].any():
                corners[foot, np.argmin(soles[foot, :, 2])] = True

        begin = _time.perf_counter()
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
            return Action.impedance(plan.qpos[k, 7:], plan.qvel[k, 6:])
        qacc, forces, tau = qp.split(solution.x, layout)
        if self.trace is not None:
            self.trace.append(
                {
                    "time": time,
                    "feet": list(feet),
                    "ref_contact": plan.contact[k].tolist(),
                    "sole_height": soles[:, :, 2].min(axis=1).tolist(),
                    "forces": forces.copy(),
                    "tau": tau.copy(),
                    "qacc": qacc.copy(),
                    "qvel": qp.data.qvel.copy(),
                    "com": qp.com.copy(),
                    "com_target": plan.com[k] + self._offsets["com"],
                    "com_acc_des": com_acc_des.copy(),
                    "com_acc_qp": forces.sum(axis=0) / qp.robot.mass + qp.robot.gravity,
                }
            )
        return self._command(qp, plan, time, qacc, tau)

    # ------------------------------------------------------------------ the steps of act()
    def _contacts(
        self, qp: WholeBodyQP, plan: ReferencePlan, k: int, soles: np.ndarray
    ) -> tuple[list[int], list[int]]:
        """(feet held by the QP, feet the robot balances on): the reference's contacts the robot can make."""
        config = self.config
        grounded = soles[:, :, 2] < config.robot_contact_height_m  # (2, 4) robot sole corners on the floor
        planned = plan.contact[k] if plan.contact[k].any() else np.ones(2, dtype=bool)  # reference flight: stay put
        feet = [foot for foot in (0, 1) if planned[foot] and grounded[foot].any()]
        support = list(feet)
        if config.liftoff_capture_margin_m is not None and len(feet) == 1:
            # Lift a loaded foot only once the robot can balance on the other one: its capture point
            # (the CoM plus velocity / ω) over that sole. Until then it stays a contact (the robot steps
            # late) while the CoM target moves over the stance foot.
            other = 1 - feet[0]
            if grounded[other].any() and not self._capturable(qp, soles[feet[0]]):
                feet = sorted([*feet, other])
                self._stats["delayed_liftoff_steps"] = self._stats.get("delayed_liftoff_steps", 0) + 1
        return feet, support

    def _posture_targets(self, qp: WholeBodyQP, plan: ReferencePlan, k: int) -> np.ndarray:
        """(nv,) desired q̈: joints (reference or a wrapping tracker's targets) and the re-anchored pelvis."""
        config, robot = self.config, qp.robot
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
        # Pelvis: the reference's, placed on the robot's support (see _anchor).
        root_q = q[robot.root_qpos : robot.root_qpos + 7]
        root_v = v[robot.root_dof : robot.root_dof + 6]
        target_pos = ref_q[:3] + self._offsets["pelvis"]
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
        return qacc_des

    def _com_target(
        self, qp: WholeBodyQP, plan: ReferencePlan, k: int, soles: np.ndarray, support: list[int]
    ) -> np.ndarray:
        """(3,) desired CoM acceleration toward the re-anchored (and support-clamped) reference CoM."""
        config = self.config
        com_target = plan.com[k] + self._offsets["com"]
        com_vel_target = plan.com_vel[k] + self._offset_rates["com"]
        com_acc_ff = plan.com_acc[k].copy()
        if self._com_clamped:
            # The reference's CoM is past the robot's support: hold the target on its edge.
            com_vel_target[:2] = 0.0
            com_acc_ff[:2] = 0.0
        com_acc_des = com_acc_ff + config.com_kp * (com_target - qp.com) + config.com_kd * (com_vel_target - qp.com_vel)
        if config.balance == "dcm" and support:
            com_acc_des[:2] = self._dcm_acceleration(qp, soles[support], com_target, com_vel_target, com_acc_ff)
        return com_acc_des

    def _swing_targets(
        self, qp: WholeBodyQP, plan: ReferencePlan, k: int, feet: list[int], stance_shift: np.ndarray
    ) -> dict[int, np.ndarray]:
        """Desired 6D accelerations of the feet not in contact, toward the reference's feet (re-anchored)."""
        config, robot = self.config, qp.robot
        swing: dict[int, np.ndarray] = {}
        if config.weight_swing <= 0:
            return swing
        for foot in (0, 1):
            if foot in feet:
                continue
            jac, _ = qp.foot_jacobian(foot)
            velocity = jac @ qp.data.qvel
            body = robot.foot_bodies[foot]
            target = plan.foot_pos[k, foot] + stance_shift
            acc = np.empty(6)
            acc[:3] = (
                plan.foot_acc[k, foot]
                + config.swing_kp * (target - qp.data.xpos[body])
                + config.swing_kd * (plan.foot_vel[k, foot] - velocity[:3])
            )
            rot_err = rotation_error(plan.foot_rot[k, foot], qp.data.xmat[body].reshape(3, 3))
            acc[3:] = config.swing_kp * rot_err - config.swing_kd * velocity[3:]
            swing[foot] = acc
        return swing

    def _command(self, qp: WholeBodyQP, plan: ReferencePlan, time: float, qacc: np.ndarray, tau: np.ndarray) -> Action:
        """The motor command of the solution (see ``WBCConfig.command``)."""
        config, robot, dt = self.config, qp.robot, self._dt
        if config.command == "torques":
            return Action.torques(tau)
        if config.command == "impedance_reference":
            # PD toward the reference itself (half a step ahead), the QP's torques as feed-forward.
            if self.joint_targets is not None:  # a wrapping tracker's targets are the reference here
                return Action.impedance(self.joint_targets, np.zeros(NUM_JOINTS), tau)
            k_next = plan.index(time + dt / 2)
            return Action.impedance(plan.qpos[k_next, 7:], plan.qvel[k_next, 6:], tau)
        # PD around the QP's motion over the step, evaluated at its midpoint.
        joints_q, joints_v = qp.data.qpos[robot.joint_qpos], qp.data.qvel[robot.joint_dof]
        joint_acc = qacc[robot.joint_dof]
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

