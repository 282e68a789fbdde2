"""The ``perceptive-locomotion`` task as the vision plugin registers it (``VisionSpec.tasks()``).

``omg eval --task perceptive-locomotion --model RUN [--task-option KEY=VALUE ...]`` calls
:meth:`PerceptiveLocomotionTask.evaluate`; ``omg data perceptive-demos`` calls
:meth:`PerceptiveLocomotionTask.generate_data`. Task options (strings from the CLI):
``layouts_per_color`` (30), ``budget_frames`` (210), ``rows``
(comma-separated, of physics, kinematic, wrong_command, blank_image),
``plan_seconds`` (2), ``execute_seconds`` (0.5). ``--no-sim`` keeps only the
kinematic row.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from omg_core.errors import ConfigError

__all__ = ["PerceptiveLocomotionTask"]

_INT_OPTIONS = ("layouts_per_color", "budget_frames")
_FLOAT_OPTIONS = ("plan_seconds", "execute_seconds")


def _eval_config(request: Any) -> Any:
    from omg_modalities.vision.perceptive.evaluate import CONTROLS, PerceptiveEvalConfig

    options: Mapping[str, str] = dict(request.options)
    fields: dict[str, Any] = {"seed": request.seed, "steps": request.steps, "guidance": request.guidance,
                              "tracker": request.tracker}
    for key, value in options.items():
        try:
            if key in _INT_OPTIONS:
                fields[key] = int(value)
            elif key in _FLOAT_OPTIONS:
                fields[key] = float(value)
            elif key == "rows":
                fields["rows"] = tuple(part.strip() for part in value.split(",") if part.strip())
            else:
                known = ", ".join((*_INT_OPTIONS, *_FLOAT_OPTIONS, "rows"))
                raise ConfigError(f"perceptive-locomotion: unknown --task-option {key!r}; known: {known}")
        except ValueError as exc:
            raise ConfigError(f"perceptive-locomotion: --task-option {key}={value!r}: {exc}") from None
    if not request.simulate:
        fields["rows"] = ("kinematic",)
    elif "rows" not in fields:
        fields["rows"] = CONTROLS
    try:
        return PerceptiveEvalConfig(**fields)
    except ValueError as exc:
        raise ConfigError(f"perceptive-locomotion options: {exc}") from None


class PerceptiveLocomotionTask:
    """Walk to the square of the commanded colour (see :mod:`omg_modalities.vision.perceptive`)."""

    name = "perceptive-locomotion"

    def evaluate(self, model: Any, request: Any, progress: Callable[[str, int, int], None] | None = None) -> dict[str, Any]:
        from omg_modalities.vision.perceptive.evaluate import evaluate_perceptive, success_rate_interval

        report = evaluate_perceptive(model, _eval_config(request), device=request.device, progress=progress)
        for row in report["rows"].values():
            row["wilson95"] = list(success_rate_interval(row["successes"], row["rollouts"]))
        return report

    def generate_data(
        self, out: str | Path, options: Mapping[str, Any], progress: Callable[[int, int], None] | None = None
    ) -> dict[str, Any]:
        from omg_modalities.vision.perceptive.demos import DemoConfig, generate_demos

        try:
            config = DemoConfig(**dict(options))
        except ValueError as exc:
            raise ConfigError(f"perceptive-demos options: {exc}") from None
        return generate_demos(out, config, progress=progress)
