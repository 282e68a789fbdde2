"""Few-step samplers: DPM-Solver++(2M) and DDIM against diffusers, the guidance interval, sampler selection."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from plugin_fixtures import constant_plugin_module

from omg_core.conditioning import ModelInputError
from omg_core.diffusion import HISTORY_KEY, CosineSchedule, DDIMScheduler, Guidance
from omg_core.diffusion.dpm_solver import DPMSolverMultistepScheduler, solver_timesteps
from omg_core.diffusion.samplers import SamplerConfig, make_scheduler, parse_guidance_interval, sampler_config
from omg_core.errors import ConfigError
from omg_core.model import Condition
from omg_core.model.denoiser import OMGDenoiser
from omg_core.runtime.acceleration import AccelerationConfig, GuidedSampler
from omg_core.testing import registered_plugin
from omg_core.plugins import resolve_modalities

diffusers = pytest.importorskip("diffusers")

H, L, F = 60, 10, 125


@pytest.fixture(scope="module")
def model() -> OMGDenoiser:
    """A fixed tiny denoiser with non-zero adapters, so the CFG branches differ."""
    with registered_plugin(constant_plugin_module(), name="omg-constant-samplers"):
        torch.manual_seed(0)
        denoiser = OMGDenoiser("tiny", resolve_modalities(["constant", "tag"]))
        generator = torch.Generator().manual_seed(7)
        with torch.no_grad():
            for module in denoiser.modality_modules.values():
                for param in module.parameters():
                    param.add_(0.05 * torch.randn(param.shape, generator=generator))
        yield denoiser.eval()


def _conditions(batch: int = 2) -> dict[str, Condition]:
    g = torch.Generator().manual_seed(0)
    return {
        HISTORY_KEY: Condition(torch.randn(batch, L, F, generator=g), torch.ones(batch, dtype=torch.bool)),
        "constant": Condition(torch.randn(batch, H, 3, generator=g), torch.ones(batch, H, dtype=torch.bool)),
        "tag": Condition(torch.randint(0, 4, (batch, 1), generator=g), torch.ones(batch, dtype=torch.bool)),
    }


def _noise(batch: int = 2) -> torch.Tensor:
    return torch.randn(batch, H, F, generator=torch.Generator().manual_seed(1))


def _diffusers_dpm(*, float64_table: bool):
    scheduler = diffusers.DPMSolverMultistepScheduler(
        num_train_timesteps=1000,
        beta_schedule="squaredcos_cap_v2",
        prediction_type="sample",
        algorithm_type="dpmsolver++",
        solver_order=2,
        solver_type="midpoint",
        lower_order_final=True,
        final_sigmas_type="zero",
    )
    if float64_table:
        # diffusers keeps float32 tables: 1 - abar_0 (≈ 4e-5) then carries a 3e-3 relative error that the
        # step into t = 0 amplifies; with our float64 table the step maths itself is compared.
        scheduler.alphas_cumprod = CosineSchedule().alphas_cumprod.clone()
    return scheduler


def _reference_loop(model, scheduler, guidance, conditions, x_T):
    """diffusers' scheduler driven by our model's guided x0 predictions, step by step."""
    x = x_T.clone()
    with torch.inference_mode():
        for t in scheduler.timesteps.tolist():
            t_batch = torch.full((x.shape[0],), t, dtype=torch.long)
            x0 = guidance.predict(model, x, t_batch, conditions, batched=False)
            x = scheduler.step(x0, t, x).prev_sample
    return x


@pytest.mark.parametrize("steps", [1, 2, 5, 10, 20, 333])
def test_linspace_timesteps_are_diffusers(steps: int) -> None:
    reference = _diffusers_dpm(float64_table=False)
    reference.set_timesteps(steps)
    assert solver_timesteps("linspace", 1000, steps) == reference.timesteps.tolist()


def test_official_and_leading_timesteps() -> None:
    assert solver_timesteps("official", 1000, 10) == [999, 888, 777, 666, 555, 444, 333, 222, 111, 0]
    assert solver_timesteps("leading", 1000, 10) == [900, 800, 700, 600, 500, 400, 300, 200, 100, 0]
    ddim = DDIMScheduler(timestep_spacing="official")
    ddim.set_timesteps(10)
    assert ddim.timesteps.tolist() == solver_timesteps("official", 1000, 10)


@pytest.mark.parametrize("steps", [3, 10])
@pytest.mark.parametrize("guidance", ["global", "per_modality"])
def test_dpm_solver_matches_diffusers_on_a_fixed_model_and_noise(model, steps, guidance) -> None:
    """The whole guided chain, our sampler (cached, batched CFG) vs diffusers' scheduler, to 1e-5."""
    guide = Guidance.global_scale(2.5) if guidance == "global" else Guidance.per_modality({"constant": 2.0, "tag": 3.0})
    conditions, x_T = _conditions(), _noise()
    reference = _diffusers_dpm(float64_table=False)
    reference.set_timesteps(steps)
    expected = _reference_loop(model, reference, guide, conditions, x_T)
    ours = GuidedSampler(model, AccelerationConfig()).sample(
        conditions,
        guidance=guide,
        num_inference_steps=steps,
        x_T=x_T,
        scheduler=DPMSolverMultistepScheduler(timestep_spacing="linspace"),
    )
    assert ours.stats.steps == steps and ours.stats.nfe == steps * ours.guidance_plan.nfe
    assert float((ours.x0 - expected).abs().max()) < 1e-5


@pytest.mark.parametrize("spacing", ["official", "leading"])
def test_dpm_solver_on_spacings_ending_at_zero_matches_diffusers(model, spacing) -> None:
    conditions, x_T, guide = _conditions(), _noise(), Guidance.global_scale(2.5)
    ours_scheduler = DPMSolverMultistepScheduler(timestep_spacing=spacing)
    ours_scheduler.set_timesteps(10)
    reference = _diffusers_dpm(float64_table=True)
    reference.set_timesteps(timesteps=ours_scheduler.timesteps.tolist())
    expected = _reference_loop(model, reference, guide, conditions, x_T)
    ours = GuidedSampler(model).sample(
        conditions, guidance=guide, num_inference_steps=10, x_T=x_T, scheduler=ours_scheduler
    )
    assert float((ours.x0 - expected).abs().max()) < 1e-5


@pytest.mark.parametrize("steps", [10, 25])
def test_few_step_ddim_matches_diffusers(model, steps) -> None:
    """DDIM on its leading timesteps at 10 / 25 steps is diffusers' DDIM (on our float64 table)."""
    conditions, x_T, guide = _conditions(), _noise(), Guidance.global_scale(2.5)
    reference = diffusers.DDIMScheduler(
        num_train_timesteps=1000, beta_schedule="squaredcos_cap_v2", prediction_type="sample",
        clip_sample=False, set_alpha_to_one=True, timestep_spacing="leading", steps_offset=0,
    )
    reference.alphas_cumprod = CosineSchedule().alphas_cumprod.clone()
    reference.set_timesteps(steps)
    expected = _reference_loop(model, reference, guide, conditions, x_T)
    ours = GuidedSampler(model).sample(conditions, guidance=guide, num_inference_steps=steps, x_T=x_T)
    assert float((ours.x0 - expected).abs().max()) < 1e-5


def test_few_step_ddim_on_the_official_rule_is_the_ddim_update_on_the_release_table(model) -> None:
    """10 steps on round(k·999/9): each step is x_prev = sqrt(a') x0 + sqrt(1 - a') eps on the respaced table."""
    from omg_core.diffusion.scheduler import official_respaced_alphas_cumprod, official_timesteps

    conditions, x_T, guide = _conditions(), _noise(), Guidance.global_scale(2.5)
    ascending = official_timesteps(1000, 10)
    abar = dict(zip(ascending, official_respaced_alphas_cumprod(1000, ascending)))
    x = x_T.double()
    with torch.inference_mode():
        for index, t in enumerate(ascending[::-1]):
            x0 = guide.predict(model, x.float(), torch.full((2,), t), conditions, batched=False).double()
            eps = (x - abar[t] ** 0.5 * x0) / (1 - abar[t]) ** 0.5
            a_prev = abar[ascending[::-1][index + 1]] if index + 1 < len(ascending) else 1.0
            x = a_prev**0.5 * x0 + (1 - a_prev) ** 0.5 * eps
    ours = GuidedSampler(model).sample(
        conditions, guidance=guide, num_inference_steps=10, x_T=x_T,
        scheduler=DDIMScheduler(timestep_spacing="official"),
    )
    assert float((ours.x0.double() - x).abs().max()) < 1e-5


def test_dpm_solver_steps_in_order_and_validates() -> None:
    scheduler = DPMSolverMultistepScheduler(timestep_spacing="official")
    x = torch.zeros(1, 4)
    with pytest.raises(ConfigError, match="set_timesteps"):
        scheduler.step(x, 999, x)
    scheduler.set_timesteps(4)
    with pytest.raises(ModelInputError, match="order of .timesteps"):
        scheduler.step(x, 333, x)
    with pytest.raises(ModelInputError, match="not one of"):
        scheduler.step(x, 998, x)
    with pytest.raises(ModelInputError, match="shape"):
        scheduler.step(torch.zeros(2, 4), 999, x)
    with pytest.raises(ConfigError, match="deterministic"):
        scheduler.step(x, 999, x, noise=x)
    for t in scheduler.timesteps.tolist():
        x = scheduler.step(torch.ones(1, 4), t, x)
    assert torch.equal(x, torch.ones(1, 4))  # the chain ends on the clean sample, the last x0 prediction
    with pytest.raises(ConfigError, match="timestep_spacing"):
        DPMSolverMultistepScheduler(timestep_spacing="trailing")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="descending"):
        scheduler.set_custom_timesteps([0, 10])


# --------------------------------------------------------------------------- the guidance interval


def _manual_interval(model, guide, conditions, x_T, scheduler, interval):
    """CFG inside the interval, the all-conditions branch outside it, step by step."""
    x = x_T.clone()
    with torch.inference_mode():
        for t in scheduler.timesteps.tolist():
            t_batch = torch.full((x.shape[0],), t, dtype=torch.long)
            use = guide if interval[0] <= t <= interval[1] else Guidance.none()
            x = scheduler.step(use.predict(model, x, t_batch, conditions, batched=False), t, x)
    return x


@pytest.mark.parametrize("acceleration", ["naive", "cached", "cached+dit_cache"])
@pytest.mark.parametrize("guidance", ["global", "per_modality"])
def test_guidance_interval_runs_cfg_only_inside_it(model, acceleration, guidance) -> None:
    guide = Guidance.global_scale(2.5) if guidance == "global" else Guidance.per_modality({"constant": 2.0, "tag": 3.0})
    conditions, x_T, interval = _conditions(), _noise(), (200, 700)
    scheduler = DDIMScheduler(timestep_spacing="official")
    scheduler.set_timesteps(10)
    expected = _manual_interval(model, guide, conditions, x_T, scheduler, interval)
    acc = {
        "naive": AccelerationConfig.naive(),
        "cached": AccelerationConfig(),
        "cached+dit_cache": AccelerationConfig(dit_cache={"threshold": 0.0}),  # threshold 0: every step computed
    }[acceleration]
    result = GuidedSampler(model, acc).sample(
        conditions, guidance=guide, num_inference_steps=10, x_T=x_T,
        scheduler=DDIMScheduler(timestep_spacing="official"), guidance_interval=interval,
    )
    guided = [t for t in scheduler.timesteps.tolist() if interval[0] <= t <= interval[1]]
    branches = result.guidance_plan.nfe
    assert result.stats.guided_steps == len(guided) == 5  # 666, 555, 444, 333, 222
    assert result.stats.nfe == len(guided) * branches + (10 - len(guided))
    assert float((result.x0 - expected).abs().max()) < 1e-5


def test_guidance_interval_edges(model) -> None:
    conditions, x_T, guide = _conditions(), _noise(), Guidance.global_scale(2.5)
    sampler = GuidedSampler(model)
    plain = sampler.sample(conditions, guidance=guide, num_inference_steps=6, x_T=x_T)
    everywhere = sampler.sample(conditions, guidance=guide, num_inference_steps=6, x_T=x_T, guidance_interval=(0, 999))
    assert torch.equal(plain.x0, everywhere.x0)
    nowhere = sampler.sample(conditions, guidance=guide, num_inference_steps=6, x_T=x_T, guidance_interval=(1000, 1000))
    conditional = sampler.sample(conditions, guidance=Guidance.none(), num_inference_steps=6, x_T=x_T)
    assert torch.allclose(nowhere.x0, conditional.x0, atol=1e-6)
    assert nowhere.stats.guided_steps == 0 and nowhere.stats.nfe == 6


# --------------------------------------------------------------------------- selection


def test_sampler_config_resolution_and_validation() -> None:
    default = SamplerConfig()
    assert sampler_config(None) == default and default.describe() == "ddim-50"
    assert sampler_config("dpmpp_2m").steps == 10
    assert sampler_config("dpmpp_2m", steps=6, guidance_interval=(0, 800)).describe() == "dpmpp_2m-6+cfg[0,800]"
    chosen = SamplerConfig(name="dpmpp_2m", steps=8, timestep_spacing="linspace")
    assert sampler_config("dpmpp_2m", default=chosen) == chosen  # a bare name keeps the default's settings
    assert SamplerConfig(name="dpmpp_2m").spacing("leading") == "official"
    assert SamplerConfig().spacing("official") == "official"
    assert isinstance(make_scheduler(SamplerConfig(name="dpmpp_2m")), DPMSolverMultistepScheduler)
    ddim = make_scheduler(SamplerConfig(), profile_spacing="official")
    assert isinstance(ddim, DDIMScheduler) and ddim.timestep_spacing == "official"
    with pytest.raises(ConfigError, match="unknown sampler 'euler'"):
        sampler_config("euler")
    with pytest.raises(ConfigError, match="steps must be a positive int"):
        sampler_config("ddim", steps=0)
    with pytest.raises(ValueError, match="timestep_spacing"):
        SamplerConfig(name="ddim", timestep_spacing="linspace")
    with pytest.raises(ValueError, match="low <= high"):
        SamplerConfig(guidance_interval=(800, 100))
    assert parse_guidance_interval("0, 600") == (0, 600) and parse_guidance_interval(None) is None
    with pytest.raises(ConfigError, match="LOW,HIGH"):
        parse_guidance_interval("600")


def test_pipeline_generates_with_a_named_sampler_and_records_it(tmp_path) -> None:
    from omg_core.motion.normalizer import Normalizer
    from omg_core.runtime.pipeline import OMG

    torch.manual_seed(0)
    model = OMGDenoiser("tiny", [])
    pipe = OMG(model, Normalizer(np.zeros(F), np.ones(F)))
    motion = pipe.generate(seconds=0.5, sampler="dpmpp_2m", steps=4)
    assert motion.meta["sampler"]["name"] == "dpmpp_2m" and motion.meta["steps"] == 4
    assert motion.meta["plans"][0]["nfe"] == 4 and motion.meta["plans"][0]["plan_ms"] > 0
    again = pipe.generate(seconds=0.5, sampler=SamplerConfig(name="dpmpp_2m", steps=4))
    np.testing.assert_array_equal(motion.qpos, again.qpos)
    fast = OMG(model, Normalizer(np.zeros(F), np.ones(F)), sampler=SamplerConfig(name="ddim", steps=3))
    assert fast.generate(seconds=0.5).meta["steps"] == 3
