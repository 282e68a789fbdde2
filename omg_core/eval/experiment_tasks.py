"""Evaluation tasks provided by modality plugins (``omg eval --task NAME`` beyond the built-in tables).

A modality spec lists its tasks in :meth:`omg_core.plugins.spec.ModalitySpec.tasks`:
``{name: provider}``, where a provider has

- ``evaluate(model, request: TaskRequest, progress) -> dict``: run the task on a
  model (a run / checkpoint directory) and return a JSON-able report with a
  ``rows`` table ``{row: {"successes", "rollouts", "success_rate", ...}}``;
- optionally ``generate_data(out, options: dict, progress) -> dict``: make the
  task's training data (``omg data NAME-demos``-style commands call it).

``progress(stage, done, total)`` reports work for a progress bar. The core
never knows which plugin provides a task; it looks it up here by name.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from omg_core.errors import ConfigError

__all__ = ["TaskRequest", "find_task", "list_tasks", "parse_task_options"]

Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class TaskRequest:
    """What ``omg eval`` hands a plugin task: the shared options and the task's own ``--task-option`` values."""

    seed: int = 0
    steps: int | None = None
    guidance: float | None = None
    simulate: bool = True
    tracker: str = "wbc"
    device: str = "cpu"
    options: Mapping[str, str] = field(default_factory=dict)


def list_tasks() -> dict[str, tuple[str, Any]]:
    """``{task: (modality, provider)}`` over every registered modality (sorted by task name)."""
    from omg_core.plugins.manager import list_modalities

    found: dict[str, tuple[str, Any]] = {}
    for modality, spec in list_modalities().items():
        provided = spec.tasks() or {}
        if not isinstance(provided, Mapping):
            raise ConfigError(f"modality {modality!r}: tasks() must return a mapping, got {type(provided).__name__}")
        for name, provider in provided.items():
            if name in found:
                raise ConfigError(f"task {name!r} is provided by both {found[name][0]!r} and {modality!r}")
            found[name] = (modality, provider)
    return dict(sorted(found.items()))


def find_task(name: str, *, needs: str = "evaluate") -> Any:
    """The provider of task ``name`` (with a ``needs`` method), else ConfigError listing what is available."""
    tasks = list_tasks()
    if name not in tasks or not callable(getattr(tasks[name][1], needs, None)):
        available = [task for task, (_, provider) in tasks.items() if callable(getattr(provider, needs, None))]
        raise ConfigError(f"no plugin task {name!r} with {needs}(); plugin tasks: {', '.join(available) or 'none'}")
    return tasks[name][1]


def parse_task_options(pairs: list[str] | None) -> dict[str, str]:
    """``["key=value", ...]`` -> ``{key: value}``; a malformed or repeated key is an error naming it."""
    options: dict[str, str] = {}
    for pair in pairs or []:
        key, sep, value = pair.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"--task-option {pair!r}: expected KEY=VALUE, e.g. layouts_per_color=30")
        if key in options:
            raise ConfigError(f"--task-option {key!r} is given twice")
        options[key] = value.strip()
    return options
