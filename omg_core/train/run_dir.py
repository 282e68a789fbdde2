"""The run directory of a :class:`~omg_core.train.trainer.Trainer`: layout, resume checks, checkpoints, export.

The layout is documented in :mod:`omg_core.train.trainer`. :class:`RunDirectoryMixin` holds the
methods of ``Trainer`` that read and write ``RUN/``; it relies on the trainer's attributes
(``config``, ``run_dir``, ``ctx``, ``model``, ``optimizer``, ``metrics``, ...).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from omg_core.errors import CheckpointError, ConfigError, ResumeMismatchError
from omg_core.fileio import atomic_write
from omg_core.model.pretrained import (
    CONFIG_NAME,
    MODALITY_DIR,
    MODEL_WEIGHTS_NAME,
    NORMALIZER_NAME,
    save_pretrained,
)
from omg_core.train.checkpointing import (
    capture_rng_state,
    latest_checkpoint,
    load_latest_good_checkpoint,
    prune_checkpoints,
    remove_stale_partials,
    restore_rng_state,
    save_training_checkpoint,
)
from omg_core.train.data_stream import _base_dataset

if TYPE_CHECKING:
    from omg_core.train.data_stream import _BatchStream

__all__ = ["EXPORT_LINKS", "FINAL_DIR", "METRICS_NAME", "TENSORBOARD_DIR", "TRAIN_CONFIG_NAME", "RunDirectoryMixin"]

TRAIN_CONFIG_NAME = "train_config.json"
METRICS_NAME = "metrics.jsonl"
FINAL_DIR = "final"
TENSORBOARD_DIR = "tensorboard"
EXPORT_LINKS = (CONFIG_NAME, MODEL_WEIGHTS_NAME, NORMALIZER_NAME, MODALITY_DIR)
# Config fields that may differ when resuming (they do not change what a step computes).
_RESUMABLE_CHANGES = ("steps", "logging", "checkpoint", "validation", "device", "num_threads", "data.num_workers")


class RunDirectoryMixin:
    """``Trainer``'s run-directory methods: check and prepare RUN, fingerprint, checkpoint, restore, export."""

    def _check_run_dir(self) -> Path | None:
        """Check RUN before anything is written; returns the checkpoint to resume from (None: fresh)."""
        previous = self.run_dir / TRAIN_CONFIG_NAME
        checkpoint = latest_checkpoint(self.run_dir) if self.run_dir.is_dir() else None
        exported = (self.run_dir / FINAL_DIR / CONFIG_NAME).exists()
        # A run that stopped before its first checkpoint left nothing to keep: it may start afresh.
        if not self.resume and (checkpoint is not None or exported):
            raise ConfigError(
                f"{self.run_dir}: already holds a training run; pass --resume to continue it or choose another --out"
            )
        if self.resume and checkpoint is not None and previous.exists():
            try:
                saved = json.loads(previous.read_text(encoding="utf-8"))
            except (OSError, json.JSONDecodeError) as exc:
                raise CheckpointError(f"{previous}: unreadable ({exc})") from exc
            self._check_resumable(saved)
        return checkpoint

    def _prepare_run_dir(self) -> int | None:
        """Lock RUN, create it and record the config; returns the step to resume from (None: fresh)."""
        self.ctx.barrier()  # every rank has looked at RUN before rank 0 writes to it
        if self.ctx.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            self._lock.acquire()  # a second `omg train --out RUN` stops here; released however this one ends
            self._resume_from = self._check_run_dir()  # again, under the lock: another run may have written RUN
            remove_stale_partials(self.run_dir)
            if self.resume and self._resume_from is not None:
                self._checkpoint = load_latest_good_checkpoint(self.run_dir, notice=self.notice)
            with atomic_write(self.run_dir / TRAIN_CONFIG_NAME) as handle:
                handle.write((self.config.to_json() + "\n").encode("utf-8"))
        self.ctx.barrier()
        if not self.ctx.is_main and self.resume and self._resume_from is not None:
            self._checkpoint = load_latest_good_checkpoint(self.run_dir)  # rank 0 moved damaged ones aside
        if self.resume and self._checkpoint is None:
            self.notice(f"{self.run_dir}: no checkpoint to resume from; starting from step 0")
        return None if self._checkpoint is None else self._checkpoint.step

    def _fingerprint(self) -> dict[str, Any]:
        """What the run trains on: the dataset's digest and the modalities with their plugins' versions."""
        from omg_core.plugins import modality_provider

        store = getattr(_base_dataset(self.train_dataset), "store", None)
        fingerprint = getattr(store, "fingerprint", None)
        modalities = {}
        for name in sorted(self.model.modality_names):
            info = modality_provider(name)
            modalities[name] = {"plugin": info.package or info.name, "version": info.version}
        return {"dataset": fingerprint() if callable(fingerprint) else None, "modalities": modalities}

    def _check_fingerprint(self, saved: Mapping[str, Any] | None, path: Path) -> None:
        if not saved:
            return  # a checkpoint from before fingerprints: nothing to compare
        differences = []
        if saved.get("dataset") is not None and self.fingerprint["dataset"] is not None:
            if saved["dataset"] != self.fingerprint["dataset"]:
                differences.append(
                    f"the dataset changed (manifest digest {str(saved['dataset'])[:12]}... -> "
                    f"{str(self.fingerprint['dataset'])[:12]}...)"
                )
        if saved.get("modalities") != self.fingerprint["modalities"]:
            differences.append(f"modalities {saved.get('modalities')} -> {self.fingerprint['modalities']}")
        if not differences:
            return
        if not self.force_resume:
            raise ResumeMismatchError(
                f"{path}: --resume on other data than the run started with: " + "; ".join(differences)
                + ". Use a new --out, or --force-resume to continue anyway (recorded in metrics.jsonl)"
            )
        self.notice("--force-resume: continuing although " + "; ".join(differences))
        self.metrics.write({"type": "force_resume", "step": int(self._checkpoint.step if self._checkpoint else 0),
                            "differences": differences})

    def _check_resumable(self, saved: Mapping[str, Any]) -> None:
        current = json.loads(self.config.to_json())
        differences = []

        def compare(a: Any, b: Any, prefix: str) -> None:
            if isinstance(a, dict) and isinstance(b, dict):
                for key in sorted(set(a) | set(b)):
                    compare(a.get(key), b.get(key), f"{prefix}.{key}" if prefix else key)
            elif a != b and not any(prefix == item or prefix.startswith(item + ".") for item in _RESUMABLE_CHANGES):
                differences.append(f"{prefix}: {a!r} -> {b!r}")

        compare(dict(saved), current, "")
        if differences:
            raise ConfigError(
                f"{self.run_dir}: --resume with a config that changes what the run computes: "
                + "; ".join(differences[:10])
                + f" (only {', '.join(_RESUMABLE_CHANGES)} may change)"
            )

    # ----------------------------------------------------------------- checkpoints

    def _state(self, step: int, stream: _BatchStream, window: dict[str, float], samples: int) -> dict[str, Any]:
        payload = json.dumps(capture_rng_state()).encode("utf-8")
        gathered = self.ctx.gather_bytes(payload)
        return {
            "data": {
                "epoch": stream.epoch,
                "position": stream.position,
                "batches_per_epoch": stream.batches_per_epoch,
                "global_micro_batch": self.config.batch_size * self.ctx.world_size,
                "samples": samples,
            },
            "world_size": self.ctx.world_size,
            "lr_schedule": self.lr_schedule.state_dict(),
            "ema_updates": self.ema.num_updates if self.ema is not None else None,
            "log_window": window,
            "rng": [json.loads(item) for item in gathered] if gathered is not None else [],
            "train_config": json.loads(self.config.to_json()),
            "fingerprint": self.fingerprint,
        }

    def save_checkpoint(self, step: int, stream: _BatchStream, window: dict[str, float], samples: int) -> Path | None:
        state = self._state(step, stream, window, samples)  # collective: every rank takes part
        path = None
        if self.ctx.is_main:
            path = save_training_checkpoint(
                self.run_dir,
                step,
                model=self.model,
                optimizer_state=self.optimizer.state_dict(),
                state=state,
                normalizer=self.normalizer,
                ema_tensors=self.ema.state_tensors() if self.ema is not None else None,
                fps=self.fps,
                metadata={"training_step": step},
            )
            prune_checkpoints(self.run_dir, self.config.checkpoint.keep_last)
        self.ctx.barrier()
        return path

    def _restore(self, step: int) -> dict[str, Any]:
        checkpoint = self._checkpoint
        if checkpoint is None:
            raise CheckpointError(f"{self.run_dir}: the checkpoint of step {step} disappeared")
        path = checkpoint.path
        self._check_fingerprint(checkpoint.state.get("fingerprint"), path)
        from omg_core.model.pretrained import load_pretrained

        saved_model, _, _ = load_pretrained(checkpoint.model_dir)
        try:
            self.model.load_state_dict(saved_model.state_dict(), strict=True)
        except RuntimeError as exc:
            raise CheckpointError(f"{checkpoint.model_dir}: does not fit this run's model ({exc})") from exc
        try:
            self.optimizer.load_state_dict(checkpoint.optimizer_state_dict())
        except (ValueError, KeyError) as exc:
            raise CheckpointError(f"{path}: optimizer state does not fit this run's parameters ({exc})") from exc
        if self.ema is not None:
            if checkpoint.ema_tensors is None:
                raise CheckpointError(f"{path}: EMA is enabled but the checkpoint has no EMA state")
            self.ema.load_state(checkpoint.ema_tensors, checkpoint.state.get("ema_updates") or 0)
        changes = self.lr_schedule.check_state(checkpoint.state["lr_schedule"])
        if changes:
            self.notice("resuming with a different LR schedule: " + "; ".join(changes))
        rng = checkpoint.state["rng"]
        if checkpoint.state.get("world_size") == self.ctx.world_size and len(rng) == self.ctx.world_size:
            restore_rng_state(rng[self.ctx.rank])
        else:
            self.notice(
                f"checkpoint was written by {checkpoint.state.get('world_size')} process(es), this run has "
                f"{self.ctx.world_size}: global RNG states are re-seeded (per-step noise is unaffected)"
            )
        data = checkpoint.state["data"]
        if data["global_micro_batch"] != self.config.batch_size * self.ctx.world_size:
            raise CheckpointError(
                f"{path}: saved with a global micro-batch of {data['global_micro_batch']}, this run has "
                f"{self.config.batch_size} x {self.ctx.world_size}; keep batch_size x processes unchanged to resume"
            )
        return checkpoint.state

    # ----------------------------------------------------------------- export

    def export(self, metadata: dict[str, Any]) -> Path:
        """Write RUN/final (EMA weights when EMA is on) and the top-level links to it; rank 0 only."""
        target = self.run_dir / FINAL_DIR
        context = self.ema.applied(self.model) if self.ema is not None else contextlib.nullcontext()
        with context:
            save_pretrained(
                self.model,
                target,
                normalizer=self.normalizer,
                fps=self.fps,
                metadata=metadata,
                sampling_profile=self._sampling_profile,
            )
        _link_export(self.run_dir, target)
        return target



def _link_export(run_dir: Path, final: Path) -> None:
    """RUN/config.json etc. -> final/... (relative links, each swapped in atomically; copies without symlinks)."""
    for name in EXPORT_LINKS:
        link = run_dir / name
        source = Path(FINAL_DIR) / name
        if link.is_symlink() and os.readlink(link) == str(source):
            continue
        if link.is_dir() and not link.is_symlink():
            shutil.rmtree(link)
        temp = run_dir / f".{name}.link-{os.getpid()}"
        try:
            temp.unlink(missing_ok=True)
            temp.symlink_to(source, target_is_directory=name == MODALITY_DIR)
            os.replace(temp, link)
        except OSError:  # e.g. Windows without the symlink privilege: copy (not atomic)
            temp.unlink(missing_ok=True)
            if link.is_symlink() or link.is_file():
                link.unlink()
            if (final / name).is_dir():
                shutil.copytree(final / name, link)
            elif (final / name).exists():
                shutil.copy2(final / name, link)
