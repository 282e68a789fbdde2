"""What the server plans with: a :class:`Planner` (one plan from a history and conditions) and its config.

:class:`PipelinePlanner` plans with an :class:`omg_core.OMG` pipeline through its
public streaming API (one plan per call: seam blending, guidance and the
sampler's accelerations are the pipeline's). Anything with the same three
attributes and ``plan()`` can stand in (tests slow one down to check the
async server's latency compensation).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from omg_core.errors import ConfigError
from omg_core.serve.protocol import DecodeLimits

__all__ = ["DEFAULT_BIND", "PipelinePlanner", "Planner", "PlanOutput", "ServeConfig", "SlowPlanner"]

DEFAULT_BIND = "tcp://127.0.0.1:5555"


class ServeConfig(BaseModel):
    """How ``omg serve`` answers requests. Defaults: loopback, sync, the official bridge's settings."""

    model_config = ConfigDict(extra="forbid")

    mode: Literal["sync", "async"] = Field("sync", description="sync: plan every request; async: plan ahead")
    bind: str = Field(DEFAULT_BIND, description="ZeroMQ endpoint; loopback unless you bind elsewhere")
    steps: int | None = Field(None, ge=1, le=1000, description="denoising steps per plan (None: the sampler's)")
    seed: int = Field(0, description="seed of plan 0 of a session; plan k uses seed + k")
    guidance: str | float | None = Field(None, description="CFG: a scale or 'text=3,audio=1.5' (None: model's)")
    tracker_fps: float = Field(50.0, gt=0, description="tracker frame rate when a request's metadata omits it")
    replan_threshold_frames: int = Field(
        40, ge=0, description="async: replan when a request reports this many buffered tracker frames or fewer"
    )
    include_motion_features: bool = Field(False, description="send the plan's 125-D features too")
    condition_sequence: str | None = Field(
        None, description="conditions for requests without metadata.condition_sequence or prompt (plan k: chunk k)"
    )
    text: str | None = Field(None, description="default prompt for requests that bring no conditions")
    prompt_modality: str = Field("text", description="the modality a request's prompt conditions")
    audio_fps: float = Field(30.0, gt=0, description="audio feature rate of condition sequences")
    audio_type: Literal["audio", "feature"] = "audio"
    audio_step_frames: int | None = Field(None, ge=1, description="audio frames advanced per repeated chunk")
    media_root: Path | None = Field(
        None, description="relative paths in condition sequences are read from here (default: working directory)"
    )
    max_payload_bytes: int = Field(16 << 20, ge=1024, description="largest request payload answered (compressed)")
    max_array_bytes: int = Field(64 << 20, ge=1024, description="largest uncompressed request arrays")
    max_history_frames: int = Field(3000, ge=1, description="longest qpos_36_history accepted")
    max_pending: int = Field(64, ge=1, description="requests waiting for the planner before 'busy' errors")
    max_sessions: int = Field(1024, ge=1, description="sessions remembered (least recently seen dropped first)")
    max_sequences: int = Field(32, ge=1, description="loaded condition sequences kept per server")

    @field_validator("bind")
    @classmethod
    def _bind_is_endpoint(cls, value: str) -> str:
        if "://" not in value:
            raise ValueError(f"bind must be a ZeroMQ endpoint such as {DEFAULT_BIND}, got {value!r}")
        return value

    @property
    def limits(self) -> DecodeLimits:
        return DecodeLimits(max_payload_bytes=self.max_payload_bytes, max_array_bytes=self.max_array_bytes)


@dataclass
class PlanOutput:
    """One plan: ``qpos`` (H,36) float32 world frame at ``fps``, ``features`` (H,125) or None."""

    qpos: np.ndarray
    features: np.ndarray | None
    fps: float
    conditions: list[str] = field(default_factory=list)
    stats: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0


@runtime_checkable
class Planner(Protocol):
    fps: float
    history_len: int
    modalities: list[str]

    def plan(self, history_qpos: np.ndarray, inputs: dict[str, Any], *, seed: int) -> PlanOutput:
        """One plan continuing ``history_qpos`` (L,36) at ``fps`` under ``inputs`` ({modality: raw})."""
        ...


class PipelinePlanner:
    """Plans with an :class:`~omg_core.OMG` pipeline: one ``pipe.stream`` step of a full horizon."""

    def __init__(self, pipe: Any, *, steps: int | None = None, guidance: Any = None) -> None:
        self.pipe = pipe
        self.steps = None if steps is None else int(steps)
        self.guidance = guidance
        self.fps = float(pipe.fps)
        self.history_len = int(pipe.history_len)
        self.modalities = list(pipe.modalities)
        self.horizon = int(pipe.horizon)

    def plan(self, history_qpos: np.ndarray, inputs: dict[str, Any], *, seed: int) -> PlanOutput:
        from omg_core.runtime.streaming import Timeline

        begin = time.perf_counter()
        seconds = self.horizon / self.fps
        chunk = next(
            iter(
                self.pipe.stream(
                    history=history_qpos,
                    conditions=Timeline.constant(inputs),
                    plan_seconds=seconds,
                    execute_seconds=seconds,
                    seconds=seconds,
                    seed=int(seed),
                    steps=self.steps,
                    guidance=self.guidance if inputs else None,
                )
            )
        )
        return PlanOutput(
            qpos=chunk.planned_qpos.astype(np.float32),
            features=chunk.features.astype(np.float32),
            fps=self.fps,
            conditions=list(chunk.conditions),
            stats={k: v for k, v in chunk.stats.items() if k in ("sampling_ms", "nfe", "guidance")},
            seconds=time.perf_counter() - begin,
        )


class SlowPlanner:
    """A planner that takes at least ``delay_s`` per plan (for latency tests and load rehearsals)."""

    def __init__(self, planner: Planner, delay_s: float) -> None:
        if not (math.isfinite(delay_s) and delay_s >= 0):
            raise ConfigError(f"SlowPlanner: delay_s must be >= 0, got {delay_s}")
        self.planner = planner
        self.delay_s = float(delay_s)
        self.fps = planner.fps
        self.history_len = planner.history_len
        self.modalities = planner.modalities
        self.horizon = getattr(planner, "horizon", 60)

    def plan(self, history_qpos: np.ndarray, inputs: dict[str, Any], *, seed: int) -> PlanOutput:
        begin = time.perf_counter()
        out = self.planner.plan(history_qpos, inputs, seed=seed)
        remaining = self.delay_s - (time.perf_counter() - begin)
        if remaining > 0:
            time.sleep(remaining)
        out.seconds = time.perf_counter() - begin
        return out
