"""``omg serve``: the planner as a service (official realtime protocol v1 over ZeroMQ), and what drives it.

    from omg_core.serve import PlanClient, PlanServer, PipelinePlanner, ServeConfig
    server = PlanServer(PipelinePlanner(OMG.from_pretrained()), ServeConfig(mode="async")).start()
    with PlanClient(server.endpoint) as client:
        plan = client.request(history, history_fps=30.0, tracker_frame=0, prompt="walk forward")

Submodules load lazily (pyzmq is imported only by the server and client).
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "MESSAGE_VERSION": "omg_core.serve.protocol",
    "DecodeLimits": "omg_core.serve.protocol",
    "MotionPlanChunk": "omg_core.serve.protocol",
    "PlanServerError": "omg_core.serve.protocol",
    "ProtocolError": "omg_core.serve.protocol",
    "RobotStateRequest": "omg_core.serve.protocol",
    "decode_message": "omg_core.serve.protocol",
    "encode_message": "omg_core.serve.protocol",
    "PlanClient": "omg_core.serve.client",
    "PlanTimeout": "omg_core.serve.client",
    "PlanServer": "omg_core.serve.server",
    "PlanService": "omg_core.serve.service",
    "PipelinePlanner": "omg_core.serve.planner",
    "Planner": "omg_core.serve.planner",
    "PlanOutput": "omg_core.serve.planner",
    "ServeConfig": "omg_core.serve.planner",
    "SlowPlanner": "omg_core.serve.planner",
    "LiveTracker": "omg_core.serve.live",
    "LiveTrackerConfig": "omg_core.serve.live",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'omg_core.serve' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
