"""Cosine schedule, DDIM scheduler (against diffusers), x0 loss and the sampling loop."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from omg_core.conditioning import ModelInputError
from omg_core.diffusion import CosineSchedule, DDIMScheduler, ScheduleConfig, ddim_sample, x0_mse
from omg_core.errors import ConfigError

diffusers = pytest.importorskip("diffusers")

HORIZON = 60


@pytest.fixture(autouse=True, scope="module")
def _single_thread():
    """These tensors are tiny; on a busy 2-core host intra-op threads only add sync stalls (10-50x)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def _cosine_f(s: float) -> float:
    return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2


@pytest.fixture(scope="module")
def motion_windows(g1_moves_csvs: list[Path]) -> torch.Tensor:
    """Real G1 motion as x0: 8 windows of 60 frames at 30 FPS, per-column standardized.

    A stand-in for normalized 125-D features (those belong to the motion
    module): the diffusion maths only needs realistic, smooth, unit-scale data.
    """
    rows = np.loadtxt(g1_moves_csvs[0], delimiter=",", dtype=np.float64)[::2]  # 60 FPS -> 30 FPS, [T,36]
    rows = (rows - rows.mean(axis=0)) / (rows.std(axis=0) + 1e-6)
    starts = np.linspace(0, rows.shape[0] - HORIZON, 8).astype(int)
    windows = np.stack([rows[s : s + HORIZON] for s in starts])  # [8,60,36]
    return torch.from_numpy(windows).float()


def _reference_ddim(set_alpha_to_one: bool = True):
    return diffusers.DDIMScheduler(
        num_train_timesteps=1000,
        beta_schedule="squaredcos_cap_v2",
        prediction_type="sample",
        clip_sample=False,
        set_alpha_to_one=set_alpha_to_one,
    )


def _toy_x0_model(x_t: torch.Tensor, t: int) -> torch.Tensor:
    """A deterministic stand-in denoiser whose x0 guess depends on x_t and t."""
    return 0.8 * torch.tanh(x_t) + 0.1 * math.sin(t / 100.0)


# ---------------------------------------------------------------- schedule


def test_schedule_closed_form_and_monotone() -> None:
    schedule = CosineSchedule()
    abar = schedule.alphas_cumprod
    assert abar.dtype == torch.float64 and abar.shape == (1000,)
    assert schedule.betas.dtype == torch.float64
    assert bool((abar[1:] < abar[:-1]).all()), "alphas_cumprod must be strictly decreasing"
    assert 0.0 < float(abar[-1]) < float(abar[0]) < 1.0
    # Uncapped, the product telescopes to f((t+1)/T) / f(0).
    assert float(abar[0]) == pytest.approx(_cosine_f(1 / 1000) / _cosine_f(0.0), rel=1e-14)
    assert float(abar[500]) == pytest.approx(_cosine_f(501 / 1000) / _cosine_f(0.0), rel=1e-12)
    # f(1) = 0, so the last beta is the cap and abar_999 = abar_998 * (1 - max_beta).
    assert float(schedule.betas[-1]) == 0.999
    assert float(abar[-1]) == pytest.approx(float(abar[-2]) * (1 - 0.999), rel=1e-12)
    assert float(schedule.betas.max()) <= 0.999
    torch.testing.assert_close(schedule.alphas, 1 - schedule.betas)


def test_schedule_matches_diffusers_tables() -> None:
    ours = CosineSchedule()
    reference = _reference_ddim()
    # diffusers keeps float32 tables; ours are float64 masters.
    torch.testing.assert_close(ours.betas.float(), reference.betas, rtol=1e-6, atol=0)
    assert float((ours.alphas_cumprod - reference.alphas_cumprod.double()).abs().max()) < 1e-6


def test_schedule_config_validation() -> None:
    assert CosineSchedule(num_train_timesteps=50).alphas_cumprod.shape == (50,)
    assert CosineSchedule.from_config(ScheduleConfig(num_train_timesteps=20)).num_train_timesteps == 20
    with pytest.raises(ConfigError, match="num_train_timesteps"):
        CosineSchedule(num_train_timesteps=0)
    with pytest.raises(ConfigError, match="max_beta"):
        CosineSchedule(max_beta=1.0)
    with pytest.raises(ValueError, match="Extra inputs"):
        ScheduleConfig.model_validate({"num_train_timesteps": 10, "beta_schedule": "linear"})


def test_add_noise_matches_formula_per_sample(motion_windows: torch.Tensor) -> None:
    schedule = CosineSchedule()
    x0 = motion_windows
    noise = torch.randn(x0.shape, generator=torch.Generator().manual_seed(0))
    t = torch.tensor([0, 1, 10, 250, 500, 750, 980, 999])
    x_t = schedule.add_noise(x0, noise, t)
    assert x_t.shape == x0.shape and x_t.dtype == torch.float32
    for i, step in enumerate(t.tolist()):
        abar = float(schedule.alphas_cumprod[step])
        expected = math.sqrt(abar) * x0[i].double() + math.sqrt(1 - abar) * noise[i].double()
        torch.testing.assert_close(x_t[i].double(), expected, atol=1e-6, rtol=0)
    # An int and a 0-dim tensor broadcast over the batch.
    torch.testing.assert_close(schedule.add_noise(x0, noise, 300), schedule.add_noise(x0, noise, torch.tensor(300)))
    torch.testing.assert_close(schedule.add_noise(x0, noise, 300), schedule.add_noise(x0, noise, torch.full((8,), 300)))
    # dtype is preserved (tables are cast on use).
    assert schedule.add_noise(x0.double(), noise.double(), t).dtype == torch.float64
    assert schedule.add_noise(x0.bfloat16(), noise.bfloat16(), t).dtype == torch.bfloat16


def test_add_noise_statistics(motion_windows: torch.Tensor) -> None:
    schedule = CosineSchedule()
    x0 = motion_windows[:1].expand(4000, -1, -1)  # one real window, many noise draws: [4000,60,36]
    noise = torch.randn(x0.shape, generator=torch.Generator().manual_seed(1))
    for step in (50, 500, 900):
        x_t = schedule.add_noise(x0, noise, step)
        abar = float(schedule.alphas_cumprod[step])
        mean = x_t.mean(dim=0)
        std = x_t.std(dim=0)
        # 4000 draws: the standard error of the mean is sqrt(1-abar)/63.
        assert float((mean - math.sqrt(abar) * x0[0]).abs().max()) < 6 * math.sqrt(1 - abar) / math.sqrt(4000)
        assert float((std - math.sqrt(1 - abar)).abs().max()) < 0.08 * math.sqrt(1 - abar)
    # Variance preserving: Var(x_t) = abar Var(x0) + (1 - abar), i.e. ~1 for standardized data.
    data = motion_windows
    for step in (10, 500, 990):
        x_t = schedule.add_noise(data, torch.randn(data.shape, generator=torch.Generator().manual_seed(step)), step)
        assert float(x_t.var()) == pytest.approx(
            float(data.var()) * float(schedule.alphas_cumprod[step]) + 1 - float(schedule.alphas_cumprod[step]),
            abs=0.05,
        )


def test_add_noise_rejects_bad_input(motion_windows: torch.Tensor) -> None:
    schedule = CosineSchedule()
    x0 = motion_windows
    with pytest.raises(ModelInputError, match=r"noise has shape \[8, 60, 35\], expected x0's shape \[8, 60, 36\]"):
        schedule.add_noise(x0, torch.zeros(8, 60, 35), 3)
    with pytest.raises(ModelInputError, match="timestep 1000 is outside"):
        schedule.add_noise(x0, torch.zeros_like(x0), 1000)
    with pytest.raises(ModelInputError, match="timestep -1 is outside"):
        schedule.add_noise(x0, torch.zeros_like(x0), torch.full((8,), -1))
    with pytest.raises(ModelInputError, match=r"shape \[\] or \[8\]"):
        schedule.add_noise(x0, torch.zeros_like(x0), torch.zeros(3, dtype=torch.long))
    with pytest.raises(ModelInputError, match="integers"):
        schedule.add_noise(x0, torch.zeros_like(x0), torch.zeros(8))


def test_sample_timesteps_seeded_and_uniform() -> None:
    schedule = CosineSchedule()
    first = schedule.sample_timesteps(100_000, torch.Generator().manual_seed(3))
    second = schedule.sample_timesteps(100_000, torch.Generator().manual_seed(3))
    assert torch.equal(first, second) and first.dtype == torch.long
    assert int(first.min()) == 0 and int(first.max()) == 999
    counts = torch.bincount(first // 100, minlength=10).double()  # 10 bins of 100 timesteps
    # Uniform: 10_000 per bin, binomial sd ~ 95.
    assert float((counts - 10_000).abs().max()) < 500
    assert not torch.equal(first, schedule.sample_timesteps(100_000, torch.Generator().manual_seed(4)))
    with pytest.raises(ConfigError, match="batch"):
        schedule.sample_timesteps(0)


def test_snr() -> None:
    schedule = CosineSchedule()
    t = torch.arange(1000)
    snr = schedule.snr(t, dtype=torch.float64)
    torch.testing.assert_close(snr, schedule.alphas_cumprod / (1 - schedule.alphas_cumprod))
    assert bool((snr[1:] < snr[:-1]).all())
    assert float(schedule.snr(500)) == pytest.approx(float(snr[500]), rel=1e-6)
    with pytest.raises(ModelInputError, match="outside"):
        schedule.snr(torch.tensor([0, 1000]))


# ---------------------------------------------------------------- DDIM


@pytest.mark.parametrize("steps", [1, 7, 10, 30, 50, 1000])
def test_timesteps_match_diffusers_leading(steps: int) -> None:
    ours = DDIMScheduler(CosineSchedule())
    reference = _reference_ddim()
    ours.set_timesteps(steps)
    reference.set_timesteps(steps)
    assert reference.config.timestep_spacing == "leading" and reference.config.steps_offset == 0
    assert torch.equal(ours.timesteps, reference.timesteps)
    assert ours.num_inference_steps == steps


def test_default_timesteps_are_50() -> None:
    scheduler = DDIMScheduler()
    scheduler.set_timesteps()
    assert scheduler.timesteps.tolist() == list(range(980, -1, -20))


def _run_trajectories(ours: DDIMScheduler, reference, steps: int, x_T: torch.Tensor, eta: float, seed: int):
    ours.set_timesteps(steps)
    reference.set_timesteps(steps)
    ours_generator = torch.Generator().manual_seed(seed)
    reference_generator = torch.Generator().manual_seed(seed)
    x_ours, x_reference = x_T.clone(), x_T.clone()
    worst = 0.0
    for t in ours.timesteps:
        x_ours = ours.step(_toy_x0_model(x_ours, int(t)), t, x_ours, generator=ours_generator)
        x_reference = reference.step(
            _toy_x0_model(x_reference, int(t)), t, x_reference, eta=eta, generator=reference_generator
        ).prev_sample
        worst = max(worst, float((x_ours - x_reference).abs().max()))
    return worst, x_ours


@pytest.mark.parametrize("steps", [50, 10, 1000])
@pytest.mark.parametrize("eta", [0.0, 0.7])
def test_ddim_trajectory_matches_diffusers(steps: int, eta: float) -> None:
    """Full closed-loop trajectories agree with diffusers at every step.

    diffusers' schedule is float32 (its cumprod carries ~3e-7 absolute error,
    5e-4 relative in 1 - abar near t = 0, which a non-oracle model amplifies),
    so the step maths is compared with diffusers running on our float64 table.
    """
    schedule = CosineSchedule()
    reference = _reference_ddim(set_alpha_to_one=True)
    reference.alphas_cumprod = schedule.alphas_cumprod.clone()
    x_T = torch.randn(2, HORIZON, 32, generator=torch.Generator().manual_seed(0))
    worst64, _ = _run_trajectories(DDIMScheduler(schedule, eta=eta), reference, steps, x_T.double(), eta, 11)
    assert worst64 < 1e-10
    if steps <= 50:  # float32 rounding alone stays < 1e-5 on these shorter chains
        worst32, _ = _run_trajectories(DDIMScheduler(schedule, eta=eta), reference, steps, x_T, eta, 11)
        assert worst32 < 1e-5


@pytest.mark.parametrize("steps", [50, 10, 1000])
def test_ddim_matches_stock_diffusers(steps: int) -> None:
    """Against diffusers exactly as shipped (its float32 tables); see above for the tolerance."""
    x_T = torch.randn(2, HORIZON, 32, generator=torch.Generator().manual_seed(0))
    worst, _ = _run_trajectories(DDIMScheduler(CosineSchedule()), _reference_ddim(True), steps, x_T, 0.0, 0)
    assert worst < 5e-5
    # The other diffusers setting is a different sampler: it ends at abar_0, not 1.
    other, _ = _run_trajectories(DDIMScheduler(CosineSchedule()), _reference_ddim(False), steps, x_T, 0.0, 0)
    assert other > 1e-2


@pytest.mark.parametrize("steps", [1, 10, 50, 1000])
@pytest.mark.parametrize("eta", [0.0, 1.0])
def test_ddim_oracle_recovers_x0_exactly(motion_windows: torch.Tensor, steps: int, eta: float) -> None:
    schedule = CosineSchedule()
    scheduler = DDIMScheduler(schedule, eta=eta)
    scheduler.set_timesteps(steps)
    x0 = motion_windows
    for seed in (0, 1):
        generator = torch.Generator().manual_seed(seed)
        x_t = 3.0 * torch.randn(x0.shape, generator=generator)  # any start, even off-distribution
        for t in scheduler.timesteps:
            x_t = scheduler.step(x0, t, x_t, generator=generator)
        assert torch.equal(x_t, x0)


def test_ddim_oracle_stays_on_forward_path(motion_windows: torch.Tensor) -> None:
    """With eta = 0 and a perfect x0, each state is add_noise(x0, eps, t_prev) for one fixed eps."""
    schedule = CosineSchedule()
    scheduler = DDIMScheduler(schedule)
    scheduler.set_timesteps(25)
    x0 = motion_windows.double()
    eps = torch.randn(x0.shape, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    first = int(scheduler.timesteps[0])
    x_t = schedule.add_noise(x0, eps, first)
    for t in scheduler.timesteps.tolist():
        x_t = scheduler.step(x0, t, x_t)
        t_prev = scheduler.previous_timestep(t)
        expected = x0 if t_prev < 0 else schedule.add_noise(x0, eps, t_prev)
        torch.testing.assert_close(x_t, expected, atol=1e-12, rtol=0)


def test_ddim_step_rejects_bad_input() -> None:
    scheduler = DDIMScheduler()
    x = torch.zeros(2, 4, 3)
    with pytest.raises(ConfigError, match="set_timesteps"):
        scheduler.step(x, 980, x)
    with pytest.raises(ConfigError, match=r"\[1, 1000\]"):
        scheduler.set_timesteps(1001)
    with pytest.raises(ConfigError, match=r"\[1, 1000\]"):
        scheduler.set_timesteps(0)
    scheduler.set_timesteps(50)
    with pytest.raises(ModelInputError, match="one integer timestep"):
        scheduler.step(x, torch.tensor([980, 980]), x)
    with pytest.raises(ModelInputError, match="x0_pred has shape"):
        scheduler.step(x[:1], 980, x)
    with pytest.raises(ConfigError, match="eta"):
        DDIMScheduler(eta=-0.1)
    stochastic = DDIMScheduler(eta=0.5)
    stochastic.set_timesteps(10)
    with pytest.raises(ConfigError, match="not both"):
        stochastic.step(x, 900, x, generator=torch.Generator(), noise=torch.zeros_like(x))


def test_scheduler_add_noise_is_the_schedules(motion_windows: torch.Tensor) -> None:
    schedule = CosineSchedule()
    noise = torch.randn(motion_windows.shape, generator=torch.Generator().manual_seed(5))
    t = torch.arange(8) * 100
    assert torch.equal(
        DDIMScheduler(schedule).add_noise(motion_windows, noise, t), schedule.add_noise(motion_windows, noise, t)
    )


# ---------------------------------------------------------------- loss


def test_x0_mse_unmasked_and_masked() -> None:
    generator = torch.Generator().manual_seed(0)
    pred = torch.randn(3, 5, 4, generator=generator)
    target = torch.randn(3, 5, 4, generator=generator)
    torch.testing.assert_close(x0_mse(pred, target), torch.nn.functional.mse_loss(pred, target))
    frames = torch.tensor([[1, 1, 0, 0, 0], [1, 1, 1, 1, 1], [0, 0, 0, 0, 1]], dtype=torch.bool)
    squared = (pred - target).square()
    expected = squared[frames].sum() / (frames.sum() * 4)
    torch.testing.assert_close(x0_mse(pred, target, frames), expected)
    samples = torch.tensor([True, False, True])
    torch.testing.assert_close(x0_mse(pred, target, samples), squared[samples].mean())
    channels = torch.zeros(3, 5, 4, dtype=torch.bool)
    channels[..., :2] = True
    torch.testing.assert_close(x0_mse(pred, target, channels), squared[..., :2].mean())
    per_sample = x0_mse(pred, target, frames, reduction="per_sample")
    assert per_sample.shape == (3,)
    torch.testing.assert_close(per_sample[2], squared[2, 4].mean())
    torch.testing.assert_close(x0_mse(pred, target, reduction="per_sample"), squared.mean(dim=(1, 2)))


def test_x0_mse_masked_elements_have_no_effect() -> None:
    pred = torch.randn(2, 6, 3, generator=torch.Generator().manual_seed(1))
    target = torch.zeros(2, 6, 3)
    frames = torch.ones(2, 6, dtype=torch.bool)
    frames[:, 4:] = False
    poisoned = pred.clone()
    poisoned[:, 4:] = float("nan")
    poisoned.requires_grad_(True)
    loss = x0_mse(poisoned, target, frames)
    loss.backward()
    torch.testing.assert_close(loss, x0_mse(pred, target, frames))
    assert poisoned.grad is not None and bool(torch.isfinite(poisoned.grad).all())
    assert bool((poisoned.grad[:, 4:] == 0).all()) and bool((poisoned.grad[:, :4] != 0).any())
    # No valid element at all: zero loss, zero gradient, never NaN.
    empty = pred.clone().requires_grad_(True)
    zero = x0_mse(empty, target, torch.zeros(2, 6, dtype=torch.bool))
    zero.backward()
    assert float(zero.detach()) == 0.0 and bool((empty.grad == 0).all())


def test_x0_mse_rejects_bad_input() -> None:
    pred = torch.zeros(2, 6, 3)
    with pytest.raises(ModelInputError, match=r"target has \[2, 6, 4\]"):
        x0_mse(pred, torch.zeros(2, 6, 4))
    with pytest.raises(ModelInputError, match="bool"):
        x0_mse(pred, pred, torch.ones(2, 6))
    with pytest.raises(ModelInputError, match=r"mask has shape \[2, 5\]"):
        x0_mse(pred, pred, torch.ones(2, 5, dtype=torch.bool))
    with pytest.raises(ConfigError, match="reduction"):
        x0_mse(pred, pred, reduction="sum")  # type: ignore[arg-type]


# ---------------------------------------------------------------- sampling loop


def _oracle(x0: torch.Tensor):
    def model_fn(x_t: torch.Tensor, t: torch.Tensor, conditions: dict) -> torch.Tensor:
        return x0.to(x_t.dtype).expand_as(x_t)

    return model_fn


def _smooth_model(x_t: torch.Tensor, t: torch.Tensor, conditions: dict) -> torch.Tensor:
    # Per-sample t as [N,1,1]; uses both x_t and t so trajectories depend on the noise.
    return 0.9 * torch.tanh(x_t) * (1.0 - t.view(-1, 1, 1).to(x_t.dtype) / 2000.0)


def test_ddim_sample_oracle_returns_x0(motion_windows: torch.Tensor) -> None:
    scheduler = DDIMScheduler()
    sample = ddim_sample(
        _oracle(motion_windows), motion_windows.shape, scheduler, generator=torch.Generator().manual_seed(0)
    )
    assert torch.equal(sample, motion_windows)


def test_ddim_sample_seed_determinism_and_x_T() -> None:
    scheduler = DDIMScheduler()
    shape = (2, HORIZON, 125)
    first = ddim_sample(
        _smooth_model, shape, scheduler, num_inference_steps=10, generator=torch.Generator().manual_seed(7)
    )
    again = ddim_sample(
        _smooth_model, shape, scheduler, num_inference_steps=10, generator=torch.Generator().manual_seed(7)
    )
    other = ddim_sample(
        _smooth_model, shape, scheduler, num_inference_steps=10, generator=torch.Generator().manual_seed(8)
    )
    assert torch.equal(first, again)
    assert not torch.allclose(first, other)
    x_T = torch.randn(shape, generator=torch.Generator().manual_seed(7))
    assert torch.equal(ddim_sample(_smooth_model, shape, scheduler, num_inference_steps=10, x_T=x_T), first)
    stochastic = DDIMScheduler(eta=1.0)
    a = ddim_sample(
        _smooth_model, shape, stochastic, num_inference_steps=10, generator=torch.Generator().manual_seed(1)
    )
    b = ddim_sample(
        _smooth_model, shape, stochastic, num_inference_steps=10, generator=torch.Generator().manual_seed(1)
    )
    assert torch.equal(a, b) and not torch.allclose(
        a,
        ddim_sample(
            _smooth_model, shape, scheduler, num_inference_steps=10, generator=torch.Generator().manual_seed(1)
        ),
    )


def test_ddim_sample_equals_manual_loop_and_calls_back() -> None:
    scheduler = DDIMScheduler()
    shape = (3, HORIZON, 125)
    seen: list[tuple[int, int]] = []
    states: list[torch.Tensor] = []

    def callback(index: int, t: int, x_prev: torch.Tensor, x0_pred: torch.Tensor) -> None:
        seen.append((index, t))
        states.append(x_prev)

    sample = ddim_sample(
        _smooth_model,
        shape,
        scheduler,
        num_inference_steps=20,
        generator=torch.Generator().manual_seed(3),
        callback=callback,
    )
    assert seen == list(enumerate(range(950, -1, -50)))
    manual = DDIMScheduler()
    manual.set_timesteps(20)
    x_t = torch.randn(shape, generator=torch.Generator().manual_seed(3))
    for i, t in enumerate(manual.timesteps.tolist()):
        x0_pred = _smooth_model(x_t, torch.full((3,), t), {})
        x_t = manual.step(x0_pred, t, x_t)
        assert torch.equal(x_t, states[i])
    assert torch.equal(sample, x0_pred)
    assert torch.equal(sample, states[-1])  # last step goes to abar = 1


def test_clip_x0_clamps_every_steps_prediction_channel_wise() -> None:
    from omg_core.diffusion import clip_x0

    shape = (2, HORIZON, 125)
    low, high = torch.full((125,), -0.3), torch.full((125,), 0.3)
    low[:5], high[:5] = -5.0, 5.0  # five channels with room to move
    seen: list[torch.Tensor] = []
    sample = ddim_sample(
        _smooth_model, shape, DDIMScheduler(), num_inference_steps=10, generator=torch.Generator().manual_seed(2),
        x0_projection=lambda x: clip_x0(x, (low, high)), callback=lambda i, t, x_prev, x0_pred: seen.append(x0_pred),
    )
    free = ddim_sample(_smooth_model, shape, DDIMScheduler(), num_inference_steps=10,
                       generator=torch.Generator().manual_seed(2))
    assert all(((x >= low) & (x <= high)).all() for x in seen) and torch.equal(sample, seen[-1])
    assert (free.abs() > 0.3).any() and not torch.allclose(sample, free)
    # The helper itself: a no-op without a range, a channel-wise clamp with one, shapes checked.
    x = torch.linspace(-1, 1, 125).expand(3, 125)
    assert clip_x0(x, None) is x
    torch.testing.assert_close(clip_x0(x, (low, high)), torch.maximum(torch.minimum(x, high), low))
    with pytest.raises(ConfigError, match=r"x0_range: expected \(low, high\) of shape \(125,\)"):
        clip_x0(x, (low[:3], high[:3]))


def test_ddim_sample_rejects_bad_input() -> None:
    with pytest.raises(ModelInputError, match="x_T has shape"):
        ddim_sample(_smooth_model, (2, 4, 3), DDIMScheduler(), x_T=torch.zeros(2, 4, 4))
    with pytest.raises(ConfigError, match="positive sizes"):
        ddim_sample(_smooth_model, (0, 4, 3), DDIMScheduler())
    with pytest.raises(ConfigError, match="num_inference_steps"):
        ddim_sample(_smooth_model, (1, 4, 3), DDIMScheduler(), num_inference_steps=2000)
