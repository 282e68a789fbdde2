"""Runtime accelerations: each switch gives the naive path's output (or a reported, bounded deviation)."""

from __future__ import annotations

import pytest
import torch
from plugin_fixtures import constant_plugin_module
from pydantic import ValidationError

from omg_core.diffusion import HISTORY_KEY, DDIMScheduler, Guidance, ddim_sample
from omg_core.errors import ConfigError
from omg_core.model import Condition
from omg_core.model.config import MotionDiTConfig, official_backbone
from omg_core.model.denoiser import OMGDenoiser
from omg_core.runtime.acceleration import (
    AccelerationConfig,
    DiTCacheConfig,
    DiTCacheState,
    GuidedSampler,
    PreparedContext,
    denoise_prepared,
    expand_branches,
)
from omg_core.testing import registered_plugin
from omg_core.plugins import resolve_modalities

H, L, F = 60, 10, 125
STEPS = 12


@pytest.fixture(scope="module")
def plugin():
    with registered_plugin(constant_plugin_module(), name="omg-constant-runtime-acc"):
        yield


def _perturbed(model: OMGDenoiser, seed: int = 7) -> OMGDenoiser:
    """Non-zero adapters (as after training), so every branch really differs."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in model.modality_modules.values():
            for param in module.parameters():
                param.add_(0.05 * torch.randn(param.shape, generator=generator))
    return model.eval()


@pytest.fixture(scope="module", params=["tiny", "official"])
def model(plugin, request) -> OMGDenoiser:
    """Our tiny backbone, and the official release's denoiser at the same size (every row runs on both)."""
    torch.manual_seed(0)
    backbone = "tiny" if request.param == "tiny" else MotionDiTConfig(**official_backbone(64, 2, 4, dropout=0.0))
    return _perturbed(OMGDenoiser(backbone, resolve_modalities(["constant", "tag"])))


def _conditions(batch: int = 2, seed: int = 0) -> dict[str, Condition]:
    g = torch.Generator().manual_seed(seed)
    frame_mask = torch.ones(batch, H, dtype=torch.bool)
    frame_mask[0, 40:] = False  # a partly covered window, as at the end of a song
    return {
        HISTORY_KEY: Condition(torch.randn(batch, L, F, generator=g), torch.ones(batch, dtype=torch.bool)),
        "constant": Condition(torch.randn(batch, H, 3, generator=g), frame_mask),
        "tag": Condition(torch.randint(0, 4, (batch, 1), generator=g), torch.ones(batch, dtype=torch.bool)),
    }


def _noise(batch: int = 2) -> torch.Tensor:
    return torch.randn(batch, H, F, generator=torch.Generator().manual_seed(1))


GUIDANCES = {
    "per_modality": Guidance.per_modality({"constant": 2.0, "tag": 3.0}),  # 3 branches
    "global": Guidance.global_scale(2.5),  # 2 branches
}


def _naive(model, guidance, conditions, x_T, steps=STEPS):
    """The library's plain loop: ddim_sample over model.forward, one call per branch."""
    return ddim_sample(
        model, (x_T.shape[0], H, F), DDIMScheduler(), guidance=guidance, conditions=conditions,
        num_inference_steps=steps, x_T=x_T, batched=False,
    )


def test_denoise_prepared_is_bit_identical_to_the_backbone(model):
    sampler = GuidedSampler(model)
    conditions = _conditions()
    prepared = sampler.prepare(conditions)
    x_t = _noise()
    t = torch.tensor([981, 20])
    with torch.no_grad():
        expected = model(x_t, t, conditions)
        got = denoise_prepared(model.backbone, x_t, t, prepared)
    assert torch.equal(got, expected)


def test_denoise_prepared_with_adaln_and_last_history_residual(plugin):
    torch.manual_seed(3)
    config = {"hidden_dim": 64, "num_layers": 2, "num_heads": 4, "timestep_embed_dim": 32,
              "x0_residual": "last_history", "qk_norm": True}
    from omg_core.model.config import MotionDiTConfig

    model = _perturbed(OMGDenoiser(MotionDiTConfig(**config), resolve_modalities([{"kind": "human_ref", "adapter": "adaln"}, "constant"])))
    g = torch.Generator().manual_seed(5)
    conditions = {
        HISTORY_KEY: Condition(torch.randn(3, L, F, generator=g), torch.ones(3, dtype=torch.bool)),
        "human_ref": Condition(torch.randn(3, H, 66, generator=g), torch.rand(3, H, generator=g) > 0.2),
        "constant": Condition(torch.randn(3, H, 3, generator=g), torch.ones(3, H, dtype=torch.bool)),
    }
    prepared = GuidedSampler(model).prepare(conditions)
    assert prepared.film is not None and prepared.adaln is not None
    x_t, t = torch.randn(3, H, F, generator=g), torch.tensor([5, 500, 999])
    with torch.no_grad():
        assert torch.equal(denoise_prepared(model.backbone, x_t, t, prepared), model(x_t, t, conditions))


@pytest.mark.parametrize("guidance_name", sorted(GUIDANCES))
@pytest.mark.parametrize(
    "acceleration",
    [
        AccelerationConfig.naive(),
        AccelerationConfig(batched_cfg=True, cache_context=False),
        AccelerationConfig(batched_cfg=False, cache_context=True),
        AccelerationConfig(batched_cfg=True, cache_context=True),
        AccelerationConfig(dit_cache=DiTCacheConfig(threshold=0.0)),  # never skips: must equal the cached path
        AccelerationConfig(compile=True, compile_backend="eager"),  # dynamo capture of the block, eager kernels
    ],
    ids=lambda acc: acc.describe(),
)
def test_exact_accelerations_match_the_naive_path(model, guidance_name, acceleration):
    guidance = GUIDANCES[guidance_name]
    conditions, x_T = _conditions(), _noise()
    reference = _naive(model, guidance, conditions, x_T)
    result = GuidedSampler(model, acceleration).sample(
        conditions, guidance=guidance, num_inference_steps=STEPS, x_T=x_T
    )
    # Batch-size changes reorder float sums: equal up to rounding, not bitwise.
    torch.testing.assert_close(result.x0, reference, atol=2e-5, rtol=0)
    branches = guidance.nfe(list(conditions))
    stats = result.stats
    assert stats.nfe == stats.nfe_nominal == STEPS * branches
    assert stats.backend_calls == (STEPS if acceleration.batched_cfg else STEPS * branches)
    assert stats.skipped_calls == 0
    assert stats.sampling_s >= stats.denoiser_s > 0


def test_context_caching_encodes_once_per_chunk(model, monkeypatch):
    calls = {"encode": 0}
    original = OMGDenoiser.encode_conditions

    def counting(self, conditions):
        calls["encode"] += 1
        return original(self, conditions)

    monkeypatch.setattr(OMGDenoiser, "encode_conditions", counting)
    guidance = GUIDANCES["per_modality"]
    GuidedSampler(model, AccelerationConfig()).sample(_conditions(), guidance=guidance, num_inference_steps=STEPS)
    assert calls["encode"] == 1  # all branches expanded and encoded together, once
    calls["encode"] = 0
    GuidedSampler(model, AccelerationConfig(batched_cfg=False)).sample(
        _conditions(), guidance=guidance, num_inference_steps=STEPS
    )
    assert calls["encode"] == 3  # once per branch
    calls["encode"] = 0
    GuidedSampler(model, AccelerationConfig.naive()).sample(_conditions(), guidance=guidance, num_inference_steps=STEPS)
    assert calls["encode"] == 3 * STEPS  # naive: every branch at every step


def test_bf16_deviation_is_small_and_reported(model):
    guidance = GUIDANCES["global"]
    conditions, x_T = _conditions(), _noise()
    reference = _naive(model, guidance, conditions, x_T)
    sampler = GuidedSampler(model, AccelerationConfig(precision="bf16"))
    result = sampler.sample(conditions, guidance=guidance, num_inference_steps=STEPS, x_T=x_T)
    assert result.x0.dtype == torch.float32
    assert sampler.step_backbone().input_proj.weight.dtype == torch.bfloat16
    assert model.backbone.input_proj.weight.dtype == torch.float32  # the model itself is untouched
    deviation = (result.x0 - reference).abs().max().item()
    assert 0 < deviation < 0.05 * reference.abs().max().item(), deviation
    assert "bf16" in result.stats.acceleration


def test_dit_cache_skips_blocks_and_stays_close(model):
    guidance = GUIDANCES["global"]
    conditions, x_T = _conditions(), _noise()
    steps = 50
    reference = GuidedSampler(model).sample(conditions, guidance=guidance, num_inference_steps=steps, x_T=x_T)
    result = GuidedSampler(model, AccelerationConfig(dit_cache=DiTCacheConfig())).sample(
        conditions, guidance=guidance, num_inference_steps=steps, x_T=x_T
    )
    stats = result.stats
    assert 0 < stats.skipped_calls < steps
    assert stats.backend_calls + stats.skipped_calls == steps
    assert stats.nfe == 2 * stats.backend_calls < stats.nfe_nominal == 2 * steps
    relative = ((result.x0 - reference.x0).abs().mean() / reference.x0.abs().mean()).item()
    assert 0 < relative < 0.25, relative


def test_dit_cache_state_follows_the_accumulated_change():
    config = DiTCacheConfig(threshold=0.5, warmup_steps=2, final_steps=1)
    state = DiTCacheState(config, num_steps=8)
    base = torch.ones(1, 4, 2)
    decisions = []
    # relative changes per step: -, 0.1, 0.2, 0.35 (sum 0.55 -> compute), 0.1, 0.1, 0.1, 0.1 (last: forced)
    scale = 1.0
    for change in [0.0, 0.1, 0.2, 0.35, 0.1, 0.1, 0.1, 0.1]:
        scale *= 1 + change
        signal = base * scale
        compute = state.should_compute(signal)
        if compute:
            state.store(signal, signal + 1.0)
        else:
            torch.testing.assert_close(state.reuse(signal), signal + 1.0)
        state.advance()
        decisions.append(compute)
    # step 0, 1: warm-up; step 2: 0.2 < 0.5 skip; 3: 0.2 + 0.35 >= 0.5 compute; 4-6: 0.1, 0.2, 0.3 skip; 7: final
    assert decisions == [True, True, False, True, False, False, False, True]
    assert state.computed_steps == 4 and state.skipped_steps == 4


def test_expand_branches_drops_only_the_unkept_modalities(model):
    conditions = _conditions(batch=2)
    branches = [frozenset(), frozenset({"tag"}), frozenset({"constant"})]
    stacked = expand_branches(conditions, branches, batch=2)
    assert stacked[HISTORY_KEY].value.shape == (6, L, F) and stacked[HISTORY_KEY].mask.all()
    tag_kept = stacked["tag"].mask  # [6]
    assert tag_kept.tolist() == [False, False, True, True, False, False]
    constant_rows = stacked["constant"].mask.any(dim=1)  # [6,H] -> [6]
    assert constant_rows.tolist() == [False, False, False, False, True, True]
    assert torch.equal(stacked["constant"].mask[4:], conditions["constant"].mask)


def test_invalid_settings_are_rejected(model):
    with pytest.raises(ConfigError, match="dit_cache needs cache_context"):
        GuidedSampler(model, AccelerationConfig(cache_context=False, dit_cache=DiTCacheConfig()))
    with pytest.raises(ConfigError, match="OMGDenoiser"):
        GuidedSampler(torch.nn.Linear(2, 2))  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match="precision"):
        AccelerationConfig(precision="fp16")  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match="extra"):
        AccelerationConfig(batched=True)  # type: ignore[call-arg]


def test_prepared_context_casts_every_float_tensor(model):
    prepared = GuidedSampler(model).prepare(_conditions())
    assert isinstance(prepared, PreparedContext) and prepared.batch_size == 2 and prepared.horizon == H
    cast = prepared.to(torch.bfloat16)
    assert cast.dtype == torch.bfloat16 and cast.film is not None and cast.film.dtype == torch.bfloat16
    assert torch.isinf(cast.bias).any() == torch.isinf(prepared.bias).any()


@pytest.mark.slow
def test_inductor_compile_matches_eager(model):
    """torch.compile with the inductor backend (needs a C compiler; tens of seconds cold)."""
    guidance = GUIDANCES["global"]
    conditions, x_T = _conditions(), _noise()
    eager = GuidedSampler(model).sample(conditions, guidance=guidance, num_inference_steps=STEPS, x_T=x_T)
    compiled = GuidedSampler(model, AccelerationConfig(compile=True)).sample(
        conditions, guidance=guidance, num_inference_steps=STEPS, x_T=x_T
    )
    torch.testing.assert_close(compiled.x0, eager.x0, atol=1e-4, rtol=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_accelerations_on_cuda_match_cpu(model):
    import copy

    guidance = GUIDANCES["per_modality"]
    conditions, x_T = _conditions(), _noise()
    cpu = GuidedSampler(model).sample(conditions, guidance=guidance, num_inference_steps=STEPS, x_T=x_T)
    gpu_model = copy.deepcopy(model).cuda()
    for acceleration, tolerance in ((AccelerationConfig(), 1e-4), (AccelerationConfig(precision="bf16"), 0.1)):
        result = GuidedSampler(gpu_model, acceleration).sample(
            conditions, guidance=guidance, num_inference_steps=STEPS, x_T=x_T
        )
        assert result.x0.device.type == "cuda"
        assert (result.x0.cpu() - cpu.x0).abs().max().item() < tolerance
