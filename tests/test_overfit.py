"""Model + schedule + sampler are consistent: a tiny model overfits one real window and DDIM reproduces it."""

from __future__ import annotations

import torch

from omg_core.diffusion import HISTORY_KEY, CosineSchedule, DDIMScheduler, ddim_sample, x0_mse
from omg_core.model import Condition
from omg_core.model.denoiser import OMGDenoiser
from omg_core.motion import features
from omg_core.motion.io import load_motion
from omg_core.motion.normalizer import Normalizer

HISTORY, HORIZON = 10, 60


def test_tiny_model_overfits_one_real_window_and_ddim_reproduces_it(g1_moves_dir):
    torch.manual_seed(0)
    motion = load_motion(g1_moves_dir / "B_HandsUp.csv")  # 30 FPS after resampling
    start = 120
    window = torch.from_numpy(motion.qpos[start : start + HISTORY + HORIZON]).double()  # (70, 36)
    feats = features.encode(window, anchor=HISTORY - 1).float()  # (70, 125), canonical to the last history frame
    normalizer = Normalizer.from_data(feats)
    x = normalizer.normalize(feats)
    history, target = x[:HISTORY][None], x[HISTORY:][None]  # [1,10,125], [1,60,125]

    model = OMGDenoiser("tiny")
    schedule = CosineSchedule()
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.0)
    batch = 16
    conditions = {HISTORY_KEY: Condition(history.expand(batch, -1, -1), torch.ones(batch, dtype=torch.bool))}
    generator = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(300):
        t = schedule.sample_timesteps(batch, generator)
        noise = torch.randn(batch, HORIZON, features.FEATURE_DIM, generator=generator)
        x_t = schedule.add_noise(target.expand(batch, -1, -1), noise, t)
        loss = x0_mse(model(x_t, t, conditions), target.expand(batch, -1, -1))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[0] > 0.3  # started far from the target (unit-variance data)
    assert sum(losses[-20:]) / 20 < 0.02, f"did not overfit: final losses {losses[-5:]}"

    model.eval()
    with torch.no_grad():
        sample = ddim_sample(
            model, (1, HORIZON, features.FEATURE_DIM), DDIMScheduler(schedule),
            conditions={HISTORY_KEY: Condition(history, torch.ones(1, dtype=torch.bool))},
            num_inference_steps=50, generator=torch.Generator().manual_seed(1),
        )
    assert x0_mse(sample, target).item() < 0.02
    # in motion space: decoded joint angles close to the real ones (rad)
    decoded = features.decode(normalizer.denormalize(sample[0]).double(), window[HISTORY - 1])
    joint_error = (decoded[:, 7:] - window[HISTORY:, 7:]).abs().mean().item()
    root_error = (decoded[:, :3] - window[HISTORY:, :3]).norm(dim=-1).mean().item()
    assert joint_error < 0.03, joint_error
    assert root_error < 0.03, root_error
