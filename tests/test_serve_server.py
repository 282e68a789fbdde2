"""``omg serve`` over real ZeroMQ in-process: the official wire request, sync/async, faults, plan ids, conditions."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
from serve_fixtures import (  # noqa: F401 (fixtures)
    OFFICIAL,
    monkeypatch_module,
    planner,
    running_server,
    serve_pipe,
    stand_history,
)

from omg_core.serve.client import PlanClient, PlanTimeout
from omg_core.serve.planner import SlowPlanner
from omg_core.serve.protocol import (
    MotionPlanChunk,
    PlanServerError,
    RobotStateRequest,
    decode_message,
    encode_message,
)
from omg_core.serve.service import skip_plan

zmq = pytest.importorskip("zmq")
TIMEOUT_MS = 20_000


def _raw_socket(endpoint: str):
    context = zmq.Context.instance()
    socket = context.socket(zmq.REQ)
    socket.setsockopt(zmq.LINGER, 0)
    socket.setsockopt(zmq.RCVTIMEO, TIMEOUT_MS)
    socket.setsockopt(zmq.SNDTIMEO, TIMEOUT_MS)
    socket.connect(endpoint)
    return socket


def _exchange(endpoint: str, frames: list[bytes]) -> tuple[dict, dict]:
    socket = _raw_socket(endpoint)
    try:
        socket.send_multipart(frames)
        reply = socket.recv_multipart()
    finally:
        socket.close()
    assert len(reply) == 2
    return decode_message(reply[0], reply[1])


def _official_client_accepts(reply: tuple[bytes, bytes] | tuple[dict, dict], request_id: str) -> MotionPlanChunk:
    """What the official ZmqPlanClient does with a reply: decode, MotionPlanChunk.from_message, request_id check."""
    header, arrays = reply
    assert header["version"] == 1 and header["kind"] == "motion_plan_chunk"
    assert set(header) == {
        "version", "kind", "created_time", "request_id", "plan_id", "request_tracker_frame", "fps",
        "planning_latency_seconds", "prompt", "metadata",
    }
    plan = MotionPlanChunk.from_message(header, arrays)
    assert plan.request_id == request_id
    assert plan.qpos_36.dtype == np.float32 and plan.qpos_36.shape[1] == 36
    return plan


def test_official_wire_request_gets_a_reply_the_official_client_accepts(planner):
    capture = json.loads((OFFICIAL / "protocol" / "protocol_messages.json").read_text())["wire_capture"]["request"]
    frames = [(OFFICIAL / "protocol" / capture[key]).read_bytes() for key in ("frame0_file", "frame1_file")]
    request_header = capture["decoded"]["header"]
    with running_server(planner) as server:
        header, arrays = _exchange(server.endpoint, frames)
    plan = _official_client_accepts((header, arrays), request_header["request_id"])
    assert plan.plan_id == 0 and plan.request_tracker_frame == request_header["tracker_frame"]
    assert plan.fps == 30.0 and plan.qpos_36.shape == (60, 36) and np.isfinite(plan.qpos_36).all()
    # the official condition keys chose the chunk: condition_index 0 of 'text[2]: walk forward | ...'
    condition = plan.metadata["realtime_condition"]
    index = request_header["metadata"]["condition_index"]
    assert condition["index"] == index and condition["chunk"]["modality"] == "text"
    assert plan.prompt == condition["chunk"]["text"]
    assert plan.metadata["realtime_request"]["request_id"] == request_header["request_id"]
    for key in ("server_recv_wall_time", "server_recv_perf_time", "server_send_wall_time", "server_send_perf_time"):
        assert key in plan.metadata["realtime_transport"]
    # the history (30 FPS, T frames) was the planner's history: the plan continues from its last frame
    history = np.load(OFFICIAL / "protocol" / capture["decoded"]["decoded_arrays_file"])["qpos_36_history"]
    assert np.linalg.norm(plan.qpos_36[0, :2] - history[-1, :2]) < 0.5


def test_sync_exchange_with_the_typed_client(planner, serve_pipe):
    history = stand_history(serve_pipe)
    with running_server(planner) as server, PlanClient(server.endpoint, timeout_s=20) as client:
        first = client.request(history, history_fps=30.0, tracker_frame=0, prompt="walk forward")
        second = client.request(history, history_fps=30.0, tracker_frame=100, buffer_remaining_frames=80)
        assert (first.plan_id, second.plan_id) == (0, 1)
        assert first.prompt == second.prompt == "walk forward"  # the session keeps its prompt
        assert second.request_tracker_frame == 100 and second.metadata["omg"]["new_plan"]
        assert client.last_plan_id == 1 and client.lost_plan_ids == []
        # 50 FPS history of any length is resampled to the model's 30 FPS
        third = client.request(stand_history(serve_pipe, 47), history_fps=50.0, tracker_frame=120, prompt="")
        assert third.prompt is None and third.metadata["realtime_condition"]["source"] == "none"
        # same history, same seed offset: plans are reproducible
        again = planner.plan(history.astype(np.float64), {"text": "walk forward"}, seed=first.metadata["omg"]["seed"])
        np.testing.assert_allclose(first.qpos_36, again.qpos, atol=1e-5)
        assert server.counters["plans"] == 3


def test_malformed_requests_get_error_replies_and_the_server_keeps_serving(planner, serve_pipe):
    history = stand_history(serve_pipe)
    good = RobotStateRequest(history, history_fps=30.0, tracker_frame=0, request_id="good")
    frame0, frame1 = good.to_message()
    header = json.loads(frame0)
    nan_history = history.copy()
    nan_history[2, 9] = np.inf
    cases = {
        "one frame": [frame0],
        "three frames": [frame0, frame1, b"x"],
        "not json": [b"{nope", frame1],
        "version 2": [json.dumps({**header, "version": 2}).encode(), frame1],
        "plan instead of request": list(
            MotionPlanChunk(history, fps=30, request_id="x", plan_id=0, request_tracker_frame=0).to_message()
        ),
        "missing history": list(encode_message(header, {})),
        "bad shape": list(encode_message(header, {"qpos_36_history": np.zeros((10, 35), np.float32)})),
        "non-finite": list(encode_message(header, {"qpos_36_history": nan_history})),
        "zip bomb": list(encode_message(header, {"qpos_36_history": np.zeros((400_000, 36), np.float32)})),
        "oversized": [frame0, np.random.default_rng(0).bytes(70_000)],
        "bad fps": [json.dumps({**header, "history_fps": 0.0}).encode(), frame1],
        "ill-typed frame": [json.dumps({**header, "tracker_frame": "ten"}).encode(), frame1],
        "unknown modality": list(
            RobotStateRequest(history, history_fps=30, tracker_frame=0, metadata={"condition_sequence": "video: x.mp4"})
            .to_message()
        ),
        "zero quaternion": list(encode_message(header, {"qpos_36_history": np.zeros((10, 36), np.float32)})),
        "missing audio file": list(
            RobotStateRequest(history, history_fps=30, tracker_frame=0, metadata={"condition_sequence": "audio: no.wav"})
            .to_message()
        ),
    }
    expected = {
        "one frame": "2 multipart frames, got 1",
        "three frames": "2 multipart frames, got 3",
        "version 2": "Unsupported realtime protocol version 2; expected 1",
        "plan instead of request": "Expected message kind robot_state_request, got motion_plan_chunk",
        "missing history": "robot_state_request payload is missing qpos_36_history",
        "bad shape": "qpos_36_history must have shape (T,36), got (10, 35)",
        "non-finite": "qpos_36_history contains non-finite values",
        "zip bomb": "over the limit",
        "oversized": "over the limit",
        "bad fps": "history_fps must be positive and finite, got 0.0",
        "ill-typed frame": "tracker_frame must be an integer",
        "unknown modality": "Unsupported condition sequence modality 'video'",
        "zero quaternion": "zero root quaternion",
        "missing audio file": "No such file or directory: 'no.wav'",
    }
    with running_server(planner, max_payload_bytes=64 * 1024, max_array_bytes=8 << 20) as server:
        for name, frames in cases.items():
            header_out, arrays = _exchange(server.endpoint, frames)
            assert header_out["kind"] == "error", name
            assert expected.get(name, "") in header_out["error"]["message"], (name, header_out["error"])
            assert arrays == {}
        with PlanClient(server.endpoint, timeout_s=20) as client:
            with pytest.raises(PlanServerError, match="no.wav"):
                client.request(history, history_fps=30, tracker_frame=0, metadata={"condition_sequence": "audio: no.wav"})
            plan = client.request(history, history_fps=30.0, tracker_frame=0)
        assert plan.plan_id == 0 and server.counters["errors"] >= len(cases)


def test_async_skips_the_frames_executed_while_planning(planner, serve_pipe):
    delay = 0.6
    slow = SlowPlanner(planner, delay)
    history = stand_history(serve_pipe)
    with running_server(slow, mode="async", replan_threshold_frames=40) as server:
        with PlanClient(server.endpoint, timeout_s=20) as client:
            first = client.request(history, history_fps=30.0, tracker_frame=0, prompt="walk forward")
            assert first.plan_id == 0 and first.metadata["omg"]["skipped_tracker_frames"] == 0  # it had to wait
            assert first.planning_latency_seconds >= delay
            # plenty buffered: the current plan again, nothing launched
            same = client.request(history, history_fps=30.0, tracker_frame=20, buffer_remaining_frames=80)
            assert same.plan_id == 0 and not same.metadata["omg"]["new_plan"]
            # at the threshold: a plan is launched from this history and the current one comes back at once
            began = time.perf_counter()
            launched = client.request(history, history_fps=30.0, tracker_frame=60, buffer_remaining_frames=40)
            assert time.perf_counter() - began < delay and launched.plan_id == 0
            assert launched.metadata["omg"]["planning"]
            time.sleep(delay + 0.3)
            # the tracker went on executing 25 frames (0.5 s at 50 Hz) while the planner worked
            ready = client.request(history, history_fps=30.0, tracker_frame=85, buffer_remaining_frames=15)
    assert ready.plan_id == 1 and ready.metadata["omg"]["new_plan"]
    omg = ready.metadata["omg"]
    assert omg["launch_tracker_frame"] == 60 and omg["skipped_tracker_frames"] == 25
    assert ready.request_tracker_frame == 85 and ready.planning_latency_seconds >= delay
    # the plan starts 0.5 s into what was planned from frame 60's history
    full = planner.plan(history.astype(np.float64), {"text": "walk forward"}, seed=omg["seed"])
    expected, _ = skip_plan(full.qpos, None, full.fps, 0.5)
    assert ready.qpos_36.shape == expected.shape == (45, 36)
    np.testing.assert_allclose(ready.qpos_36, expected, atol=1e-5)
    np.testing.assert_allclose(ready.qpos_36[0], full.qpos[15], atol=1e-5)  # 0.5 s = plan frame 15


def test_lost_plans_are_resent_and_ids_survive_a_restart(planner, serve_pipe):
    history = stand_history(serve_pipe)
    session = "fixed-session"
    with running_server(planner, mode="async") as server:
        with PlanClient(server.endpoint, timeout_s=20, session=session) as client:
            first = client.request(history, history_fps=30.0, tracker_frame=0)
            client.request(history, history_fps=30.0, tracker_frame=10, buffer_remaining_frames=10)  # launch plan 1
            deadline = time.monotonic() + 20
            while True:
                plan = client.request(history, history_fps=30.0, tracker_frame=12, buffer_remaining_frames=8)
                if plan.plan_id == 1 or time.monotonic() > deadline:
                    break
                time.sleep(0.05)
            assert (first.plan_id, plan.plan_id) == (0, 1)
            client.last_plan_id = 0  # the tracker never saw plan 1 (its reply was lost)
            resent = client.request(history, history_fps=30.0, tracker_frame=14, buffer_remaining_frames=90)
            assert resent.plan_id == 1 and resent.metadata["omg"]["resent"]
            assert resent.metadata["omg"]["lost_plan_ids"] == [1]
    # a new server (a restart): the session's ids go on from the client's last_plan_id
    with running_server(planner) as server, PlanClient(server.endpoint, timeout_s=20, session=session) as client:
        client.last_plan_id = 1
        after = client.request(history, history_fps=30.0, tracker_frame=20)
        assert after.plan_id == 2 and client.lost_plan_ids == []


def test_client_timeouts_are_bounded_and_recoverable(planner, serve_pipe):
    history = stand_history(serve_pipe)
    with PlanClient("tcp://127.0.0.1:9", timeout_s=0.2) as client:  # nothing listens there
        began = time.perf_counter()
        with pytest.raises(PlanTimeout):
            client.request(history, history_fps=30.0, tracker_frame=0)
        assert time.perf_counter() - began < 2.0
    slow = SlowPlanner(planner, 0.8)
    with running_server(slow) as server, PlanClient(server.endpoint, timeout_s=0.2) as client:
        with pytest.raises(PlanTimeout):
            client.request(history, history_fps=30.0, tracker_frame=0)
        # the same socket sends again; the late reply to the abandoned request is never mistaken for this one
        plan = client.request(history, history_fps=30.0, tracker_frame=5, timeout_s=20)
        assert plan.request_tracker_frame == 5 and plan.plan_id == 1
        assert client.lost_plan_ids == [0]  # plan 0 went to the abandoned request


def test_condition_sequence_metadata_and_server_default(planner, serve_pipe, tmp_path):
    clip = OFFICIAL / "condition_sequence" / "files" / "clip.wav"
    history = stand_history(serve_pipe)
    sequence = f"text[2]: walk forward | text+audio: dance+{clip}"
    with running_server(planner, condition_sequence="text: wave | text: bow") as server:
        with PlanClient(server.endpoint, timeout_s=20) as client:
            plans = [
                client.request(history, history_fps=30.0, tracker_frame=100 * i,
                               metadata={"condition_sequence": sequence, "condition_index": i, "tracker_fps": 50.0})
                for i in range(5)
            ]
            # the 2.5 s clip lasts two plans: chunks walk, walk, dance, dance; index 4 holds the last
            assert [p.prompt for p in plans] == ["walk forward", "walk forward", "dance", "dance", "dance"]
            condition = plans[4].metadata["realtime_condition"]
            assert condition["held_last_chunk"] and condition["index"] == 3 and condition["requested_index"] == 4
            # audio plays from the first request of its chunk: 100 tracker frames at 50 Hz = 60 audio frames at 30
            assert plans[2].metadata["realtime_condition"]["audio"]["start_frame"] == 0
            assert plans[3].metadata["realtime_condition"]["audio"]["start_frame"] == 60
            assert plans[4].metadata["realtime_condition"]["audio"]["start_frame"] == 120
            assert plans[2].metadata["omg"]["conditions"] == ["audio", "text"]
            assert plans[4].metadata["omg"]["conditions"] == ["text"]  # the clip has ended: silence
        with PlanClient(server.endpoint, timeout_s=20) as other:  # a new session walks the server's default
            prompts = [other.request(history, history_fps=30.0, tracker_frame=i).prompt for i in range(3)]
        assert prompts == ["wave", "bow", "bow"]


def test_sync_drops_requests_their_session_has_superseded(planner, serve_pipe):
    slow = SlowPlanner(planner, 0.5)
    started = threading.Event()

    class _Signalling:  # the SlowPlanner, telling the test when a plan has begun (no sleeps: the host may be loaded)
        def __getattr__(self, name):
            return getattr(slow, name)

        def plan(self, *args, **kwargs):
            started.set()
            return slow.plan(*args, **kwargs)

    history = stand_history(serve_pipe)
    meta = {"condition_session_id": "retrying"}
    with running_server(_Signalling()) as server:
        sockets = [_raw_socket(server.endpoint) for _ in range(3)]
        try:
            for index, socket in enumerate(sockets):  # a client that retried twice (new connection each time)
                request = RobotStateRequest(history, history_fps=30, tracker_frame=index, metadata=meta,
                                            request_id=f"try-{index}")
                socket.send_multipart(list(request.to_message()))
                if index == 0:
                    assert started.wait(30), "the first request was never planned"
                else:
                    time.sleep(0.05)  # the second is queued behind the first before the third arrives
            replies = [decode_message(*socket.recv_multipart()) for socket in sockets]
        finally:
            for socket in sockets:
                socket.close()
        kinds = [header["kind"] for header, _ in replies]
        # the first was being planned; the second waited and was superseded by the third: never planned
        assert kinds == ["motion_plan_chunk", "error", "motion_plan_chunk"]
        assert replies[1][0]["error"]["type"] == "Superseded"
        assert [replies[0][0]["plan_id"], replies[2][0]["plan_id"]] == [0, 1]
        assert server.counters["superseded"] == 1 and server.counters["plans"] == 2


def test_async_new_prompt_takes_effect_at_the_next_plan(planner, serve_pipe):
    history = stand_history(serve_pipe)
    with running_server(SlowPlanner(planner, 0.3), mode="async") as server:
        with PlanClient(server.endpoint, timeout_s=20) as client:
            first = client.request(history, history_fps=30.0, tracker_frame=0, prompt="walk forward")
            # plenty buffered, but a new prompt: a plan is launched at once, the current one comes back
            now = client.request(history, history_fps=30.0, tracker_frame=10, buffer_remaining_frames=89,
                                 prompt="turn around")
            assert now.plan_id == first.plan_id == 0 and now.metadata["omg"]["planning"]
            # a second change while that plan is computed: it is dropped and planned again
            client.request(history, history_fps=30.0, tracker_frame=12, buffer_remaining_frames=87, prompt="bow")
            deadline = time.monotonic() + 20
            plan = now
            while plan.plan_id == 0 and time.monotonic() < deadline:
                time.sleep(0.1)
                plan = client.request(history, history_fps=30.0, tracker_frame=20, buffer_remaining_frames=79)
        assert plan.plan_id == 1 and plan.prompt == "bow"  # the first relaunch ("turn around") was discarded
        assert plan.metadata["omg"]["skipped_tracker_frames"] == 8
        assert server.counters["discarded"] == 1


def test_a_stale_reply_never_blocks_poll(planner, serve_pipe):
    import threading

    history = stand_history(serve_pipe)
    with running_server(SlowPlanner(planner, 0.6)) as server, PlanClient(server.endpoint, timeout_s=0.1) as client:
        with pytest.raises(PlanTimeout):
            client.request(history, history_fps=30.0, tracker_frame=0)  # its reply comes ~0.5 s later
        client.begin(client.build(history, history_fps=30.0, tracker_frame=1))
        results: list = []

        def poll_until_plan() -> None:
            deadline = time.monotonic() + 15
            while time.monotonic() < deadline:
                began = time.monotonic()
                plan = client.poll(timeout_s=0.05)  # the stale reply shows up as readable here
                results.append(time.monotonic() - began)
                if plan is not None:
                    results.append(plan)
                    return

        thread = threading.Thread(target=poll_until_plan, daemon=True)
        thread.start()
        thread.join(20)
        assert not thread.is_alive(), "poll blocked on a stale reply"
        assert isinstance(results[-1], MotionPlanChunk) and results[-1].request_tracker_frame == 1
        assert max(t for t in results[:-1]) < 1.0
