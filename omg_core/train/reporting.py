"""Reporting of a :class:`~omg_core.train.trainer.Trainer`: metrics.jsonl / TensorBoard, notices, progress bar."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from omg_core.errors import ConfigError
from omg_core.fileio import atomic_write
from omg_core.train.run_dir import METRICS_NAME, TENSORBOARD_DIR

__all__ = ["ReportingMixin"]

logger = logging.getLogger("omg.train")


class _MetricsLog:
    """RUN/metrics.jsonl (rank 0) plus TensorBoard scalars when available."""

    def __init__(self, run_dir: Path, enabled: bool, tensorboard: bool | None) -> None:
        self.path = run_dir / METRICS_NAME
        self.enabled = enabled
        self._handle = None
        self._writer = None
        if not enabled:
            return
        if tensorboard is not False:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                if tensorboard:
                    raise ConfigError("logging.tensorboard is true but the `tensorboard` package is not installed")
            else:
                self._writer = SummaryWriter(str(run_dir / TENSORBOARD_DIR))

    def truncate_after(self, step: int) -> None:
        """Keep the records of steps <= ``step`` (a killed run may have logged past its last checkpoint)."""
        if not self.enabled or not self.path.exists():
            return
        kept = []
        for line in self.path.read_text(encoding="utf-8").splitlines():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue  # the partial last line of a killed run
            if isinstance(record, dict) and int(record.get("step", 0)) <= step:
                kept.append(line)
        with atomic_write(self.path) as handle:
            handle.write("".join(line + "\n" for line in kept).encode("utf-8"))

    def write(self, record: dict[str, Any]) -> None:
        if not self.enabled:
            return
        if self._handle is None:
            self._handle = self.path.open("a", encoding="utf-8")
        self._handle.write(json.dumps(record, allow_nan=True) + "\n")
        self._handle.flush()
        if self._writer is not None:
            prefix = record.get("type", "train")
            for key, value in record.items():
                if key not in ("type", "step") and isinstance(value, (int, float)) and not isinstance(value, bool):
                    self._writer.add_scalar(f"{prefix}/{key}", value, record.get("step", 0))

    def close(self) -> None:
        if self._handle is not None:
            self._handle.close()
            self._handle = None
        if self._writer is not None:
            self._writer.close()
            self._writer = None




class ReportingMixin:
    """``Trainer``'s reporting methods: its console, notices and the rich progress bar (rank 0)."""

    @property
    def console(self) -> Any:
        if self._console is None:
            from rich.console import Console

            self._console = Console(stderr=True)
        return self._console

    def notice(self, message: str) -> None:
        logger.info(message)
        if self.ctx.is_main:
            self.console.print(f"[dim]omg train:[/] {message}", highlight=False)

    def _progress_bar(self, step: int) -> tuple[Any, Any] | None:
        """(rich Progress, task) on rank 0 when enabled (default: on an interactive terminal)."""
        if not self.ctx.is_main:
            return None
        enabled = self.config.logging.progress
        if enabled is None:
            enabled = bool(self.console.is_terminal)
        if not enabled:
            return None
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        bar = Progress(
            TextColumn("[bold]train"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("loss {task.fields[loss]:.4f}  lr {task.fields[lr]:.2e}"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=self.console,
        )
        bar.start()
        return bar, bar.add_task("train", total=self.config.steps, completed=step, loss=float("nan"), lr=0.0)
