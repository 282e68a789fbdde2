"""The paper's runtime table ("Runtime Acceleration Analysis") measured on this machine.

One 60-frame chunk (2 s at 30 FPS) is sampled with 50-step DDIM and 2-branch
classifier-free guidance (a text-like context modality at the paper's global
scale 2.5) by a **randomly initialized** model of the chosen preset: timing
does not depend on the weights, and no trained weights ship yet. Each row
adds one acceleration to the row above it; the ONNX Runtime rows replace the
PyTorch step backend of the "context caching" row (the exported graph is
fp32, and compile is PyTorch-side):

=================  ============================================================
eager (naive)      one full forward per branch and step, re-encoding everything
+ batched CFG      both branches in one forward
+ context caching  conditions, K/V, modulations, RoPE once per chunk
+ bf16             per-step backbone from bf16 weights
+ DiT cache        blocks skipped when the modulated input barely changed
+ torch.compile    the block stack compiled (inductor, weights frozen)
+ int8             the context-caching row with int8 dynamic quantization
ONNX Runtime       exported fp32 step on the cached context
ORT + DiT cache    the same with the DiT cache
ORT int8           the int8-quantized export
auto               ``AccelerationConfig.auto()``: the backend measured on this
                   machine (:mod:`omg_core.runtime.autotune`)
=================  ============================================================

Columns: median sampling ms and denoiser ms over ``repeats`` timed runs after
``warmup`` runs; NFE = branch predictions computed and backend forward calls;
speedup over the naive row; max |Δ| of the normalized x0 from the naive row's
(same starting noise); ``auto``: the row whose backend the auto-tuner chose.
The "text" input stands for cached T5 embeddings: ``text_tokens`` random 768-D
vectors through the modality's real ContextProjector, so the measured work is
exactly the sampler's.

``samplers`` adds one row per few-step sampler (``dpmpp_2m-10:official``,
:func:`~omg_core.diffusion.samplers.parse_sampler`), run with the auto backend.
With ``model`` (a trained checkpoint; ``"default"``: the shipped one) the rows
time that model, conditioned on its first modality's example input; with
``data`` too, every row gets the quality columns of
:mod:`omg_core.runtime.quality` on the dataset's held-out windows (GT MPJPE,
jerk vs real, foot sliding, distance to the naive row's motions).
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import Tensor

from omg_core._version import __version__
from omg_core.conditioning import HISTORY_KEY, Condition
from omg_core.diffusion.guidance import DEFAULT_GUIDANCE_SCALE, Guidance
from omg_core.errors import ConfigError
from omg_core.model.config import PRESETS
from omg_core.model.denoiser import OMGDenoiser
from omg_core.runtime.acceleration import (
    AccelerationConfig,
    DiTCacheConfig,
    GuidedSampler,
)
from omg_core.runtime.autotune import AutoDecision
from omg_core.runtime.bench_modality import (  # noqa: F401 - BenchTextSpec re-exported
    _T5_BASE_WIDTH,
    BENCH_MODALITY,
    BenchTextConfig,
    BenchTextSpec,
    bench_modality,
)
from omg_core.plugins.manager import resolve_modalities
from omg_core.runtime.quality import QualityRow

__all__ = [
    "BENCH_MODALITY",
    "ROW_NAMES",
    "BenchReport",
    "BenchRow",
    "BenchTextConfig",
    "BenchTextSpec",
    "MachineInfo",
    "bench_modality",
    "format_report",
    "machine_info",
    "run_bench",
]

ROW_NAMES: tuple[str, ...] = (
    "eager",
    "batched_cfg",
    "context_cache",
    "bf16",
    "dit_cache",
    "compile",
    "int8",
    "onnxruntime",
    "onnxruntime_dit_cache",
    "onnxruntime_int8",
    "auto",
)
_ROW_LABELS = {
    "eager": "eager (naive)",
    "batched_cfg": "+ batched CFG",
    "context_cache": "+ context caching",
    "bf16": "+ bf16",
    "dit_cache": "+ DiT cache",
    "compile": "+ torch.compile",
    "int8": "+ int8 (on context caching)",
    "onnxruntime": "ONNX Runtime",
    "onnxruntime_dit_cache": "ONNX Runtime + DiT cache",
    "onnxruntime_int8": "ONNX Runtime int8",
    "auto": "auto",
}


# --------------------------------------------------------------------------- report types


class MachineInfo(BaseModel):
    model_config = ConfigDict(extra="forbid")

    cpu: str
    logical_cores: int
    torch_threads: int
    torch: str
    python: str
    platform: str
    device: str
    onnxruntime: str | None = None


class BenchRow(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str
    label: str
    acceleration: str
    sampler: str = ""
    available: bool = True
    note: str | None = None
    auto: bool = Field(False, description="This row's backend is what AccelerationConfig.auto() chose.")
    sampling_ms: float | None = Field(None, description="Median over the timed runs.")
    sampling_ms_min: float | None = Field(None, description="Fastest timed run (least disturbed by other load).")
    sampling_ms_runs: list[float] = Field(default_factory=list)
    denoiser_ms: float | None = None
    encode_ms: float | None = None
    nfe: int | None = None
    backend_calls: int | None = None
    speedup: float | None = None
    max_abs_dev: float | None = None
    mean_abs_dev: float | None = None
    setup_s: float | None = Field(None, description="One-time cost before the first run (compile, export).")
    quality: QualityRow | None = Field(None, description="Held-out quality columns (with a trained model and data).")


class BenchReport(BaseModel):
    model_config = ConfigDict(extra="forbid")

    omg_version: str = __version__
    preset: str
    model: str = Field("random init", description="'random init' or the trained checkpoint timed.")
    parameters: int
    random_init: bool = True
    steps: int
    batch: int
    frames: int
    chunk_seconds: float
    guidance: dict[str, Any]
    context_tokens: int
    repeats: int
    warmup: int
    machine: MachineInfo
    rows: list[BenchRow]
    auto: AutoDecision | None = None
    data: str | None = None
    real: dict[str, Any] | None = Field(None, description="The held-out windows' own jerk and foot sliding.")

    def best(self) -> BenchRow | None:
        timed = [row for row in self.rows if row.sampling_ms is not None]
        return min(timed, key=lambda row: row.sampling_ms or float("inf")) if timed else None


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info(device: str | torch.device = "cpu") -> MachineInfo:
    device = torch.device(device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else _cpu_name()
    try:
        import onnxruntime

        ort_version: str | None = onnxruntime.__version__
    except ImportError:
        ort_version = None
    return MachineInfo(
        cpu=_cpu_name(),
        logical_cores=os.cpu_count() or 1,
        torch_threads=torch.get_num_threads(),
        torch=torch.__version__,
        python=platform.python_version(),
        platform=platform.platform(),
        device=f"{device.type}: {name}",
        onnxruntime=ort_version,
    )


# --------------------------------------------------------------------------- the run


def _row_configs(dit_cache: DiTCacheConfig) -> dict[str, AccelerationConfig]:
    eager = AccelerationConfig.naive()
    batched = eager.model_copy(update={"batched_cfg": True})
    cached = batched.model_copy(update={"cache_context": True})
    bf16 = cached.model_copy(update={"precision": "bf16"})
    cache = bf16.model_copy(update={"dit_cache": dit_cache})
    compiled = cache.model_copy(update={"compile": True})
    ort = cached.model_copy(update={"backend": "onnxruntime"})
    return {
        "eager": eager,
        "batched_cfg": batched,
        "context_cache": cached,
        "bf16": bf16,
        "dit_cache": cache,
        "compile": compiled,
        "int8": cached.model_copy(update={"precision": "int8"}),
        "onnxruntime": ort,
        "onnxruntime_dit_cache": ort.model_copy(update={"dit_cache": dit_cache}),
        "onnxruntime_int8": ort.model_copy(update={"precision": "int8"}),
        "auto": AccelerationConfig.auto(),
    }


def _backend_of(acceleration: AccelerationConfig) -> tuple[str, str, int | None, bool]:
    """What the auto-tuner decides (backend, precision, ORT threads) plus whether CFG is batched and cached."""
    exact = acceleration.batched_cfg and acceleration.cache_context and acceleration.dit_cache is None
    return acceleration.backend, acceleration.precision, acceleration.ort_threads, exact and not acceleration.compile


def _trained_conditions(pipe: Any, batch: int) -> tuple[dict[str, Condition], int]:
    """History (the standing pose) + the first modality's example input, batched; and its context tokens."""
    model = pipe.model
    conditions: dict[str, Condition] = {
        HISTORY_KEY: Condition(pipe.encode_history(pipe.default_history()), torch.ones(1, dtype=torch.bool))
    }
    tokens = 0
    if pipe.modalities:
        from omg_core.plugins.manager import get_modality

        name = pipe.modalities[0]
        spec, config = get_modality(name), model.modality_configs[name]
        raw = spec.example_input(config, pipe.horizon, pipe.fps)
        condition = spec.preprocess(raw, config, horizon=pipe.horizon, fps=pipe.fps)
        conditions[name] = condition
        tokens = int(condition.mask.shape[-1]) if condition.mask.dim() > 1 else 1
    if batch > 1:
        conditions = {
            key: Condition(
                value=torch.cat([c.value] * batch), mask=torch.cat([c.mask] * batch),
                extra=None if c.extra is None else {k: torch.cat([v] * batch) for k, v in c.extra.items()},
            )
            for key, c in conditions.items()
        }
    return conditions, tokens


def run_bench(
    preset: str = "B",
    *,
    steps: int = 50,
    batch: int = 1,
    repeats: int = 3,
    warmup: int = 1,
    rows: Sequence[str] | None = None,
    guidance_scale: float = DEFAULT_GUIDANCE_SCALE,
    text_tokens: int = 50,
    dit_cache_threshold: float | None = None,
    device: str | torch.device = "cpu",
    seed: int = 0,
    samplers: Sequence[str] = (),
    model: str | None = None,
    data: str | os.PathLike | None = None,
    windows: int = 16,
    progress: Callable[[str], None] | None = None,
) -> BenchReport:
    """Measure every row (or those named in ``rows``), the ``samplers`` rows, and return the table.

    model: a trained checkpoint to time instead of a random ``preset`` ("default": the shipped model).
    data: with ``model``, add held-out quality columns over ``windows`` windows of its ``val`` split.
    """
    from omg_core.diffusion.samplers import SamplerConfig, make_scheduler, parse_sampler

    if model is None and preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; expected one of {sorted(PRESETS)}")
    if data is not None and model is None:
        raise ConfigError("bench --data measures quality, which needs a trained model: give --model too")
    selected = list(ROW_NAMES) if rows is None else list(rows)
    unknown = [name for name in selected if name not in ROW_NAMES]
    if unknown:
        raise ConfigError(f"unknown bench rows {unknown}; expected names from {list(ROW_NAMES)}")
    if "eager" not in selected:
        selected.insert(0, "eager")  # the reference for speedup and deviation
    sampler_rows = {text: parse_sampler(text) for text in samplers}
    for name, value in (("steps", steps), ("batch", batch), ("repeats", repeats), ("text_tokens", text_tokens)):
        if value < 1:
            raise ConfigError(f"{name} must be >= 1, got {value}")
    if warmup < 0:
        raise ConfigError(f"warmup must be >= 0, got {warmup}")
    say = progress or (lambda message: None)
    device = torch.device(device)
    dit_cache = DiTCacheConfig() if dit_cache_threshold is None else DiTCacheConfig(threshold=dit_cache_threshold)
    configs = _row_configs(dit_cache)
    guidance = Guidance.global_scale(guidance_scale)
    pipe = None

    with bench_modality():
        if model is not None:
            from omg_core.runtime.pipeline import OMG

            pipe = OMG.from_pretrained(None if model == "default" else model, device=device)
            denoiser = pipe.model
            conditions, tokens = _trained_conditions(pipe, batch)
            preset = pipe.config.preset if pipe.config is not None and pipe.config.preset else "custom"
        else:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed)
                denoiser = OMGDenoiser(preset, resolve_modalities([BenchTextConfig()])).to(device).eval()
            tokens = text_tokens
            generator = torch.Generator().manual_seed(seed + 1)
            conditions = {
                # Random normalized history frames: the timing does not depend on their values.
                HISTORY_KEY: Condition(
                    torch.randn(batch, denoiser.config.history_len, denoiser.config.feature_dim, generator=generator),
                    torch.ones(batch, dtype=torch.bool),
                ),
                BENCH_MODALITY: Condition(
                    torch.randn(batch, text_tokens, _T5_BASE_WIDTH, generator=generator),
                    torch.ones(batch, text_tokens, dtype=torch.bool),
                ),
            }
        denoiser.requires_grad_(False)
        cfg = denoiser.config
        x_T = torch.randn(batch, cfg.horizon, cfg.feature_dim, generator=torch.Generator().manual_seed(seed + 2))
        decision = None
        if "auto" in selected or sampler_rows:
            say("auto: choosing the backend for this machine (measured once, then cached) ...")
            from omg_core.runtime.autotune import resolve_auto

            decision = resolve_auto(denoiser, progress=say)
            say(f"auto: {decision.summary()}")
        plan: list[tuple[str, str, AccelerationConfig, SamplerConfig]] = [
            (name, _ROW_LABELS[name], configs[name], SamplerConfig(steps=steps)) for name in selected
        ]
        for text, sampler in sampler_rows.items():
            acceleration = decision.acceleration if decision is not None else AccelerationConfig()
            plan.append((f"sampler:{text}", f"{sampler.describe()} (auto)", acceleration, sampler))
        report_rows: list[BenchRow] = []
        reference: Tensor | None = None
        reference_ms: float | None = None
        for name, label, acceleration, sampler_config in plan:
            row = BenchRow(name=name, label=label, acceleration=acceleration.describe(), sampler=sampler_config.describe())
            say(f"{row.label} ...")
            try:
                setup = time.perf_counter()
                sampler = GuidedSampler(denoiser, acceleration)
                sampler.step_backbone()
                if acceleration.backend == "onnxruntime":
                    row.setup_s = time.perf_counter() - setup  # export + quantization, unless cached
                row.acceleration = sampler.describe()
                first_s = None
                results = []
                for run in range(warmup + repeats):
                    result = sampler.sample(
                        conditions,
                        guidance=guidance,
                        num_inference_steps=sampler_config.steps,
                        x_T=x_T,
                        scheduler=make_scheduler(sampler_config),
                        guidance_interval=sampler_config.guidance_interval,
                    )
                    if run == 0:
                        first_s = result.stats.sampling_s
                    if run >= warmup:
                        results.append(result)
                if name == "compile" and first_s is not None:
                    # The first call compiles; what it took beyond a steady run is the compile cost.
                    steady = statistics.median(r.stats.sampling_s for r in results)
                    row.setup_s = max(first_s - steady, 0.0)
            except Exception as exc:  # a row that cannot run here is reported, not fatal
                if not _is_expected_row_failure(exc):
                    raise
                row.available = False
                row.note = f"{type(exc).__name__}: {exc}"
                report_rows.append(row)
                say(f"{row.label}: not available ({row.note})")
                continue
            if decision is not None and name != "eager":
                row.auto = _backend_of(sampler.acceleration) == _backend_of(decision.acceleration)
            timings = [1e3 * r.stats.sampling_s for r in results]
            row.sampling_ms_runs = timings
            row.sampling_ms = statistics.median(timings)
            row.sampling_ms_min = min(timings)
            row.denoiser_ms = statistics.median(1e3 * r.stats.denoiser_s for r in results)
            row.encode_ms = statistics.median(1e3 * r.stats.encode_s for r in results)
            row.nfe = results[0].stats.nfe
            row.backend_calls = results[0].stats.backend_calls
            output = results[0].x0
            if name == "eager":
                reference, reference_ms = output, row.sampling_ms
            if reference is not None:
                deviation = (output - reference).abs()
                row.max_abs_dev = float(deviation.max())
                row.mean_abs_dev = float(deviation.mean())
            if reference_ms is not None and row.sampling_ms:
                row.speedup = reference_ms / row.sampling_ms
            report_rows.append(row)
            say(f"{row.label}: {row.sampling_ms:.1f} ms")

        real = None
        if data is not None and pipe is not None:
            from omg_core.runtime.quality import QualitySetting, real_reference, sampling_quality

            settings = {
                name: QualitySetting(sampler=sampler_config, acceleration=acceleration, guidance=guidance)
                for (name, _, acceleration, sampler_config) in plan
                if any(row.name == name and row.available for row in report_rows)
            }
            quality = sampling_quality(pipe, data, settings, reference="eager", windows=windows, progress=say)
            by_name = {row.name: row for row in quality}
            for row in report_rows:
                row.quality = by_name.get(row.name)
            real = real_reference(pipe, data, windows)

    return BenchReport(
        preset=preset,
        model="random init" if model is None else str(model),
        parameters=denoiser.num_parameters(),
        random_init=model is None,
        steps=steps,
        batch=batch,
        frames=cfg.horizon,
        chunk_seconds=cfg.horizon / 30.0,
        guidance=guidance.to_dict(),
        context_tokens=cfg.history_len + tokens,
        repeats=repeats,
        warmup=warmup,
        machine=machine_info(device),
        rows=report_rows,
        auto=decision,
        data=None if data is None else str(data),
        real=real,
    )


def _is_expected_row_failure(exc: BaseException) -> bool:
    """Failures that mean "this row cannot run on this machine" (missing package, no compiler), not a bug."""
    from omg_core.runtime.export import ExportError

    if isinstance(exc, ExportError):
        return True
    # torch.compile without a working C compiler / Triton raises from inductor.
    module = type(exc).__module__ or ""
    return module.startswith(("torch._dynamo", "torch._inductor"))


def _table(header: Sequence[str], body: list[Sequence[str]]) -> list[str]:
    table = [tuple(header), *[tuple(line) for line in body]]
    widths = [max(len(str(line[i])) for line in table) for i in range(len(header))]
    lines = []
    for index, line in enumerate(table):
        cells = [str(cell).ljust(widths[i]) if i == 0 else str(cell).rjust(widths[i]) for i, cell in enumerate(line)]
        lines.append("  ".join(cells).rstrip())
        if index == 0:
            lines.append("  ".join("-" * width for width in widths))
    return lines


def format_report(report: BenchReport) -> str:
    """The table as text (what ``omg bench`` prints without ``--json``)."""
    machine = report.machine
    model = f"{report.parameters / 1e6:.1f} M parameters, " + (
        "random init" if report.random_init else f"trained: {report.model}"
    )
    lines = [
        (
            f"omg bench: preset {report.preset} ({model}), "
            f"{report.frames} frames ({report.chunk_seconds:g} s), {report.steps} DDIM steps, batch {report.batch}, "
            f"CFG {report.guidance}"
        ),
        (
            f"machine: {machine.device}; {machine.logical_cores} logical cores, torch {machine.torch} "
            f"({machine.torch_threads} threads), onnxruntime {machine.onnxruntime or 'not installed'}"
        ),
        f"median of {report.repeats} runs after {report.warmup} warm-up",
        "",
    ]
    header = ["optimization", "sampling ms", "denoiser ms", "NFE (calls)", "speedup", "max |Δ|", "setup s", "auto"]
    quality = any(row.quality is not None for row in report.rows)
    if quality:
        header += ["GT MPJPE mm", "jerk/real", "c-slide m/s", "to naive mm"]
    body = []
    for row in report.rows:
        if not row.available:
            body.append([row.label, "n/a", "", "", "", "", row.note or "", ""] + [""] * (4 if quality else 0))
            continue
        line = [
            row.label,
            f"{row.sampling_ms:.1f}",
            f"{row.denoiser_ms:.1f}",
            f"{row.nfe} ({row.backend_calls})",
            f"{row.speedup:.2f}x" if row.speedup is not None else "",
            f"{row.max_abs_dev:.2e}" if row.max_abs_dev is not None else "",
            f"{row.setup_s:.1f}" if row.setup_s is not None and row.setup_s >= 0.05 else "",
            "<- auto" if row.auto else "",
        ]
        if quality:
            q = row.quality
            line += (
                ["", "", "", ""]
                if q is None
                else [
                    f"{q.gt_mpjpe_mm:.1f}",
                    f"{q.jerk_ratio:.2f}",
                    "" if q.c_slide is None else f"{q.c_slide:.3f}",
                    "" if q.ref_mpjpe_mm is None else f"{q.ref_mpjpe_mm:.1f}",
                ]
            )
        body.append(line)
    lines += _table(header, body)
    best = report.best()
    if best is not None and best.sampling_ms is not None:
        factor = 1e3 * report.chunk_seconds / best.sampling_ms
        lines.append("")
        lines.append(
            f"best: {best.label} — {best.sampling_ms:.0f} ms per {report.chunk_seconds:g} s chunk "
            f"({factor:.1f}x real time)"
        )
    if report.auto is not None:
        lines.append(f"auto: {report.auto.summary()}{' [cached]' if report.auto.from_cache else ''}")
        lines += format_decision(report.auto)
    if quality and report.real is not None:
        lines.append(
            f"quality: {report.rows[0].quality.windows if report.rows[0].quality else '?'} held-out windows of "
            f"{report.data}; real motion: jerk {report.real['jerk']:.1f} m/s³, c-slide "
            f"{report.real['c_slide'] or float('nan'):.3f} m/s"
        )
    return "\n".join(lines)


def format_decision(decision: AutoDecision) -> list[str]:
    """The tuner's candidate table (empty when nothing was measured)."""
    if not decision.results:
        return []
    body = [
        [
            ("* " if row.name == decision.chosen else "  ") + row.name,
            "n/a" if row.ms_per_call is None else f"{row.ms_per_call:.2f}",
            "" if row.max_abs_dev is None else f"{row.max_abs_dev:.1e}",
            "" if row.rel_rms_dev is None else f"{row.rel_rms_dev:.1e}",
            "" if row.sample_rel_rms is None else f"{row.sample_rel_rms:.1e}",
            "" if row.sample_jerk_ratio is None else f"{row.sample_jerk_ratio:.2f}",
            "" if row.within_bound is None else ("yes" if row.within_bound else "no"),
            row.note or "",
        ]
        for row in decision.results
    ]
    header = ["candidate (one CFG call)", "ms", "max |Δ|", "rel RMS", "sample rel RMS", "sample jerk", "in bound", "note"]
    return ["", *_table(header, body)]

