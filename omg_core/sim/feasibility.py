"""Tracker-free physical feasibility of a kinematic reference (inverse dynamics + contact wrench fit).

A floating-base robot can only move its root through contact with the
environment. For each frame we

1. estimate ``qvel``/``qacc`` by smoothed finite differences of the reference;
2. run MuJoCo's inverse dynamics (``mj_inverse``, constraints disabled) to get
   the generalized force the motion needs; its six free-joint rows are the
   **root wrench** the environment must supply (the other 29 rows are the
   joint torques, compared with the effort limits);
3. ask how much of that wrench the feet can supply: forces at the sole proxy
   points that are on the ground (after a per-clip ground-offset
   calibration), each inside a linearized friction cone (so normal force
   >= 0) — which also keeps the centre of pressure inside the support
   polygon — found by non-negative least squares;
4. report the **residual** wrench nobody can supply, per frame and per clip,
   in N, N·m and % of body weight.

A physically consistent motion has a small residual (mocap noise and the
unmodelled contact of hands/knees leave some); a motion that floats, leans
past its support or accelerates without ground contact has a large one. No
tracker or simulation rollout is involved, so the score is deterministic
and fast (about a millisecond per frame).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.optimize import nnls
from scipy.signal import savgol_filter

from omg_core.errors import ConfigError, MotionFormatError
from omg_core.sim.reference import finite_difference_qacc, finite_difference_qvel
from omg_core.sim.scene import GRAVITY, SimScene, build_scene
from omg_core.sim.soles import sole_points_for_qpos

if TYPE_CHECKING:
    from omg_core.motion.g1 import G1

__all__ = [
    "FeasibilityConfig",
    "FeasibilityReport",
    "smoothed_derivatives",
    "inverse_dynamics",
    "calibrate_ground",
    "contact_wrench_residual",
    "feasibility",
]


class FeasibilityConfig(BaseModel):
    """Parameters of the feasibility score (units in the field names)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    smoothing_window_s: float = Field(
        0.2, ge=0.0, description="Savitzky-Golay window for qpos before differencing (0 = raw differences)"
    )
    smoothing_order: int = Field(3, ge=1, le=5)
    friction: float = Field(0.8, gt=0.0, description="Coulomb friction coefficient of the floor")
    cone_edges: int = Field(8, ge=3, le=32, description="edges of the linearized friction cone")
    contact_height_m: float = Field(
        0.03, gt=0.0, description="a sole point at most this high above the calibrated ground may push"
    )
    calibrate_ground: bool = Field(True, description="estimate the clip's floor height from its sole points")
    max_ground_offset_m: float = Field(
        0.05, ge=0.0, description="bound on the calibration, so a clip that floats as a whole is not calibrated away"
    )
    torque_length_m: float = Field(
        1.0, gt=0.0, description="torques are divided by this length in the fit (1 N·m ~ 1 N at 1 m)"
    )
    residual_threshold_bw: float = Field(
        0.2, gt=0.0, description="a frame is infeasible when its residual force exceeds this fraction of body weight"
    )


@dataclass(frozen=True)
class FeasibilityReport:
    """Per-frame and per-clip feasibility of one reference (T frames).

    required_wrench: (T, 6) world-frame force (N) and torque about the pelvis
        origin (N·m) the environment must apply to the root.
    residual_wrench: (T, 6) the part of it the feet cannot supply.
    joint_torque: (T, 29) joint torques the motion needs (N·m).
    contact_points: (T,) number of sole points allowed to push.
    ground_height_m: the calibrated floor height (reference frame z).
    """

    required_wrench: np.ndarray
    residual_wrench: np.ndarray
    joint_torque: np.ndarray
    contact_points: np.ndarray
    ground_height_m: float
    weight_n: float
    effort_limits: np.ndarray
    fps: float
    config: FeasibilityConfig

    @property
    def residual_force_n(self) -> np.ndarray:
        return np.linalg.norm(self.residual_wrench[:, :3], axis=1)

    @property
    def residual_torque_nm(self) -> np.ndarray:
        return np.linalg.norm(self.residual_wrench[:, 3:], axis=1)

    @property
    def residual_force_bw(self) -> np.ndarray:
        """(T,) residual force as a fraction of body weight."""
        return self.residual_force_n / self.weight_n

    @property
    def residual_bw(self) -> np.ndarray:
        """(T,) combined residual ‖(F, τ / L)‖ / (m g): the per-frame score."""
        length = self.config.torque_length_m
        combined = np.concatenate([self.residual_wrench[:, :3], self.residual_wrench[:, 3:] / length], axis=1)
        return np.linalg.norm(combined, axis=1) / self.weight_n

    @property
    def torque_excess(self) -> np.ndarray:
        """(T, 29) how far each joint torque exceeds its effort limit (N·m, 0 within)."""
        return np.maximum(np.abs(self.joint_torque) - self.effort_limits[None, :], 0.0)

    def summary(self) -> dict[str, Any]:
        """JSON-ready per-clip numbers (``score`` = mean per-frame residual in % body weight)."""
        residual = self.residual_bw
        force_bw = self.residual_force_bw
        return {
            "frames": int(residual.shape[0]),
            "score_pct_bw": float(100.0 * residual.mean()),
            "residual_pct_bw_p95": float(100.0 * np.percentile(residual, 95)),
            "residual_pct_bw_max": float(100.0 * residual.max()),
            "residual_force_mean_n": float(self.residual_force_n.mean()),
            "residual_torque_mean_nm": float(self.residual_torque_nm.mean()),
            "infeasible_frame_fraction": float((force_bw > self.config.residual_threshold_bw).mean()),
            "required_force_mean_bw": float(
                (np.linalg.norm(self.required_wrench[:, :3], axis=1) / self.weight_n).mean()
            ),
            "no_contact_frame_fraction": float((self.contact_points == 0).mean()),
            "ground_height_m": self.ground_height_m,
            "torque_limit_frame_fraction": float((self.torque_excess > 0).any(axis=1).mean()),
            "weight_n": self.weight_n,
        }


def smoothed_derivatives(qpos: np.ndarray, fps: float, config: FeasibilityConfig) -> tuple[np.ndarray, np.ndarray]:
    """(qvel, qacc), each (T, 35), by finite differences of a Savitzky-Golay-smoothed reference.

    Root position and joints are smoothed directly; the root quaternion is
    left as is (smoothing its components would break unit norm) and its
    angular velocity is smoothed instead.
    """
    qpos = np.asarray(qpos, dtype=np.float64)
    window = int(round(config.smoothing_window_s * fps)) | 1  # odd
    smooth = window > config.smoothing_order + 1 and qpos.shape[0] > window
    positions = qpos.copy()
    if smooth:
        positions[:, :3] = savgol_filter(qpos[:, :3], window, config.smoothing_order, axis=0, mode="interp")
        positions[:, 7:] = savgol_filter(qpos[:, 7:], window, config.smoothing_order, axis=0, mode="interp")
    qvel = finite_difference_qvel(positions, fps)
    if smooth:
        qvel[:, 3:6] = savgol_filter(qvel[:, 3:6], window, config.smoothing_order, axis=0, mode="interp")
    qacc = finite_difference_qacc(qvel, fps)
    return qvel, qacc


def inverse_dynamics(
    scene: SimScene, qpos: np.ndarray, qvel: np.ndarray, qacc: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Root wrench (T, 6) [world force, world torque about the pelvis origin] and joint torques (T, 29).

    Constraints (contacts, joint limits) are disabled, so the result is the
    force that *something* must apply for the motion to happen; the root
    rows are what the environment has to provide.
    """
    model = scene.model
    saved_flags = int(model.opt.disableflags)
    model.opt.disableflags = saved_flags | int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
    data = mujoco.MjData(model)
    num_frames = qpos.shape[0]
    wrench = np.zeros((num_frames, 6))
    joint_torque = np.zeros((num_frames, 29))
    dof, root = scene.root_dof_adr, scene.root_body_id
    try:
        for frame in range(num_frames):
            scene.write_state(data, qpos[frame], qvel[frame])
            data.qacc[dof : dof + 6] = qacc[frame, :6]
            data.qacc[scene.joint_dof_adr] = qacc[frame, 6:]
            mujoco.mj_inverse(model, data)
            rotation = data.xmat[root].reshape(3, 3)  # (9,) -> (3, 3) pelvis-to-world
            # Free-joint generalized force: world force at the pelvis origin, torque in the pelvis frame.
            wrench[frame, :3] = data.qfrc_inverse[dof : dof + 3]
            wrench[frame, 3:] = rotation @ data.qfrc_inverse[dof + 3 : dof + 6]
            joint_torque[frame] = data.qfrc_inverse[scene.joint_dof_adr]
    finally:
        model.opt.disableflags = saved_flags
    return wrench, joint_torque


def calibrate_ground(sole_points: np.ndarray, max_offset_m: float) -> float:
    """Floor height of a clip: the median over frames of the lowest sole point, bounded by ±max_offset_m.

    The median ignores brief flight phases and single-frame glitches; the
    bound keeps a clip that floats (or sinks) as a whole from being declared
    consistent.
    """
    lowest = sole_points[..., 2].reshape(sole_points.shape[0], -1).min(axis=1)  # (T, F*P) -> (T,)
    return float(np.clip(np.median(lowest), -max_offset_m, max_offset_m))


def _cone_directions(friction: float, edges: int) -> np.ndarray:
    """(edges, 3) unit generators of the linearized friction cone about +z.

    The generators lie on the true cone (tangential / normal = μ), so the
    pyramid is inscribed in it: every non-negative combination is a force
    Coulomb friction allows.
    """
    angles = 2.0 * np.pi * np.arange(edges) / edges
    directions = np.stack([friction * np.cos(angles), friction * np.sin(angles), np.ones(edges)], axis=1)
    return directions / np.linalg.norm(directions, axis=1, keepdims=True)


def contact_wrench_residual(
    required_wrench: np.ndarray,
    root_pos: np.ndarray,
    sole_points: np.ndarray,
    ground_height_m: float,
    config: FeasibilityConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, the part of the required root wrench that ground contact cannot supply.

    required_wrench: (T, 6) world force and torque about ``root_pos`` (T, 3).
    sole_points: (T, F, P, 3) world sole proxy points.
    Returns ``(residual (T, 6), contact point count (T,))``. Each active point
    may push with a force in the friction cone (normal >= 0); forces are found
    by NNLS on the cone generators, torques scaled by 1 / torque_length_m.
    """
    num_frames = required_wrench.shape[0]
    points = sole_points.reshape(num_frames, -1, 3)  # (T, F, P, 3) -> (T, F*P, 3)
    generators = _cone_directions(config.friction, config.cone_edges)  # (E, 3)
    length = config.torque_length_m
    residual = np.zeros((num_frames, 6))
    active_count = np.zeros(num_frames, dtype=np.int64)
    for frame in range(num_frames):
        target = required_wrench[frame].copy()
        target[3:] /= length
        heights = points[frame, :, 2] - ground_height_m
        active = points[frame, heights <= config.contact_height_m]
        active_count[frame] = active.shape[0]
        if active.shape[0] == 0:
            residual[frame] = required_wrench[frame]
            continue
        lever = active - root_pos[frame]  # (A, 3)
        # Column (a, e): wrench of a unit force along generator e at point a.
        forces = np.broadcast_to(generators[None], (active.shape[0],) + generators.shape)  # (A, E, 3)
        torques = np.cross(lever[:, None, :], forces) / length  # (A, E, 3)
        basis = np.concatenate([forces, torques], axis=2).reshape(-1, 6).T  # (A*E, 6) -> (6, A*E)
        coefficients, _ = nnls(basis, target)
        fitted = basis @ coefficients
        frame_residual = target - fitted
        frame_residual[3:] *= length
        residual[frame] = frame_residual
    return residual, active_count


def feasibility(
    qpos: np.ndarray,
    fps: float,
    robot: G1 | None = None,
    config: FeasibilityConfig | None = None,
    *,
    scene: SimScene | None = None,
) -> FeasibilityReport:
    """Tracker-free feasibility of a reference (T, 36) at ``fps``; see the module docstring."""
    config = config or FeasibilityConfig()
    qpos = np.asarray(qpos, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != 36:
        raise MotionFormatError(f"feasibility: expected qpos of shape (T, 36), got {tuple(qpos.shape)}")
    if qpos.shape[0] < 3:
        raise MotionFormatError(f"feasibility: need at least 3 frames to differentiate, got {qpos.shape[0]}")
    if not np.isfinite(qpos).all():
        frame, column = np.argwhere(~np.isfinite(qpos))[0]
        raise MotionFormatError(f"feasibility: non-finite value at frame {frame}, column {column}")
    if fps <= 0:
        raise ConfigError(f"feasibility: fps must be > 0, got {fps}")
    if scene is None:
        if robot is None:
            from omg_core.motion.g1 import G1

            robot = G1.load()
        scene = build_scene(robot, timestep=0.002)
    qpos = qpos.copy()
    qpos[:, 3:7] /= np.linalg.norm(qpos[:, 3:7], axis=1, keepdims=True)

    qvel, qacc = smoothed_derivatives(qpos, fps, config)
    required, joint_torque = inverse_dynamics(scene, qpos, qvel, qacc)
    sole_points = sole_points_for_qpos(scene.robot, qpos)
    ground = calibrate_ground(sole_points, config.max_ground_offset_m) if config.calibrate_ground else 0.0
    residual, active = contact_wrench_residual(required, qpos[:, :3], sole_points, ground, config)
    return FeasibilityReport(
        required_wrench=required,
        residual_wrench=residual,
        joint_torque=joint_torque,
        contact_points=active,
        ground_height_m=ground,
        weight_n=scene.mass * GRAVITY,
        effort_limits=scene.effort_limits.copy(),
        fps=float(fps),
        config=config,
    )
