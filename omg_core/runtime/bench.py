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
ONNX Runtime       exported fp32 step on the cached context
ORT + DiT cache    the same with the DiT cache
=================  ============================================================

Columns: median sampling ms and denoiser ms over ``repeats`` timed runs after
``warmup`` runs; NFE = branch predictions computed and backend forward calls;
speedup over the naive row; max |Δ| of the normalized x0 from the naive row's
(same starting noise). The "text" input stands for cached T5 embeddings:
``text_tokens`` random 768-D vectors through the modality's real
ContextProjector, so the measured work is exactly the sampler's.
"""

from __future__ import annotations

import contextlib
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import Tensor, nn

from omg_core._version import __version__
from omg_core.diffusion.guidance import DEFAULT_GUIDANCE_SCALE, HISTORY_KEY, Guidance
from omg_core.errors import ConfigError
from omg_core.model.adapters import ContextProjector
from omg_core.model.conditioning import Condition, ContextTokens
from omg_core.model.config import PRESETS
from omg_core.model.denoiser import OMGDenoiser
from omg_core.plugins.spec import ConditionError, ModalityConfig, ModalitySpec
from omg_core.runtime.acceleration import (
    AccelerationConfig,
    DiTCacheConfig,
    GuidedSampler,
)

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
    "onnxruntime",
    "onnxruntime_dit_cache",
)
_ROW_LABELS = {
    "eager": "eager (naive)",
    "batched_cfg": "+ batched CFG",
    "context_cache": "+ context caching",
    "bf16": "+ bf16",
    "dit_cache": "+ DiT cache",
    "compile": "+ torch.compile",
    "onnxruntime": "ONNX Runtime",
    "onnxruntime_dit_cache": "ONNX Runtime + DiT cache",
}
BENCH_MODALITY = "bench_text"
_T5_BASE_WIDTH = 768


# --------------------------------------------------------------------------- the text-like modality


class BenchTextConfig(ModalityConfig):
    """Cached sentence-encoder tokens (T5-Base width) as a context modality; used only by the benchmark."""

    kind: Literal["bench_text"] = "bench_text"
    dropout: float = 0.3
    guidance_scale: float = DEFAULT_GUIDANCE_SCALE
    embed_dim: int = Field(_T5_BASE_WIDTH, ge=1, description="Width of the cached token embeddings.")


class _PassThroughTokens(nn.Module):
    def forward(self, condition: Condition) -> ContextTokens:
        return ContextTokens(tokens=condition.value, mask=condition.mask)  # [B,N,E], [B,N]


class BenchTextSpec(ModalitySpec):
    """Raw input: a float array [N, embed_dim] of token embeddings (what a frozen T5 would have produced)."""

    name = BENCH_MODALITY
    interface = "context"
    config_class = BenchTextConfig

    def input_dim(self, config: BenchTextConfig) -> int:
        return config.embed_dim

    def preprocess(self, raw: Any, config: BenchTextConfig, *, horizon: int, fps: float) -> Condition:
        tokens = torch.as_tensor(np.asarray(raw, dtype=np.float32))
        if tokens.dim() != 2 or tokens.shape[1] != config.embed_dim:
            raise ConditionError(
                f"{BENCH_MODALITY}: expected token embeddings (N, {config.embed_dim}), got {tuple(tokens.shape)}"
            )
        return Condition(value=tokens[None], mask=torch.ones(1, tokens.shape[0], dtype=torch.bool))  # [N,E] -> [1,N,E]

    def build_encoder(self, config: BenchTextConfig, hidden_dim: int) -> nn.Module:
        return _PassThroughTokens()

    def build_adapter(self, config: BenchTextConfig, hidden_dim: int, num_layers: int) -> nn.Module:
        return ContextProjector(config.embed_dim, hidden_dim)

    def null_condition(self, config: BenchTextConfig, batch_size: int, horizon: int) -> Condition:
        return Condition(
            value=torch.zeros(batch_size, 1, config.embed_dim), mask=torch.zeros(batch_size, 1, dtype=torch.bool)
        )

    def example_input(self, config: BenchTextConfig, horizon: int, fps: float) -> np.ndarray:
        return np.random.default_rng(0).standard_normal((12, config.embed_dim)).astype(np.float32)


@contextlib.contextmanager
def bench_modality() -> Iterator[None]:
    """Register the benchmark's modality for the duration of a run (and only then)."""
    from omg_core.plugins import (
        hookimpl,
        list_modalities,
        register_plugin,
        unregister_plugin,
    )

    if BENCH_MODALITY in list_modalities():
        yield
        return

    class _BenchPlugin:
        @hookimpl
        def omg_register_modalities(self, register: Callable[[ModalitySpec], None]) -> None:
            register(BenchTextSpec())

    name = f"omg-bench-{os.getpid()}"
    register_plugin(_BenchPlugin(), name=name)
    try:
        yield
    finally:
        unregister_plugin(name)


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
    available: bool = True
    note: str | None = None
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


class BenchReport(BaseModel):
    model_config = ConfigDict(extra="forbid")

    omg_version: str = __version__
    preset: str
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
    return {
        "eager": eager,
        "batched_cfg": batched,
        "context_cache": cached,
        "bf16": bf16,
        "dit_cache": cache,
        "compile": compiled,
        "onnxruntime": cached,
        "onnxruntime_dit_cache": cached.model_copy(update={"dit_cache": dit_cache}),
    }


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
    progress: Callable[[str], None] | None = None,
) -> BenchReport:
    """Measure every row (or those named in ``rows``) and return the table."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; expected one of {sorted(PRESETS)}")
    selected = list(ROW_NAMES) if rows is None else list(rows)
    unknown = [name for name in selected if name not in ROW_NAMES]
    if unknown:
        raise ConfigError(f"unknown bench rows {unknown}; expected names from {list(ROW_NAMES)}")
    if "eager" not in selected:
        selected.insert(0, "eager")  # the reference for speedup and deviation
    for name, value in (("steps", steps), ("batch", batch), ("repeats", repeats), ("text_tokens", text_tokens)):
        if value < 1:
            raise ConfigError(f"{name} must be >= 1, got {value}")
    if warmup < 0:
        raise ConfigError(f"warmup must be >= 0, got {warmup}")
    say = progress or (lambda message: None)
    device = torch.device(device)
    dit_cache = DiTCacheConfig() if dit_cache_threshold is None else DiTCacheConfig(threshold=dit_cache_threshold)
    configs = _row_configs(dit_cache)

    with bench_modality():
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model = OMGDenoiser(preset, [BenchTextConfig()]).to(device).eval()
        model.requires_grad_(False)
        cfg = model.config
        generator = torch.Generator().manual_seed(seed + 1)
        embeddings = torch.randn(batch, text_tokens, _T5_BASE_WIDTH, generator=generator)
        conditions = {
            # Random normalized history frames: the timing does not depend on their values.
            HISTORY_KEY: Condition(
                torch.randn(batch, cfg.history_len, cfg.feature_dim, generator=generator),
                torch.ones(batch, dtype=torch.bool),
            ),
            BENCH_MODALITY: Condition(embeddings, torch.ones(batch, text_tokens, dtype=torch.bool)),
        }
        guidance = Guidance.global_scale(guidance_scale)
        x_T = torch.randn(batch, cfg.horizon, cfg.feature_dim, generator=generator)
        report_rows: list[BenchRow] = []
        reference: Tensor | None = None
        reference_ms: float | None = None
        with tempfile.TemporaryDirectory(prefix="omg-bench-") as scratch:
            for name in selected:
                acceleration = configs[name]
                row = BenchRow(name=name, label=_ROW_LABELS[name], acceleration=acceleration.describe())
                say(f"{row.label} ...")
                try:
                    onnx = None
                    if name.startswith("onnxruntime"):
                        from omg_core.runtime.export import (
                            ExportError,
                            export_onnx,
                            onnx_available,
                        )

                        ok, missing = onnx_available()
                        if not ok:
                            raise ExportError(f"not installed: {missing}")
                        onnx = Path(scratch) / f"{preset}.onnx"
                        if not onnx.exists():  # one export serves both ONNX rows
                            export_start = time.perf_counter()
                            export_onnx(model, onnx, preset=preset, verify=False)
                            row.setup_s = time.perf_counter() - export_start
                        row.acceleration = f"{acceleration.describe()}+onnxruntime"
                    sampler = GuidedSampler(model, acceleration, onnx=onnx)
                    first_s = None
                    results = []
                    for run in range(warmup + repeats):
                        result = sampler.sample(conditions, guidance=guidance, num_inference_steps=steps, x_T=x_T)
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

    return BenchReport(
        preset=preset,
        parameters=model.num_parameters(),
        steps=steps,
        batch=batch,
        frames=cfg.horizon,
        chunk_seconds=cfg.horizon / 30.0,
        guidance=guidance.to_dict(),
        context_tokens=cfg.history_len + text_tokens,
        repeats=repeats,
        warmup=warmup,
        machine=machine_info(device),
        rows=report_rows,
    )


def _is_expected_row_failure(exc: BaseException) -> bool:
    """Failures that mean "this row cannot run on this machine" (missing package, no compiler), not a bug."""
    from omg_core.runtime.export import ExportError

    if isinstance(exc, ExportError):
        return True
    # torch.compile without a working C compiler / Triton raises from inductor.
    module = type(exc).__module__ or ""
    return module.startswith(("torch._dynamo", "torch._inductor"))


def format_report(report: BenchReport) -> str:
    """The table as text (what ``omg bench`` prints without ``--json``)."""
    machine = report.machine
    lines = [
        (
            f"omg bench: preset {report.preset} ({report.parameters / 1e6:.1f} M parameters, random init), "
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
    header = ("optimization", "sampling ms", "denoiser ms", "NFE (calls)", "speedup", "max |Δ|", "setup s")
    table = [header]
    for row in report.rows:
        if not row.available:
            table.append((row.label, "n/a", "", "", "", "", row.note or ""))
            continue
        table.append(
            (
                row.label,
                f"{row.sampling_ms:.1f}",
                f"{row.denoiser_ms:.1f}",
                f"{row.nfe} ({row.backend_calls})",
                f"{row.speedup:.2f}x" if row.speedup is not None else "",
                f"{row.max_abs_dev:.2e}" if row.max_abs_dev is not None else "",
                f"{row.setup_s:.1f}" if row.setup_s is not None and row.setup_s >= 0.05 else "",
            )
        )
    widths = [max(len(str(line[i])) for line in table) for i in range(len(header))]
    for index, line in enumerate(table):
        cells = [str(cell).ljust(widths[i]) if i == 0 else str(cell).rjust(widths[i]) for i, cell in enumerate(line)]
        lines.append("  ".join(cells).rstrip())
        if index == 0:
            lines.append("  ".join("-" * width for width in widths))
    best = report.best()
    if best is not None and best.sampling_ms is not None:
        factor = 1e3 * report.chunk_seconds / best.sampling_ms
        lines.append("")
        lines.append(
            f"best: {best.label} — {best.sampling_ms:.0f} ms per {report.chunk_seconds:g} s chunk "
            f"({factor:.1f}x real time)"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m omg_core.runtime.bench`` (same options as ``omg bench``)."""
    from omg_core.cli.main import main as cli_main

    return cli_main(["bench", *(argv if argv is not None else sys.argv[1:])])


if __name__ == "__main__":
    sys.exit(main())
