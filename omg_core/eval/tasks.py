"""Evaluation tasks: what ``omg eval --task NAME`` runs, registered by plugins like modalities.

A plugin registers an :class:`EvalTask` through the ``omg_register_eval_tasks``
hook (``register(task)``); the built-in text, audio, human_ref and pico tasks
come in the same way from their modality plugins. The runner
(:mod:`omg_core.eval.runner`) owns everything the tasks share: drawing the
windows, generating (or loading) the motions, the baseline, executing them in
MuJoCo and the shared motion/physics columns. A task says only

* which windows qualify (:meth:`EvalTask.eligible`, default: the windows whose
  modality's stored signals cover the whole future, else every window);
* what the model is conditioned on for one window (:meth:`EvalTask.inputs`,
  default: the window's stored signals, as the dataset holds them);
* which columns its table has (:attr:`EvalTask.columns`, composed from
  :mod:`omg_core.eval.columns`) and the metrics it adds beyond the shared ones
  (:meth:`EvalTask.prepare` once per evaluation, :meth:`EvalTask.metrics` per row:
  the model, the baseline, and :meth:`EvalTask.reference_metrics` for the real windows).

``rollout`` (long-horizon stability, :mod:`omg_core.eval.rollout`) is the
core's own task and needs no modality.
"""

from __future__ import annotations

from omg_core.errors import ConfigError
from omg_core.plugins.eval_task import ROLLOUT_TASK, EvalTask, TaskContext, TaskMetrics, validate_eval_task

__all__ = [
    "ROLLOUT_TASK",
    "EvalTask",
    "TaskContext",
    "TaskMetrics",
    "eval_task_names",
    "get_eval_task",
    "validate_eval_task",
]


def eval_task_names() -> tuple[str, ...]:
    """Every ``--task`` value: the registered tasks (sorted), then ``rollout``."""
    from omg_core.plugins import list_eval_tasks

    return (*sorted(list_eval_tasks()), ROLLOUT_TASK)


def get_eval_task(name: str) -> EvalTask:
    """The registered task ``name`` (ConfigError listing the available ones for an unknown name)."""
    from omg_core.plugins import list_eval_tasks

    tasks = list_eval_tasks()
    if name in tasks:
        return tasks[name]
    import difflib

    close = difflib.get_close_matches(name, [*tasks, ROLLOUT_TASK], n=1)
    hint = f' (did you mean "{close[0]}"?)' if close else ""
    from omg_core.eval.experiment_tasks import list_tasks as closed_loop_tasks

    closed_loop = ", ".join(closed_loop_tasks())
    raise ConfigError(
        f"unknown eval task {name!r}{hint}; available: {', '.join(eval_task_names())}"
        f"{'; closed-loop: ' + closed_loop if closed_loop else ''} "
        "(a plugin adds one through omg_register_eval_tasks; see omg plugins list)"
    )
