"""Execute a kinematic G1 reference in MuJoCo with a tracker, as the paper's filter does.

Control runs at ``control_hz`` (50 Hz); each control step the tracker returns
PD targets (or torques), then the physics advances ``control_substeps`` (10)
steps of ``1 / (control_hz · control_substeps)`` s = 2 ms, with the PD law
``τ = Kp (q_des − q) − Kd q̇`` re-evaluated every substep inside MuJoCo and
clipped to the effort limits (see :mod:`omg_core.sim.scene`).

The simulator starts from the reference's first frame (pose and
finite-difference velocity), optionally shifted vertically so that the robot
touches the floor in that frame. The executed trajectory is sampled back at
the reference's frame times and screened with :func:`omg_core.sim.falls.screen`.

**Root assist** (off by default) is *not* physics: a virtual wrench on the
pelvis that pulls it toward the reference root pose, bounded by a fraction of
the robot's weight. It measures how much external help a clip needs with a
plain PD tracker; every result reports the wrench actually applied.
"""

from __future__ import annotations

import time as _time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import mujoco
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from omg_core.errors import ConfigError, MotionFormatError
from omg_core.sim.falls import FallCriteria, ScreenResult, screen
from omg_core.sim.reference import Reference, sample_qpos_at
from omg_core.sim.scene import GRAVITY, SimScene, build_scene
from omg_core.sim.trackers import Action, Tracker, create_tracker

if TYPE_CHECKING:
    from omg_core.motion.g1 import G1

__all__ = [
    "RootAssistConfig",
    "ExecutorConfig",
    "ExecutionResult",
    "Executor",
    "execute",
    "ground_clearance",
]


# MuJoCo resets the state (to qpos0) when it meets one of these; the rollout is invalid from there.
_BLOWUP_WARNINGS = (
    int(mujoco.mjtWarning.mjWARN_BADQPOS),
    int(mujoco.mjtWarning.mjWARN_BADQVEL),
    int(mujoco.mjtWarning.mjWARN_BADQACC),
)


class RootAssistConfig(BaseModel):
    """A bounded virtual wrench on the pelvis toward the reference root pose (an aid, not physics).

    The force is a PD on the root position, the torque a PD on the root
    orientation, with gains set from the robot's mass so the root behaves like
    a critically damped oscillator of ``frequency_hz``; both are then clipped:
    ``|F| <= fraction · m g`` and ``|τ| <= fraction · m g · torque_arm_m``.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    fraction: float = Field(gt=0.0, le=1.0, description="force cap as a fraction of body weight")
    torque_arm_m: float = Field(0.5, gt=0.0, description="torque cap = force cap × this lever arm (m)")
    frequency_hz: float = Field(2.0, gt=0.0, description="natural frequency of the assist PD")
    damping_ratio: float = Field(1.0, ge=0.0)
    gyration_radius_m: float = Field(0.3, gt=0.0, description="sets the rotational gains: I = m · r²")


class ExecutorConfig(BaseModel):
    """How a reference is executed. Defaults are the paper's (app/data_details)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    control_hz: float = Field(50.0, gt=0.0, description="tracker / PD-target update rate")
    control_substeps: int = Field(10, ge=1, description="physics steps per control step (PD evaluated at each)")
    clamp_targets_to_limits: bool = Field(
        True, description="clip PD targets to the joint range (the robot's own controller does)"
    )
    ground_offset: Literal["first_frame", "none"] | float = Field(
        "first_frame",
        description=(
            "vertical shift of the reference: 'first_frame' lifts/lowers it so the robot just touches the floor "
            "in frame 0, 'none' keeps it, a number adds that many metres"
        ),
    )
    criteria: FallCriteria = Field(default_factory=FallCriteria)
    stop_on_reject: bool = Field(
        False, description="stop simulating once a fall has lasted persist_frames (the rest is held)"
    )
    root_assist: RootAssistConfig | None = None

    @property
    def timestep(self) -> float:
        return 1.0 / (self.control_hz * self.control_substeps)


@dataclass
class ExecutionResult:
    """Everything one execution produced, at the reference's frame rate (T frames).

    qpos: (T, 36) float32 executed trajectory (NaN after a divergence).
    reference_qpos: (T, 36) float32 the reference actually tracked (after the ground shift).
    screen: fall / non-finite / joint-limit screening of ``qpos``.
    assist_wrench: (T, 6) float32 world-frame force (N) and torque (N·m) the root
        assist applied over each frame (zeros without assist).
    ground_offset_m: vertical shift applied to the reference.
    diverged_frame: first frame after which MuJoCo's state was invalid, else None.
    stopped_frame: frame at which simulation stopped early (stop_on_reject), else None.
    """

    qpos: np.ndarray
    reference_qpos: np.ndarray
    fps: float
    screen: ScreenResult
    assist_wrench: np.ndarray
    weight_n: float
    ground_offset_m: float
    diverged_frame: int | None
    stopped_frame: int | None
    tracker: str
    config: ExecutorConfig
    wall_time_s: float
    sim_time_s: float
    physics_steps: int
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.qpos.shape[0])

    @property
    def kept(self) -> bool:
        return self.screen.kept

    @property
    def fall_flags(self) -> np.ndarray:
        return self.screen.fall

    @property
    def fallen(self) -> bool:
        return self.screen.fall_start is not None

    @property
    def fall_frame(self) -> int | None:
        return self.screen.fall_start

    @property
    def nonfinite(self) -> bool:
        return self.screen.nonfinite_frame is not None

    @property
    def joint_limit_flags(self) -> np.ndarray:
        """(T,) frames where some joint is outside its range by more than eps."""
        excess = self.screen.joint_limit_excess
        if excess is None:
            return np.zeros(self.num_frames, dtype=bool)
        with np.errstate(invalid="ignore"):
            return (excess > self.config.criteria.joint_limit_eps_rad).any(axis=1)

    @property
    def joint_limit_violated(self) -> bool:
        return bool(self.joint_limit_flags.any())

    @property
    def simulated_frames(self) -> int:
        """Frames covered by simulation (before an early stop or a divergence)."""
        ends = [frame for frame in (self.stopped_frame, self.diverged_frame) if frame is not None]
        return min(ends) if ends else self.num_frames

    @property
    def assist_force_fraction(self) -> np.ndarray:
        """(T,) |assist force| / body weight."""
        return np.linalg.norm(self.assist_wrench[:, :3], axis=1) / self.weight_n

    @property
    def torque_saturation_share(self) -> float | None:
        """Share of simulated control steps that ended with some actuator at its torque limit."""
        steps = round(self.sim_time_s * self.config.control_hz)
        saturated = self.extra.get("torque_saturated_steps")
        return None if saturated is None or steps == 0 else float(saturated) / steps

    @property
    def joint_limit_share(self) -> float:
        """Share of simulated frames with some joint outside its range by more than eps."""
        simulated = max(self.simulated_frames, 1)
        return float(self.joint_limit_flags[:simulated].mean())

    @property
    def realtime_factor(self) -> float:
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else float("inf")

    def summary(self) -> dict[str, Any]:
        """JSON-ready per-clip summary."""
        simulated = max(self.simulated_frames, 1)
        force_fraction = self.assist_force_fraction[:simulated]
        torque = np.linalg.norm(self.assist_wrench[:simulated, 3:], axis=1)
        screen_result = self.screen
        return {
            "kept": self.kept,
            "reject_reason": screen_result.reason,
            "frames": self.num_frames,
            "fps": self.fps,
            "duration_s": (self.num_frames - 1) / self.fps,
            "fallen": self.fallen,
            "fall_frame": screen_result.fall_start,
            "fall_time_s": None if screen_result.fall_start is None else screen_result.fall_start / self.fps,
            "reject_frame": screen_result.reject_frame,
            "fall_frames": screen_result.num_fall_frames,
            "nonfinite": self.nonfinite,
            "nonfinite_frame": screen_result.nonfinite_frame,
            "diverged_frame": self.diverged_frame,
            "joint_limit_violated": self.joint_limit_violated,
            "joint_limit_frame": screen_result.joint_limit_frame,
            "joint_limit_max_excess_rad": screen_result.max_joint_limit_excess,
            "min_root_height_m": float(np.nanmin(screen_result.height_m)) if self.num_frames else None,
            "max_root_tilt_deg": float(np.nanmax(screen_result.tilt_deg)) if self.num_frames else None,
            "ground_offset_m": self.ground_offset_m,
            "root_assist": None if self.config.root_assist is None else self.config.root_assist.model_dump(),
            "assist_force_mean_bw": float(np.mean(force_fraction)),
            "assist_force_max_bw": float(np.max(force_fraction)),
            "assist_torque_mean_nm": float(np.mean(torque)),
            "assist_torque_max_nm": float(np.max(torque)),
            "tracker": self.tracker,
            "stopped_frame": self.stopped_frame,
            "simulated_frames": self.simulated_frames,
            "wall_time_s": self.wall_time_s,
            "sim_time_s": self.sim_time_s,
            "realtime_factor": self.realtime_factor,
            "physics_steps": self.physics_steps,
            "torque_saturation_share": self.torque_saturation_share,
            "joint_limit_share": self.joint_limit_share,
            "tracker_stats": self.extra.get("tracker"),
        }


def ground_clearance(scene: SimScene, data: mujoco.MjData, max_distance: float = 1.0) -> float:
    """Signed distance (m) from the robot's lowest collision geom to the floor in ``data``'s pose.

    Uses MuJoCo's exact geom–geom distance (convex hulls for meshes), so it
    works for any collision geometry; negative = penetration. Call after
    ``mj_kinematics``/``mj_forward``.
    """
    model = scene.model
    floor_ids = np.flatnonzero((model.geom_type == int(mujoco.mjtGeom.mjGEOM_PLANE)) & (model.geom_bodyid == 0))
    if floor_ids.size == 0:
        raise ConfigError("the scene has no floor plane")
    floor = int(floor_ids[0])
    robot_geoms = np.flatnonzero(model.geom_bodyid != 0)
    collides = (model.geom_contype[robot_geoms] & model.geom_conaffinity[floor]) | (
        model.geom_conaffinity[robot_geoms] & model.geom_contype[floor]
    )
    candidates = robot_geoms[collides != 0]
    if candidates.size == 0:
        raise ConfigError("no robot geom can collide with the floor (check contype/conaffinity)")
    fromto = np.zeros(6)
    clearance = max_distance
    for geom in candidates:
        distance = mujoco.mj_geomDistance(model, data, floor, int(geom), max_distance, fromto)
        clearance = min(clearance, distance)
    return float(clearance)


class _RootAssist:
    """Per-control-step PD wrench on the root body, clipped to the configured caps."""

    def __init__(self, config: RootAssistConfig, scene: SimScene) -> None:
        omega = 2.0 * np.pi * config.frequency_hz
        mass = scene.mass
        inertia = mass * config.gyration_radius_m**2
        self.kp_pos = mass * omega**2
        self.kd_pos = 2.0 * config.damping_ratio * mass * omega
        self.kp_rot = inertia * omega**2
        self.kd_rot = 2.0 * config.damping_ratio * inertia * omega
        self.force_cap = config.fraction * scene.weight
        self.torque_cap = self.force_cap * config.torque_arm_m
        self.scene = scene
        self._error = np.zeros(3)
        self._quat_current = np.zeros(4)

    def wrench(self, data: mujoco.MjData, ref_qpos: np.ndarray, ref_qvel: np.ndarray) -> np.ndarray:
        scene = self.scene
        adr, dof = scene.root_qpos_adr, scene.root_dof_adr
        position = data.qpos[adr : adr + 3]
        self._quat_current[:] = data.qpos[adr + 3 : adr + 7]
        linear_velocity = data.qvel[dof : dof + 3]  # world frame
        rotation = data.xmat[scene.root_body_id].reshape(3, 3)  # (9,) -> (3, 3) body-to-world
        force = self.kp_pos * (ref_qpos[:3] - position) + self.kd_pos * (ref_qvel[:3] - linear_velocity)
        # Orientation error as a pelvis-frame rotation vector: q_cur ⊗ exp(e) = q_ref.
        mujoco.mju_subQuat(self._error, ref_qpos[3:7], self._quat_current)
        angular_velocity = data.qvel[dof + 3 : dof + 6]  # pelvis frame
        torque_local = self.kp_rot * self._error + self.kd_rot * (ref_qvel[3:6] - angular_velocity)
        torque = rotation @ torque_local
        force_norm = float(np.linalg.norm(force))
        if force_norm > self.force_cap:
            force *= self.force_cap / force_norm
        torque_norm = float(np.linalg.norm(torque))
        if torque_norm > self.torque_cap:
            torque *= self.torque_cap / torque_norm
        return np.concatenate([force, torque])


class Executor:
    """Executes references on one robot; reuse it across clips (the scene is compiled once).

    Not thread-safe: use one Executor per thread or process.
    """

    def __init__(self, robot: G1 | None = None, config: ExecutorConfig | None = None) -> None:
        if robot is None:
            from omg_core.motion.g1 import G1

            robot = G1.load()
        self.robot = robot
        self.config = config or ExecutorConfig()
        self.scene = build_scene(robot, timestep=self.config.timestep)
        self.data = mujoco.MjData(self.scene.model)
        self.joint_limits = np.asarray(robot.joint_limits, dtype=np.float64).reshape(29, 2)

    def run(
        self,
        reference_qpos: np.ndarray,
        fps: float,
        tracker: str | Tracker = "pd",
        *,
        root_assist: RootAssistConfig | float | None = None,
        tracker_options: dict[str, Any] | None = None,
        initial_state: np.ndarray | None = None,
    ) -> ExecutionResult:
        """Execute one reference (T, 36) recorded at ``fps``.

        root_assist: overrides ``config.root_assist``; a float is the force cap
            as a fraction of body weight with default gains.
        initial_state: continue from a previous run's physics state
            (``result.extra["final_state"]``, MuJoCo's integration state) instead of
            starting from the reference's first frame; the reference is then not shifted
            vertically. Closed-loop streaming uses this to keep one continuous simulation.
        """
        config = self.config
        if root_assist is not None:
            if not isinstance(root_assist, RootAssistConfig):
                try:
                    root_assist = RootAssistConfig(fraction=float(root_assist))
                except ValueError as exc:
                    raise ConfigError(f"root assist fraction must be in (0, 1], got {root_assist!r}") from exc
            config = config.model_copy(update={"root_assist": root_assist})
        if isinstance(tracker, str):
            tracker_impl = create_tracker(tracker, **(tracker_options or {}))
        else:
            if tracker_options:
                raise ConfigError("tracker_options only apply when the tracker is given by name")
            tracker_impl = tracker
        tracker_name = str(getattr(tracker_impl, "name", type(tracker_impl).__name__))

        qpos_in = np.asarray(reference_qpos, dtype=np.float64)
        if qpos_in.ndim != 2 or qpos_in.shape[1] != 36:
            raise MotionFormatError(f"reference qpos: expected shape (T, 36), got {tuple(qpos_in.shape)}")
        scene, data, model = self.scene, self.data, self.scene.model
        reference = Reference(qpos_in, fps)  # validates: finite, unit-normalizable quaternions, >= 2 frames
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        if initial_state is not None:
            initial_state = np.asarray(initial_state, dtype=np.float64)
            expected = mujoco.mj_stateSize(model, spec)
            if initial_state.shape != (expected,) or not np.isfinite(initial_state).all():
                raise ConfigError(f"initial_state: expected {expected} finite values (mjSTATE_INTEGRATION)")
        ground_offset = 0.0 if initial_state is not None else self._ground_offset(reference.qpos[0], config)
        reference.qpos[:, 2] += ground_offset  # a constant shift leaves the finite-difference velocities unchanged

        control_dt = 1.0 / config.control_hz
        num_control = int(np.ceil(reference.duration * config.control_hz - 1e-9))
        reference.precompute(control_dt, reference.duration)

        mujoco.mj_resetData(model, data)
        if initial_state is None:
            scene.write_state(data, reference.qpos[0], reference.qvel[0])
        else:
            mujoco.mj_setState(model, data, initial_state, spec)
        mujoco.mj_forward(model, data)
        tracker_impl.reset(model, data, reference)

        assist = None if config.root_assist is None else _RootAssist(config.root_assist, scene)
        lower, upper = self.joint_limits[:, 0], self.joint_limits[:, 1]
        states = np.full((num_control + 1, 36), np.nan)  # control-rate samples, row k at k·control_dt
        scene.read_qpos(data, states[0])
        wrenches = np.zeros((max(num_control, 1), 6))
        last_valid_row = num_control  # index of the last valid row of ``states``
        diverged = False
        stopped = False
        control_steps_run = 0
        criteria = config.criteria
        fall_steps_needed = int(np.ceil(criteria.persist_frames / fps * config.control_hz)) + 1
        consecutive_fall_steps = 0
        saturated_steps = 0
        root_body = scene.root_body_id

        start = _time.perf_counter()
        for step in range(num_control):
            now = step * control_dt
            action = tracker_impl.act(model, data, reference, now)
            if not isinstance(action, Action):
                raise ConfigError(f"tracker {tracker_name!r} returned {type(action).__name__}, expected Action")
            if not action.finite:
                # A tracker that emits NaN/inf has failed: treat it like a blown-up state.
                diverged, last_valid_row = True, step
                break
            if action.kind == "impedance":
                scene.set_impedance(action.kp, action.kd, action.velocities, action.feedforward, action.effort_limits)
                data.ctrl[:] = action.values
            else:
                scene.set_actuator_mode(action.kind)
                if action.kind == "targets":
                    targets = np.clip(action.values, lower, upper) if config.clamp_targets_to_limits else action.values
                    data.ctrl[:] = targets
                else:
                    data.ctrl[:] = np.clip(action.values, -scene.effort_limits, scene.effort_limits)
            if assist is not None:
                wrench = assist.wrench(data, reference.qpos_at(now), reference.qvel_at(now))
                data.xfrc_applied[root_body] = wrench
                wrenches[step] = wrench
            mujoco.mj_step(model, data, nstep=config.control_substeps)
            control_steps_run += 1
            # Torque saturation, sampled at the end of each control step (the last substep's actuator forces).
            limits = model.actuator_forcerange[:, 1]
            saturated_steps += bool((np.abs(data.actuator_force) >= 0.999 * limits).any())
            if any(data.warning[w].number for w in _BLOWUP_WARNINGS) or not np.isfinite(data.qpos).all():
                # MuJoCo has reset the state after a blow-up: nothing after ``step`` is valid.
                diverged, last_valid_row = True, step
                break
            scene.read_qpos(data, states[step + 1])
            if config.stop_on_reject:
                height = states[step + 1, 2] - criteria.ground_height_m
                up_z = float(data.xmat[root_body, 8])  # R[2, 2]: cosine of the root tilt
                tilt = float(np.degrees(np.arccos(np.clip(up_z, -1.0, 1.0))))
                falling = (
                    height < criteria.height_min_m
                    or tilt > criteria.tilt_max_deg
                    or (height < criteria.low_height_m and tilt > criteria.low_tilt_deg)
                )
                consecutive_fall_steps = consecutive_fall_steps + 1 if falling else 0
                if consecutive_fall_steps >= fall_steps_needed:
                    stopped, last_valid_row = True, step + 1
                    break
        wall = _time.perf_counter() - start
        data.xfrc_applied[root_body] = 0.0

        # Hold the last valid state so interpolation never mixes in unset rows.
        states[last_valid_row + 1 :] = states[last_valid_row]
        frame_times = reference.frame_times()
        executed = sample_qpos_at(states, config.control_hz, frame_times)
        # First frame after the last valid sample (the one that needs later states).
        after_last = int(np.floor(last_valid_row * control_dt * fps + 1e-9)) + 1
        diverged_frame = after_last if diverged and after_last < len(frame_times) else None
        if diverged:
            executed[after_last:] = np.nan
        stopped_frame = after_last if stopped and after_last < len(frame_times) else None
        control_index = np.minimum((frame_times * config.control_hz).astype(np.int64), wrenches.shape[0] - 1)
        frame_wrench = wrenches[control_index]

        screen_result = screen(executed, self.joint_limits, criteria)
        final_state = np.zeros(mujoco.mj_stateSize(model, spec))
        mujoco.mj_getState(model, data, final_state, spec)
        extra: dict[str, Any] = {"torque_saturated_steps": saturated_steps, "final_state": final_state}
        tracker_summary = getattr(tracker_impl, "summary", None)
        if callable(tracker_summary):
            extra["tracker"] = tracker_summary()
        return ExecutionResult(
            qpos=executed.astype(np.float32),
            reference_qpos=reference.qpos.astype(np.float32),
            fps=float(fps),
            screen=screen_result,
            assist_wrench=frame_wrench.astype(np.float32),
            weight_n=scene.mass * GRAVITY,
            ground_offset_m=float(ground_offset),
            diverged_frame=diverged_frame,
            stopped_frame=stopped_frame,
            tracker=tracker_name,
            config=config,
            wall_time_s=wall,
            sim_time_s=control_steps_run * control_dt,
            physics_steps=control_steps_run * config.control_substeps,
            extra=extra,
        )

    def _ground_offset(self, first_frame: np.ndarray, config: ExecutorConfig) -> float:
        """Vertical shift of the reference: configured, or so that frame 0 just touches the floor."""
        if isinstance(config.ground_offset, float | int) and not isinstance(config.ground_offset, bool):
            return float(config.ground_offset)
        if config.ground_offset == "none":
            return 0.0
        mujoco.mj_resetData(self.scene.model, self.data)
        self.scene.write_state(self.data, first_frame)
        mujoco.mj_kinematics(self.scene.model, self.data)
        return -ground_clearance(self.scene, self.data)


def execute(
    reference_qpos: np.ndarray,
    fps: float,
    robot: G1 | None = None,
    tracker: str | Tracker = "pd",
    root_assist: RootAssistConfig | float | None = None,
    config: ExecutorConfig | None = None,
    tracker_options: dict[str, Any] | None = None,
) -> ExecutionResult:
    """Execute a reference ``(T, 36)`` at ``fps`` on ``robot`` (default: the shipped G1).

    One-shot convenience over :class:`Executor`; build an Executor to run many clips.
    """
    executor = Executor(robot, config)
    return executor.run(reference_qpos, fps, tracker, root_assist=root_assist, tracker_options=tracker_options)
