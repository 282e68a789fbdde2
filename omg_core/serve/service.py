"""The planner service: per-session state, sync and async planning, plan ids, conditions of a request.

Everything here runs on the server's I/O thread except :meth:`Job.run`, which
the planner thread calls; results come back through :meth:`PlanService.complete`.

**Sessions.** A session is ``metadata.condition_session_id`` (the official
bridge sends one; :class:`~omg_core.serve.PlanClient` too), else the client's
connection. Each session's new plans get consecutive ids, starting after the
``last_plan_id`` its first request reports, so ids keep increasing across a
server restart and a gap tells the client a plan was lost. A request whose
``last_plan_id`` is behind the newest plan sent to its session gets that plan
again (``metadata.omg.resent``) and the lost ids (``metadata.omg.lost_plan_ids``).

**sync**: every request is planned from its own history; the plan starts at
the request's ``tracker_frame`` (the client bridges the frames it executes
while waiting, as the official bridge does).

**async**: a request reporting ``buffer_remaining_frames <= replan_threshold_frames``
(or, when planning is slower than that, 1.5 x the recent planning latency in frames) launches a plan from its history on the planner thread and is answered at
once with the session's current plan (same ``plan_id``: nothing new). The
first request after the plan is ready receives it with the tracker frames
executed since the launch skipped (the plan is resampled to start at that
request's ``tracker_frame``; ``metadata.omg.skipped_tracker_frames``). A
request with nothing to execute (no plan yet, or an empty buffer) waits for
the plan instead.

**Conditions** of a plan, first match: ``metadata.condition_sequence`` (the
official keys: ``condition_index``, ``condition_session_id``, ``audio_fps``,
``tracker_fps``, ``audio_type``, ``condition_audio_step_frames``); the
session's prompt (the latest non-null ``prompt``, "" clears it); the server's
default sequence (plan k of a session: chunk k) or text; none.
"""

from __future__ import annotations

import collections
import logging
import math
import queue
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from omg_core.errors import ConfigError, OMGError
from omg_core.motion.io import resample_qpos
from omg_core.runtime.condition_sequence import (
    OFFICIAL_MODALITIES,
    ConditionSequence,
    load_condition_sequence,
)
from omg_core.serve.planner import Planner, PlanOutput, ServeConfig
from omg_core.serve.protocol import MotionPlanChunk, ProtocolError, RobotStateRequest, encode_error

__all__ = ["Job", "Outgoing", "PlanService", "Session"]

logger = logging.getLogger(__name__)


@dataclass
class Outgoing:
    """A reply to send: the client's envelope (routing frames) and the two protocol frames."""

    envelope: list[bytes]
    frames: tuple[bytes, bytes]
    plan: MotionPlanChunk | None = None


@dataclass
class Waiter:
    envelope: list[bytes]
    request: RobotStateRequest
    received_wall: float
    received_perf: float


@dataclass
class Job:
    """One plan to compute on the planner thread, and who waits for it."""

    session: Session
    history: np.ndarray  # (L,36) at the planner's fps
    inputs: dict[str, Any]
    condition: dict[str, Any]
    prompt: str | None
    seed: int
    launch_frame: int
    tracker_fps: float
    launch_request: RobotStateRequest
    waiters: list[Waiter] = field(default_factory=list)
    queued_perf: float = field(default_factory=time.perf_counter)
    started_wall: float = 0.0
    started_perf: float = 0.0
    ended_wall: float = 0.0
    ended_perf: float = 0.0
    result: PlanOutput | None = None
    error: BaseException | None = None
    superseded: bool = False  # a newer request of the session came first: not planned
    discarded: bool = False  # async: the session's prompt changed while this was planned

    @property
    def done(self) -> bool:
        return self.result is not None or self.error is not None

    def run(self, planner: Planner) -> None:
        self.started_wall, self.started_perf = time.time(), time.perf_counter()
        if self.superseded or (self.discarded and not self.waiters):
            self.error = Superseded("a newer request of this session arrived before this one was planned")
            self.ended_wall, self.ended_perf = self.started_wall, self.started_perf
            return
        try:
            self.result = planner.plan(self.history, self.inputs, seed=self.seed)
        except Exception as exc:  # reported to the waiting clients as an error reply
            self.error = exc
        self.ended_wall, self.ended_perf = time.time(), time.perf_counter()

    @property
    def latency(self) -> float:
        return max(0.0, self.ended_perf - self.started_perf)


@dataclass
class Session:
    key: str
    next_plan_id: int = 0
    last_sent_id: int | None = None
    first_sent_id: int | None = None
    latest: MotionPlanChunk | None = None
    job: Job | None = None
    prompt: str | None = None
    plans: int = 0
    timeline_starts: dict[str, int] = field(default_factory=dict)
    tracker_frame: int = 0
    queued: Job | None = None  # sync: the session's request waiting for the planner


class Superseded(OMGError):
    """A request was dropped unplanned: the same session sent a newer one (a REQ client retried)."""


def _error(envelope: list[bytes], request_id: str | None, exc: BaseException) -> Outgoing:
    kind = type(exc).__name__ if isinstance(exc, (OMGError, ValueError, KeyError, OSError)) else "InternalError"
    message = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
    return Outgoing(envelope, encode_error(request_id, kind, str(message)))


def _lost(session: Session, request: RobotStateRequest) -> list[int]:
    """Plan ids sent to ``session`` that ``request`` says it never received."""
    if session.last_sent_id is None:
        return []
    if request.last_plan_id is None:
        return list(range(session.first_sent_id, session.last_sent_id + 1))
    return list(range(max(request.last_plan_id + 1, session.first_sent_id), session.last_sent_id + 1))


def _index(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not float(value).is_integer():
        raise ProtocolError(f"metadata.{name} must be an integer, got {value!r:.40}")
    return int(value)


def _fps(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
        raise ProtocolError(f"metadata.{name} must be positive and finite, got {value!r:.40}")
    return float(value)


def skip_plan(qpos: np.ndarray, features: np.ndarray | None, fps: float, seconds: float):
    """The plan from ``seconds`` in: frames at ``seconds + k / fps`` (interpolated), None if nothing is left."""
    from omg_core.sim.reference import sample_qpos_at

    last = (qpos.shape[0] - 1) / fps
    if seconds <= 1e-9:
        return qpos, features
    if seconds > last - 1.0 / fps + 1e-9:
        return None
    times = seconds + np.arange(int(math.floor((last - seconds) * fps + 1e-9)) + 1) / fps
    moved = sample_qpos_at(qpos.astype(np.float64), fps, times).astype(np.float32)
    moved_features = None
    if features is not None:
        grid = np.arange(features.shape[0]) / fps
        moved_features = np.stack([np.interp(times, grid, channel) for channel in features.T], axis=1)
        moved_features = moved_features.astype(np.float32)
    return moved, moved_features


class PlanService:
    """Turns requests into replies and planner jobs; see the module docs for the rules."""

    def __init__(self, planner: Planner, config: ServeConfig | None = None) -> None:
        self.planner = planner
        self.config = config or ServeConfig()
        self.jobs: queue.Queue[Job] = queue.Queue()
        self.sessions: collections.OrderedDict[str, Session] = collections.OrderedDict()
        self._sequences: collections.OrderedDict[tuple, ConditionSequence] = collections.OrderedDict()
        self.pending = 0
        self.latency_s = 0.0
        self.counters = collections.Counter()
        if self.config.prompt_modality not in planner.modalities and self.config.text:
            raise ConfigError(
                f"--text needs the model's {self.config.prompt_modality!r} modality; "
                f"it has: {', '.join(planner.modalities) or 'none'}"
            )
        self._default_sequence: ConditionSequence | None = None
        if self.config.condition_sequence:
            self._default_sequence = self._load_sequence(
                self.config.condition_sequence,
                self.config.audio_fps,
                self.config.audio_type,
                self.config.audio_step_frames,
            )

    # ------------------------------------------------------------------ sessions and conditions

    def _session(self, key: str) -> Session:
        session = self.sessions.get(key)
        if session is None:
            session = self.sessions[key] = Session(key)
            while len(self.sessions) > self.config.max_sessions:
                self.sessions.popitem(last=False)
        self.sessions.move_to_end(key)
        return session

    def _load_sequence(
        self, raw: str, audio_fps: float, audio_type: str, step: int | None
    ) -> ConditionSequence:
        key = (raw, audio_fps, audio_type, step)
        sequence = self._sequences.get(key)
        if sequence is None:
            have = set(self.planner.modalities)
            sequence = load_condition_sequence(
                raw,
                use_audio=OFFICIAL_MODALITIES["audio"] in have,
                use_human_motion=OFFICIAL_MODALITIES["humanref"] in have,
                target_fps=audio_fps,
                num_frames_per_chunk=round(self._plan_frames() * audio_fps / self.planner.fps),
                audio_step_frames=step,
                audio_type=audio_type,
                base_dir=self.config.media_root,
            )
            if not len(sequence):
                raise ConfigError("Realtime condition sequence is empty")
            self._sequences[key] = sequence
            while len(self._sequences) > self.config.max_sequences:
                self._sequences.popitem(last=False)
        self._sequences.move_to_end(key)
        return sequence

    def _plan_frames(self) -> int:
        return int(getattr(self.planner, "horizon", 60))

    def _chunk_inputs(
        self, sequence: ConditionSequence, index: int, requested: int, request: RobotStateRequest,
        session: Session, tracker_fps: float,
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        chunk = sequence.chunk(index)
        held = min(max(index, 0), len(sequence) - 1)
        audio_start = None
        audio = None
        if chunk.audio is not None and chunk.audio_timeline_key is not None:
            start = session.timeline_starts.setdefault(chunk.audio_timeline_key, request.tracker_frame)
            elapsed = max(0, request.tracker_frame - start)
            audio_start = int(math.floor(elapsed * sequence.fps / tracker_fps + 1e-9))
            audio = {"start_frame": audio_start, "end_frame": audio_start + sequence.frames_per_chunk}
        inputs = chunk.inputs(fps=sequence.fps, audio_start_frame=audio_start)
        condition = {
            "source": "request" if request.metadata.get("condition_sequence") else "server",
            "index": held,
            "requested_index": requested,
            "held_last_chunk": held != requested,
            "chunk": chunk.describe(),
            "audio": audio,
        }
        return inputs, condition

    def conditions(self, request: RobotStateRequest, session: Session) -> tuple[dict[str, Any], dict[str, Any], str | None]:
        """``(inputs, condition metadata, prompt)`` of the next plan for ``request``."""
        meta = request.metadata
        tracker_fps = _fps(meta.get("tracker_fps", self.config.tracker_fps), "tracker_fps")
        raw = meta.get("condition_sequence")
        if raw is not None and str(raw).strip():
            if not isinstance(raw, str):
                raise ProtocolError(f"metadata.condition_sequence must be a string, got {type(raw).__name__}")
            audio_fps = _fps(meta.get("audio_fps", self.config.audio_fps), "audio_fps")
            audio_type = str(meta.get("audio_type", self.config.audio_type))
            step_raw = meta.get("condition_audio_step_frames", self.config.audio_step_frames)
            step = None if step_raw is None else _index(step_raw, "condition_audio_step_frames")
            sequence = self._load_sequence(raw, audio_fps, audio_type, step)
            index = _index(meta.get("condition_index", 0), "condition_index")
            inputs, condition = self._chunk_inputs(sequence, index, index, request, session, tracker_fps)
        elif session.prompt:
            inputs, condition = {self.config.prompt_modality: session.prompt}, {"source": "prompt"}
        elif self._default_sequence is not None:
            index = session.plans
            inputs, condition = self._chunk_inputs(
                self._default_sequence, index, index, request, session, tracker_fps
            )
        elif self.config.text:
            inputs, condition = {self.config.prompt_modality: self.config.text}, {"source": "server_text"}
        else:
            inputs, condition = {}, {"source": "none"}
        missing = [name for name in inputs if name not in self.planner.modalities]
        if missing:
            raise ConfigError(
                f"the request conditions {', '.join(map(repr, missing))}, which this model does not take "
                f"(it has: {', '.join(self.planner.modalities) or 'none'})"
            )
        text = inputs.get(self.config.prompt_modality)
        return inputs, condition, text if isinstance(text, str) else None

    def _history(self, request: RobotStateRequest) -> np.ndarray:
        history = request.qpos_36_history
        if history.shape[0] > self.config.max_history_frames:
            raise ProtocolError(
                f"qpos_36_history has {history.shape[0]} frames, over the limit of {self.config.max_history_frames}"
            )
        norms = np.linalg.norm(history[:, 3:7].astype(np.float64), axis=1)
        if (norms < 1e-6).any():
            raise ProtocolError(f"qpos_36_history frame {int(np.argmax(norms < 1e-6))} has a zero root quaternion")
        qpos = resample_qpos(history.astype(np.float64), request.history_fps, self.planner.fps)
        return qpos[-max(self.planner.history_len, 1) :]

    # ------------------------------------------------------------------ requests

    def handle(self, request: RobotStateRequest, envelope: list[bytes], key: str) -> list[Outgoing]:
        """Replies to send now for ``request`` (possibly none: it waits for a plan)."""
        received_wall, received_perf = time.time(), time.perf_counter()
        self.counters["requests"] += 1
        session_id = request.metadata.get("condition_session_id")
        session = self._session(str(session_id) if session_id is not None else key)
        prompt_changed = False
        if request.prompt is not None:
            prompt = request.prompt.strip() or None
            prompt_changed = prompt != session.prompt
            session.prompt = prompt
        if request.last_plan_id is not None and session.last_sent_id is None:
            session.next_plan_id = max(session.next_plan_id, request.last_plan_id + 1)
        waiter = Waiter(envelope, request, received_wall, received_perf)
        if session.job is not None and request.tracker_frame < session.job.launch_frame:
            session.job = None  # the tracker restarted its clock: that plan is for a past it never had
        session.tracker_frame = request.tracker_frame
        lost = bool(_lost(session, request))
        if self.config.mode == "sync":
            return self._launch(session, waiter, wait=True)
        job = session.job
        if job is not None and prompt_changed:
            # planned for the old prompt: the new prompt takes effect at the next plan, so plan again now
            # (waiters move to the new plan; the old result is dropped when it arrives)
            session.job = None
            job.discarded = True
            waiters, job.waiters = job.waiters, []
            replies = self._launch(session, waiter, wait=session.latest is None or request.buffer_remaining_frames == 0)
            if session.job is not None:
                session.job.waiters.extend(waiters)
            if replies or session.job is None or any(w is waiter for w in session.job.waiters):
                return replies
            return [self._resend(session, waiter)]
        if job is not None and job.done:
            session.job = None
            reply = self._deliver(job, waiter)
            if reply is not None:
                return [reply]
            return self._launch(session, waiter, wait=True)  # the plan went stale while waiting
        if lost and session.latest is not None:
            return [self._resend(session, waiter)]
        nothing_to_run = session.latest is None or request.buffer_remaining_frames == 0
        if job is not None:  # planning now
            if nothing_to_run:
                job.waiters.append(waiter)
                return []
            return [self._resend(session, waiter)]
        if nothing_to_run:
            return self._launch(session, waiter, wait=True)
        if prompt_changed or request.buffer_remaining_frames <= self._threshold(request):
            replies = self._launch(session, waiter, wait=False)
            return replies or [self._resend(session, waiter)]
        return [self._resend(session, waiter)]

    def _threshold(self, request: RobotStateRequest) -> int:
        """Buffered tracker frames at which async replans: the configured threshold, or more when planning
        takes longer than that many frames (1.5 x the recent planning latency), so the plan is ready in time."""
        tracker_fps = _fps(request.metadata.get("tracker_fps", self.config.tracker_fps), "tracker_fps")
        return max(self.config.replan_threshold_frames, math.ceil(1.5 * self.latency_s * tracker_fps))

    def _launch(self, session: Session, waiter: Waiter, *, wait: bool) -> list[Outgoing]:
        request = waiter.request
        if self.pending >= self.config.max_pending:
            self.counters["busy"] += 1
            return [
                Outgoing(
                    waiter.envelope,
                    encode_error(request.request_id, "ServerBusy", f"{self.pending} requests are waiting; retry later"),
                )
            ]
        try:
            inputs, condition, prompt = self.conditions(request, session)
            history = self._history(request)
            tracker_fps = _fps(request.metadata.get("tracker_fps", self.config.tracker_fps), "tracker_fps")
        except Exception as exc:
            self.counters["errors"] += 1
            return [_error(waiter.envelope, request.request_id, exc)]
        job = Job(
            session=session,
            history=history,
            inputs=inputs,
            condition=condition,
            prompt=prompt,
            seed=self.config.seed + session.next_plan_id,
            launch_frame=request.tracker_frame,
            tracker_fps=tracker_fps,
            launch_request=request,
            waiters=[waiter] if wait else [],
        )
        if self.config.mode == "async":
            session.job = job
        else:
            if session.queued is not None and not session.queued.done:
                session.queued.superseded = True  # its client has given up on it (one request at a time)
            session.queued = job
        self.pending += 1
        self.jobs.put(job)
        return []

    def complete(self, job: Job) -> list[Outgoing]:
        """Replies once the planner thread has finished ``job``."""
        self.pending -= 1
        session = job.session
        if job.result is not None:  # recent planning latency (exponential average) for the async threshold
            self.latency_s = job.latency if self.latency_s == 0.0 else 0.7 * self.latency_s + 0.3 * job.latency
        if session.queued is job:
            session.queued = None
        if job.discarded and not job.waiters:
            self.counters["discarded"] += 1
            return []
        if isinstance(job.error, Superseded):
            self.counters["superseded"] += 1
            return [_error(w.envelope, w.request.request_id, job.error) for w in job.waiters]
        if job.error is not None:
            self.counters["errors"] += 1
            if session.job is job:
                session.job = None
            level = logging.INFO if isinstance(job.error, OMGError) else logging.WARNING
            logger.log(level, "planning failed: %s: %s", type(job.error).__name__, job.error)
            return [_error(w.envelope, w.request.request_id, job.error) for w in job.waiters]
        if not job.waiters:
            return []  # async: kept in the session until the next request collects it
        if session.job is job:
            session.job = None
        replies = []
        newest = max(job.waiters, key=lambda w: w.request.tracker_frame)
        first = self._deliver(job, newest)
        if first is not None:
            replies.append(first)
        else:  # planned too slowly: the tracker has executed past the plan's end; plan from where it is now
            replies.extend(self._launch(session, newest, wait=True))
        for waiter in job.waiters:
            if waiter is not newest and session.latest is not None:
                replies.append(self._resend(session, waiter))
        return replies

    # ------------------------------------------------------------------ replies

    def _deliver(self, job: Job, waiter: Waiter) -> Outgoing | None:
        """A new plan from ``job`` for ``waiter``'s request, skipped to its tracker frame (None: nothing left)."""
        assert job.result is not None
        session, request = job.session, waiter.request
        skipped = max(0, request.tracker_frame - job.launch_frame) if self.config.mode == "async" else 0
        moved = skip_plan(job.result.qpos, job.result.features, job.result.fps, skipped / job.tracker_fps)
        if moved is None:
            self.counters["stale"] += 1
            return None
        qpos, features = moved
        plan_id = session.next_plan_id
        lost = _lost(session, request)
        omg = {
            "session": session.key,
            "mode": self.config.mode,
            "new_plan": True,
            "resent": False,
            "seed": job.seed,
            "conditions": sorted(job.inputs),
            "launch_tracker_frame": job.launch_frame,
            "skipped_tracker_frames": skipped,
            "skipped_seconds": skipped / job.tracker_fps,
            "queue_seconds": max(0.0, job.started_perf - job.queued_perf),
            "lost_plan_ids": lost,
            "stats": job.result.stats,
        }
        chunk = self._chunk(job, waiter, qpos, features, plan_id, omg)
        session.next_plan_id = plan_id + 1
        session.last_sent_id = plan_id
        if session.first_sent_id is None:
            session.first_sent_id = plan_id
        session.latest = chunk
        session.plans += 1
        self.counters["plans"] += 1
        return Outgoing(waiter.envelope, chunk.to_message(), chunk)

    def _chunk(self, job, waiter, qpos, features, plan_id, omg) -> MotionPlanChunk:
        request = waiter.request
        transport = dict(request.metadata.get("realtime_transport") or {})
        transport.update(
            {
                "server_recv_wall_time": waiter.received_wall,
                "server_recv_perf_time": waiter.received_perf,
                "server_plan_start_wall_time": job.started_wall,
                "server_plan_end_wall_time": job.ended_wall,
                "server_plan_ms": job.latency * 1000.0,
                "server_send_wall_time": time.time(),
                "server_send_perf_time": time.perf_counter(),
            }
        )
        request_meta = {k: v for k, v in request.metadata.items() if k != "realtime_transport"}
        metadata = {
            "omg": omg,
            "planning_latency_seconds": job.latency,
            "realtime_request": {
                "request_id": request.request_id,
                "tracker_frame": request.tracker_frame,
                "buffer_remaining_frames": request.buffer_remaining_frames,
                "last_plan_id": request.last_plan_id,
                "history_fps": request.history_fps,
                "history_frames": int(request.qpos_36_history.shape[0]),
                "metadata": request_meta,
            },
            "realtime_transport": transport,
            "realtime_condition": job.condition,
        }
        return MotionPlanChunk(
            qpos_36=qpos,
            motion_features=features if self.config.include_motion_features else None,
            fps=job.result.fps,
            request_id=request.request_id,
            plan_id=plan_id,
            request_tracker_frame=request.tracker_frame if self.config.mode == "async" else job.launch_frame,
            planning_latency_seconds=job.latency,
            prompt=job.prompt,
            metadata=metadata,
        )

    def _resend(self, session: Session, waiter: Waiter) -> Outgoing:
        """The session's newest plan again, for this request (no new plan; or a lost one)."""
        latest = session.latest
        assert latest is not None
        request = waiter.request
        lost = _lost(session, request)
        metadata = dict(latest.metadata)
        omg = dict(metadata.get("omg", {}))
        omg.update({"new_plan": False, "resent": bool(lost), "lost_plan_ids": lost, "planning": session.job is not None})
        metadata["omg"] = omg
        self.counters["resent" if lost else "unchanged"] += 1
        chunk = MotionPlanChunk(
            qpos_36=latest.qpos_36,
            motion_features=latest.motion_features,
            fps=latest.fps,
            request_id=request.request_id,
            plan_id=latest.plan_id,
            request_tracker_frame=latest.request_tracker_frame,
            planning_latency_seconds=latest.planning_latency_seconds,
            prompt=latest.prompt,
            metadata=metadata,
        )
        return Outgoing(waiter.envelope, chunk.to_message(), chunk)

    def error(self, envelope: list[bytes], request_id: str | None, exc: BaseException) -> Outgoing:
        self.counters["errors"] += 1
        return _error(envelope, request_id, exc)
