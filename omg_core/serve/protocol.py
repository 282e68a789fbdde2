"""The realtime planning wire protocol, version 1 (byte-compatible with the official OMG release).

A message is **two ZeroMQ frames**:

* frame 0: the header, UTF-8 JSON written with sorted keys and compact separators
  (``json.dumps(header, sort_keys=True, separators=(",", ":"))``), numpy values as lists / scalars;
* frame 1: the arrays, ``np.savez_compressed`` bytes, read back with ``allow_pickle=False``.

Every header carries ``version`` (1) and ``kind``. A tracker sends a
``robot_state_request`` (header ``created_time, request_id, history_fps,
tracker_frame, buffer_remaining_frames, last_plan_id, prompt, metadata``;
array ``qpos_36_history (T,36) float32``); the planner answers with one
``motion_plan_chunk`` carrying the same ``request_id`` (header ``created_time,
request_id, plan_id, request_tracker_frame, fps, planning_latency_seconds,
prompt, metadata``; arrays ``qpos_36 (T,36) float32``, optional
``motion_features (T,F) float32``).

Our addition: when a request cannot be planned, the server answers with an
``error`` message (header ``request_id``, ``error: {type, message}``, empty
payload) instead of dropping it, so a REQ client never waits forever. The
official client rejects it with ``Expected message kind motion_plan_chunk,
got error``; :class:`omg_core.serve.PlanClient` raises :class:`PlanServerError`.

Decoding an untrusted message is bounded: the payload's size, the declared
uncompressed size of every array and the number of arrays are checked before
anything is allocated (:class:`DecodeLimits`), so a zip bomb is an error, not
an out-of-memory. Validation errors use the official messages.
"""

from __future__ import annotations

import io
import json
import math
import time
import uuid
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from omg_core.errors import OMGError

__all__ = [
    "KIND_ERROR",
    "KIND_MOTION_PLAN_CHUNK",
    "KIND_ROBOT_STATE_REQUEST",
    "MESSAGE_VERSION",
    "DecodeLimits",
    "MissingArrayError",
    "MotionPlanChunk",
    "PlanServerError",
    "ProtocolError",
    "RobotStateRequest",
    "decode_message",
    "encode_error",
    "encode_message",
    "jsonable",
]

MESSAGE_VERSION = 1
KIND_ROBOT_STATE_REQUEST = "robot_state_request"
KIND_MOTION_PLAN_CHUNK = "motion_plan_chunk"
KIND_ERROR = "error"
QPOS_DIM = 36


class ProtocolError(OMGError, ValueError):
    """A message does not follow protocol v1 (the text is what the error reply carries)."""


class MissingArrayError(KeyError, ProtocolError):
    """A message lacks a required array (a KeyError, as in the official decoder)."""


class PlanServerError(OMGError, RuntimeError):
    """The server answered a request with an ``error`` message."""

    def __init__(self, error_type: str, message: str, request_id: str | None = None) -> None:
        super().__init__(f"{error_type}: {message}")
        self.error_type = error_type
        self.message = message
        self.request_id = request_id


@dataclass(frozen=True)
class DecodeLimits:
    """Bounds on one decoded message (defaults fit a minute of 30 FPS history many times over).

    max_header_bytes: frame 0 size; max_payload_bytes: frame 1 size (compressed);
    max_array_bytes: total uncompressed bytes of all arrays; max_arrays: arrays per message.
    """

    max_header_bytes: int = 1 << 20
    max_payload_bytes: int = 16 << 20
    max_array_bytes: int = 64 << 20
    max_arrays: int = 16

    def __post_init__(self) -> None:
        for name in ("max_header_bytes", "max_payload_bytes", "max_array_bytes", "max_arrays"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ProtocolError(f"DecodeLimits.{name} must be a positive int, got {value!r}")


# --------------------------------------------------------------------------- encoding


def jsonable(value: Any) -> Any:
    """``value`` with numpy arrays / scalars turned into lists / Python scalars (mappings, lists, tuples recursed)."""
    if isinstance(value, Mapping):
        return {str(key): jsonable(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(item) for item in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


def encode_message(header: Mapping[str, Any], arrays: Mapping[str, Any] | None = None) -> tuple[bytes, bytes]:
    """``(frame0, frame1)``: the JSON header and the ``np.savez_compressed`` payload."""
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **{str(name): np.asarray(array) for name, array in (arrays or {}).items()})
    text = json.dumps(jsonable(dict(header)), sort_keys=True, separators=(",", ":"))
    return text.encode("utf-8"), buffer.getvalue()


def encode_error(request_id: str | None, error_type: str, message: str) -> tuple[bytes, bytes]:
    """An ``error`` reply (our extension): the failed request's id and what went wrong."""
    header = {
        "version": MESSAGE_VERSION,
        "kind": KIND_ERROR,
        "created_time": time.time(),
        "request_id": request_id,
        "error": {"type": str(error_type), "message": str(message)},
    }
    return encode_message(header)


def _read_header(header_bytes: bytes, limits: DecodeLimits) -> dict[str, Any]:
    if len(header_bytes) > limits.max_header_bytes:
        raise ProtocolError(f"header frame is {len(header_bytes)} bytes, over the limit of {limits.max_header_bytes}")
    try:
        header = json.loads(bytes(header_bytes).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise ProtocolError(f"header frame is not UTF-8 JSON: {exc}") from None
    if not isinstance(header, dict):
        raise ProtocolError(f"header frame must be a JSON object, got {type(header).__name__}")
    return header


def _check_version(header: Mapping[str, Any]) -> None:
    raw = header.get("version", -1)
    if isinstance(raw, bool) or not isinstance(raw, (int, float, str)):
        raise ProtocolError(f"Unsupported realtime protocol version {raw!r}; expected {MESSAGE_VERSION}")
    try:
        version = int(raw)
    except (TypeError, ValueError):
        raise ProtocolError(f"Unsupported realtime protocol version {raw!r}; expected {MESSAGE_VERSION}") from None
    if version != MESSAGE_VERSION:
        raise ProtocolError(f"Unsupported realtime protocol version {version}; expected {MESSAGE_VERSION}")


def _read_arrays(payload_bytes: bytes, limits: DecodeLimits) -> dict[str, np.ndarray]:
    if len(payload_bytes) > limits.max_payload_bytes:
        raise ProtocolError(
            f"payload frame is {len(payload_bytes)} bytes, over the limit of {limits.max_payload_bytes}"
        )
    try:
        archive = zipfile.ZipFile(io.BytesIO(payload_bytes))
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise ProtocolError(f"payload frame is not an .npz archive: {exc}") from None
    arrays: dict[str, np.ndarray] = {}
    with archive:
        members = archive.infolist()
        if len(members) > limits.max_arrays:
            raise ProtocolError(f"payload holds {len(members)} arrays, over the limit of {limits.max_arrays}")
        declared = sum(member.file_size for member in members)
        if declared > limits.max_array_bytes:
            raise ProtocolError(
                f"payload arrays unpack to {declared} bytes, over the limit of {limits.max_array_bytes}"
            )
        for member in members:
            name = member.filename[:-4] if member.filename.endswith(".npy") else member.filename
            try:
                with archive.open(member) as handle:
                    version = np.lib.format.read_magic(handle)
                    read_header = (
                        np.lib.format.read_array_header_1_0
                        if version == (1, 0)
                        else np.lib.format.read_array_header_2_0
                    )
                    shape, _, dtype = read_header(handle)
                    if dtype.hasobject:
                        raise ProtocolError(f"payload array {name!r} has dtype {dtype} (objects are not allowed)")
                    nbytes = math.prod(shape) * dtype.itemsize
                    if nbytes > member.file_size:
                        raise ProtocolError(
                            f"payload array {name!r} declares shape {shape} ({nbytes} bytes) but stores "
                            f"{member.file_size} bytes"
                        )
                with archive.open(member) as handle:
                    arrays[name] = np.lib.format.read_array(handle, allow_pickle=False)
            except ProtocolError:
                raise
            except Exception as exc:  # corrupt member: CRC, truncated stream, bad .npy header
                raise ProtocolError(f"payload array {name!r} cannot be read: {type(exc).__name__}: {exc}") from None
    return arrays


def decode_message(
    header_bytes: bytes, payload_bytes: bytes, limits: DecodeLimits | None = None
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """``(header, arrays)`` of one message; raises :class:`ProtocolError` for anything not protocol v1."""
    limits = limits or DecodeLimits()
    header = _read_header(header_bytes, limits)
    _check_version(header)
    return header, _read_arrays(payload_bytes, limits)


# --------------------------------------------------------------------------- field checks (official messages)


def _qpos_36(value: Any, *, name: str) -> np.ndarray:
    try:
        qpos = np.asarray(value, dtype=np.float32)
    except (TypeError, ValueError) as exc:
        raise ProtocolError(f"{name} must be a numeric array of shape (T,{QPOS_DIM}): {exc}") from None
    if qpos.ndim != 2 or qpos.shape[1] != QPOS_DIM:
        raise ProtocolError(f"{name} must have shape (T,{QPOS_DIM}), got {qpos.shape}")
    if qpos.shape[0] <= 0:
        raise ProtocolError(f"{name} is empty")
    if not np.isfinite(qpos).all():
        raise ProtocolError(f"{name} contains non-finite values")
    return qpos


def _number(value: Any, *, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ProtocolError(f"{name} must be a number, got {type(value).__name__} {value!r:.40}")
    return float(value)


def _positive_fps(value: Any, *, name: str) -> float:
    fps = _number(value, name=name)
    if not math.isfinite(fps) or fps <= 0.0:
        raise ProtocolError(f"{name} must be positive and finite, got {value}")
    return fps


def _integer(value: Any, *, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ProtocolError(f"{name} must be an integer, got {type(value).__name__} {value!r:.40}")
    if isinstance(value, (float, np.floating)) and not (math.isfinite(value) and float(value).is_integer()):
        raise ProtocolError(f"{name} must be an integer, got {value!r}")
    return int(value)


def _non_negative(value: Any, *, name: str) -> int:
    out = _integer(value, name=name)
    if out < 0:
        raise ProtocolError(f"{name} must be non-negative, got {value}")
    return out


def _request_id(value: Any) -> str:
    if value is None or str(value).strip() == "":
        return uuid.uuid4().hex
    if not isinstance(value, (str, int)) or isinstance(value, bool):
        raise ProtocolError(f"request_id must be a string, got {type(value).__name__}")
    return str(value)


def _prompt(value: Any) -> str | None:
    if value is not None and not isinstance(value, str):
        raise ProtocolError(f"prompt must be a string or null, got {type(value).__name__}")
    return value


def _metadata(value: Any) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ProtocolError(f"metadata must be a JSON object, got {type(value).__name__}")
    return dict(value)


def _require(header: Mapping[str, Any], key: str, kind: str) -> Any:
    if key not in header:
        raise ProtocolError(f"{kind} header is missing {key!r}")
    return header[key]


def _check_kind(header: Mapping[str, Any], expected: str) -> None:
    if header.get("kind") != expected:
        raise ProtocolError(f"Expected message kind {expected}, got {header.get('kind')}")


# --------------------------------------------------------------------------- messages


@dataclass(frozen=True)
class RobotStateRequest:
    """What a tracker tells the planner: its recent motion and where it is in its reference buffer.

    qpos_36_history: (T,36) float32 executed motion (root xyz, root quat wxyz, 29 joints), oldest first.
    history_fps:     frame rate of that history.
    tracker_frame:   the tracker's frame counter (at its own rate, ``metadata.tracker_fps``, 50 by default).
    buffer_remaining_frames: tracker frames still buffered from earlier plans.
    request_id:      echoed by the reply (a uuid4 hex when empty).
    last_plan_id:    the newest plan id the tracker received (None before the first).
    prompt:          a text prompt for the next plan (None: keep the conditions).
    metadata:        free-form JSON; the official ``condition_sequence`` keys select conditions.
    """

    qpos_36_history: np.ndarray
    history_fps: float
    tracker_frame: int
    buffer_remaining_frames: int = 0
    request_id: str | None = None
    last_plan_id: int | None = None
    prompt: str | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        setattr_ = object.__setattr__
        setattr_(self, "qpos_36_history", _qpos_36(self.qpos_36_history, name="qpos_36_history"))
        setattr_(self, "history_fps", _positive_fps(self.history_fps, name="history_fps"))
        setattr_(self, "tracker_frame", _non_negative(self.tracker_frame, name="tracker_frame"))
        setattr_(
            self,
            "buffer_remaining_frames",
            _non_negative(self.buffer_remaining_frames, name="buffer_remaining_frames"),
        )
        setattr_(self, "request_id", _request_id(self.request_id))
        if self.last_plan_id is not None:
            setattr_(self, "last_plan_id", _integer(self.last_plan_id, name="last_plan_id"))
        setattr_(self, "prompt", _prompt(self.prompt))
        setattr_(self, "metadata", _metadata(self.metadata))

    def header(self, created_time: float | None = None) -> dict[str, Any]:
        return {
            "version": MESSAGE_VERSION,
            "kind": KIND_ROBOT_STATE_REQUEST,
            "created_time": time.time() if created_time is None else float(created_time),
            "request_id": self.request_id,
            "history_fps": self.history_fps,
            "tracker_frame": self.tracker_frame,
            "buffer_remaining_frames": self.buffer_remaining_frames,
            "last_plan_id": self.last_plan_id,
            "prompt": self.prompt,
            "metadata": self.metadata,
        }

    def to_message(self, created_time: float | None = None) -> tuple[bytes, bytes]:
        return encode_message(self.header(created_time), {"qpos_36_history": self.qpos_36_history})

    @classmethod
    def from_message(cls, header: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> RobotStateRequest:
        _check_kind(header, KIND_ROBOT_STATE_REQUEST)
        if "qpos_36_history" not in arrays:
            raise MissingArrayError("robot_state_request payload is missing qpos_36_history")
        kind = KIND_ROBOT_STATE_REQUEST
        return cls(
            qpos_36_history=arrays["qpos_36_history"],
            history_fps=_require(header, "history_fps", kind),
            tracker_frame=_require(header, "tracker_frame", kind),
            buffer_remaining_frames=header.get("buffer_remaining_frames", 0),
            request_id=_require(header, "request_id", kind),
            last_plan_id=header.get("last_plan_id"),
            prompt=header.get("prompt"),
            metadata=_metadata(header.get("metadata")),
        )

    @classmethod
    def decode(cls, frames: list[bytes], limits: DecodeLimits | None = None) -> RobotStateRequest:
        header, arrays = decode_message(*_two_frames(frames), limits=limits)
        return cls.from_message(header, arrays)


@dataclass(frozen=True)
class MotionPlanChunk:
    """A plan: ``qpos_36`` (T,36) at ``fps`` starting at the tracker frame ``request_tracker_frame``.

    plan_id increases with every new plan a session receives; ``motion_features``
    (T,F) are the model's features when the server sends them.
    """

    qpos_36: np.ndarray
    fps: float
    request_id: str
    plan_id: int
    request_tracker_frame: int
    motion_features: np.ndarray | None = None
    planning_latency_seconds: float = 0.0
    prompt: str | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        setattr_ = object.__setattr__
        setattr_(self, "qpos_36", _qpos_36(self.qpos_36, name="qpos_36"))
        setattr_(self, "fps", _positive_fps(self.fps, name="fps"))
        setattr_(self, "request_id", _request_id(self.request_id))
        plan_id = _integer(self.plan_id, name="plan_id")
        if plan_id < 0:
            raise ProtocolError(f"plan_id must be non-negative, got {plan_id}")
        setattr_(self, "plan_id", plan_id)
        setattr_(
            self, "request_tracker_frame", _non_negative(self.request_tracker_frame, name="request_tracker_frame")
        )
        latency = _number(self.planning_latency_seconds, name="planning_latency_seconds")
        if not math.isfinite(latency) or latency < 0.0:
            raise ProtocolError(f"planning_latency_seconds must be non-negative and finite, got {latency}")
        setattr_(self, "planning_latency_seconds", latency)
        if self.motion_features is not None:
            features = np.asarray(self.motion_features, dtype=np.float32)
            if features.ndim != 2 or features.shape[0] != self.qpos_36.shape[0]:
                raise ProtocolError(
                    "motion_features must have shape (T,F) matching qpos_36 frames, "
                    f"got {features.shape} for qpos {self.qpos_36.shape}"
                )
            if not np.isfinite(features).all():
                raise ProtocolError("motion_features contains non-finite values")
            setattr_(self, "motion_features", features)
        setattr_(self, "prompt", _prompt(self.prompt))
        setattr_(self, "metadata", _metadata(self.metadata))

    def header(self, created_time: float | None = None) -> dict[str, Any]:
        return {
            "version": MESSAGE_VERSION,
            "kind": KIND_MOTION_PLAN_CHUNK,
            "created_time": time.time() if created_time is None else float(created_time),
            "request_id": self.request_id,
            "plan_id": self.plan_id,
            "request_tracker_frame": self.request_tracker_frame,
            "fps": self.fps,
            "planning_latency_seconds": self.planning_latency_seconds,
            "prompt": self.prompt,
            "metadata": self.metadata,
        }

    def to_message(self, created_time: float | None = None) -> tuple[bytes, bytes]:
        arrays: dict[str, np.ndarray] = {"qpos_36": self.qpos_36}
        if self.motion_features is not None:
            arrays["motion_features"] = self.motion_features
        return encode_message(self.header(created_time), arrays)

    @property
    def duration(self) -> float:
        return self.qpos_36.shape[0] / self.fps

    @classmethod
    def from_message(cls, header: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> MotionPlanChunk:
        _check_kind(header, KIND_MOTION_PLAN_CHUNK)
        if "qpos_36" not in arrays:
            raise MissingArrayError("motion_plan_chunk payload is missing qpos_36")
        kind = KIND_MOTION_PLAN_CHUNK
        return cls(
            qpos_36=arrays["qpos_36"],
            motion_features=arrays.get("motion_features"),
            fps=_require(header, "fps", kind),
            request_id=_require(header, "request_id", kind),
            plan_id=_require(header, "plan_id", kind),
            request_tracker_frame=_require(header, "request_tracker_frame", kind),
            planning_latency_seconds=header.get("planning_latency_seconds", 0.0),
            prompt=header.get("prompt"),
            metadata=_metadata(header.get("metadata")),
        )


def _two_frames(frames: list[bytes]) -> tuple[bytes, bytes]:
    if len(frames) != 2:
        raise ProtocolError(f"Realtime protocol expects 2 multipart frames, got {len(frames)}")
    return bytes(frames[0]), bytes(frames[1])


def decode_reply(frames: list[bytes], limits: DecodeLimits | None = None) -> MotionPlanChunk:
    """A reply's frames -> the plan; an ``error`` reply raises :class:`PlanServerError`."""
    header, arrays = decode_message(*_two_frames(frames), limits=limits)
    if header.get("kind") == KIND_ERROR:
        error = header.get("error") if isinstance(header.get("error"), Mapping) else {}
        raise PlanServerError(
            str(error.get("type", "Error")), str(error.get("message", "")), request_id=header.get("request_id")
        )
    return MotionPlanChunk.from_message(header, arrays)
