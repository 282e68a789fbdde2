"""Options of the whole-body controller (:mod:`omg_core.sim.wbc`): gains (1/s², 1/s), weights, contacts, command."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from omg_core.sim.wbc.plan import ContactScheduleConfig

__all__ = ["WBCConfig"]


class WBCConfig(BaseModel):
    """Gains (1/s², 1/s), weights and options of the whole-body controller."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    solver: Literal["daqp", "proxqp", "osqp"] = Field("daqp", description="QP solver (through qpsolvers)")
    command: Literal["impedance", "impedance_reference", "torques"] = Field(
        "impedance",
        description="impedance: τ_ff + the robot's joint PD around the QP's motion; impedance_reference: τ_ff + joint "
        "PD toward the reference; torques: τ held for the step (docs/physics.md has all three measured)",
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
