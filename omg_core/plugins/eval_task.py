"""The evaluation-task contract a plugin implements (``omg_register_eval_tasks``): :class:`EvalTask`.

It lives beside :class:`~omg_core.plugins.spec.ModalitySpec` because it is part of the plugin contract:
the plugin manager validates registered tasks with :func:`validate_eval_task` without importing the
evaluation code, and a modality's task module imports only this (and the metrics it computes). What
the tasks share at run time — drawing the windows, generating, the baseline, MuJoCo and the shared
columns — is :mod:`omg_core.eval.runner`; see :mod:`omg_core.eval.tasks` for the lookup by name.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from omg_core.errors import ConfigError, PluginError
from omg_core.plugins.eval_columns import (
    FAILURE_COLUMNS,
    GROUND_TRUTH_COLUMNS,
    PHYSICAL_COLUMNS,
    Column,
    tracker_columns,
)

if TYPE_CHECKING:
    from omg_core.eval.runner import EvalConfig, EvalSample

__all__ = ["ROLLOUT_TASK", "EvalTask", "TaskContext", "TaskMetrics", "validate_eval_task"]

ROLLOUT_TASK = "rollout"
_MAX_NAME = 64


@dataclass
class TaskContext:
    """What a task's hooks see of one evaluation.

    dataset: the :class:`~omg_core.data.WindowDataset` of the evaluated split (``normalize=False``).
    samples: the evaluated windows, in order (:class:`~omg_core.eval.runner.EvalSample`).
    truth: ``(N, H, 36)`` float64 the windows' real future qpos.
    g1: the :class:`~omg_core.motion.g1.G1` the motions are measured with.
    fps: the motion frame rate; config: the run's :class:`~omg_core.eval.runner.EvalConfig`.
    options: task inputs given to :func:`~omg_core.eval.runner.run_eval` (e.g. ``evaluator``: the text-motion
        evaluator instance, or None).
    """

    dataset: Any
    samples: Sequence[EvalSample]
    truth: np.ndarray
    g1: Any
    fps: float
    config: EvalConfig
    options: Mapping[str, Any] = field(default_factory=dict)

    @property
    def horizon(self) -> int:
        return int(self.dataset.store.future)

    def future_frames(self, sample: EvalSample) -> tuple[int, int]:
        """Clip frames ``[first, end)`` of ``sample``'s future."""
        first = sample.start + self.dataset.store.history
        return first, first + self.horizon

    def signal(self, sample: EvalSample, name: str) -> tuple[np.ndarray, np.ndarray]:
        """The stored signal ``name`` over ``sample``'s future: values ``(H, C)`` float32 and mask ``(H,)`` bool."""
        store = self.dataset.store
        if name not in store.signals:
            raise ConfigError(f"{store.root}: this dataset stores no signal {name!r} (it has: {sorted(store.signals)})")
        first, end = self.future_frames(sample)
        values = np.asarray(store.clip_array(name, sample.clip)[first:end], dtype=np.float32)
        mask = np.asarray(store.clip_array(f"{name}_mask", sample.clip)[first:end], dtype=bool)
        return values, mask


@dataclass
class TaskMetrics:
    """What :meth:`EvalTask.metrics` adds to one row: column values, values for the real windows' row, details."""

    values: dict[str, float | None] = field(default_factory=dict)
    reference: dict[str, float | None] = field(default_factory=dict)
    details: dict[str, Any] = field(default_factory=dict)


class EvalTask:
    """One ``omg eval --task NAME`` task. Subclass it, set the attributes, override what differs.

    Attributes:
        name: the ``--task`` value (a lowercase identifier; unique; ``rollout`` is the core's).
        modality: the modality whose input the model is conditioned on (the model must have it).
        num_samples: default number of windows (the paper's 1024 for text, 512 for the others).
        condition: which windows qualify, for messages ("an IMU recording over the whole future").
        own_columns: the task's own columns, shown before the shared ones.
    """

    name: str
    modality: str
    num_samples: int = 512
    condition: str = "any window"
    own_columns: tuple[Column, ...] = ()

    @property
    def columns(self) -> list[Column]:
        """The table's columns: the task's own, then the shared ground-truth, physics, tracker and failure ones."""
        return [*self.own_columns, *GROUND_TRUTH_COLUMNS, *PHYSICAL_COLUMNS, *tracker_columns(), *FAILURE_COLUMNS]

    def _signal_names(self) -> tuple[str, ...]:
        from omg_core.plugins import get_modality

        return tuple(signal.name for signal in get_modality(self.modality).signals)

    def eligible(self, batch: Mapping[str, Any]) -> np.ndarray:
        """(B,) bool: which windows of a :class:`~omg_core.data.WindowDataset` batch this task evaluates.

        Default: those whose stored signals of :attr:`modality` cover the whole future (every window when the
        modality stores none: its input comes from the motion itself).
        """
        size = len(batch["clip"])
        keep = np.ones(size, dtype=bool)
        for name in self._signal_names():
            mask = batch.get(f"{name}_mask")
            keep &= np.zeros(size, dtype=bool) if mask is None else np.asarray(mask).all(axis=1)
        return keep

    def inputs(self, sample: EvalSample, context: TaskContext, future_qpos: np.ndarray) -> dict[str, Any]:
        """The ``OMG.generate`` keyword inputs for ``sample`` (``future_qpos`` ``(H, 36)``: its real future).

        Default: the modality's one stored signal over the window's future, ``(H, C)`` at the dataset rate,
        which the modality's ``preprocess`` must accept.
        """
        names = self._signal_names()
        if len(names) != 1:
            raise PluginError(
                f"eval task {self.name!r}: modality {self.modality!r} stores signals {list(names)}; override "
                "EvalTask.inputs() to build its input"
            )
        values, _ = context.signal(sample, names[0])
        return {self.modality: values}

    def rollout_inputs(self, sample: EvalSample, context: TaskContext) -> dict[str, Any]:
        """Optional: what the ``rollout`` task conditions on for ``sample`` when the model has :attr:`modality`
        (e.g. the window's caption); default nothing."""
        return {}

    def check_samples(self, samples: Sequence[EvalSample], *, where: str) -> None:
        """Optional: check the samples of a motions folder's manifest (``where``) carry what the task needs."""

    def prepare(self, context: TaskContext) -> Any:
        """Optional: per-evaluation state for :meth:`metrics` (e.g. encoded captions); default None."""
        return None

    def metrics(self, motions: np.ndarray, context: TaskContext, state: Any) -> TaskMetrics:
        """Optional: the task's own metrics of ``motions`` ``(N, H, 36)`` (the model's or the baseline's)."""
        return TaskMetrics()

    def reference_metrics(self, context: TaskContext, state: Any) -> dict[str, float | None]:
        """Optional: the task's own metrics of the real windows (the "real" row); default: none."""
        return {}

    def skipped_columns(self, details: Mapping[str, Any]) -> set[str]:
        """Columns a finished run did not compute on purpose (from its ``details``); default none."""
        return set()

    def notes(self, details: Mapping[str, Any]) -> list[str]:
        """Lines printed under the table (e.g. why columns were skipped); default none."""
        return []

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={getattr(self, 'name', None)!r}, modality={getattr(self, 'modality', None)!r})"


def validate_eval_task(task: object) -> EvalTask:
    """Return ``task`` if it is a valid :class:`EvalTask` instance, else raise PluginError saying why."""
    if isinstance(task, type):
        raise PluginError(f"register() got the class {task.__name__}; register an instance: register({task.__name__}())")
    if not isinstance(task, EvalTask):
        raise PluginError(f"register() expects an EvalTask instance, got {type(task).__name__} {task!r}")
    label = type(task).__name__
    for attribute in ("name", "modality"):
        value = getattr(task, attribute, None)
        if not isinstance(value, str) or not value.isidentifier() or value != value.lower() or len(value) > _MAX_NAME:
            raise PluginError(f"{label}.{attribute}: expected a lowercase identifier, got {value!r}")
    if task.name == ROLLOUT_TASK:
        raise PluginError(f"{label}: task name {ROLLOUT_TASK!r} is the core's own (long-horizon stability)")
    if isinstance(task.num_samples, bool) or not isinstance(task.num_samples, int) or task.num_samples < 2:
        raise PluginError(f"{label}.num_samples: expected an int >= 2, got {task.num_samples!r}")
    columns = task.columns
    if not columns or not all(isinstance(column, Column) for column in columns):
        raise PluginError(f"{label}.columns: expected a non-empty list of omg_core.plugins.eval_columns.Column")
    keys = [column.key for column in columns]
    if len(set(keys)) != len(keys):
        raise PluginError(f"{label}.columns: duplicate column keys {sorted({k for k in keys if keys.count(k) > 1})}")
    return task
