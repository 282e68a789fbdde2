"""Guided DDIM sampling over an :class:`~omg_core.model.denoiser.OMGDenoiser`, with switchable accelerations.

The paper's real-time deployment (app. "Real-Time Deployment", "Runtime
Acceleration Analysis") stacks several independent tricks; each one is a
field of :class:`AccelerationConfig` and each can be switched off:

``batched_cfg``
    All classifier-free-guidance branches of a step run as one forward pass on
    a batch repeated per branch ("CFG parallelism"), instead of one pass per branch.
``cache_context``
    Everything that does not depend on ``x_t`` or ``t`` — the modality encoders,
    the history tokens, the per-layer cross-attention keys/values, the summed
    frame modulations and the RoPE tables — is computed once per chunk on the
    branch-expanded conditions (:meth:`GuidedSampler.prepare`), not once per step.
``precision="bf16"``
    The per-step backbone runs from a bfloat16 copy of its weights (conditions
    are still encoded in fp32 and cast once; the DDIM arithmetic stays fp32).
    Not bit-equal to fp32: the deviation is reported, not asserted away. Fast
    only where the CPU has bf16 matrix units (AMX, AVX-512 BF16) or on a GPU;
    on AVX2-only CPUs it is 3-8x *slower* than fp32.
``precision="int8"``
    Dynamic int8 quantization of the transformer blocks' linear layers (weights
    int8 per tensor, activations quantized per call), on a copy of the backbone;
    with the ONNX Runtime backend, the export quantized the same way.
``backend="auto"``
    :mod:`omg_core.runtime.autotune` times the candidate backends on this
    machine for this model once, keeps the fastest that stays within the
    accuracy bound (never one slower than fp32 eager), and caches the decision.
``dit_cache``
    A timestep cache in the spirit of TeaCache (Liu et al., 2025) / FORA: the
    transformer blocks are skipped at a step when the accumulated relative L1
    change of the blocks' modulated input since the last computed step is below
    a threshold, and the residual the blocks added last time is reused.
``compile``
    ``torch.compile`` of the block stack as one graph; with the inductor
    backend the weights are frozen into it (``freezing``: constant-folded,
    oneDNN-prepacked). Off by default: a cold compile of the B preset takes
    25-60 s and, on the 2-core CPU, gains nothing beyond noise (MEASURED.md
    found the same; see ``docs/runtime.md``).

The ONNX Runtime path (:mod:`omg_core.runtime.export`) plugs in as the
per-step backend of the same sampler (``GuidedSampler(model, onnx=...)``),
with or without the DiT cache.

The reference for every equality check is the plain library path: one
:meth:`Guidance.predict` per step with ``batched=False`` over ``model.forward``
(which re-encodes every condition at every step), i.e.
``AccelerationConfig.naive()``.
"""

from __future__ import annotations

import copy
import functools
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import Tensor, nn

from omg_core.conditioning import (
    HISTORY_KEY,
    Condition,
    FrameModulation,
    ModelInputError,
    drop,
)
from omg_core.diffusion.guidance import Guidance, GuidancePlan
from omg_core.diffusion.samplers import Scheduler
from omg_core.diffusion.sampling import X0Projection
from omg_core.diffusion.scheduler import DDIMScheduler
from omg_core.errors import ConfigError
from omg_core.model.denoiser import OMGDenoiser
from omg_core.model.dit import BlocksFn, MotionDiT, StepContext, combine_modulations

if TYPE_CHECKING:
    from omg_core.runtime.autotune import AutoDecision
    from omg_core.runtime.export import OnnxDenoiser

__all__ = [
    "AccelerationConfig",
    "DiTCacheConfig",
    "DiTCacheState",
    "GuidedSampler",
    "PreparedContext",
    "SampleResult",
    "SamplingStats",
    "combine_modulations",
    "denoise_prepared",
    "expand_branches",
    "quantized_backbone",
]

Precision = Literal["fp32", "bf16", "int8"]
Backend = Literal["torch", "onnxruntime", "auto"]


class DiTCacheConfig(BaseModel):
    """When the DiT timestep cache may skip the transformer blocks of a step.

    At every step the blocks' modulated input ``u`` (the projected ``[x_t, emb(t)]``
    after the first block's FiLM) is compared with the previous step's:
    ``δ = mean|u − u_prev| / mean|u_prev|``. The δ are summed since the last
    computed step; while the sum stays below ``threshold`` the blocks are
    skipped and ``u + r`` is used, where ``r`` is the residual the blocks added
    at the last computed step. Reaching the threshold computes the blocks and
    resets the sum.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    threshold: float = Field(
        1.0,
        ge=0.0, description="Accumulated relative L1 change of the modulated input that forces a recompute."
    )
    warmup_steps: int = Field(2, ge=1, description="The first steps are always computed (the signal moves most there).")
    final_steps: int = Field(1, ge=0, description="The last steps are always computed (they set the output's detail).")


class AccelerationConfig(BaseModel):
    """Which accelerations the sampler uses (defaults: the fastest exact-or-near-exact setting for CPU eager)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    batched_cfg: bool = Field(True, description="All CFG branches of a step in one batched forward pass.")
    cache_context: bool = Field(
        True, description="Encode conditions, K/V, modulations and RoPE once per chunk instead of once per step."
    )
    precision: Precision = Field("fp32", description="'bf16': the per-step backbone runs from bfloat16 weights.")
    dit_cache: DiTCacheConfig | None = Field(
        None, description="Skip the DiT blocks on steps whose input barely changed (None: always compute)."
    )
    compile: bool = Field(False, description="torch.compile the DiT block stack (weights frozen with inductor).")
    compile_backend: str = Field("inductor", min_length=1, description="torch.compile backend ('inductor', 'eager').")
    backend: Backend = Field(
        "torch",
        description="What runs the denoiser steps: 'torch', 'onnxruntime' (an export of the model) or 'auto' "
        "(measured per machine and model, see omg_core.runtime.autotune).",
    )
    ort_threads: int | None = Field(
        None, ge=1, le=1024, description="ONNX Runtime intra-op threads (None: torch's thread count)."
    )

    @classmethod
    def auto(cls, **overrides: Any) -> AccelerationConfig:
        """The backend chosen by measurement on this machine (the default of ``generate``, ``stream``, ``serve``).

        ``overrides`` keep their value in the decision (e.g. ``dit_cache=DiTCacheConfig()``); the tuner picks
        ``backend``, ``precision`` and ``ort_threads``.
        """
        return cls(backend="auto", **overrides)

    @property
    def is_auto(self) -> bool:
        return self.backend == "auto"

    @classmethod
    def naive(cls) -> AccelerationConfig:
        """The reference path: one full forward (re-encoding everything) per branch and step, fp32, eager."""
        return cls(batched_cfg=False, cache_context=False)

    @classmethod
    def fastest(cls, *, dit_cache_threshold: float | None = None) -> AccelerationConfig:
        """Batched CFG + context caching + bf16 + DiT cache (the best row of ``omg bench`` on AMX CPUs and GPUs).

        On CPUs without bf16 matrix units bf16 is several times slower than fp32: use :meth:`auto` instead.
        """
        dit_cache = DiTCacheConfig() if dit_cache_threshold is None else DiTCacheConfig(threshold=dit_cache_threshold)
        return cls(precision="bf16", dit_cache=dit_cache)

    def describe(self) -> str:
        """A short human-readable summary, e.g. ``batched-cfg+context-cache+bf16``."""
        parts = []
        if self.backend == "auto":
            parts.append("auto")
        if self.batched_cfg:
            parts.append("batched-cfg")
        if self.cache_context:
            parts.append("context-cache")
        if self.precision != "fp32":
            parts.append(self.precision)
        if self.dit_cache is not None:
            parts.append(f"dit-cache({self.dit_cache.threshold:g})")
        if self.compile:
            parts.append(f"compile({self.compile_backend})")
        if self.backend == "onnxruntime":
            parts.append("onnxruntime" if self.ort_threads is None else f"onnxruntime({self.ort_threads}t)")
        return "+".join(parts) or "naive"


# --------------------------------------------------------------------------- prepared context


PreparedContext = StepContext
"""The per-chunk context of the steps (the backbone's :class:`~omg_core.model.dit.StepContext`)."""


def expand_branches(
    conditions: Mapping[str, Condition], branches: Sequence[frozenset[str]], batch: int
) -> dict[str, Condition]:
    """The conditions of several CFG branches stacked along the batch: [B,...] -> [len(branches)*B,...].

    Branch ``i`` occupies rows ``i*B .. (i+1)*B-1``; in it every modality it does not
    keep goes through the null path (:func:`drop`); the history is always kept.
    """
    copies = len(branches)
    stacked: dict[str, Condition] = {}
    for name, condition in conditions.items():
        if copies == 1:
            repeated = condition
        else:
            repeated = Condition(
                value=_repeat(condition.value, copies),
                mask=_repeat(condition.mask, copies),
                extra=None if condition.extra is None else {k: _repeat(v, copies) for k, v in condition.extra.items()},
            )
        kept_by_branch = [name == HISTORY_KEY or name in keep for keep in branches]
        if not all(kept_by_branch):
            keep = torch.tensor(kept_by_branch, dtype=torch.bool).repeat_interleave(batch)  # [copies] -> [copies*B]
            repeated = drop(repeated, keep)
        stacked[name] = repeated
    return stacked


def _repeat(tensor: Tensor, copies: int) -> Tensor:
    return torch.cat([tensor] * copies, dim=0)  # [B,...] -> [copies*B,...]


# --------------------------------------------------------------------------- the DiT cache


class DiTCacheState:
    """Per-chunk state of the DiT timestep cache for one backend call group (see :class:`DiTCacheConfig`)."""

    def __init__(self, config: DiTCacheConfig, num_steps: int) -> None:
        self.config = config
        self.num_steps = num_steps
        self.step = 0
        self.accumulated = 0.0
        self.previous_signal: Tensor | None = None
        self.residual: Tensor | None = None
        self.computed_steps = 0
        self.skipped_steps = 0

    def should_compute(self, signal: Tensor) -> bool:
        """Decide for the current step from the blocks' modulated input ``signal`` [B,H,D]."""
        signal = signal.detach()
        forced = (
            self.residual is None
            or self.step < self.config.warmup_steps
            or self.step >= self.num_steps - self.config.final_steps
        )
        if self.previous_signal is not None:
            previous = self.previous_signal.float()
            change = (signal.float() - previous).abs().mean() / previous.abs().mean().clamp_min(1e-12)
            self.accumulated += float(change)
        self.previous_signal = signal
        compute = forced or self.accumulated >= self.config.threshold
        if compute:
            self.accumulated = 0.0
        return compute

    def store(self, block_input: Tensor, block_output: Tensor) -> None:
        """Remember what the blocks added at a computed step."""
        self.store_residual(block_output - block_input)

    def store_residual(self, residual: Tensor) -> None:
        """Remember the blocks' residual of a computed step (when a backend returns it directly)."""
        self.residual = residual.detach()
        self.computed_steps += 1

    def reuse(self, block_input: Tensor) -> Tensor:
        """The blocks' output at a skipped step: the input plus the last computed residual."""
        assert self.residual is not None  # should_compute() forces a compute until one exists
        self.skipped_steps += 1
        return block_input + self.residual

    def advance(self) -> None:
        self.step += 1


def quantized_backbone(backbone: MotionDiT) -> MotionDiT:
    """A copy of ``backbone`` whose transformer blocks' linear layers are dynamically int8-quantized.

    Weights become int8 (per tensor), activations are quantized per call (``torch.ao`` dynamic quantization,
    fbgemm on x86, qnnpack on ARM). The input / output projections and the timestep MLP stay fp32: they are a
    small part of a step and the timestep embedding is precision-sensitive.
    """
    import warnings

    from torch.ao.quantization import quantize_dynamic

    quantized = copy.deepcopy(backbone).float().eval()
    quantized.requires_grad_(False)
    with warnings.catch_warnings():
        # torch.ao's eager quantization is deprecated in favour of torchao, which is not a dependency.
        warnings.simplefilter("ignore")
        quantized.blocks = quantize_dynamic(quantized.blocks, {nn.Linear}, dtype=torch.qint8)
    return quantized


def denoise_prepared(
    backbone: MotionDiT,
    x_t: Tensor,
    t: Tensor,
    prepared: PreparedContext,
    *,
    blocks: BlocksFn | None = None,
    cache: DiTCacheState | None = None,
) -> Tensor:
    """One denoiser evaluation from a prepared context: :meth:`MotionDiT.denoise_step`, with the DiT ``cache``."""
    return backbone.denoise_step(x_t, t, prepared, blocks=blocks, block_cache=cache)


# --------------------------------------------------------------------------- the sampler


@dataclass
class SamplingStats:
    """What one sampling call did and how long it took.

    guided_steps:  steps that ran every CFG branch (the others, outside a guidance interval, one).
    nfe:           branch predictions whose transformer blocks actually ran.
    nfe_nominal:   branch predictions the sampler would run without the DiT cache.
    backend_calls: denoiser forward calls that ran the blocks (after CFG batching).
    skipped_calls: denoiser calls answered from the DiT cache.
    branches:      CFG branches per step.
    encode_s:      condition encoding / preparation time.
    denoiser_s:    time inside the denoiser calls.
    sampling_s:    the whole call (encode + every step + DDIM updates).
    """

    steps: int
    branches: int
    guided_steps: int = 0
    nfe: int = 0
    nfe_nominal: int = 0
    backend_calls: int = 0
    skipped_calls: int = 0
    encode_s: float = 0.0
    denoiser_s: float = 0.0
    sampling_s: float = 0.0
    acceleration: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {
            "steps": self.steps,
            "branches": self.branches,
            "guided_steps": self.guided_steps,
            "nfe": self.nfe,
            "nfe_nominal": self.nfe_nominal,
            "backend_calls": self.backend_calls,
            "skipped_calls": self.skipped_calls,
            "encode_ms": 1e3 * self.encode_s,
            "denoiser_ms": 1e3 * self.denoiser_s,
            "sampling_ms": 1e3 * self.sampling_s,
            "acceleration": self.acceleration,
        }


@dataclass
class SampleResult:
    """x0 [B,H,F] (normalized features, fp32) and the stats of the call that produced it."""

    x0: Tensor
    stats: SamplingStats
    guidance_plan: GuidancePlan | None = field(default=None, repr=False)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class GuidedSampler:
    """A scheduler (DDIM by default) with classifier-free guidance over ``model``, accelerated as ``acceleration`` says.

    Args:
        model: the denoiser (in eval mode; its parameters must not change while the
            sampler is in use, because the bf16 / int8 copy and compiled blocks are built once).
        acceleration: the switches (default: :class:`AccelerationConfig`()). ``backend="auto"``
            is resolved here, once (:func:`omg_core.runtime.autotune.resolve_auto`; the decision is
            :attr:`decision`); ``backend="onnxruntime"`` without ``onnx`` exports the model into the
            user cache on first use.
        onnx: an :class:`~omg_core.runtime.export.OnnxDenoiser` (or the path of an
            exported ``.onnx``) to run the per-step denoiser in ONNX Runtime; needs
            ``cache_context`` and the file's precision (fp32, or int8 for a quantized export), and cannot be
            combined with compile; the DiT cache works with it (skipped steps run the cheap input and output
            projections in PyTorch).
    """

    def __init__(
        self,
        model: OMGDenoiser,
        acceleration: AccelerationConfig | None = None,
        *,
        onnx: OnnxDenoiser | str | os.PathLike | None = None,
    ) -> None:
        if not isinstance(model, OMGDenoiser):
            raise ConfigError(f"GuidedSampler needs an OMGDenoiser, got {type(model).__name__}")
        self.model = model
        acc = acceleration if acceleration is not None else AccelerationConfig()
        self.decision: AutoDecision | None = None
        if acc.is_auto:
            if onnx is not None:  # an explicit export is the choice
                from omg_core.runtime.export import OnnxDenoiser

                onnx = onnx if isinstance(onnx, OnnxDenoiser) else OnnxDenoiser(onnx)
                acc = acc.model_copy(update={"backend": "onnxruntime", "precision": onnx.precision})
            else:
                from omg_core.runtime.autotune import resolve_auto

                self.decision = resolve_auto(model, acc)
                acc = self.decision.acceleration
        self.acceleration = acc
        if acc.dit_cache is not None and not acc.cache_context:
            raise ConfigError("dit_cache needs cache_context=True (the cache works on the per-chunk prepared context)")
        if acc.backend == "onnxruntime" and onnx is None:
            from omg_core.runtime.autotune import onnx_session

            onnx = onnx_session(model, precision=acc.precision, threads=acc.ort_threads)
        self.onnx: OnnxDenoiser | None = None
        if onnx is not None:
            from omg_core.runtime.export import OnnxDenoiser

            self.onnx = onnx if isinstance(onnx, OnnxDenoiser) else OnnxDenoiser(onnx, threads=acc.ort_threads)
            problems = [
                name
                for name, bad in (
                    ("cache_context=False", not acc.cache_context),
                    ("precision='bf16'", acc.precision == "bf16"),
                    ("compile", acc.compile),
                )
                if bad
            ]
            if problems:
                raise ConfigError(
                    f"the ONNX Runtime backend runs the exported denoiser on a prepared context; "
                    f"it cannot be combined with {', '.join(problems)}"
                )
            if acc.precision != self.onnx.precision:
                raise ConfigError(
                    f"{self.onnx.path}: the export's weights are {self.onnx.precision}, the acceleration asks for "
                    f"precision={acc.precision!r}"
                )
            self.onnx.check_compatible(model)
        self._step_backbone: MotionDiT | None = None
        self._step_blocks: BlocksFn | None = None

    # ------------------------------------------------------------------ backends

    @property
    def device(self) -> torch.device:
        return next(self.model.backbone.parameters()).device

    @property
    def step_dtype(self) -> torch.dtype:
        """The dtype the per-step backbone computes in."""
        if self.acceleration.precision == "bf16":
            return torch.bfloat16
        return next(self.model.backbone.parameters()).dtype

    def step_backbone(self) -> MotionDiT:
        """The backbone the steps run: the model's own, or a bf16 / int8 copy of it (made on first use).

        With the ONNX backend this is the fp32 backbone (the DiT cache's projections run in it).
        """
        if self._step_backbone is None:
            backbone = self.model.backbone
            if self.acceleration.precision == "bf16":
                backbone = copy.deepcopy(backbone).to(torch.bfloat16).eval()
                backbone.requires_grad_(False)
            elif self.acceleration.precision == "int8" and self.onnx is None:
                backbone = quantized_backbone(backbone)
            self._step_backbone = backbone
        return self._step_backbone

    def step_blocks(self) -> BlocksFn | None:
        """The compiled block stack (built on first use), or None for the eager one."""
        if not self.acceleration.compile:
            return None
        if self._step_blocks is None:
            backend = self.acceleration.compile_backend
            # Freezing folds the (fixed) weights into the graph so inductor can prepack them for oneDNN.
            options = {"freezing": True} if backend == "inductor" else None
            self._step_blocks = torch.compile(
                self.step_backbone().run_blocks, backend=backend, dynamic=False, options=options
            )
        return self._step_blocks

    # ------------------------------------------------------------------ preparation

    @torch.inference_mode()
    def prepare(self, conditions: Mapping[str, Condition]) -> PreparedContext:
        """Encode ``conditions`` (history + modalities, any batch) into a :class:`PreparedContext`.

        Runs the modality encoders and the backbone's context encoder in the model's
        own precision, then casts to the step dtype.
        """
        model = self.model
        encoded = model.encode_conditions(conditions)
        prepared = model.backbone.step_context(encoded.cache, encoded.modulations)
        step_dtype = self.step_dtype
        return prepared if step_dtype == prepared.dtype else prepared.to(step_dtype)

    def _denoise(self, x_t: Tensor, t: Tensor, prepared: PreparedContext, cache: DiTCacheState | None) -> Tensor:
        """x0_hat [B,H,F] in fp32 from the step backend."""
        if self.onnx is not None:
            return self.onnx.denoise(x_t, t, prepared, cache=cache, backbone=self.step_backbone())
        out = denoise_prepared(
            self.step_backbone(), x_t.to(prepared.dtype), t, prepared, blocks=self.step_blocks(), cache=cache
        )
        return out.to(x_t.dtype)

    # ------------------------------------------------------------------ sampling

    @torch.inference_mode()
    def sample(
        self,
        conditions: Mapping[str, Condition],
        *,
        guidance: Guidance | None = None,
        num_inference_steps: int = 50,
        generator: torch.Generator | None = None,
        x_T: Tensor | None = None,
        scheduler: Scheduler | None = None,
        x0_projection: X0Projection | None = None,
        guidance_interval: tuple[int, int] | None = None,
    ) -> SampleResult:
        """Sample normalized x0 [B,H,F] for ``conditions`` (which must include ``history`` [B,L,F]).

        guidance: how the modalities are combined (default: no CFG).
        generator: draws the starting noise on the CPU (so a seed gives the same
            sample on any device); ``x_T`` [B,H,F] gives it explicitly instead.
        scheduler: DDIM (default), DPM-Solver++ or any object with the scheduler surface
            (:class:`~omg_core.diffusion.samplers.Scheduler`); its timesteps are set here.
        x0_projection: applied to every step's x0 prediction [B,H,F] before the scheduler update
            (:class:`omg_core.runtime.DataRangeProjection`); None: the paper's plain update.
        guidance_interval: ``(low, high)``: CFG only at steps whose timestep is in [low, high]; the others
            run the single all-conditions branch. None: CFG at every step.
        """
        if HISTORY_KEY not in conditions:
            raise ModelInputError(f"conditions: missing {HISTORY_KEY!r} (the motion history [B,L,F])")
        device = self.device
        start = time.perf_counter()
        acc = self.acceleration
        cfg = self.model.config
        guidance = guidance if guidance is not None else Guidance.none()
        conditions = {name: condition.to(device) for name, condition in conditions.items()}
        batch = conditions[HISTORY_KEY].batch_size
        shape = (batch, cfg.horizon, cfg.feature_dim)
        if x_T is None:
            x_t = torch.randn(shape, generator=generator, dtype=torch.float32).to(device)
        else:
            if tuple(x_T.shape) != shape:
                raise ModelInputError(f"x_T: expected {list(shape)} = [B,H,F], got {list(x_T.shape)}")
            x_t = x_T.to(device=device, dtype=torch.float32)
        scheduler = scheduler if scheduler is not None else DDIMScheduler()
        scheduler.set_timesteps(num_inference_steps)
        timesteps = [int(t) for t in scheduler.timesteps.tolist()]
        plan = guidance.plan(list(conditions))
        # Outside the guidance interval a step runs only the branch that keeps every given modality.
        conditional = GuidancePlan(
            branches=(frozenset(n for n in conditions if n != HISTORY_KEY),), scales=(), null_base=False
        )
        guided = [guidance_interval is None or guidance_interval[0] <= t <= guidance_interval[1] for t in timesteps]
        if not plan.null_base:
            guided = [True] * len(timesteps)  # nothing to skip: the plan already is one branch
        stats = SamplingStats(steps=len(timesteps), branches=plan.nfe, acceleration=self.describe())
        stats.guided_steps = sum(guided)
        stats.nfe_nominal = sum(plan.nfe if g else 1 for g in guided)

        guided_steps = sum(guided)
        if acc.cache_context:
            full = self._cached_steps(conditions, plan, batch, guided_steps, stats) if guided_steps else None
            single = (
                self._cached_steps(conditions, conditional, batch, len(timesteps) - guided_steps, stats)
                if guided_steps < len(timesteps)
                else None
            )
        else:
            full = self._uncached_steps(conditions, guidance, batch, stats)
            single = self._uncached_steps(conditions, Guidance.none(), batch, stats)

        for timestep, with_cfg in zip(timesteps, guided, strict=True):
            t_batch = torch.full((batch,), timestep, dtype=torch.long, device=device)
            step_fn = full if with_cfg else single
            assert step_fn is not None
            x0_pred = step_fn(x_t, t_batch)
            if x0_projection is not None:
                x0_pred = x0_projection(x0_pred)
            x_t = scheduler.step(x0_pred.float(), timestep, x_t)
        _sync(device)
        stats.sampling_s = time.perf_counter() - start
        # The schedulers end on the clean sample (DDIM: abar = 1; DPM-Solver: sigma = 0), for DDIM exactly
        # the last x0 prediction.
        return SampleResult(x0=x_t.float(), stats=stats, guidance_plan=plan)

    def describe(self) -> str:
        text = self.acceleration.describe()
        return f"{text}+onnxruntime" if self.onnx is not None and self.acceleration.backend != "onnxruntime" else text

    def _timed(self, stats: SamplingStats, function: Callable[[], Tensor]) -> Tensor:
        device = self.device
        _sync(device)
        start = time.perf_counter()
        out = function()
        _sync(device)
        stats.denoiser_s += time.perf_counter() - start
        return out

    def _uncached_steps(
        self, conditions: dict[str, Condition], guidance: Guidance, batch: int, stats: SamplingStats
    ) -> Callable[[Tensor, Tensor], Tensor]:
        """Every step re-encodes the conditions (the model's own forward, or prepare + step backend)."""
        acc = self.acceleration
        plain = acc.precision == "fp32" and not acc.compile and self.onnx is None

        def model_fn(x: Tensor, t: Tensor, branch_conditions: dict[str, Condition]) -> Tensor:
            def run() -> Tensor:
                if plain:
                    return self.model(x, t, branch_conditions)
                return self._denoise(x, t, self.prepare(branch_conditions), None)

            out = self._timed(stats, run)
            stats.backend_calls += 1
            stats.nfe += x.shape[0] // batch
            return out

        def step(x_t: Tensor, t: Tensor) -> Tensor:
            return guidance.predict(model_fn, x_t, t, conditions, batched=acc.batched_cfg)

        return step

    def _cached_steps(
        self,
        conditions: dict[str, Condition],
        plan: GuidancePlan,
        batch: int,
        num_steps: int,
        stats: SamplingStats,
    ) -> Callable[[Tensor, Tensor], Tensor]:
        """Conditions are encoded once per call group; each step only runs the denoiser."""
        acc = self.acceleration
        branches = list(plan.branches)
        groups = [branches] if acc.batched_cfg else [[keep] for keep in branches]
        encode_start = time.perf_counter()
        prepared = [self.prepare(expand_branches(conditions, group, batch)) for group in groups]
        _sync(self.device)
        stats.encode_s += time.perf_counter() - encode_start
        caches = [None if acc.dit_cache is None else DiTCacheState(acc.dit_cache, num_steps) for _ in groups]

        def step(x_t: Tensor, t: Tensor) -> Tensor:
            predictions: list[Tensor] = []
            for group, context, cache in zip(groups, prepared, caches, strict=True):
                copies = len(group)
                x_in = x_t if copies == 1 else _repeat(x_t, copies)  # [B,H,F] -> [copies*B,H,F]
                t_in = t if copies == 1 else _repeat(t, copies)
                skipped_before = 0 if cache is None else cache.skipped_steps
                out = self._timed(stats, functools.partial(self._denoise, x_in, t_in, context, cache))
                if cache is not None:
                    cache.advance()
                if cache is not None and cache.skipped_steps > skipped_before:
                    stats.skipped_calls += 1
                else:
                    stats.backend_calls += 1
                    stats.nfe += copies
                # [copies*B,H,F] -> copies x [B,H,F], in branch order
                predictions.extend(out.reshape((copies, batch) + tuple(out.shape[1:])).unbind(0))
            return plan.combine(predictions)

        return step
