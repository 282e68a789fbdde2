"""AccelerationConfig.auto(): the choice on fake timing tables, the cached decision and its invalidation."""

from __future__ import annotations

import json

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from omg_core.errors import ConfigError
from omg_core.model.denoiser import OMGDenoiser
from omg_core.runtime import autotune
from omg_core.runtime.acceleration import AccelerationConfig, DiTCacheConfig, GuidedSampler
from omg_core.runtime.autotune import (
    CANDIDATES,
    REFERENCE,
    CandidateResult,
    TuneConfig,
    choose,
    resolve_auto,
)

TORCH_ONLY = ["torch-fp32", "torch-bf16", "torch-int8"]


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    """A private cache and measurement turned on (conftest pins OMG_AUTOTUNE=0 for every other test)."""
    monkeypatch.setenv("OMG_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("OMG_AUTOTUNE", "1")
    return tmp_path / "cache" / "runtime" / "auto"


@pytest.fixture(scope="module")
def model() -> OMGDenoiser:
    torch.manual_seed(0)
    return OMGDenoiser("tiny", []).eval()


def _table(rows: list[tuple[str, float | None, bool, bool]]) -> list[CandidateResult]:
    return [
        CandidateResult(name=name, ms_per_call=ms, within_bound=ok, available=available)
        for name, ms, ok, available in rows
    ]


names = st.sampled_from([name for name in CANDIDATES if name != REFERENCE])
row = st.tuples(names, st.one_of(st.none(), st.floats(0.01, 1e4)), st.booleans(), st.booleans())


@settings(max_examples=300, deadline=None)
@given(reference_ms=st.floats(0.01, 1e4), others=st.lists(row, max_size=8, unique_by=lambda r: r[0]), margin=st.floats(0.0, 0.5))
def test_the_choice_is_never_slower_than_fp32_eager(reference_ms, others, margin) -> None:
    table = _table([(REFERENCE, reference_ms, True, True), *others])
    chosen, reason = choose(table, TuneConfig(margin=margin))
    picked = next(r for r in table if r.name == chosen)
    assert picked.ms_per_call is not None and picked.ms_per_call <= reference_ms
    assert picked.available and picked.within_bound
    if chosen != REFERENCE:
        assert picked.ms_per_call <= (1 - margin) * reference_ms
        faster = [r for r in table if r.available and r.within_bound and r.ms_per_call is not None]
        assert picked.ms_per_call == min(r.ms_per_call for r in faster)
    assert reason


def test_the_choice_on_concrete_tables() -> None:
    config = TuneConfig(margin=0.05)
    # bf16 on an AVX2 CPU: slower; int8 faster but outside the bound; ORT the fastest within it.
    table = _table([
        (REFERENCE, 100.0, True, True), ("torch-bf16", 700.0, True, True), ("torch-int8", 40.0, False, True),
        ("onnxruntime-fp32", 60.0, True, True), ("onnxruntime-int8", None, True, False),
    ])
    assert choose(table, config)[0] == "onnxruntime-fp32"
    # Nothing beats fp32 by the margin: fp32.
    table = _table([(REFERENCE, 100.0, True, True), ("onnxruntime-fp32", 97.0, True, True)])
    assert choose(table, config) == (REFERENCE, "nothing beat fp32 eager by 5% (best: onnxruntime-fp32)")
    # Everything slower (a loaded AMD host with bf16 and no ONNX Runtime): fp32.
    table = _table([(REFERENCE, 100.0, True, True), ("torch-bf16", 350.0, True, True)])
    assert choose(table, config)[0] == REFERENCE
    with pytest.raises(ConfigError, match="no timed 'torch-fp32' row"):
        choose(_table([("torch-bf16", 1.0, True, True)]), config)


def _fake(table: dict[str, float], calls: list[str] | None = None):
    def measure(name, sampler):
        if calls is not None:
            calls.append(name)
        return [table[name] / 1e3] * 3

    return measure


def test_resolve_auto_tunes_once_and_caches_the_decision(cache, model) -> None:
    calls: list[str] = []
    fake = _fake({"torch-fp32": 10.0, "torch-bf16": 30.0, "torch-int8": 6.0}, calls)
    decision = resolve_auto(model, candidates=TORCH_ONLY, measure=fake)
    assert not decision.from_cache and calls == TORCH_ONLY
    row = decision.result("torch-int8")
    assert row.max_abs_dev > 0 and row.sample_rel_rms > 0 and row.sample_jerk_ratio > 0  # the accuracy check ran
    assert decision.result(REFERENCE).sample_rel_rms == 0.0 and decision.result(REFERENCE).within_bound
    # int8 (6 ms) wins if the real accuracy check on this machine put it within the bound, else fp32.
    expected = "torch-int8" if row.within_bound else REFERENCE
    assert decision.chosen == expected and decision.acceleration == autotune.candidate_acceleration(expected)
    assert decision.acceleration.backend == "torch"
    assert decision.speedup == pytest.approx(10 / 6 if row.within_bound else 1.0)
    stored = json.loads((cache / f"{decision.key}.json").read_text())
    assert stored["chosen"] == "torch-int8" and stored["machine"]["torch"] == torch.__version__

    def no_measuring(name, sampler):
        raise AssertionError("a cached decision must not measure again")

    again = resolve_auto(model, candidates=TORCH_ONLY, measure=no_measuring)
    assert again.from_cache and again.chosen == expected and again.key == decision.key
    # The other switches of the auto() config are kept.
    kept = resolve_auto(model, AccelerationConfig.auto(dit_cache=DiTCacheConfig()), candidates=TORCH_ONLY,
                        measure=no_measuring)
    assert kept.acceleration.dit_cache == DiTCacheConfig()
    assert kept.acceleration.precision == decision.acceleration.precision
    # The sampler resolves auto() through the same cache.
    sampler = GuidedSampler(model, AccelerationConfig.auto())
    assert sampler.decision is not None
    assert sampler.describe() == sampler.acceleration.describe()
    assert sampler.acceleration.backend != "auto"
    refreshed = resolve_auto(model, candidates=TORCH_ONLY, measure=_fake({**dict.fromkeys(TORCH_ONLY, 10.0)}),
                             refresh=True)
    assert not refreshed.from_cache and refreshed.chosen == REFERENCE


def test_the_cache_invalidates_when_the_model_or_versions_change(cache, model, monkeypatch) -> None:
    fake = _fake({"torch-fp32": 10.0, "torch-bf16": 3.0, "torch-int8": 20.0})
    first = resolve_auto(model, candidates=TORCH_ONLY, measure=fake)
    calls: list[str] = []
    counting = _fake({"torch-fp32": 10.0, "torch-bf16": 3.0, "torch-int8": 20.0}, calls)

    # Other weights, same shape.
    torch.manual_seed(1)
    retrained = OMGDenoiser("tiny", []).eval()
    assert resolve_auto(retrained, candidates=TORCH_ONLY, measure=counting).key != first.key and calls
    # Another shape.
    calls.clear()
    wider = OMGDenoiser(model.config.model_copy(update={"num_layers": model.config.num_layers + 1}), []).eval()
    assert not resolve_auto(wider, candidates=TORCH_ONLY, measure=counting).from_cache and calls
    # Other library versions or another CPU.
    for field, value in (("torch", "9.9.9"), ("onnxruntime", "0.0.1"), ("omg", "9.0"), ("cpu", "Other CPU")):
        calls.clear()
        real = autotune.machine_fingerprint
        monkeypatch.setattr(autotune, "machine_fingerprint", lambda real=real, f=field, v=value: {**real(), f: v})
        decision = resolve_auto(model, candidates=TORCH_ONLY, measure=counting)
        assert not decision.from_cache and calls, field
        monkeypatch.setattr(autotune, "machine_fingerprint", real)
    # Same model and machine: cached.
    assert resolve_auto(model, candidates=TORCH_ONLY, measure=counting).from_cache
    # A corrupt cache file is a re-tune, not an error.
    (cache / f"{first.key}.json").write_text("{not json")
    calls.clear()
    assert not resolve_auto(model, candidates=TORCH_ONLY, measure=counting).from_cache and calls


def test_autotune_modes(cache, model, monkeypatch) -> None:
    monkeypatch.setenv("OMG_AUTOTUNE", "0")
    off = resolve_auto(model, measure=_fake({}))
    assert off.chosen == REFERENCE and off.reason == "OMG_AUTOTUNE=0" and not cache.exists()
    monkeypatch.setenv("OMG_AUTOTUNE", "torch")
    seen: list[str] = []
    resolve_auto(model, measure=_fake({name: 1.0 for name in CANDIDATES}, seen))
    assert seen and all(CANDIDATES[name]["backend"] == "torch" for name in seen)
    monkeypatch.setenv("OMG_AUTOTUNE", "sometimes")
    with pytest.raises(ConfigError, match="OMG_AUTOTUNE"):
        resolve_auto(model)


def test_real_measurement_of_the_torch_candidates(cache, model) -> None:
    decision = resolve_auto(model, candidates=TORCH_ONLY, config=TuneConfig(rounds=2, calls=1, warmup=1))
    reference = decision.result(REFERENCE)
    assert reference.ms_per_call > 0 and reference.rounds == 2 and reference.max_abs_dev == 0.0
    chosen = decision.result(decision.chosen)
    assert chosen.ms_per_call <= reference.ms_per_call
    assert decision.tuning_s > 0 and decision.summary().startswith(decision.chosen)


def test_int8_backend_stays_close_to_fp32(model) -> None:
    from omg_core.diffusion import HISTORY_KEY, Guidance
    from omg_core.model import Condition

    g = torch.Generator().manual_seed(0)
    conditions = {HISTORY_KEY: Condition(torch.randn(1, 10, 125, generator=g), torch.ones(1, dtype=torch.bool))}
    x_T = torch.randn(1, 60, 125, generator=g)
    exact = GuidedSampler(model).sample(conditions, guidance=Guidance.none(), num_inference_steps=5, x_T=x_T)
    int8 = GuidedSampler(model, AccelerationConfig(precision="int8"))
    quantized = int8.sample(conditions, guidance=Guidance.none(), num_inference_steps=5, x_T=x_T)
    def has_quantized(module: torch.nn.Module) -> bool:
        return any(".quantized." in type(child).__module__ for child in module.modules())

    assert has_quantized(int8.step_backbone().blocks) and not has_quantized(model)  # a copy; the model is untouched
    deviation = float((quantized.x0 - exact.x0).abs().max())
    assert 0 < deviation < 0.5, deviation
    assert int8.describe() == "batched-cfg+context-cache+int8"


def test_onnx_candidates_export_once_into_the_cache(cache, model, monkeypatch) -> None:
    pytest.importorskip("onnxruntime")
    from omg_core.diffusion import HISTORY_KEY, Guidance
    from omg_core.model import Condition
    from omg_core.runtime import export

    exports: list[str] = []
    real_export = export.export_onnx
    monkeypatch.setattr(export, "export_onnx", lambda *a, **k: exports.append(str(a[1])) or real_export(*a, **k))
    int8 = autotune.onnx_session(model, precision="int8", threads=1)
    fp32 = autotune.onnx_session(model, precision="fp32")
    assert len(exports) == 1 and fp32.precision == "fp32" and int8.precision == "int8" and int8.threads == 1
    assert int8.metadata["omg.format"] == export.ONNX_FORMAT and int8.path.stat().st_size < fp32.path.stat().st_size
    with pytest.raises(export.ExportError, match="already quantized"):
        export.quantize_onnx(int8.path, cache.parent / "twice.onnx")

    g = torch.Generator().manual_seed(0)
    conditions = {HISTORY_KEY: Condition(torch.randn(1, 10, 125, generator=g), torch.ones(1, dtype=torch.bool))}
    x_T = torch.randn(1, 60, 125, generator=g)
    exact = GuidedSampler(model).sample(conditions, guidance=Guidance.none(), num_inference_steps=4, x_T=x_T)
    for precision, bound in (("fp32", 1e-4), ("int8", 0.5)):
        sampler = GuidedSampler(model, AccelerationConfig(backend="onnxruntime", precision=precision))
        assert sampler.onnx is not None and sampler.onnx.precision == precision
        out = sampler.sample(conditions, guidance=Guidance.none(), num_inference_steps=4, x_T=x_T)
        assert float((out.x0 - exact.x0).abs().max()) < bound
    assert len(exports) == 1  # both sessions came from the cached export
    with pytest.raises(ConfigError, match="weights are int8"):
        GuidedSampler(model, AccelerationConfig(), onnx=int8)
    # An explicit export given with auto() is the choice (no tuning).
    chosen = GuidedSampler(model, AccelerationConfig.auto(), onnx=int8)
    assert chosen.decision is None and chosen.acceleration.precision == "int8"
    assert chosen.describe() == "batched-cfg+context-cache+int8+onnxruntime"


def test_the_pipeline_defaults_to_auto_and_records_the_choice(cache, model, monkeypatch) -> None:
    import numpy as np

    from omg_core.motion.normalizer import Normalizer
    from omg_core.runtime.pipeline import OMG

    monkeypatch.setenv("OMG_AUTOTUNE", "torch")
    decision = resolve_auto(
        model, candidates=TORCH_ONLY, measure=_fake({"torch-fp32": 10.0, "torch-bf16": 20.0, "torch-int8": 5.0})
    )
    pipe = OMG(model, Normalizer(np.zeros(125), np.ones(125)))
    assert pipe.acceleration == AccelerationConfig.auto()
    motion = pipe.generate(seconds=0.5, steps=3)
    assert motion.meta["acceleration_auto"] == decision.chosen  # read from the cache, not measured again
    assert motion.meta["acceleration"] == decision.acceleration.describe()
    explicit = pipe.generate(seconds=0.5, steps=3, acceleration=AccelerationConfig())
    assert explicit.meta["acceleration_auto"] is None and explicit.meta["acceleration"] == "batched-cfg+context-cache"
