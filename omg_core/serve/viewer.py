"""``omg serve --viewer``: a local web page to watch and steer the planner.

The page shows a live MuJoCo render of a :class:`~omg_core.serve.live.LiveTracker`
executing the server's plans (an MJPEG stream), a text box that changes the
prompt, buttons for the model's other modalities (a server-side file, sent as
an official condition sequence), and readouts of the plan id, the planning
latency and the prompt the newest plan was made with. The tracker talks to the
planner over the real protocol (loopback ZeroMQ), like a robot would.

Routes: ``/`` the page, ``/stream.mjpg`` the video, ``/frame.jpg`` one frame,
``/status`` JSON, ``POST /prompt`` ``{"text": ...}``, ``POST /condition``
``{"modality": "audio"|"humanref", "path": ...}`` or ``{"clear": true}``.
It binds to 127.0.0.1 by default; it has no authentication.
"""

from __future__ import annotations

import html
import io
import json
import logging
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import numpy as np

from omg_core.errors import ConfigError
from omg_core.serve.live import LiveTracker

__all__ = ["Viewer"]

logger = logging.getLogger(__name__)

MAX_PROMPT_CHARS = 500
MAX_BODY_BYTES = 4096
MAX_STREAMS = 4
SEQUENCE_TOKENS = {"audio": "audio", "human_ref": "humanref"}  # our modality -> official sequence token

PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>OMG live planner</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 1.5rem; background: #f4f5f7; color: #1d2330; }}
main {{ display: flex; gap: 1.5rem; flex-wrap: wrap; align-items: flex-start; }}
#view {{ border-radius: 6px; background: #cfd5dc; width: {width}px; height: {height}px; }}
section {{ flex: 1 1 22rem; max-width: 34rem; }}
input[type=text] {{ width: 20rem; padding: .4rem; font-size: 1rem; }}
button {{ padding: .4rem .8rem; margin: .2rem .2rem .2rem 0; font-size: .95rem; cursor: pointer; }}
dl {{ display: grid; grid-template-columns: max-content auto; gap: .25rem 1rem; }}
dt {{ color: #5b6475; }} dd {{ margin: 0; font-variant-numeric: tabular-nums; }}
.error {{ color: #b3261e; }}
</style></head>
<body>
<h1>OMG live planner</h1>
<main>
<img id="view" src="/stream.mjpg" alt="live MuJoCo render of the G1 executing the plans">
<section>
<form id="prompt-form">
<label for="prompt">Prompt</label><br>
<input id="prompt" type="text" maxlength="{max_prompt}" placeholder="walk forward" autocomplete="off">
<button id="send" type="submit">Send</button>
</form>
<p id="modalities">Modalities: {buttons}</p>
<p><input id="path" type="text" placeholder="server-side file for audio / human reference">
<button id="clear" type="button">Clear conditions</button></p>
<dl>
<dt>Plan id</dt><dd id="plan-id">-</dd>
<dt>Plan prompt</dt><dd id="plan-prompt">-</dd>
<dt>Planning latency</dt><dd id="latency">-</dd>
<dt>Round trip</dt><dd id="round-trip">-</dd>
<dt>Tracker frame</dt><dd id="tracker-frame">-</dd>
<dt>Buffered frames</dt><dd id="buffer">-</dd>
<dt>Rendered frames</dt><dd id="frames">-</dd>
<dt>Tracker</dt><dd id="tracker">{tracker}</dd>
<dt>Mode</dt><dd id="mode">{mode}</dd>
<dt>Resets</dt><dd id="resets">-</dd>
</dl>
<p id="error" class="error"></p>
</section>
</main>
<script>
const $ = (id) => document.getElementById(id);
async function post(path, body) {{
  const response = await fetch(path, {{method: "POST", headers: {{"Content-Type": "application/json"}}, body: JSON.stringify(body)}});
  if (!response.ok) {{ $("error").textContent = await response.text(); }}
}}
$("prompt-form").addEventListener("submit", (event) => {{ event.preventDefault(); post("/prompt", {{text: $("prompt").value}}); }});
$("clear").addEventListener("click", () => post("/condition", {{clear: true}}));
for (const button of document.querySelectorAll("button[data-modality]")) {{
  button.addEventListener("click", () => {{
    const modality = button.dataset.modality;
    if (modality === "text") {{ $("prompt").focus(); return; }}
    post("/condition", {{modality: modality, path: $("path").value}});
  }});
}}
async function refresh() {{
  try {{
    const s = await (await fetch("/status")).json();
    $("plan-id").textContent = s.plan_id === null ? "-" : s.plan_id;
    $("plan-prompt").textContent = s.plan_prompt === null ? "-" : s.plan_prompt;
    $("latency").textContent = s.planning_latency_ms === null ? "-" : s.planning_latency_ms.toFixed(0) + " ms";
    $("round-trip").textContent = s.round_trip_ms === null ? "-" : s.round_trip_ms.toFixed(0) + " ms";
    $("tracker-frame").textContent = s.tracker_frame;
    $("buffer").textContent = s.buffer_remaining_frames;
    $("frames").textContent = s.rendered_frames;
    $("resets").textContent = s.resets;
    $("error").textContent = (s.errors || []).join("; ");
  }} catch (error) {{ $("error").textContent = String(error); }}
}}
setInterval(refresh, 250); refresh();
</script>
</body></html>
"""


class Viewer:
    """Runs ``tracker`` in real time, renders it and serves the page on ``host:port`` (0: any free port)."""

    def __init__(
        self,
        tracker: LiveTracker,
        *,
        modalities: list[str],
        host: str = "127.0.0.1",
        port: int = 7860,
        width: int = 480,
        height: int = 360,
        render_fps: float = 15.0,
        mode: str = "",
    ) -> None:
        self.tracker = tracker
        self.modalities = list(modalities)
        self.width, self.height = int(width), int(height)
        self.render_fps = float(render_fps)
        self.mode = mode
        self._stop = threading.Event()
        self._frame_lock = threading.Condition()
        self._jpeg: bytes | None = None
        self.rendered_frames = 0
        self._streams = threading.BoundedSemaphore(MAX_STREAMS)
        self._threads: list[threading.Thread] = []
        self._condition: dict[str, str] | None = None
        self._condition_plans = 0
        self._render_error: str | None = None
        self.httpd = ThreadingHTTPServer((host, int(port)), self._handler())
        self.httpd.daemon_threads = True

    @property
    def url(self) -> str:
        host, port = self.httpd.server_address[:2]
        return f"http://{host}:{port}/"

    # ------------------------------------------------------------------ threads

    def start(self) -> Viewer:
        for target, name in ((self._run_tracker, "omg-viewer-tracker"), (self._run_renderer, "omg-viewer-render")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.2}, daemon=True)
        thread.start()
        self._threads.append(thread)
        return self

    def stop(self) -> None:
        self._stop.set()
        with self._frame_lock:
            self._frame_lock.notify_all()
        self.httpd.shutdown()
        self.httpd.server_close()
        for thread in self._threads:
            thread.join(10.0)

    def _run_tracker(self) -> None:
        period = 1.0 / self.tracker.config.control_hz
        next_tick = time.perf_counter()
        while not self._stop.is_set():
            try:
                previous = self.tracker.plans
                self.tracker.step()
                if self.tracker.plans != previous and self._condition is not None:
                    self._condition_plans += 1
                    self._apply_condition()
            except Exception as exc:  # keep serving the page; show what happened, start the robot again
                logger.exception("live tracker step failed")
                self.tracker.errors.append(f"{type(exc).__name__}: {exc}")
                self.tracker.reset(np.asarray(self.tracker.robot.stand_qpos, dtype=np.float64))
                time.sleep(0.5)
            next_tick += period
            delay = next_tick - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            else:
                next_tick = time.perf_counter()  # running late: do not try to catch up

    def _run_renderer(self) -> None:
        from PIL import Image

        from omg_core.sim.render import MotionRenderer, RenderConfig

        try:
            renderer = MotionRenderer(
                self.tracker.scene, RenderConfig(width=self.width, height=self.height, labels=True)
            )
        except Exception as exc:
            self._render_error = f"rendering unavailable: {exc}"
            self.tracker.errors.append(self._render_error)
            return
        period = 1.0 / self.render_fps
        try:
            while not self._stop.is_set():
                begin = time.perf_counter()
                qpos = self.tracker.qpos
                status = self.tracker.status()
                label = f"plan {status['plan_id']}  {status['plan_prompt'] or ''}"[:60]
                image = renderer.render(qpos, qpos[:2], label=label, label_right=f"t={status['time_s']:.1f}s")
                buffer = io.BytesIO()
                Image.fromarray(image).save(buffer, format="JPEG", quality=80)
                with self._frame_lock:
                    self._jpeg = buffer.getvalue()
                    self.rendered_frames += 1
                    self._frame_lock.notify_all()
                delay = period - (time.perf_counter() - begin)
                if delay > 0:
                    self._stop.wait(delay)
        finally:
            renderer.close()

    # ------------------------------------------------------------------ conditions

    def set_condition(self, modality: str, path: str) -> None:
        token = SEQUENCE_TOKENS.get(modality)
        if token is None or modality not in self.modalities:
            raise ConfigError(f"the model has no {modality!r} modality to condition on a file")
        if not path.strip():
            raise ConfigError(f"give a server-side file for {modality}")
        self._condition = {"token": token, "path": path.strip()}
        self._condition_plans = 0
        self._apply_condition()

    def clear_condition(self) -> None:
        self._condition = None
        self.tracker.set_metadata({})

    def _apply_condition(self) -> None:
        condition = self._condition
        if condition is None:
            return
        prompt = self.tracker.prompt
        if prompt and "text" in self.modalities:
            sequence = f"text+{condition['token']}[1000]: {prompt}+{condition['path']}"
        else:
            sequence = f"{condition['token']}[1000]: {condition['path']}"
        self.tracker.set_metadata({"condition_sequence": sequence, "condition_index": self._condition_plans})

    def status(self) -> dict[str, Any]:
        status = self.tracker.status()
        status.update(
            {
                "rendered_frames": self.rendered_frames,
                "modalities": self.modalities,
                "mode": self.mode,
                "condition": self._condition,
                "render_error": self._render_error,
            }
        )
        return status

    def latest_jpeg(self, timeout_s: float = 5.0) -> bytes | None:
        with self._frame_lock:
            if self._jpeg is None:
                self._frame_lock.wait(timeout_s)
            return self._jpeg

    # ------------------------------------------------------------------ HTTP

    def page(self) -> str:
        buttons = " ".join(
            f'<button type="button" data-modality="{html.escape(name)}">{html.escape(name)}</button>'
            for name in self.modalities
        )
        return PAGE.format(
            width=self.width,
            height=self.height,
            max_prompt=MAX_PROMPT_CHARS,
            buttons=buttons or "none",
            tracker=html.escape(self.tracker.config.tracker),
            mode=html.escape(self.mode),
        )

    def _handler(self) -> type[BaseHTTPRequestHandler]:
        viewer = self

        class Handler(BaseHTTPRequestHandler):
            server_version = "omg-viewer"

            def log_message(self, format: str, *args: Any) -> None:
                logger.debug("viewer: " + format, *args)

            def _send(self, status: HTTPStatus, body: bytes, content_type: str) -> None:
                self.send_response(status)
                self.send_header("Content-Type", content_type)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                self.wfile.write(body)

            def do_GET(self) -> None:  # noqa: N802 (http.server's naming)
                path = self.path.split("?", 1)[0]
                if path == "/":
                    self._send(HTTPStatus.OK, viewer.page().encode(), "text/html; charset=utf-8")
                elif path == "/status":
                    body = json.dumps(viewer.status(), default=float).encode()
                    self._send(HTTPStatus.OK, body, "application/json")
                elif path == "/frame.jpg":
                    jpeg = viewer.latest_jpeg()
                    if jpeg is None:
                        self._send(HTTPStatus.SERVICE_UNAVAILABLE, b"no frame yet", "text/plain")
                    else:
                        self._send(HTTPStatus.OK, jpeg, "image/jpeg")
                elif path == "/stream.mjpg":
                    self._stream()
                else:
                    self._send(HTTPStatus.NOT_FOUND, b"not found", "text/plain")

            def _stream(self) -> None:
                if not viewer._streams.acquire(blocking=False):
                    self._send(HTTPStatus.SERVICE_UNAVAILABLE, b"too many viewers", "text/plain")
                    return
                try:
                    self.send_response(HTTPStatus.OK)
                    self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=omgframe")
                    self.send_header("Cache-Control", "no-store")
                    self.end_headers()
                    seen = -1
                    while not viewer._stop.is_set():
                        with viewer._frame_lock:
                            if viewer.rendered_frames == seen:
                                viewer._frame_lock.wait(1.0)
                            jpeg, seen = viewer._jpeg, viewer.rendered_frames
                        if jpeg is None:
                            continue
                        self.wfile.write(
                            b"--omgframe\r\nContent-Type: image/jpeg\r\nContent-Length: "
                            + str(len(jpeg)).encode()
                            + b"\r\n\r\n"
                            + jpeg
                            + b"\r\n"
                        )
                        self.wfile.flush()
                except (BrokenPipeError, ConnectionResetError):
                    pass
                finally:
                    viewer._streams.release()

            def _json_body(self) -> dict[str, Any]:
                length = int(self.headers.get("Content-Length") or 0)
                if length > MAX_BODY_BYTES:
                    raise ConfigError(f"request body over {MAX_BODY_BYTES} bytes")
                try:
                    body = json.loads(self.rfile.read(length) or b"{}")
                except json.JSONDecodeError as exc:
                    raise ConfigError(f"request body is not JSON: {exc}") from None
                if not isinstance(body, dict):
                    raise ConfigError("request body must be a JSON object")
                return body

            def do_POST(self) -> None:  # noqa: N802
                path = self.path.split("?", 1)[0]
                try:
                    body = self._json_body()
                    if path == "/prompt":
                        text = body.get("text")
                        if not isinstance(text, str) or len(text) > MAX_PROMPT_CHARS:
                            raise ConfigError(f"prompt: give 'text', a string of at most {MAX_PROMPT_CHARS} characters")
                        viewer.tracker.set_prompt(text.strip() or None)
                        viewer._apply_condition()
                    elif path == "/condition":
                        if body.get("clear"):
                            viewer.clear_condition()
                        else:
                            viewer.set_condition(str(body.get("modality", "")), str(body.get("path", "")))
                    else:
                        self._send(HTTPStatus.NOT_FOUND, b"not found", "text/plain")
                        return
                except ConfigError as exc:
                    self._send(HTTPStatus.BAD_REQUEST, str(exc).encode(), "text/plain; charset=utf-8")
                    return
                self._send(HTTPStatus.OK, json.dumps(viewer.status(), default=float).encode(), "application/json")

        return Handler


def frame_difference(first: bytes, second: bytes) -> float:
    """Mean absolute pixel difference of two encoded images (0-255), for tests and checks."""
    from PIL import Image

    a = np.asarray(Image.open(io.BytesIO(first)).convert("RGB"), dtype=np.float32)
    b = np.asarray(Image.open(io.BytesIO(second)).convert("RGB"), dtype=np.float32)
    if a.shape != b.shape:
        return float("inf")
    return float(np.abs(a - b).mean())
