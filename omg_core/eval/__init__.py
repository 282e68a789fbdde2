"""Evaluation: the paper's metrics, the text-motion evaluator, the ``omg eval`` runner and its task registry.

Tasks (``omg eval --task NAME``) are registered by plugins (:mod:`omg_core.eval.tasks`); the built-in
modalities' tasks, and their own metrics (e.g. ``omg_modalities.audio.metrics``), live in their plugins.

::

    from omg_core.eval import metrics                       # g_mpjpe, mpjpe, ee_error, e_vel, e_acc, jerk, ...
    from omg_core.eval import EvalConfig, run_eval
    result = run_eval(EvalConfig(task="text", num_samples=64), "data/g1", model="runs/demo", evaluator="eval/t2m")
    result = run_eval(EvalConfig(task="rollout"), "data/g1", model="runs/demo")   # 16 windows x 30 s of replanning

Submodules load lazily: importing ``omg_core.eval`` pulls in neither transformers
nor the simulator. The body-position metrics are defined in
:mod:`omg_core.motion.metrics` (``omg track`` and the sampler quality check use
them too); :mod:`omg_core.eval.metrics` re-exports them with the rates and FID.
See ``docs/evaluation.md``.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "EvalConfig": "omg_core.eval.runner",
    "EvalResult": "omg_core.eval.runner",
    "run_eval": "omg_core.eval.runner",
    "TextMotionEvaluator": "omg_core.eval.evaluator",
    "EvaluatorConfig": "omg_core.eval.evaluator",
    "train_evaluator": "omg_core.eval.evaluator",
    "TASK_COLUMNS": "omg_core.eval.report",
    "EvalTask": "omg_core.eval.tasks",
    "TaskContext": "omg_core.eval.tasks",
    "TaskMetrics": "omg_core.eval.tasks",
    "UprightCriteria": "omg_core.eval.rollout",
    "rollout_metrics": "omg_core.eval.rollout",
}
_SUBMODULES = (
    "metrics", "text_metrics", "evaluator", "runner", "report", "rollout", "tasks", "columns"
)

__all__ = [
    "TASK_COLUMNS",
    "EvalConfig",
    "EvalResult",
    "EvalTask",
    "EvaluatorConfig",
    "TaskContext",
    "TaskMetrics",
    "TextMotionEvaluator",
    "UprightCriteria",
    "rollout_metrics",
    "run_eval",
    "train_evaluator",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        return importlib.import_module(f"omg_core.eval.{name}")
    raise AttributeError(f"module 'omg_core.eval' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(__all__) | set(_SUBMODULES))
