"""The training loop: single process or ``torchrun`` DDP, resumable bit-for-bit.

Run directory layout (``omg train --out RUN``; one writer at a time: the
directory is ``flock``-ed while a run writes it, see :mod:`omg_core.locking`)::

    RUN/
      train_config.json          the resolved TrainConfig of the run
      metrics.jsonl              one JSON record per line: {"type": "train"|"val"|..., "step": ...}
      checkpoints/step-NNNNNNNN/ training state every checkpoint.every steps (last keep_last kept)
      final/                     the exported model (save_pretrained; EMA weights when EMA is on)
      config.json, model.safetensors, normalizer.safetensors, modalities/
                                 links into final/, so load_pretrained(RUN) loads the export
      tensorboard/               event files, when tensorboard is installed

Reproducibility. The per-sample randomness of a step (diffusion timestep,
noise, modality dropout) is drawn for the whole *global* micro-batch from
generators seeded by ``(seed, step, micro-step)``, and every rank takes its
rows. Data order is ``DistributedSampler(seed, epoch)``; the data position is
(epoch, micro-batches consumed). Hence a run resumed from a checkpoint
replays exactly the steps an uninterrupted run takes, and ``N`` processes
with batch ``b`` compute the gradients one process computes with batch ``N·b``.

Resuming checks the run's *fingerprint* (the dataset's manifest digest, the
modalities and the plugins providing them, stored in every checkpoint)
against the current one: other data means a different run, so it is refused
unless ``force_resume`` (``--force-resume``), which is logged. A damaged latest
checkpoint (its hashes no longer match) is moved aside and the previous intact
one is used, with a notice.

The loop and the step live here; the run directory (resume checks, checkpoints, export) in
:mod:`omg_core.train.run_dir`, metrics and progress in :mod:`omg_core.train.reporting`, the data
streams and per-step seeds in :mod:`omg_core.train.data_stream`.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import Dataset

from omg_core.conditioning import HISTORY_KEY, Condition, drop
from omg_core.diffusion.loss import x0_mse
from omg_core.diffusion.schedule import CosineSchedule
from omg_core.errors import ConfigError
from omg_core.locking import DirectoryLock
from omg_core.model.denoiser import OMGDenoiser
from omg_core.motion.normalizer import Normalizer
from omg_core.plugins.manager import resolve_modalities
from omg_core.train.batching import ConditionBuilder, FeatureRenormalizer
from omg_core.train.checkpointing import TrainingCheckpoint
from omg_core.train.config import TrainConfig
from omg_core.train.data_stream import (
    _base_dataset,
    _BatchStream,
    _default_collate,
    _mixed_seed,
    open_datasets,
    step_generators,
)
from omg_core.train.distributed import DistributedContext
from omg_core.train.ema import EMA
from omg_core.train.precision import autocast, resolve_precision, use_fp32_attention
from omg_core.train.reporting import ReportingMixin, _MetricsLog
from omg_core.train.result import TrainingError, TrainResult
from omg_core.train.run_dir import (  # the layout names, re-exported where they were defined
    EXPORT_LINKS,  # noqa: F401
    FINAL_DIR,
    METRICS_NAME,  # noqa: F401
    TENSORBOARD_DIR,  # noqa: F401
    TRAIN_CONFIG_NAME,  # noqa: F401
    RunDirectoryMixin,
)
from omg_core.train.schedule import WarmupCosineSchedule

__all__ = ["TrainResult", "Trainer", "TrainingError", "open_datasets", "step_generators"]

logger = logging.getLogger("omg.train")

# Streams of the per-step generators (mixed into their seeds).
_TRAIN_STREAM, _VAL_STREAM, _PROBE_STREAM = 0, 1, 2

BatchTransform = Callable[[dict[str, Any]], dict[str, Any]]


# --------------------------------------------------------------------------- trainer


@dataclass
class _Progress:
    """Where the loop is: optimizer steps done, samples seen, data position, the metric window."""

    step: int
    samples: int
    epoch: int = 0
    position: int = 0
    window: dict[str, float] = field(default_factory=lambda: {"loss_sum": 0.0, "count": 0})
    last_loss: float | None = None
    val: dict[str, float] = field(default_factory=dict)


class Trainer(RunDirectoryMixin, ReportingMixin):
    """Trains an :class:`OMGDenoiser` as ``config`` says, writing the run directory ``run_dir``.

    Args:
        config: the run's :class:`TrainConfig`.
        run_dir: the output directory (see the module docstring).
        train_dataset, val_dataset: datasets yielding the batch contract of
            ``omg_core.data.WindowDataset``; default: opened from ``config.data``.
        model: a model to train instead of building one from ``config`` (e.g. in code);
            fine-tuning (``config.finetune``) loads its own.
        normalizer: the model's feature normalizer, exported with it (default: the base
            model's when fine-tuning, else the dataset's); batches normalized with other
            statistics are mapped to it.
        batch_transform: applied to every batch dict before conditions are built
            (e.g. to derive a modality from the motion window).
        collate_fn: batch collation (default: the dataset's ``collate``).
        resume: continue from the latest checkpoint of ``run_dir`` (fresh if it has none).
        force_resume: resume even when the data or modalities differ from the run's (logged).
        console: a rich console for the progress bar and notices (default: stderr).
    """

    def __init__(
        self,
        config: TrainConfig,
        run_dir: str | os.PathLike,
        *,
        train_dataset: Dataset | None = None,
        val_dataset: Dataset | None = None,
        model: OMGDenoiser | None = None,
        normalizer: Normalizer | None = None,
        batch_transform: BatchTransform | None = None,
        collate_fn: Callable[[Any], Any] | None = None,
        resume: bool = False,
        force_resume: bool = False,
        console: Any = None,
    ) -> None:
        self.config = config
        self.run_dir = Path(run_dir)
        self.resume = resume or force_resume
        self.force_resume = force_resume
        self._lock = DirectoryLock(self.run_dir, what="training run")
        self._checkpoint: TrainingCheckpoint | None = None
        self.batch_transform = batch_transform
        if config.num_threads is not None:
            # On a busy CPU host, fewer intra-op threads than cores avoids threads waiting on each other.
            torch.set_num_threads(config.num_threads)
        self.ctx = DistributedContext.from_env(config.device)
        self.device = self.ctx.device
        self._console = console
        self._finetune_info: dict[str, Any] = {}
        self._sampling_profile = "omg"  # a fine-tuned model samples the way its base did
        try:
            self._setup(train_dataset, val_dataset, model, normalizer, collate_fn)
        except BaseException:
            self.ctx.close()
            raise

    # ----------------------------------------------------------------- setup

    def _setup(
        self,
        train_dataset: Dataset | None,
        val_dataset: Dataset | None,
        model: OMGDenoiser | None,
        normalizer: Normalizer | None,
        collate_fn: Callable[[Any], Any] | None,
    ) -> None:
        config = self.config
        if train_dataset is None:
            train_dataset, opened_val = open_datasets(config)
            val_dataset = opened_val if val_dataset is None else val_dataset
        self.train_dataset, self.val_dataset = train_dataset, val_dataset
        base = _base_dataset(train_dataset)
        store = getattr(base, "store", None)
        self.fps = float(getattr(store, "fps", 30.0))
        data_normalizer: Normalizer | None = getattr(base, "normalizer", None)

        torch.manual_seed(config.seed)  # model init is identical on every rank (DDP also broadcasts it)
        if config.finetune is not None:
            if model is not None:
                raise ConfigError("pass either a model or config.finetune, not both")
            from omg_core.train.finetune import prepare_finetune

            setup = prepare_finetune(
                config.finetune.base,
                config.finetune.modality,
                modality_overrides=config.modalities.get(config.finetune.modality),
                freeze_backbone=config.finetune.freeze_backbone,
            )
            model = setup.model
            self._sampling_profile = setup.base_config.sampling_profile
            default_normalizer = setup.normalizer if setup.normalizer is not None else data_normalizer
            self._finetune_info = {
                "base": setup.base_path,
                "modality": setup.modality,
                "added": setup.added,
                "freeze_backbone": config.finetune.freeze_backbone,
                "frozen_scalars": setup.frozen_scalars,
            }
        else:
            if model is None:
                model = OMGDenoiser(config.backbone_config(), resolve_modalities(config.modality_config_dicts()))
            default_normalizer = data_normalizer
        model_normalizer = normalizer if normalizer is not None else default_normalizer
        self.model: OMGDenoiser = model.to(self.device)
        self.model.train()
        self.normalizer = model_normalizer
        self.builder = ConditionBuilder(self.model, fps=self.fps)
        self.renormalize = FeatureRenormalizer(data_normalizer, model_normalizer)
        self.collate = collate_fn or _default_collate(train_dataset)

        trainable = [param for param in self.model.parameters() if param.requires_grad]
        if not trainable:
            raise ConfigError("the model has no trainable parameter (everything is frozen)")
        self.trainable_parameters = sum(param.numel() for param in trainable)
        self.optimizer = torch.optim.AdamW(
            self.model.optimizer_groups(config.optimizer.weight_decay),
            lr=config.optimizer.lr,
            betas=config.optimizer.betas,
            eps=config.optimizer.eps,
            foreach=True,  # one fused pass over all tensors (torch uses it on CUDA by default, not on CPU)
        )
        self.lr_schedule = WarmupCosineSchedule(config.optimizer.lr, config.steps, config.lr_schedule)
        self.diffusion = CosineSchedule()
        self.ema = EMA(self.model, config.ema.decay, warmup=config.ema.warmup) if config.ema.enabled else None
        self.precision = resolve_precision(config.precision, self.device)  # auto: what this device does fast
        self.fp32_attention = use_fp32_attention(config.attention_fp32, self.device, self.precision)
        self.ddp_model: nn.Module = self.model
        self._draw_cache: tuple[Any, ...] | None = None
        self.metrics = _MetricsLog(self.run_dir, self.ctx.is_main, config.logging.tensorboard)
        self.fingerprint = self._fingerprint()
        self._resume_from = self._check_run_dir()

    def _wrap_ddp(self, probe_batch: dict[str, Any]) -> None:
        if not self.ctx.is_distributed:
            return
        from torch.nn.parallel import DistributedDataParallel

        setting = self.config.find_unused_parameters
        if setting == "auto":
            unused = self._probe_unused(probe_batch)
            flag = bool(self.ctx.all_reduce_max(torch.tensor([float(bool(unused))]))[0] > 0)
            if flag:
                self.notice(f"{len(unused)} parameter(s) get no gradient (e.g. {unused[0]}); find_unused_parameters on")
        else:
            flag = bool(setting)
        device_ids = [self.device.index or 0] if self.device.type == "cuda" else None
        self.ddp_model = DistributedDataParallel(
            self.model, device_ids=device_ids, find_unused_parameters=flag, broadcast_buffers=False
        )
        self.find_unused_parameters = flag

    def _probe_unused(self, batch: dict[str, Any]) -> list[str]:
        """Names of trainable parameters that one forward/backward leaves without a gradient."""
        with torch.random.fork_rng(devices=[self.device] if self.device.type == "cuda" else []):
            loss = self._loss(batch, self.model, _PROBE_STREAM, 0, 0)
            loss.backward()
        unused = [name for name, param in self.model.named_parameters() if param.requires_grad and param.grad is None]
        self.optimizer.zero_grad(set_to_none=True)
        return unused

    # ----------------------------------------------------------------- one step

    def draw(self, total: int, rows: Tensor, stream: int, step: int) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        """Timesteps [n], noise [n,H,F] and per-modality keep masks [n] for ``rows`` (n) of a ``total``-sample batch.

        The whole batch's draws come from generators seeded by ``(seed, stream, step)``, and
        ``rows`` picks this process's samples, so the draws of a sample depend only on its
        position in the step's global batch: not on the rank, the process count or the
        gradient-accumulation split.
        """
        key = (stream, step, total)
        if self._draw_cache is None or self._draw_cache[0] != key:  # once per step, reused by its micro-batches
            cpu, dev = step_generators(self.config.seed, stream, step, 0, self.device)
            timesteps = self.diffusion.sample_timesteps(total, cpu).to(self.device)
            config = self.model.config
            noise = torch.randn(total, config.horizon, config.feature_dim, generator=dev, device=self.device)
            keep = {name: self.model.dropout_keep(name, total, cpu) for name in self.model.modality_names}
            self._draw_cache = (key, timesteps, noise, keep)
        _, timesteps, noise, keep = self._draw_cache
        rows = rows.to(self.device)
        return timesteps[rows], noise[rows], {name: kept[rows] for name, kept in keep.items()}

    def _noisy_history(self, history: Condition, total: int, rows: Tensor, step: int) -> Condition:
        """History features + N(0, s^2), s ~ U[0, history_noise] per sample; drawn like :meth:`draw` (rank-free)."""
        # sub-stream 1 of the step's generators: the timestep / noise / dropout draws stay as without augmentation
        cpu, dev = step_generators(self.config.seed, _TRAIN_STREAM, step, 1, self.device)
        _, length, features = history.value.shape
        scale = torch.rand(total, 1, 1, generator=cpu).to(self.device) * self.config.history_noise  # [total,1,1]
        noise = torch.randn(total, length, features, generator=dev, device=self.device)  # [total,L,F]
        rows = rows.to(self.device)
        return Condition(history.value + (scale[rows] * noise[rows]).to(history.value.dtype), history.mask)

    def _rows(self, micro: int, batch_size: int) -> tuple[int, Tensor]:
        """(samples per optimizer step, this rank's rows of micro-batch ``micro``).

        DistributedSampler gives rank r the positions r, r+W, ... of each global micro-batch.
        """
        world = self.ctx.world_size
        per_micro = batch_size * world
        total = per_micro * self.config.grad_accum
        return total, micro * per_micro + torch.arange(self.ctx.rank, per_micro, world)

    def _conditions(self, batch: dict[str, Any]) -> tuple[dict[str, Condition], Tensor]:
        if self.batch_transform is not None:
            batch = self.batch_transform(batch)
        conditions, future = self.builder(batch, self.device)
        if not self.renormalize.is_identity:
            history = conditions[HISTORY_KEY]
            conditions[HISTORY_KEY] = Condition(self.renormalize(history.value), history.mask)
            future = self.renormalize(future)
        return conditions, future

    def _loss(self, batch: dict[str, Any], module: nn.Module, stream: int, step: int, micro: int) -> Tensor:
        conditions, future = self._conditions(batch)
        if future.shape[0] != self.config.batch_size:
            raise TrainingError(f"step {step + 1}: a micro-batch of {future.shape[0]}, expected {self.config.batch_size}")
        total, rows = self._rows(micro, future.shape[0])
        timesteps, noise, keep = self.draw(total, rows, stream, step)
        for name, kept in keep.items():
            conditions[name] = drop(conditions[name], kept)
        if self.config.history_noise > 0 and stream == _TRAIN_STREAM:
            conditions[HISTORY_KEY] = self._noisy_history(conditions[HISTORY_KEY], total, rows, step)
        x_t = self.diffusion.add_noise(future, noise, timesteps)
        with autocast(self.device, self.precision, self.fp32_attention):
            prediction = module(x_t, timesteps, conditions)
        return x0_mse(prediction.float(), future)

    def _train_step(self, stream: Iterator[dict[str, Any]], step: int) -> tuple[float, Tensor]:
        """One optimizer update (``grad_accum`` micro-batches); returns (local mean loss, grad norm)."""
        accum = self.config.grad_accum
        self.optimizer.zero_grad(set_to_none=True)
        total = torch.zeros((), device=self.device)
        for micro in range(accum):
            batch = next(stream)
            sync = micro == accum - 1 or not self.ctx.is_distributed
            context = contextlib.nullcontext() if sync else self.ddp_model.no_sync()  # type: ignore[operator]
            with context:
                loss = self._loss(batch, self.ddp_model, _TRAIN_STREAM, step, micro)
                (loss / accum).backward()
            total = total + loss.detach()
        lr = self.lr_schedule.apply(self.optimizer, step)
        params = [param for param in self.model.parameters() if param.requires_grad]
        clip = self.config.optimizer.grad_clip
        grad_norm = torch.nn.utils.clip_grad_norm_(params, clip if clip is not None else math.inf)
        if not bool(torch.isfinite(grad_norm)):
            raise TrainingError(
                f"step {step + 1}: non-finite gradient norm ({float(grad_norm)}) at lr {lr:.3g}; "
                "lower the learning rate, or check the data for extreme values"
            )
        self.optimizer.step()
        if self.ema is not None:
            self.ema.update()
        return float(total / accum), grad_norm

    # ----------------------------------------------------------------- validation

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """Mean x0-MSE over the val batches (all ranks), with conditions and (optionally) with all dropped."""
        if self.val_dataset is None:
            return {}
        config = self.config.validation
        batch_size = config.batch_size or self.config.batch_size
        world, rank = self.ctx.world_size, self.ctx.rank
        global_size = batch_size * world
        order = np.random.default_rng(_mixed_seed(self.config.seed, _VAL_STREAM)).permutation(len(self.val_dataset))
        if config.max_batches is not None:
            order = order[: config.max_batches * global_size]
        collate = _default_collate(self.val_dataset)
        base = _base_dataset(self.val_dataset)
        if hasattr(base, "set_epoch"):
            base.set_epoch(0)
        sums = torch.zeros(3, dtype=torch.float64)  # [loss sum, null-branch loss sum, samples]
        module = self.model
        ema_context = self.ema.applied(module) if self.ema is not None else contextlib.nullcontext()
        was_training = module.training
        module.eval()
        try:
            with ema_context:
                for index, begin in enumerate(range(0, len(order), global_size)):
                    chunk = order[begin : begin + global_size]
                    mine = chunk[rank::world].tolist()  # rows rank, rank+W, ... of the global batch
                    if not mine:
                        continue
                    batch = collate(self.val_dataset.__getitems__(mine)) if hasattr(
                        self.val_dataset, "__getitems__"
                    ) else collate([self.val_dataset[i] for i in mine])
                    conditions, future = self._conditions(batch)
                    cpu, dev = step_generators(self.config.seed, _VAL_STREAM, index, 0, self.device)
                    rows = torch.arange(rank, len(chunk), world)
                    timesteps = self.diffusion.sample_timesteps(len(chunk), cpu)[rows].to(self.device)
                    noise = torch.randn(
                        len(chunk), *future.shape[1:], generator=dev, device=self.device
                    )[rows.to(self.device)]
                    x_t = self.diffusion.add_noise(future, noise, timesteps)
                    with autocast(self.device, self.precision, self.fp32_attention):
                        prediction = module(x_t, timesteps, conditions)
                    sums[0] += float(x0_mse(prediction.float(), future, reduction="per_sample").sum())
                    if config.null_branch and self.model.modality_names:
                        null = {HISTORY_KEY: conditions[HISTORY_KEY]}
                        null.update(self.model.null_conditions(future.shape[0]))
                        with autocast(self.device, self.precision, self.fp32_attention):
                            prediction = module(x_t, timesteps, null)
                        sums[1] += float(x0_mse(prediction.float(), future, reduction="per_sample").sum())
                    sums[2] += future.shape[0]
        finally:
            module.train(was_training)
        totals = self.ctx.all_reduce_sum(sums)
        count = float(totals[2])
        if count == 0:
            return {}
        result = {"loss": float(totals[0]) / count, "samples": int(count)}
        if config.null_branch and self.model.modality_names:
            result["loss_null"] = float(totals[1]) / count
        return result

    # ----------------------------------------------------------------- loop

    def fit(self) -> TrainResult:
        """Train for ``config.steps`` optimizer steps (from the checkpoint when resuming)."""
        try:
            return self._fit()
        finally:
            self.metrics.close()
            self.ctx.close()
            self._lock.release()

    def _fit(self) -> TrainResult:
        config = self.config
        resume_step = self._prepare_run_dir()
        progress = _Progress(step=0, samples=0)
        if resume_step is not None:
            state = self._restore(resume_step)
            data = state["data"]
            progress = _Progress(
                step=int(state["step"]), samples=data["samples"], epoch=data["epoch"], position=data["position"],
                window=dict(state.get("log_window") or {"loss_sum": 0.0, "count": 0}),
            )
            self.metrics.truncate_after(progress.step)
            self.notice(f"resumed from {self.run_dir / 'checkpoints'} at step {progress.step}")
        else:
            self.metrics.truncate_after(0)
        if progress.step >= config.steps:
            self.notice(f"the run is already at step {progress.step} of {config.steps}; exporting")

        stream = self._stream(progress.epoch, progress.position, config.data.num_workers)
        first = next(iter(self._stream(progress.epoch, min(progress.position, stream.batches_per_epoch - 1), 0)))
        self._check_batch(first)
        if self._finetune_info.get("added") and progress.step == 0:
            self._finetune_identity(first)
        self._wrap_ddp(first)

        started = time.perf_counter()
        start_samples = progress.samples
        bar = self._progress_bar(progress.step)
        try:
            self._loop(iter(stream), stream, progress, started, bar)
        finally:
            if bar is not None:
                bar[0].stop()
        seconds = time.perf_counter() - started
        result = TrainResult(
            run_dir=str(self.run_dir),
            export_dir=str(self.run_dir / FINAL_DIR),
            steps=progress.step,
            epochs=progress.samples / max(1, stream.batches_per_epoch * config.batch_size * self.ctx.world_size),
            samples=progress.samples,
            seconds=seconds,
            samples_per_second=(progress.samples - start_samples) / max(seconds, 1e-9),
            final_loss=progress.last_loss,
            val_loss=progress.val.get("loss"),
            val_loss_null=progress.val.get("loss_null"),
            resumed_from=resume_step,
            world_size=self.ctx.world_size,
            trainable_parameters=self.trainable_parameters,
            extra={"finetune": self._finetune_info} if self._finetune_info else {},
        )
        if self.ctx.is_main:
            # no wall-clock figures in the export: the same run gives the same files, byte for byte
            skip = ("run_dir", "export_dir", "seconds", "samples_per_second")
            self.export({"training": {k: v for k, v in result.to_dict().items() if k not in skip}})
        self.ctx.barrier()
        return result

    def _stream(self, epoch: int, position: int, num_workers: int) -> _BatchStream:
        return _BatchStream(
            self.train_dataset,
            batch_size=self.config.batch_size,
            ctx=self.ctx,
            seed=self.config.seed,
            collate=self.collate,
            num_workers=num_workers,
            epoch=epoch,
            position=position,
        )

    def _loop(
        self, batches: Iterator[dict[str, Any]], stream: _BatchStream, progress: _Progress, started: float, bar: Any
    ) -> None:
        config = self.config
        global_batch = config.global_batch_size(self.ctx.world_size)
        start_samples = progress.samples
        while progress.step < config.steps:
            local_loss, grad_norm = self._train_step(batches, progress.step)
            lr = self.lr_schedule.lr_at(progress.step)
            progress.step += 1
            progress.samples += global_batch
            progress.window["loss_sum"] += local_loss
            progress.window["count"] += 1
            step, last = progress.step, progress.step == config.steps
            if step % config.logging.every == 0 or last:
                totals = torch.tensor([local_loss, progress.window["loss_sum"], float(progress.window["count"])])
                sums = self.ctx.all_reduce_sum(totals)
                progress.last_loss = float(sums[0]) / self.ctx.world_size
                elapsed = time.perf_counter() - started
                self.metrics.write(
                    {
                        "type": "train",
                        "step": step,
                        "epoch": stream.epoch,
                        "loss": progress.last_loss,
                        "loss_avg": float(sums[1]) / float(sums[2]),
                        "lr": lr,
                        "grad_norm": float(grad_norm),
                        "samples": progress.samples,
                        "samples_per_s": (progress.samples - start_samples) / max(elapsed, 1e-9),
                        "elapsed_s": elapsed,
                    }
                )
                progress.window = {"loss_sum": 0.0, "count": 0}
            if bar is not None:
                loss = progress.last_loss if progress.last_loss is not None else float("nan")
                bar[0].update(bar[1], completed=step, loss=loss, lr=lr)
            if self.val_dataset is not None and (step % config.validation.every == 0 or last):
                progress.val = self.validate()
                if progress.val:
                    self.metrics.write({"type": "val", "step": step, **progress.val})
            if step % config.checkpoint.every == 0 or last:
                self.save_checkpoint(step, stream, progress.window, progress.samples)

    def _check_batch(self, batch: dict[str, Any]) -> None:
        """Fail early on data that cannot train the model's modalities (checked on the first batch)."""
        if self.batch_transform is not None:
            batch = self.batch_transform(batch)
        # a modality whose spec implements from_motion is derived from the window's qpos (ConditionBuilder)
        missing = [
            name for name in self.model.modality_names if not self.builder.provides(name, batch) and not self.builder.derives(name)
        ]
        target = self._finetune_info.get("modality")
        if target in missing:
            raise ConfigError(
                f"fine-tuning modality {target!r}, but the training batches have no {target!r} "
                f"(keys: {', '.join(sorted(batch))}); only its null branch would train. Build the dataset with "
                f"that modality, or derive it with a batch transform"
            )
        if missing:
            self.notice(f"the training data has no {', '.join(missing)}: their null condition is used throughout")

    def _finetune_identity(self, batch: dict[str, Any]) -> None:
        """Record how much adding the modality changed the loaded model's output before any update (0 for zero-init)."""
        name = self._finetune_info["modality"]
        was_training = self.model.training
        self.model.eval()  # without dropout (the official models train with 0.1): compare the deterministic outputs
        with torch.no_grad():
            conditions, future = self._conditions(batch)
            total, rows = self._rows(0, future.shape[0])
            timesteps, noise, _ = self.draw(total, rows, _PROBE_STREAM, 0)
            x_t = self.diffusion.add_noise(future, noise, timesteps)
            without = {key: value for key, value in conditions.items() if key != name}
            difference = (self.model(x_t, timesteps, conditions) - self.model(x_t, timesteps, without)).abs().max()
        self.model.train(was_training)
        value = float(self.ctx.all_reduce_max(difference.reshape(1))[0])  # [] -> [1]
        self._finetune_info["step0_max_abs_change"] = value
        self.metrics.write({"type": "finetune", "step": 0, "modality": name, "step0_max_abs_change": value})
        self.notice(f"added modality {name!r}: the base model's output changed by at most {value:.3g} at step 0")
