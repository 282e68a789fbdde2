"""Realtime protocol v1 against the official fixtures: decode, encode (byte-compatible), validation messages."""

from __future__ import annotations

import io
import json
import os
import re
import zipfile
from pathlib import Path

import numpy as np
import pytest

from omg_core.serve.protocol import (
    KIND_ERROR,
    DecodeLimits,
    MissingArrayError,
    MotionPlanChunk,
    PlanServerError,
    ProtocolError,
    RobotStateRequest,
    decode_message,
    decode_reply,
    encode_error,
    encode_message,
)

PROTOCOL = Path(os.environ.get("OMG_SHARED", Path(__file__).resolve().parents[2] / "shared")) / "official" / "protocol"


@pytest.fixture(scope="module")
def messages() -> dict:
    if not PROTOCOL.is_dir():
        pytest.skip(f"official protocol fixtures not found at {PROTOCOL}")
    return json.loads((PROTOCOL / "protocol_messages.json").read_text())


def _fixture_messages(messages: dict) -> list[tuple[str, dict]]:
    found = list(messages["messages"].items())
    capture = messages.get("wire_capture", {})
    found += [(f"wire_{side}", capture[side]) for side in ("request", "reply") if side in capture]
    return found


def _frames(entry: dict) -> tuple[bytes, bytes]:
    return (PROTOCOL / entry["frame0_file"]).read_bytes(), (PROTOCOL / entry["frame1_file"]).read_bytes()


def _members(payload: bytes) -> dict[str, bytes]:
    with zipfile.ZipFile(io.BytesIO(payload)) as archive:
        return {name: archive.read(name) for name in archive.namelist()}


def test_every_fixture_message_decodes_and_reencodes_byte_for_byte(messages):
    checked = 0
    for name, entry in _fixture_messages(messages):
        frame0, frame1 = _frames(entry)
        header, arrays = decode_message(frame0, frame1)
        assert header == entry["decoded"]["header"], name
        # the base64 copies are the same frames
        import base64

        assert base64.b64decode(entry["frame0_header_b64"]) == frame0
        assert base64.b64decode(entry["frame1_payload_b64"]) == frame1
        expected = np.load(PROTOCOL / entry["decoded"]["decoded_arrays_file"], allow_pickle=False)
        assert sorted(arrays) == sorted(expected.files), name
        for key in expected.files:
            assert arrays[key].dtype == expected[key].dtype and np.array_equal(arrays[key], expected[key]), (name, key)
            described = entry["decoded"]["arrays"][key]
            assert list(arrays[key].shape) == described["shape"] and arrays[key].dtype.str == described["dtype"]
        encoded0, encoded1 = encode_message(header, arrays)
        assert encoded0 == frame0, name  # sorted keys, compact separators: the same bytes
        assert _members(encoded1) == _members(frame1), name  # the same .npy members (zip framing aside)
        kind = header.get("kind")
        if kind == "robot_state_request":
            request = RobotStateRequest.from_message(header, arrays)
            assert request.request_id == entry.get("from_message_request_id", header["request_id"])
            typed0, typed1 = request.to_message(created_time=header["created_time"])
            assert typed0 == frame0 and _members(typed1) == _members(frame1)
        elif kind == "motion_plan_chunk":
            plan = MotionPlanChunk.from_message(header, arrays)
            assert plan.request_id == header["request_id"] and plan.plan_id == header["plan_id"]
            typed0, typed1 = plan.to_message(created_time=header["created_time"])
            assert typed0 == frame0 and _members(typed1) == _members(frame1)
        checked += 1
    assert checked >= 5


def test_generic_message_keeps_numpy_values_as_json(messages):
    entry = messages["messages"]["encode_message_generic"]
    header = entry["decoded"]["header"]
    arrays = dict(np.load(PROTOCOL / entry["decoded"]["decoded_arrays_file"]))
    as_numpy = {key: (np.asarray(value) if isinstance(value, list) and None not in value else value)
                for key, value in header.items()}
    frame0, _ = encode_message(as_numpy, arrays)
    assert frame0 == _frames(entry)[0]


def _shape(message: str) -> tuple[int, ...]:
    return tuple(int(v) for v in re.findall(r"\(([^)]*)\)", message)[-1].replace(" ", "").split(",") if v)


def _number(message: str) -> float:
    return float(re.findall(r"-?\d+(?:\.\d+)?", message)[-1])


def _request_message(**header_updates) -> tuple[dict, dict]:
    request = RobotStateRequest(np.zeros((10, 36), np.float32), history_fps=30.0, tracker_frame=0, request_id="r")
    header = {**request.header(), **header_updates}
    return header, {"qpos_36_history": request.qpos_36_history}


def _plan_message(**header_updates) -> tuple[dict, dict]:
    plan = MotionPlanChunk(np.zeros((60, 36), np.float32), fps=30.0, request_id="r", plan_id=0, request_tracker_frame=0)
    return {**plan.header(), **header_updates}, {"qpos_36": plan.qpos_36}


def _raise_case(name: str, message: str) -> None:
    """Reproduce the official error case ``name`` (values read from its message, so any fixture set works)."""
    history = np.zeros((10, 36), np.float32)
    if name.startswith("decode_"):
        header, arrays = _request_message()
        if "missing" in name:
            header.pop("version")
        else:
            header["version"] = int(_number(message.split(";")[0]))
        decode_message(*encode_message(header, arrays))
    elif name == "request_from_plan_message":
        RobotStateRequest.from_message(*_plan_message())
    elif name == "plan_from_request_message":
        MotionPlanChunk.from_message(*_request_message())
    elif name == "request_missing_history":
        header, _ = _request_message()
        RobotStateRequest.from_message(header, {})
    elif name == "request_bad_shape":
        RobotStateRequest(np.zeros(_shape(message), np.float32), history_fps=30.0, tracker_frame=0)
    elif name == "request_empty":
        RobotStateRequest(np.zeros((0, 36), np.float32), history_fps=30.0, tracker_frame=0)
    elif name == "request_nan":
        history[3, 5] = np.nan
        RobotStateRequest(history, history_fps=30.0, tracker_frame=0)
    elif name == "request_fps_zero":
        RobotStateRequest(history, history_fps=_number(message), tracker_frame=0)
    elif name == "request_negative_tracker_frame":
        RobotStateRequest(history, history_fps=30.0, tracker_frame=int(_number(message)))
    elif name == "request_negative_buffer":
        RobotStateRequest(history, history_fps=30.0, tracker_frame=0, buffer_remaining_frames=int(_number(message)))
    elif name == "plan_negative_plan_id":
        MotionPlanChunk(np.zeros((60, 36)), fps=30.0, request_id="r", plan_id=int(_number(message)), request_tracker_frame=0)
    elif name == "plan_features_frame_mismatch":
        features_shape, qpos_shape = [tuple(int(v) for v in m.split(",")) for m in re.findall(r"\((\d+, ?\d+)\)", message)]
        MotionPlanChunk(
            np.zeros(qpos_shape), fps=30.0, request_id="r", plan_id=0, request_tracker_frame=0,
            motion_features=np.zeros(features_shape),
        )
    elif name == "plan_negative_latency":
        MotionPlanChunk(
            np.zeros((60, 36)), fps=30.0, request_id="r", plan_id=0, request_tracker_frame=0,
            planning_latency_seconds=_number(message),
        )
    else:
        raise AssertionError(f"no reproduction for official error case {name!r}")


def test_official_validation_errors_have_the_official_messages(messages):
    cases = {k: v for k, v in messages["errors"].items() if "error_message" in v}
    assert len(cases) >= 10
    for name, case in cases.items():
        expected_type = {"ValueError": ValueError, "KeyError": KeyError}[case["error_type"]]
        with pytest.raises(expected_type) as caught:
            _raise_case(name, case["error_message"])
        assert isinstance(caught.value, ProtocolError), name
        assert str(caught.value) == case["error_message"], name
    gets_uuid = messages["errors"].get("plan_empty_request_id_gets_uuid")
    if gets_uuid is not None:
        plan = MotionPlanChunk(np.zeros((5, 36)), fps=30.0, request_id="", plan_id=0, request_tracker_frame=0)
        assert len(plan.request_id) == gets_uuid["request_id_len"]
        assert len(RobotStateRequest(np.zeros((1, 36)), history_fps=30, tracker_frame=0).request_id) == 32


@pytest.mark.parametrize(
    ("field", "value", "text"),
    [
        ("history_fps", "30", "history_fps must be a number"),
        ("tracker_frame", 2.5, "tracker_frame must be an integer"),
        ("tracker_frame", True, "tracker_frame must be an integer"),
        ("buffer_remaining_frames", None, "buffer_remaining_frames must be an integer"),
        ("last_plan_id", "7", "last_plan_id must be an integer"),
        ("prompt", 3, "prompt must be a string"),
        ("metadata", [1], "metadata must be a JSON object"),
    ],
)
def test_ill_typed_header_fields_are_refused(field, value, text):
    header, arrays = _request_message(**{field: value})
    with pytest.raises(ProtocolError, match=text):
        RobotStateRequest.from_message(header, arrays)


def test_missing_header_fields_are_named():
    for field in ("history_fps", "tracker_frame", "request_id"):
        header, arrays = _request_message()
        header.pop(field)
        with pytest.raises(ProtocolError, match=f"missing '{field}'"):
            RobotStateRequest.from_message(header, arrays)
    assert issubclass(MissingArrayError, KeyError)


def test_decoding_is_bounded_before_anything_is_allocated():
    header, _ = _request_message()
    big = np.zeros((200_000, 36), np.float32)  # 28.8 MB of zeros compresses to ~30 kB: a small zip bomb
    frame0, frame1 = encode_message(header, {"qpos_36_history": big})
    assert len(frame1) < 100_000
    with pytest.raises(ProtocolError, match="unpack to .* over the limit"):
        decode_message(frame0, frame1, DecodeLimits(max_array_bytes=1 << 20))
    with pytest.raises(ProtocolError, match="payload frame is .* over the limit"):
        decode_message(frame0, frame1, DecodeLimits(max_payload_bytes=1024))
    with pytest.raises(ProtocolError, match="header frame is .* over the limit"):
        decode_message(b" " * 2048 + frame0, frame1, DecodeLimits(max_header_bytes=1024))
    many = {f"a{i}": np.zeros(1) for i in range(20)}
    with pytest.raises(ProtocolError, match="20 arrays"):
        decode_message(*encode_message(header, many))
    # a member that lies about its size, a truncated archive, not a zip, object arrays
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        archive.writestr("qpos_36_history.npy", _npy_header(big))
    with pytest.raises(ProtocolError, match="declares shape"):
        decode_message(frame0, buffer.getvalue())
    with pytest.raises(ProtocolError, match="not an .npz archive"):
        decode_message(frame0, b"PK\x03\x04garbage")
    objects = io.BytesIO()
    np.save(objects, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        archive.writestr("x.npy", objects.getvalue())
    with pytest.raises(ProtocolError, match="objects are not allowed"):
        decode_message(frame0, buffer.getvalue())
    for bad in (b"\xff\xfe", b"[1, 2]", b"{" * 100_000):
        with pytest.raises(ProtocolError):
            decode_message(bad, frame1)


def _npy_header(array: np.ndarray) -> bytes:
    out = io.BytesIO()
    np.lib.format.write_array_header_1_0(out, np.lib.format.header_data_from_array_1_0(array))
    return out.getvalue() + b"\x00" * 16  # claims 28.8 MB, stores 16 bytes


def test_error_reply_round_trip():
    frames = encode_error("req-1", "ProtocolError", "qpos_36_history is empty")
    header, arrays = decode_message(*frames)
    assert header["kind"] == KIND_ERROR and header["version"] == 1 and arrays == {}
    with pytest.raises(PlanServerError) as caught:
        decode_reply(list(frames))
    assert caught.value.error_type == "ProtocolError" and caught.value.request_id == "req-1"
    assert "qpos_36_history is empty" in str(caught.value)
    with pytest.raises(ProtocolError, match="2 multipart frames, got 1"):
        decode_reply([frames[0]])
