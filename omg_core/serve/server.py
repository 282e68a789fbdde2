"""The ZeroMQ planner server: one I/O thread, one planner thread.

The socket is a ROUTER, which speaks to REQ clients (the official
``ZmqPlanClient``, :class:`~omg_core.serve.PlanClient`) exactly as a REP
socket would, but lets the server answer a malformed message or an async
poll while a plan is being computed, and tells clients apart. Every message
is answered: a plan, or an ``error`` reply naming what was wrong (bad frames,
version, fields, sizes; a busy planner). Messages larger than four times
``max_payload_bytes`` are refused by ZeroMQ itself (the sender is disconnected)
so no message can exhaust memory.
"""

from __future__ import annotations

import itertools
import logging
import threading
from collections.abc import Callable
from typing import Any

from omg_core.errors import ConfigError
from omg_core.serve.planner import Planner, ServeConfig
from omg_core.serve.protocol import ProtocolError, RobotStateRequest, decode_message
from omg_core.serve.service import Job, Outgoing, PlanService

__all__ = ["PlanServer", "zmq"]

logger = logging.getLogger(__name__)
_ids = itertools.count()


def zmq() -> Any:
    """The ``zmq`` module (pyzmq), with a clear message when it is missing."""
    try:
        import zmq as module
    except ImportError as exc:  # pragma: no cover - a declared dependency
        raise ConfigError("omg serve needs pyzmq: pip install pyzmq") from exc
    return module


class PlanServer:
    """Serves plans from ``planner`` on ``config.bind`` until :meth:`stop`.

    Use :meth:`start` to run it on background threads (tests, the viewer) or
    :meth:`serve_forever` on the calling thread (``omg serve``). ``on_plan`` is
    called on the I/O thread with every reply that carries a plan.
    """

    def __init__(
        self,
        planner: Planner,
        config: ServeConfig | None = None,
        *,
        on_plan: Callable[[Any], None] | None = None,
    ) -> None:
        self.config = config or ServeConfig()
        self.service = PlanService(planner, self.config)
        self.planner = planner
        self.on_plan = on_plan
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._threads: list[threading.Thread] = []
        self._done: list[Job] = []
        self._done_lock = threading.Lock()
        self._wake_address = f"inproc://omg-serve-wake-{next(_ids)}"
        self.endpoint: str | None = None
        self._error: BaseException | None = None
        self._zmq = zmq()
        self._context = self._zmq.Context()

    # ------------------------------------------------------------------ lifecycle

    def start(self, timeout_s: float = 10.0) -> PlanServer:
        """Bind and serve on background threads; returns once the socket is bound."""
        thread = threading.Thread(target=self._run_io, name="omg-serve-io", daemon=True)
        self._threads.append(thread)
        thread.start()
        if not self._ready.wait(timeout_s):
            raise ConfigError(f"omg serve: the server did not start within {timeout_s:g} s")
        if self._error is not None:
            raise self._error
        return self

    def serve_forever(self) -> None:
        """Serve on this thread until :meth:`stop` (or KeyboardInterrupt)."""
        try:
            self._run_io()
        finally:
            self.stop()
        if self._error is not None:
            raise self._error

    def stop(self, timeout_s: float = 10.0) -> None:
        self._stop.set()
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout_s)
        self._threads.clear()

    def __enter__(self) -> PlanServer:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()
        self.close()

    def close(self) -> None:
        self.stop()
        self._context.term()

    # ------------------------------------------------------------------ threads

    def _run_planner(self) -> None:
        import queue

        wake = self._context.socket(self._zmq.PUSH)
        wake.setsockopt(self._zmq.LINGER, 0)
        wake.connect(self._wake_address)
        try:
            while not self._stop.is_set():
                try:
                    job = self.service.jobs.get(timeout=0.05)
                except queue.Empty:
                    continue
                job.run(self.planner)
                with self._done_lock:
                    self._done.append(job)
                wake.send(b"", self._zmq.NOBLOCK)
        finally:
            wake.close()

    def _bind(self) -> Any:
        zmq = self._zmq
        socket = self._context.socket(zmq.ROUTER)
        socket.setsockopt(zmq.LINGER, 0)
        socket.setsockopt(zmq.MAXMSGSIZE, 4 * self.config.max_payload_bytes)
        socket.setsockopt(zmq.ROUTER_MANDATORY, 0)
        socket.setsockopt(zmq.SNDHWM, 1000)
        socket.setsockopt(zmq.RCVHWM, 1000)
        try:
            socket.bind(self.config.bind)
        except zmq.ZMQError as exc:
            socket.close()
            raise ConfigError(f"omg serve: cannot bind {self.config.bind}: {exc}") from None
        self.endpoint = socket.getsockopt_string(zmq.LAST_ENDPOINT)
        return socket

    def _run_io(self) -> None:
        zmq = self._zmq
        wake = self._context.socket(zmq.PULL)
        wake.setsockopt(zmq.LINGER, 0)
        wake.bind(self._wake_address)
        try:
            socket = self._bind()
        except BaseException as exc:
            self._error = exc
            wake.close()
            self._ready.set()
            if threading.current_thread() is threading.main_thread():
                raise
            return
        planner_thread = threading.Thread(target=self._run_planner, name="omg-serve-planner", daemon=True)
        planner_thread.start()
        poller = zmq.Poller()
        poller.register(socket, zmq.POLLIN)
        poller.register(wake, zmq.POLLIN)
        self._ready.set()
        try:
            while not self._stop.is_set():
                events = dict(poller.poll(50))
                if wake in events:
                    while wake.poll(0):
                        wake.recv()
                for reply in self._completed():
                    self._send(socket, reply)
                if socket in events:
                    for _ in range(64):  # bounded burst, then look at completions again
                        try:
                            frames = socket.recv_multipart(zmq.NOBLOCK, copy=True)
                        except zmq.Again:
                            break
                        for reply in self._receive(frames):
                            self._send(socket, reply)
        finally:
            self._stop.set()
            planner_thread.join(10.0)
            socket.close()
            wake.close()

    def _completed(self) -> list[Outgoing]:
        with self._done_lock:
            done, self._done = self._done, []
        replies: list[Outgoing] = []
        for job in done:
            try:
                replies.extend(self.service.complete(job))
            except Exception as exc:  # never let one job take the server down
                logger.exception("completing a plan failed")
                replies.extend(self.service.error(w.envelope, w.request.request_id, exc) for w in job.waiters)
        return replies

    def _receive(self, frames: list[bytes]) -> list[Outgoing]:
        """Replies for one ROUTER message ``[identity, ..., b"", frame0, frame1]``."""
        try:
            delimiter = frames.index(b"", 1)
        except ValueError:
            return []  # not a REQ-style envelope: there is no way to address a reply
        envelope, body = frames[: delimiter + 1], frames[delimiter + 1 :]
        key = envelope[0].hex()
        request_id = None
        try:
            if len(body) != 2:
                raise ProtocolError(f"Realtime protocol expects 2 multipart frames, got {len(body)}")
            header, arrays = decode_message(body[0], body[1], self.config.limits)
            request_id = header.get("request_id") if isinstance(header.get("request_id"), str) else None
            request = RobotStateRequest.from_message(header, arrays)
        except Exception as exc:
            return [self.service.error(envelope, request_id, exc)]
        try:
            return self.service.handle(request, envelope, key)
        except Exception as exc:
            logger.exception("handling a request failed")
            return [self.service.error(envelope, request.request_id, exc)]

    def _send(self, socket: Any, reply: Outgoing) -> None:
        try:
            socket.send_multipart([*reply.envelope, *reply.frames], self._zmq.NOBLOCK)
        except self._zmq.ZMQError as exc:  # the client is gone or not reading: drop the reply
            logger.info("reply dropped: %s", exc)
            return
        if reply.plan is not None and self.on_plan is not None:
            try:
                self.on_plan(reply.plan)
            except Exception:
                logger.exception("on_plan callback failed")

    @property
    def counters(self) -> dict[str, int]:
        return dict(self.service.counters)
