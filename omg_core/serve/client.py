"""A typed client for the planner server: :class:`PlanClient`.

::

    from omg_core.serve import PlanClient

    with PlanClient("tcp://127.0.0.1:5555") as client:
        plan = client.request(history_qpos, history_fps=30.0, tracker_frame=0, prompt="walk forward")
        plan.qpos_36            # (T, 36) float32 at plan.fps, starting at tracker frame plan.request_tracker_frame

Every call is bounded by ``timeout_s``; a timeout raises :class:`PlanTimeout`
and the socket stays usable (its REQ socket is relaxed and correlates replies,
so a late reply to an abandoned request is dropped, never mistaken for the
next one). The client keeps the newest ``plan_id`` it received, reports it as
``last_plan_id`` and records the ids it never received (``lost_plan_ids``):
plan ids of a session are consecutive. Its session id
(``metadata.condition_session_id``) survives reconnects and server restarts.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Mapping
from typing import Any

import numpy as np

from omg_core.errors import OMGError
from omg_core.serve.protocol import (
    DecodeLimits,
    MotionPlanChunk,
    ProtocolError,
    RobotStateRequest,
    decode_reply,
)
from omg_core.serve.server import zmq

__all__ = ["PlanClient", "PlanTimeout"]


class PlanTimeout(OMGError, TimeoutError):
    """No reply within the timeout."""


class PlanClient:
    """REQ client of the protocol v1 (works with ``omg serve`` and the official planner server).

    session: the session id sent as ``metadata.condition_session_id`` (default: a new uuid4 hex).
    """

    def __init__(
        self,
        connect: str = "tcp://127.0.0.1:5555",
        *,
        timeout_s: float = 30.0,
        session: str | None = None,
        limits: DecodeLimits | None = None,
    ) -> None:
        if not timeout_s > 0:
            raise OMGError(f"PlanClient: timeout_s must be > 0, got {timeout_s}")
        self._zmq = zmq()
        self.connect = connect
        self.timeout_s = float(timeout_s)
        self.session = session or uuid.uuid4().hex
        self.limits = limits or DecodeLimits(max_payload_bytes=64 << 20, max_array_bytes=256 << 20)
        self.last_plan_id: int | None = None
        self.lost_plan_ids: list[int] = []
        self.plans_received = 0
        self._pending: tuple[RobotStateRequest, float] | None = None
        self._context = self._zmq.Context()
        self._socket = self._open()

    def _open(self) -> Any:
        socket = self._context.socket(self._zmq.REQ)
        socket.setsockopt(self._zmq.LINGER, 0)
        socket.setsockopt(self._zmq.REQ_RELAXED, 1)
        socket.setsockopt(self._zmq.REQ_CORRELATE, 1)
        socket.connect(self.connect)
        return socket

    def reconnect(self) -> None:
        """Drop the connection and open a new one (same session)."""
        self._socket.close(0)
        self._pending = None
        self._socket = self._open()

    def build(
        self,
        qpos_36_history: np.ndarray,
        *,
        history_fps: float,
        tracker_frame: int,
        buffer_remaining_frames: int = 0,
        prompt: str | None = None,
        metadata: Mapping[str, Any] | None = None,
        request_id: str | None = None,
    ) -> RobotStateRequest:
        """A request from this client (its session id and ``last_plan_id`` filled in)."""
        return RobotStateRequest(
            qpos_36_history=qpos_36_history,
            history_fps=history_fps,
            tracker_frame=tracker_frame,
            buffer_remaining_frames=buffer_remaining_frames,
            request_id=request_id,
            last_plan_id=self.last_plan_id,
            prompt=prompt,
            metadata={"condition_session_id": self.session, **dict(metadata or {})},
        )

    def request(
        self,
        qpos_36_history: np.ndarray,
        *,
        history_fps: float,
        tracker_frame: int,
        buffer_remaining_frames: int = 0,
        prompt: str | None = None,
        metadata: Mapping[str, Any] | None = None,
        timeout_s: float | None = None,
        request_id: str | None = None,
    ) -> MotionPlanChunk:
        """Send one ``robot_state_request`` and return the plan; raises PlanTimeout or PlanServerError."""
        request = self.build(
            qpos_36_history,
            history_fps=history_fps,
            tracker_frame=tracker_frame,
            buffer_remaining_frames=buffer_remaining_frames,
            prompt=prompt,
            metadata=metadata,
            request_id=request_id,
        )
        return self.send(request, timeout_s=timeout_s)

    def send(self, request: RobotStateRequest, *, timeout_s: float | None = None) -> MotionPlanChunk:
        """Send a prepared request and wait for its plan (the reply must carry its ``request_id``)."""
        timeout = self.timeout_s if timeout_s is None else float(timeout_s)
        self.begin(request)
        plan = self.poll(timeout_s=timeout)
        if plan is None:
            self._pending = None
            raise PlanTimeout(f"no plan from {self.connect} within {timeout:g} s (request {request.request_id})")
        return plan

    def begin(self, request: RobotStateRequest) -> None:
        """Send ``request`` without waiting; collect the plan with :meth:`poll` (a newer begin abandons it)."""
        self._pending = (request, time.perf_counter())
        self._socket.send_multipart(list(request.to_message()))

    @property
    def pending(self) -> RobotStateRequest | None:
        return None if self._pending is None else self._pending[0]

    def poll(self, *, timeout_s: float = 0.0) -> MotionPlanChunk | None:
        """The plan of the pending request if it arrives within ``timeout_s`` (None otherwise)."""
        if self._pending is None:
            raise ProtocolError("PlanClient.poll: no request is pending")
        request, sent = self._pending
        deadline = time.perf_counter() + max(0.0, timeout_s)
        while True:
            remaining_ms = int(max(0.0, deadline - time.perf_counter()) * 1000)
            if not self._socket.poll(remaining_ms, self._zmq.POLLIN):
                return None
            try:
                # Never a blocking recv: a correlating REQ socket drops a stale reply inside recv, after
                # poll has reported it, and a blocking recv would then wait for ever.
                frames = self._socket.recv_multipart(self._zmq.NOBLOCK)
            except self._zmq.Again:
                if time.perf_counter() >= deadline:
                    return None
                continue
            break
        self._pending = None
        plan = decode_reply(frames, self.limits)  # raises PlanServerError for an error reply
        if plan.request_id != request.request_id:
            raise ProtocolError(f"Plan response request_id mismatch: {plan.request_id} != {request.request_id}")
        transport = plan.metadata.setdefault("realtime_transport", {})
        transport["client_request_total_ms"] = (time.perf_counter() - sent) * 1000.0
        self._note(plan)
        return plan

    def _note(self, plan: MotionPlanChunk) -> None:
        reported = plan.metadata.get("omg", {}).get("lost_plan_ids") if isinstance(plan.metadata.get("omg"), dict) else None
        for plan_id in reported or ():
            if isinstance(plan_id, int) and plan_id not in self.lost_plan_ids and plan_id != plan.plan_id:
                self.lost_plan_ids.append(plan_id)
        if self.last_plan_id is None or plan.plan_id > self.last_plan_id:
            if self.last_plan_id is not None and plan.plan_id > self.last_plan_id + 1:
                gap = range(self.last_plan_id + 1, plan.plan_id)
                self.lost_plan_ids.extend(i for i in gap if i not in self.lost_plan_ids)
            self.last_plan_id = plan.plan_id
            self.plans_received += 1

    def is_new(self, plan: MotionPlanChunk, previous_plan_id: int | None) -> bool:
        """Whether ``plan`` is newer than ``previous_plan_id`` (async servers resend the current plan)."""
        return previous_plan_id is None or plan.plan_id > previous_plan_id

    def close(self) -> None:
        self._socket.close(0)
        self._context.term()

    def __enter__(self) -> PlanClient:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
