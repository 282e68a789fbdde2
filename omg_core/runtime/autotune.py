"""``AccelerationConfig.auto()``: choose the denoiser backend by measuring it on this machine, once.

Which backend is fastest depends on the CPU far more than on the model: bf16 halves a step on a CPU
with AMX and makes it 3-8x *slower* on an AVX2-only one; int8 kernels need VNNI (or AVX2) to pay off;
ONNX Runtime beats PyTorch eager on small, overhead-bound models. So the first time a model is used on
a machine the tuner

1. builds every candidate backend (:data:`CANDIDATES`: PyTorch fp32 / bf16 / int8, ONNX Runtime fp32
   with the default and with all-core threading, ONNX Runtime int8) for the model,
2. times one CFG-batched denoiser call of each, interleaved round by round so that a burst of load on a
   shared host hits every candidate alike (median per candidate; a candidate already 3x slower than
   fp32 after its first round is dropped),
3. measures each candidate against PyTorch fp32 on the same inputs: one x0 prediction at several noise
   levels (max |Δ| and relative RMS, in the model's normalized units, reported), and a whole 10-step
   sampling chain from the same noise, whose output must stay within ``tolerance_rel_rms`` of fp32's and
   must not be jerkier than fp32's by more than ``tolerance_jerk`` (RMS of the third difference over
   frames). The second bound is the one that matters for motion: quantization noise is high-frequency,
   and on the shipped model int8 passed a 2 % per-call bound yet made the motion 3-4x jerkier,
4. keeps the fastest candidate within the accuracy bound that beats fp32 eager by at least
   ``margin``; otherwise fp32 eager (:func:`choose`). fp32 eager is always measured and always
   eligible, so the choice is never slower than it *in the measured table*.

The decision is written to ``$OMG_CACHE_DIR/runtime/auto/<key>.json`` (default
``~/.cache/omg/runtime/auto``), keyed by the machine (CPU model, the instruction-set flags that decide
kernels, cores, torch threads), the library versions (omg, torch, onnxruntime) and the model (backbone
config, modulation inputs, a digest of the weights); a change to any of them tunes again. ONNX exports
the candidates need are cached next to it (``runtime/onnx/<digest>[-int8].onnx``).

``OMG_AUTOTUNE=0`` turns measurement off (auto resolves to PyTorch fp32 without timing anything),
``OMG_AUTOTUNE=torch`` restricts the candidates to PyTorch (no ONNX export).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import platform
import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from pydantic import BaseModel, ConfigDict, Field

from omg_core._version import __version__
from omg_core.conditioning import HISTORY_KEY, Condition
from omg_core.diffusion.guidance import Guidance
from omg_core.diffusion.scheduler import DDIMScheduler
from omg_core.errors import ConfigError
from omg_core.model.denoiser import OMGDenoiser
from omg_core.runtime.acceleration import AccelerationConfig, GuidedSampler, expand_branches

if TYPE_CHECKING:
    from omg_core.runtime.export import OnnxDenoiser

__all__ = [
    "CANDIDATES",
    "AutoDecision",
    "CandidateResult",
    "TuneConfig",
    "cache_root",
    "choose",
    "decision_key",
    "machine_fingerprint",
    "model_fingerprint",
    "onnx_session",
    "resolve_auto",
    "tune",
]

log = logging.getLogger("omg.autotune")

REFERENCE = "torch-fp32"
# name -> the backend fields of an AccelerationConfig ("all" threads: every logical core).
CANDIDATES: dict[str, dict[str, Any]] = {
    "torch-fp32": {"backend": "torch", "precision": "fp32"},
    "torch-bf16": {"backend": "torch", "precision": "bf16"},
    "torch-int8": {"backend": "torch", "precision": "int8"},
    "onnxruntime-fp32": {"backend": "onnxruntime", "precision": "fp32"},
    "onnxruntime-fp32-all-cores": {"backend": "onnxruntime", "precision": "fp32", "ort_threads": "all"},
    "onnxruntime-int8": {"backend": "onnxruntime", "precision": "int8"},
}
# The CPU flags that decide which kernels run (x86 /proc/cpuinfo names; ARM "Features").
_KERNEL_FLAGS = (
    "avx", "avx2", "fma", "f16c", "avx512f", "avx512bw", "avx512vl", "avx512_vnni", "avx512_bf16", "avx512_fp16",
    "avx_vnni", "amx_tile", "amx_bf16", "amx_int8", "asimd", "asimddp", "bf16", "i8mm", "sve", "sve2",
)
_FORMAT = "omg-auto-decision"
_FORMAT_VERSION = 2


class TuneConfig(BaseModel):
    """How the tuner measures (defaults: a few seconds for the B preset on 2 cores)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    rounds: int = Field(5, ge=1, le=100, description="Timed rounds; every candidate runs `calls` calls per round.")
    calls: int = Field(2, ge=1, le=100, description="Denoiser calls per candidate and round.")
    warmup: int = Field(2, ge=0, le=100, description="Untimed calls per candidate before timing.")
    branches: int = Field(2, ge=1, le=8, description="CFG branches batched per call (2: the null and the conditional).")
    chain_steps: int = Field(10, ge=1, le=100, description="DDIM steps of the accuracy chain (official timesteps).")
    tolerance_rel_rms: float = Field(
        0.05, gt=0, description="Largest RMS(Δ) / RMS(fp32) of the chain's output a candidate may have."
    )
    tolerance_jerk: float = Field(
        0.05, ge=0, description="Largest relative increase of the chain output's frame jerk over fp32's."
    )
    margin: float = Field(0.05, ge=0, lt=1, description="A candidate must be this much faster than fp32 to be chosen.")
    prune_factor: float = Field(3.0, gt=1, description="Stop timing a candidate this much slower than fp32.")


class CandidateResult(BaseModel):
    """One candidate's row of the tuning table."""

    model_config = ConfigDict(extra="forbid")

    name: str
    acceleration: str = ""
    available: bool = True
    note: str | None = None
    ms_per_call: float | None = Field(None, description="Median over the timed rounds.")
    ms_per_call_min: float | None = None
    rounds: int = 0
    max_abs_dev: float | None = Field(None, description="One x0 prediction: largest |Δ| from fp32.")
    rel_rms_dev: float | None = Field(None, description="One x0 prediction: RMS(Δ) / RMS(fp32).")
    sample_rel_rms: float | None = Field(None, description="The chain's output: RMS(Δ) / RMS(fp32).")
    sample_jerk_ratio: float | None = Field(None, description="The chain output's frame jerk / fp32's.")
    within_bound: bool | None = None
    setup_s: float | None = Field(None, description="Building the backend: copy, quantization, ONNX export.")


class AutoDecision(BaseModel):
    """What ``AccelerationConfig.auto()`` resolved to, why, and where it was measured."""

    model_config = ConfigDict(extra="forbid")

    format: str = _FORMAT
    format_version: int = _FORMAT_VERSION
    key: str
    chosen: str
    acceleration: AccelerationConfig
    reason: str
    machine: dict[str, Any]
    model: dict[str, Any]
    results: list[CandidateResult] = Field(default_factory=list)
    tune: TuneConfig | None = None
    tuned_at: float = 0.0
    tuning_s: float = 0.0
    from_cache: bool = False

    def result(self, name: str) -> CandidateResult | None:
        return next((row for row in self.results if row.name == name), None)

    @property
    def speedup(self) -> float | None:
        """fp32 eager ms / chosen ms in the tuning table."""
        reference, chosen = self.result(REFERENCE), self.result(self.chosen)
        if reference is None or chosen is None or not reference.ms_per_call or not chosen.ms_per_call:
            return None
        return reference.ms_per_call / chosen.ms_per_call

    def summary(self) -> str:
        speed = self.speedup
        extra = f", {speed:.2f}x fp32 eager" if speed is not None else ""
        return f"{self.chosen} ({self.acceleration.describe()}{extra}; {self.reason})"


# --------------------------------------------------------------------------- keys


def cache_root() -> Path:
    """``$OMG_CACHE_DIR/runtime`` (default ``~/.cache/omg/runtime``)."""
    base = os.environ.get("OMG_CACHE_DIR")
    root = Path(base) if base else Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "omg"
    return root / "runtime"


def _cpu_info() -> tuple[str, set[str]]:
    name, flags = platform.processor() or platform.machine(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip().lower()
            if key in ("model name", "hardware", "cpu model") and value.strip():
                name = value.strip()
            elif key in ("flags", "features"):
                flags.update(value.split())
    except OSError:
        pass
    if platform.system() == "Darwin":
        name = f"{platform.machine()} (macOS)"
    return name, flags


def machine_fingerprint() -> dict[str, Any]:
    """What about this machine and its libraries decides which backend is fastest."""
    try:
        import onnxruntime

        ort: str | None = onnxruntime.__version__
    except ImportError:
        ort = None
    name, flags = _cpu_info()
    return {
        "cpu": name,
        "arch": platform.machine(),
        "kernel_flags": sorted(flag for flag in _KERNEL_FLAGS if flag in flags),
        "logical_cores": os.cpu_count() or 1,
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "onnxruntime": ort,
        "omg": __version__,
        "python": platform.python_version(),
    }


def weights_digest(model: torch.nn.Module) -> str:
    """blake2b of every parameter and buffer (names, dtypes, shapes, bytes): changes with any weight."""
    digest = hashlib.blake2b(digest_size=16)
    state = model.state_dict()
    for name in sorted(state):
        tensor = state[name].detach().cpu().contiguous()
        digest.update(f"{name}:{tensor.dtype}:{tuple(tensor.shape)};".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes() if tensor.numel() else b"")
    return digest.hexdigest()


def model_fingerprint(model: OMGDenoiser) -> dict[str, Any]:
    """The model's shape (backbone config, modulation inputs) and a digest of its weights."""
    from omg_core.runtime.export import modulation_kinds

    film, adaln = modulation_kinds(model)
    return {
        "backbone": model.config.model_dump(mode="json"),
        "film": film,
        "adaln": adaln,
        "parameters": model.num_parameters(),
        "weights": weights_digest(model),
        "device": str(next(model.parameters()).device),
    }


def decision_key(machine: Mapping[str, Any], model: Mapping[str, Any], tune: TuneConfig | None = None) -> str:
    """A stable hash of everything a decision depends on."""
    payload = {"machine": dict(machine), "model": dict(model), "tune": None if tune is None else tune.model_dump()}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:32]


# --------------------------------------------------------------------------- choice


def choose(results: Sequence[CandidateResult], config: TuneConfig | None = None) -> tuple[str, str]:
    """(name, reason) of the candidate to use: the fastest within the bound that beats fp32 eager by the margin.

    The fp32 PyTorch row must be present and timed; it is the answer whenever nothing else qualifies.
    """
    config = config or TuneConfig()
    reference = next((row for row in results if row.name == REFERENCE), None)
    if reference is None or reference.ms_per_call is None:
        raise ConfigError(f"the tuning table has no timed {REFERENCE!r} row to compare with")
    eligible = [
        row
        for row in results
        if row.name != REFERENCE and row.available and row.ms_per_call is not None and row.within_bound
    ]
    if not eligible:
        return REFERENCE, "no other backend ran within the accuracy bound"
    best = min(eligible, key=lambda row: row.ms_per_call or float("inf"))
    assert best.ms_per_call is not None
    if best.ms_per_call <= (1.0 - config.margin) * reference.ms_per_call:
        return best.name, f"fastest within the accuracy bound: {best.ms_per_call:.2f} vs {reference.ms_per_call:.2f} ms"
    return REFERENCE, f"nothing beat fp32 eager by {config.margin:.0%} (best: {best.name})"


def candidate_acceleration(name: str, base: AccelerationConfig | None = None) -> AccelerationConfig:
    """The concrete config of candidate ``name``, keeping ``base``'s other switches."""
    fields = dict(CANDIDATES[name])
    if fields.get("ort_threads") == "all":
        fields["ort_threads"] = os.cpu_count() or 1
    base = base if base is not None else AccelerationConfig()
    return base.model_copy(update={"backend": "torch", "precision": "fp32", "ort_threads": None, **fields})


# --------------------------------------------------------------------------- measurement


def _step_inputs(model: OMGDenoiser, branches: int, generator: torch.Generator) -> dict[str, Condition]:
    """A realistic prepared-context input: the mean-pose history and every modality's null condition."""
    cfg = model.config
    conditions = dict(model.null_conditions(1))
    device = next(model.parameters()).device
    history = 0.1 * torch.randn(1, cfg.history_len, cfg.feature_dim, generator=generator)
    conditions[HISTORY_KEY] = Condition(history.to(device), torch.ones(1, dtype=torch.bool, device=device))
    return expand_branches(conditions, [frozenset()] * branches, 1)


Measure = Callable[[str, GuidedSampler | None], list[float]]
"""A timing source for tests: (candidate name, its sampler or None) -> seconds per call, one per round."""


def tune(
    model: OMGDenoiser,
    *,
    config: TuneConfig | None = None,
    candidates: Sequence[str] | None = None,
    base: AccelerationConfig | None = None,
    measure: Measure | None = None,
    progress: Callable[[str], None] | None = None,
) -> tuple[list[CandidateResult], dict[str, GuidedSampler]]:
    """Build, check and time the candidates for ``model``; returns the table and the built samplers.

    measure: replaces the wall-clock timing (the table's ms come from it); accuracy is still measured.
    """
    config = config or TuneConfig()
    names = list(CANDIDATES) if candidates is None else list(candidates)
    unknown = [name for name in names if name not in CANDIDATES]
    if unknown:
        raise ConfigError(f"unknown tuning candidates {unknown}; expected names from {list(CANDIDATES)}")
    if REFERENCE not in names:
        names.insert(0, REFERENCE)
    if os.cpu_count() == torch.get_num_threads() and "onnxruntime-fp32-all-cores" in names:
        names.remove("onnxruntime-fp32-all-cores")  # the same session as "onnxruntime-fp32"
    say = progress or (lambda message: None)
    model = model.eval()
    generator = torch.Generator().manual_seed(0)
    conditions = _step_inputs(model, config.branches, generator)
    cfg = model.config
    device = next(model.parameters()).device
    x_t = torch.randn(config.branches, cfg.horizon, cfg.feature_dim, generator=generator).to(device)
    probe_steps = (999, 500, 100, 0)

    results: dict[str, CandidateResult] = {}
    samplers: dict[str, GuidedSampler] = {}
    contexts: dict[str, Any] = {}
    reference_out: list[torch.Tensor] = []
    reference_chain = torch.zeros(())
    for name in names:
        acceleration = candidate_acceleration(name, base)
        row = CandidateResult(name=name, acceleration=acceleration.describe())
        results[name] = row
        start = time.perf_counter()
        try:
            sampler = GuidedSampler(model, acceleration)
            sampler.step_backbone()
            prepared = sampler.prepare(conditions)
            with torch.inference_mode():
                outputs = [
                    sampler._denoise(x_t, torch.full((config.branches,), t, device=device), prepared, None)
                    for t in probe_steps
                ]
            chain = sampler.sample(
                conditions,
                guidance=Guidance.none(),
                num_inference_steps=config.chain_steps,
                x_T=x_t,
                scheduler=DDIMScheduler(timestep_spacing="official"),
            ).x0
        except Exception as exc:  # a backend that cannot run here is reported, not fatal
            if not _expected_failure(exc):
                raise
            row.available, row.note = False, f"{type(exc).__name__}: {exc}"
            say(f"{name}: not available ({row.note})")
            continue
        row.setup_s = time.perf_counter() - start
        if name == REFERENCE:
            reference_out, reference_chain = [out.float() for out in outputs], chain
        deltas = [(out.float() - ref) for out, ref in zip(outputs, reference_out, strict=True)]
        row.max_abs_dev = max(float(d.abs().max()) for d in deltas)
        rms_ref = max(_rms(ref) for ref in reference_out)
        row.rel_rms_dev = max(_rms(d) for d in deltas) / max(rms_ref, 1e-12)
        row.sample_rel_rms = _rms(chain - reference_chain) / max(_rms(reference_chain), 1e-12)
        jerk_ref = _rms(torch.diff(reference_chain, n=3, dim=1)) if reference_chain.shape[1] > 3 else 0.0
        row.sample_jerk_ratio = (
            _rms(torch.diff(chain, n=3, dim=1)) / jerk_ref if jerk_ref > 0 else 1.0
        )  # [B,H,F]: third difference over the H frames
        row.within_bound = (
            row.sample_rel_rms <= config.tolerance_rel_rms and row.sample_jerk_ratio <= 1.0 + config.tolerance_jerk
        )
        samplers[name], contexts[name] = sampler, prepared

    timings: dict[str, list[float]] = {name: [] for name in samplers}
    if measure is not None:
        for name in samplers:
            timings[name] = list(measure(name, samplers[name]))
    else:
        t_probe = torch.full((config.branches,), 500, device=device)
        with torch.inference_mode():
            for name, sampler in samplers.items():
                for _ in range(config.warmup):
                    sampler._denoise(x_t, t_probe, contexts[name], None)
            active = list(samplers)
            for round_index in range(config.rounds):
                for name in list(active):
                    sampler = samplers[name]
                    begin = time.perf_counter()
                    for _ in range(config.calls):
                        sampler._denoise(x_t, t_probe, contexts[name], None)
                    timings[name].append((time.perf_counter() - begin) / config.calls)
                reference_s = statistics.median(timings[REFERENCE])
                for name in list(active):
                    if name != REFERENCE and min(timings[name]) > config.prune_factor * reference_s:
                        active.remove(name)  # clearly slower: not worth more rounds
                        results[name].note = f"stopped after {round_index + 1} round(s): > {config.prune_factor:g}x fp32"
                say(f"round {round_index + 1}/{config.rounds}")
    for name, values in timings.items():
        if values:
            row = results[name]
            row.ms_per_call = 1e3 * statistics.median(values)
            row.ms_per_call_min = 1e3 * min(values)
            row.rounds = len(values)
    return [results[name] for name in names], samplers


def _rms(tensor: torch.Tensor) -> float:
    return float(torch.sqrt((tensor.float() ** 2).mean()))


def _expected_failure(exc: BaseException) -> bool:
    """A candidate that cannot run on this machine (missing package, no quantized engine), not a bug."""
    from omg_core.runtime.export import ExportError

    if isinstance(exc, (ExportError, ImportError)):
        return True
    text = str(exc)
    return isinstance(exc, RuntimeError) and ("quantized" in text or "engine" in text or "bfloat16" in text.lower())


# --------------------------------------------------------------------------- cache + resolution


def _decision_path(key: str) -> Path:
    return cache_root() / "auto" / f"{key}.json"


def load_decision(key: str) -> AutoDecision | None:
    """The cached decision for ``key``, or None (absent, unreadable or of another format)."""
    path = _decision_path(key)
    try:
        decision = AutoDecision.model_validate_json(path.read_text())
    except (OSError, ValueError):
        return None
    if decision.format != _FORMAT or decision.format_version != _FORMAT_VERSION or decision.key != key:
        return None
    return decision.model_copy(update={"from_cache": True})


def _save_decision(decision: AutoDecision) -> None:
    from omg_core.fileio import write_text_atomic

    try:
        write_text_atomic(_decision_path(decision.key), decision.model_dump_json(indent=1))
    except OSError as exc:  # a read-only cache costs a re-tune next time, nothing else
        log.warning("could not cache the auto-acceleration decision: %s", exc)


def _mode() -> str:
    value = os.environ.get("OMG_AUTOTUNE", "1").strip().lower()
    if value in ("0", "off", "false", "no"):
        return "off"
    if value == "torch":
        return "torch"
    if value in ("1", "on", "true", "yes", ""):
        return "on"
    raise ConfigError(f"OMG_AUTOTUNE={value!r}: expected 1 (measure), 0 (off: PyTorch fp32) or torch (no ONNX)")


def resolve_auto(
    model: OMGDenoiser,
    acceleration: AccelerationConfig | None = None,
    *,
    config: TuneConfig | None = None,
    candidates: Sequence[str] | None = None,
    measure: Measure | None = None,
    refresh: bool = False,
    progress: Callable[[str], None] | None = None,
) -> AutoDecision:
    """The decision for ``model`` on this machine: cached, or measured now (and cached).

    acceleration: the ``auto()`` config whose other switches (DiT cache, batched CFG, ...) the result keeps.
    refresh: measure again even when a cached decision exists.
    """
    base = (acceleration or AccelerationConfig.auto()).model_copy(
        update={"backend": "torch", "precision": "fp32", "ort_threads": None}
    )
    config = config or TuneConfig()
    mode = _mode()
    if next(model.parameters()).device.type != "cpu":
        mode = "device"
    if mode in ("off", "device"):  # nothing is measured: no fingerprint, no cache
        reason = "OMG_AUTOTUNE=0" if mode == "off" else "not a CPU model: PyTorch in the model's precision"
        return AutoDecision(key="", chosen=REFERENCE, acceleration=base, reason=reason, machine={}, model={})
    machine, fingerprint = machine_fingerprint(), model_fingerprint(model)
    names = list(CANDIDATES) if candidates is None else list(candidates)
    if mode == "torch":
        names = [name for name in names if CANDIDATES[name]["backend"] == "torch"]
    key = decision_key({**machine, "candidates": sorted(names)}, fingerprint, config)
    if not refresh:
        cached = load_decision(key)
        if cached is not None:
            return cached.model_copy(
                update={"acceleration": candidate_acceleration(cached.chosen, base)}
            )
    log.info("tuning the denoiser backend for this machine and model (once; cached under %s)", cache_root())
    begin = time.perf_counter()
    results, _ = tune(model, config=config, candidates=names, base=base, measure=measure, progress=progress)
    chosen, reason = choose(results, config)
    decision = AutoDecision(
        key=key,
        chosen=chosen,
        acceleration=candidate_acceleration(chosen, base),
        reason=reason,
        machine=machine,
        model=fingerprint,
        results=results,
        tune=config,
        tuned_at=time.time(),
        tuning_s=time.perf_counter() - begin,
    )
    _save_decision(decision)
    return decision


def cached_decisions() -> list[AutoDecision]:
    """Every decision in the cache (newest first)."""
    folder = cache_root() / "auto"
    decisions = []
    for path in sorted(folder.glob("*.json")) if folder.is_dir() else []:
        decision = load_decision(path.stem)
        if decision is not None:
            decisions.append(decision)
    return sorted(decisions, key=lambda decision: -decision.tuned_at)


def onnx_session(model: OMGDenoiser, *, precision: str = "fp32", threads: int | None = None) -> OnnxDenoiser:
    """An ONNX Runtime session of ``model``'s denoiser step, exported (and quantized) once into the cache."""
    from omg_core.runtime.export import ExportError, OnnxDenoiser, export_onnx, quantize_onnx

    if precision not in ("fp32", "int8"):
        raise ExportError(f"ONNX Runtime runs fp32 or int8 exports, not {precision!r}")
    folder = cache_root() / "onnx"
    digest = weights_digest(model)
    fp32_path = folder / f"{digest}.onnx"
    if not fp32_path.is_file():
        log.info("exporting the denoiser step to ONNX (once per model): %s", fp32_path)
        export_onnx(model, fp32_path, verify=False)
    path = fp32_path
    if precision == "int8":
        path = folder / f"{digest}-int8.onnx"
        if not path.is_file():
            quantize_onnx(fp32_path, path)
    return OnnxDenoiser(path, threads=threads)
