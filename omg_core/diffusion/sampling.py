"""The plain DDIM sampling loop: noise -> guided x0 predictions -> sample.

``model_fn`` stays a plain callable so that runtime layers (caching, exported
engines) can wrap it without this loop knowing.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import torch
from torch import Tensor

from omg_core.conditioning import Condition, ModelInputError
from omg_core.diffusion.guidance import Guidance, ModelFn
from omg_core.diffusion.scheduler import DDIMScheduler
from omg_core.errors import ConfigError

__all__ = ["SamplingCallback", "X0Projection", "X0Range", "clip_x0", "ddim_sample"]

X0Range = tuple[Tensor, Tensor]
"""Per-channel ``(low, high)`` bounds of the x0 prediction, each (C,) in the model's (normalized) units."""

X0Projection = Callable[[Tensor], Tensor]
"""Maps every step's x0 prediction [B,H,C] onto the set of states allowed (e.g. the data's range), same shape."""


def clip_x0(x0_pred: Tensor, x0_range: X0Range | None) -> Tensor:
    """``x0_pred`` [..., C] clamped channel-wise to ``x0_range`` (unchanged for None).

    Like diffusers' ``clip_sample`` for images in [-1, 1]: every step's x0 prediction is kept inside the range
    of the training data, so DDIM never steps towards a state no training frame has.
    """
    if x0_range is None:
        return x0_pred
    low, high = x0_range
    channels = x0_pred.shape[-1]
    if tuple(low.shape) != (channels,) or tuple(high.shape) != (channels,):
        raise ConfigError(
            f"x0_range: expected (low, high) of shape ({channels},) each, got {tuple(low.shape)} and {tuple(high.shape)}"
        )
    low = low.to(device=x0_pred.device, dtype=x0_pred.dtype)
    high = high.to(device=x0_pred.device, dtype=x0_pred.dtype)
    return torch.maximum(torch.minimum(x0_pred, high), low)

# callback(step_index, t, x_prev, x0_pred), called after every step.
SamplingCallback = Callable[[int, int, Tensor, Tensor], None]


@torch.no_grad()
def ddim_sample(
    model_fn: ModelFn,
    shape: Sequence[int],
    scheduler: DDIMScheduler,
    *,
    guidance: Guidance | None = None,
    conditions: Mapping[str, Condition] | None = None,
    num_inference_steps: int = 50,
    generator: torch.Generator | None = None,
    x_T: Tensor | None = None,
    callback: SamplingCallback | None = None,
    batched: bool = True,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
    x0_projection: X0Projection | None = None,
) -> Tensor:
    """Sample x0 of ``shape`` [B,H,C] with DDIM.

    model_fn: ``(x_t [N,H,C], t [N], conditions) -> x0_hat [N,H,C]``.
    guidance: how conditions are combined; None = no CFG (one conditional
        branch per step, :meth:`Guidance.none`).
    conditions: {modality: Condition} with batch B (plus optional ``history``).
    generator: source of the starting noise (and of the per-step noise when the
        scheduler's eta > 0); the same seed gives the same sample.
    x_T: starting noise instead of drawing it; must have ``shape``.
    callback: called as ``callback(i, t, x_prev, x0_pred)`` after step i.
    batched: run all guidance branches of a step as one model call.
    dtype, device: of the drawn noise (device defaults to the generator's).
    x0_projection: applied to every step's x0 prediction before the step (e.g. ``lambda x: clip_x0(x, range)``,
        or :class:`omg_core.runtime.DataRangeProjection`); None: the plain DDIM update.

    Returns the x0 prediction of the last step. The scheduler steps to
    abar = 1 after its last timestep, so this equals the final DDIM state.
    """
    shape = tuple(int(size) for size in shape)
    if len(shape) < 1 or any(size < 1 for size in shape):
        raise ConfigError(f"sample shape must be non-empty with positive sizes, got {list(shape)}")
    if x_T is None:
        if device is None:
            device = generator.device if generator is not None else torch.device("cpu")
        x_t = torch.randn(shape, generator=generator, device=device, dtype=dtype)
    else:
        if tuple(x_T.shape) != shape:
            raise ModelInputError(f"x_T has shape {list(x_T.shape)}, expected the sample shape {list(shape)}")
        x_t = x_T
    guidance = guidance if guidance is not None else Guidance.none()
    conditions = dict(conditions or {})
    scheduler.set_timesteps(num_inference_steps)
    batch = shape[0]
    x0_pred = x_t
    for step_index, timestep in enumerate(scheduler.timesteps.tolist()):
        t_batch = torch.full((batch,), timestep, dtype=torch.long, device=x_t.device)
        x0_pred = guidance.predict(model_fn, x_t, t_batch, conditions, batched=batched)
        if x0_projection is not None:
            x0_pred = x0_projection(x0_pred)
        x_t = scheduler.step(x0_pred, timestep, x_t, generator=generator)
        if callback is not None:
            callback(step_index, timestep, x_t, x0_pred)
    return x0_pred
