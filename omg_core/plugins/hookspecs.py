"""The hooks an OMG plugin can implement (pluggy project name ``"omg"``).

Each hook receives a ``register`` callback and calls it once per thing it
provides, like ``llm``'s ``register_models(register)``. Mark implementations
with :data:`hookimpl`; see ``docs/plugins.md`` for the full author guide.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import pluggy

if TYPE_CHECKING:
    from omg_core.plugins.spec import ModalitySpec

__all__ = ["hookimpl", "hookspec", "omg_register_eval_tasks", "omg_register_modalities", "omg_register_trackers"]

hookspec = pluggy.HookspecMarker("omg")
hookimpl = pluggy.HookimplMarker("omg")


@hookspec
def omg_register_modalities(register: Callable[[ModalitySpec], None]) -> None:
    """Register conditioning modalities: call ``register(spec)`` with each ModalitySpec instance."""


@hookspec
def omg_register_trackers(register: Callable[[str, Callable[..., Any]], None]) -> None:
    """Register learned motion trackers: call ``register(name, factory)``; omg_core.sim defines the factory's contract."""


@hookspec
def omg_register_eval_tasks(register: Callable[[Any], None]) -> None:
    """Register evaluation tasks: call ``register(task)`` with each ``omg_core.eval.tasks.EvalTask`` instance.

    ``omg eval --task NAME`` runs the task called NAME: which windows qualify, the model's inputs for one
    window, and the columns and metrics it adds to the shared motion/physics ones.
    """
