"""Inference runtime: the composition API, online replanning, acceleration, ONNX export, benchmark.

    from omg_core.runtime import OMG, Timeline
    pipe = OMG.from_pretrained("runs/demo")
    motion = pipe.generate(text="a karate front kick", seconds=4)
    for chunk in pipe.stream(conditions=Timeline([(0, 3, {"text": "walk"}), (3, 6, {"text": "wave"})])):
        ...

Submodules are imported lazily: ``import omg_core.runtime`` stays cheap, and the
ONNX and benchmark parts load only when used.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "OMG": "omg_core.runtime.pipeline",
    "DataRangeProjection": "omg_core.runtime.pipeline",
    "GeneratedMotion": "omg_core.runtime.pipeline",
    "resolve_guidance": "omg_core.runtime.pipeline",
    "Timeline": "omg_core.runtime.streaming",
    "Segment": "omg_core.runtime.streaming",
    "StreamChunk": "omg_core.runtime.streaming",
    "PlanContext": "omg_core.runtime.streaming",
    "transition_report": "omg_core.runtime.streaming",
    "AccelerationConfig": "omg_core.runtime.acceleration",
    "DiTCacheConfig": "omg_core.runtime.acceleration",
    "GuidedSampler": "omg_core.runtime.acceleration",
    "SamplingStats": "omg_core.runtime.acceleration",
    "export_onnx": "omg_core.runtime.export",
    "OnnxDenoiser": "omg_core.runtime.export",
    "run_bench": "omg_core.runtime.bench",
}

__all__ = [
    "OMG",
    "AccelerationConfig",
    "DataRangeProjection",
    "DiTCacheConfig",
    "GeneratedMotion",
    "GuidedSampler",
    "OnnxDenoiser",
    "PlanContext",
    "SamplingStats",
    "Segment",
    "StreamChunk",
    "Timeline",
    "export_onnx",
    "resolve_guidance",
    "run_bench",
    "transition_report",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'omg_core.runtime' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
