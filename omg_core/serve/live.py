"""A tracker in MuJoCo that drives itself with plans from a server: what ``omg serve --viewer`` shows.

:class:`LiveTracker` is the robot side of the protocol, in simulation: it
executes a reference buffer at the tracker rate (50 Hz) with a tracker from
the registry (``pd`` by default; any ``omg_register_trackers`` plugin by
name), keeps the executed history, and asks the server for the next plan when
its buffer runs low, without stopping while it waits. A plan is spliced in
at the current frame, skipping the frames executed since it was requested
(as the official bridge does), so the robot never jumps back in time.

The physics state persists across plans. ``root_assist`` (off by default)
is the executor's bounded virtual wrench toward the reference root; with the
plain PD tracker a G1 cannot keep its balance for long, so a demo may use it
(the status reports it). After ``reset_after_fall_s`` of a fall the robot is
put back on its reference.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any

import mujoco
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from omg_core.errors import OMGError
from omg_core.motion.io import resample_qpos
from omg_core.serve.client import PlanClient
from omg_core.serve.protocol import MotionPlanChunk, PlanServerError
from omg_core.sim.executor import RootAssistConfig, _RootAssist
from omg_core.sim.reference import Reference
from omg_core.sim.scene import build_scene
from omg_core.sim.trackers import create_tracker

__all__ = ["LiveTracker", "LiveTrackerConfig"]

_KEEP_FRAMES = 100  # buffer frames kept behind the cursor (the tracker may look back one)


class LiveTrackerConfig(BaseModel):
    """How the simulated robot runs and when it asks for plans."""

    model_config = ConfigDict(extra="forbid")

    tracker: str = Field("pd", description="tracker name in the registry (pd, or a plugin's)")
    tracker_options: dict[str, Any] = Field(default_factory=dict)
    control_hz: float = Field(50.0, gt=0, description="tracker rate = the protocol's tracker_fps")
    control_substeps: int = Field(10, ge=1)
    history_fps: float = Field(30.0, gt=0, description="rate of the history sent to the planner")
    history_frames: int = Field(10, ge=1)
    replan_threshold_frames: int = Field(40, ge=0, description="ask for a plan at this many buffered frames")
    request_interval_s: float = Field(0.1, ge=0, description="least time between two requests")
    request_timeout_s: float = Field(30.0, gt=0)
    error_backoff_s: float = Field(1.0, ge=0, description="wait this long after an error reply")
    root_assist: float | None = Field(None, gt=0, le=1, description="root assist cap (fraction of weight)")
    reset_after_fall_s: float | None = Field(1.0, gt=0, description="put a fallen robot back after this long")


class LiveTracker:
    """Steps a simulated G1 one control step at a time (:meth:`step`), requesting plans from ``client``."""

    def __init__(self, client: PlanClient, robot: Any = None, config: LiveTrackerConfig | None = None) -> None:
        from omg_core.motion.g1 import G1

        self.client = client
        self.robot = robot if robot is not None else G1.load()
        self.config = config or LiveTrackerConfig()
        cfg = self.config
        self.scene = build_scene(self.robot, timestep=1.0 / (cfg.control_hz * cfg.control_substeps))
        self.model = self.scene.model
        self.data = mujoco.MjData(self.model)
        self.tracker = create_tracker(cfg.tracker, **cfg.tracker_options)
        self.assist = None if cfg.root_assist is None else _RootAssist(RootAssistConfig(fraction=cfg.root_assist), self.scene)
        self.lower, self.upper = np.asarray(self.robot.joint_limits, dtype=np.float64).reshape(29, 2).T
        self._lock = threading.Lock()
        self.prompt: str | None = None
        self.metadata: dict[str, Any] = {}
        self.frame = 0  # tracker frames executed from the buffer (the protocol's tracker_frame)
        self.steps = 0  # control steps simulated (the frame counter plus the steps spent holding)
        self._buffer = np.zeros((0, 36))  # reference at control_hz; row i is tracker frame _offset + i
        self._offset = 0
        self._reference: Reference | None = None
        self._reference_start = 0
        self._history: list[np.ndarray] = []
        self._last_request = -math.inf
        self._prompt_sent: str | None = None
        self._fallen_steps = 0
        self.resets = 0
        self.latest_plan: MotionPlanChunk | None = None
        self.latency_s: float | None = None
        self.round_trip_s: float | None = None
        self.errors: list[str] = []
        self.plans = 0
        self.reset(np.asarray(self.robot.stand_qpos, dtype=np.float64))

    # ------------------------------------------------------------------ state

    def reset(self, qpos: np.ndarray) -> None:
        """Put the robot at ``qpos`` (36,), at rest, and hold it there until a plan arrives."""
        mujoco.mj_resetData(self.model, self.data)
        self.scene.write_state(self.data, np.asarray(qpos, dtype=np.float64))
        mujoco.mj_forward(self.model, self.data)
        state = self.scene.read_qpos(self.data).copy()
        self._hold = state
        self._history = [state] * max(2, math.ceil(self.config.history_frames * self.config.control_hz / self.config.history_fps) + 2)
        self._fallen_steps = 0

    @property
    def qpos(self) -> np.ndarray:
        with self._lock:
            return self.scene.read_qpos(self.data).copy()

    @property
    def buffer_remaining(self) -> int:
        return max(0, self._offset + self._buffer.shape[0] - self.frame)

    def history(self) -> np.ndarray:
        """(history_frames, 36) float32 executed motion at ``history_fps``."""
        cfg = self.config
        recent = np.stack(self._history[-(math.ceil(cfg.history_frames * cfg.control_hz / cfg.history_fps) + 2) :])
        return resample_qpos(recent, cfg.control_hz, cfg.history_fps)[-cfg.history_frames :].astype(np.float32)

    def set_prompt(self, prompt: str | None) -> None:
        with self._lock:
            self.prompt = prompt

    def set_metadata(self, metadata: dict[str, Any]) -> None:
        with self._lock:
            self.metadata = dict(metadata)

    # ------------------------------------------------------------------ plans

    def _maybe_request(self, now: float) -> None:
        if self.client.pending is not None:
            return
        prompt_changed = self.prompt != self._prompt_sent
        # ask early enough for the plan to arrive before the buffer runs out (sync: the round trip is the
        # planning; async: the server plans after this request arrives)
        expected = max(self.round_trip_s or 0.0, self.latency_s or 0.0)
        lead = math.ceil(1.5 * expected * self.config.control_hz)
        if self.buffer_remaining > max(self.config.replan_threshold_frames, lead) and not prompt_changed:
            return
        if now - self._last_request < self.config.request_interval_s:
            return
        with self._lock:
            prompt, metadata = self.prompt, dict(self.metadata)
        metadata.setdefault("tracker_fps", self.config.control_hz)
        request = self.client.build(
            self.history(),
            history_fps=self.config.history_fps,
            tracker_frame=self.frame,
            buffer_remaining_frames=self.buffer_remaining,
            prompt=prompt if prompt is not None else None,
            metadata=metadata,
        )
        self.client.begin(request)
        self._prompt_sent = prompt
        self._last_request = now

    def _collect(self) -> None:
        if self.client.pending is None:
            return
        previous = self.client.last_plan_id
        try:
            plan = self.client.poll(timeout_s=0.0)
        except PlanServerError as exc:
            self.errors.append(str(exc))
            del self.errors[:-20]
            self._last_request = time.perf_counter() + self.config.error_backoff_s  # do not hammer the server
            return
        if plan is None:
            return
        if not self.client.is_new(plan, previous):
            return
        self.round_trip_s = plan.metadata.get("realtime_transport", {}).get("client_request_total_ms", 0.0) / 1000.0
        self.splice(plan)

    def splice(self, plan: MotionPlanChunk) -> None:
        """Put ``plan`` in the buffer from the current frame on (frames executed since its request skipped)."""
        hz = self.config.control_hz
        reference = resample_qpos(plan.qpos_36.astype(np.float64), plan.fps, hz)
        skip = max(0, self.frame - plan.request_tracker_frame)
        if skip >= reference.shape[0]:
            self.errors.append(f"plan {plan.plan_id} arrived after its last frame (skip {skip})")
            return
        keep_from = max(self._offset, self.frame - _KEEP_FRAMES)
        kept = self._buffer[keep_from - self._offset : self.frame - self._offset]
        if kept.shape[0] == 0:
            kept = self.qpos[None]
            keep_from = self.frame - 1
        self._buffer = np.concatenate([kept, reference[skip:]], axis=0)
        self._offset = keep_from
        self._reference_start = max(self._offset, self.frame - 1)
        local = self._buffer[self._reference_start - self._offset :]
        if local.shape[0] < 2:
            local = np.concatenate([local, local], axis=0)
        self._reference = Reference(local, hz)
        self._reference.precompute(1.0 / hz, self._reference.duration)
        with self._lock:
            self.tracker.reset(self.model, self.data, self._reference)
            self.latest_plan = plan
            self.latency_s = plan.planning_latency_seconds
            self.plans += 1

    # ------------------------------------------------------------------ stepping

    def step(self) -> None:
        """One control step: poll / request plans, then physics for ``1 / control_hz`` s."""
        now = time.perf_counter()
        self._collect()
        self._maybe_request(now)
        cfg = self.config
        with self._lock:
            executing = self._reference is not None and self.buffer_remaining > 0
            if not executing:
                # Nothing to track: hold the last reference pose. The tracker frame does not advance
                # (it counts executed buffer frames, as the official bridge's cursor does).
                self.scene.set_actuator_mode("targets")
                self.data.ctrl[:] = np.clip(self._hold[7:], self.lower, self.upper)
                reference_qpos, reference_qvel = self._hold, np.zeros(35)
            else:
                time_s = (self.frame - self._reference_start) / cfg.control_hz
                action = self.tracker.act(self.model, self.data, self._reference, time_s)
                self.scene.set_actuator_mode(action.kind)
                if action.kind == "targets":
                    self.data.ctrl[:] = np.clip(action.values, self.lower, self.upper)
                else:
                    self.data.ctrl[:] = np.clip(action.values, -self.scene.effort_limits, self.scene.effort_limits)
                reference_qpos = self._reference.qpos_at(time_s)
                reference_qvel = self._reference.qvel_at(time_s)
                self._hold = reference_qpos
            if self.assist is not None:
                self.data.xfrc_applied[self.scene.root_body_id] = self.assist.wrench(self.data, reference_qpos, reference_qvel)
            mujoco.mj_step(self.model, self.data, nstep=cfg.control_substeps)
            state = self.scene.read_qpos(self.data).copy()
        if not np.isfinite(state).all():
            raise OMGError("the simulation diverged")
        self._history.append(state)
        del self._history[: -int(4 * cfg.control_hz)]
        self.steps += 1
        if executing:
            self.frame += 1
        self._watch_fall(state, reference_qpos)

    def _watch_fall(self, state: np.ndarray, reference_qpos: np.ndarray) -> None:
        if self.config.reset_after_fall_s is None:
            return
        up_z = float(self.data.xmat[self.scene.root_body_id, 8])
        fallen = state[2] < 0.35 or up_z < 0.5
        self._fallen_steps = self._fallen_steps + 1 if fallen else 0
        if self._fallen_steps >= self.config.reset_after_fall_s * self.config.control_hz:
            target = reference_qpos
            with self._lock:
                self.reset(target)
            self.resets += 1

    def run(self, seconds: float, *, realtime: bool = False, stop: threading.Event | None = None) -> None:
        """Step for ``seconds`` of simulated time (at wall-clock pace with ``realtime``)."""
        steps = int(round(seconds * self.config.control_hz))
        period = 1.0 / self.config.control_hz
        start = time.perf_counter()
        for index in range(steps):
            if stop is not None and stop.is_set():
                return
            self.step()
            if realtime:
                delay = start + (index + 1) * period - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)

    def status(self) -> dict[str, Any]:
        plan = self.latest_plan
        return {
            "tracker_frame": self.frame,
            "time_s": self.steps / self.config.control_hz,
            "buffer_remaining_frames": self.buffer_remaining,
            "plan_id": None if plan is None else plan.plan_id,
            "plans": self.plans,
            "plan_prompt": None if plan is None else plan.prompt,
            "prompt": self.prompt,
            "planning_latency_ms": None if self.latency_s is None else 1000.0 * self.latency_s,
            "round_trip_ms": None if self.round_trip_s is None else 1000.0 * self.round_trip_s,
            "lost_plan_ids": list(self.client.lost_plan_ids),
            "resets": self.resets,
            "tracker": self.config.tracker,
            "root_assist": self.config.root_assist,
            "errors": self.errors[-3:],
        }
