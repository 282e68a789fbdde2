"""Physics: MuJoCo execution of G1 references, fall / joint-limit screening, feasibility, rendering.

    from omg_core.sim import execute, screen, feasibility
    result = execute(motion.qpos, motion.fps)          # PD tracker, 50 Hz x 10 substeps
    result.kept, result.fall_frame, result.summary()
    screen(motion.qpos).kept                           # the fall rule on any qpos array
    feasibility(motion.qpos, motion.fps).summary()     # tracker-free residual wrench

Rendering lives in :mod:`omg_core.sim.render` (it needs an OpenGL backend).
See ``docs/physics.md``.
"""

from __future__ import annotations

from omg_core.sim.executor import (
    ExecutionResult,
    Executor,
    ExecutorConfig,
    RootAssistConfig,
    execute,
    ground_clearance,
)
from omg_core.sim.falls import (
    FallCriteria,
    ScreenResult,
    fall_frames,
    first_persistent_run,
    joint_limit_excess,
    nonfinite_frames,
    root_height,
    root_tilt_deg,
    screen,
)
from omg_core.sim.feasibility import FeasibilityConfig, FeasibilityReport, feasibility
from omg_core.sim.metrics import tracking_metrics
from omg_core.sim.reference import Reference
from omg_core.sim.trackers import (
    Action,
    PDTracker,
    Tracker,
    available_trackers,
    create_tracker,
    register_tracker,
    unregister_tracker,
)

__all__ = [
    "Action",
    "ExecutionResult",
    "Executor",
    "ExecutorConfig",
    "FallCriteria",
    "FeasibilityConfig",
    "FeasibilityReport",
    "PDTracker",
    "Reference",
    "RootAssistConfig",
    "ScreenResult",
    "Tracker",
    "available_trackers",
    "create_tracker",
    "execute",
    "fall_frames",
    "feasibility",
    "first_persistent_run",
    "ground_clearance",
    "joint_limit_excess",
    "nonfinite_frames",
    "register_tracker",
    "root_height",
    "root_tilt_deg",
    "screen",
    "tracking_metrics",
    "unregister_tracker",
]
