"""Plan assembly of :class:`~omg_core.runtime.pipeline.OMG`: one plan from the history and the inputs' windows,
and the replanning loop of :meth:`OMG.stream <omg_core.runtime.pipeline.OMG.stream>` over plans."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from omg_core._version import __version__
from omg_core.conditioning import HISTORY_KEY, Condition
from omg_core.diffusion.guidance import Guidance
from omg_core.diffusion.samplers import SamplerConfig, make_scheduler
from omg_core.diffusion.sampling import clip_x0 as clamp_to_range
from omg_core.errors import ConfigError
from omg_core.motion import features
from omg_core.motion.normalizer import Normalizer
from omg_core.plugins.manager import get_modality
from omg_core.runtime.acceleration import AccelerationConfig
from omg_core.runtime.guidance_request import GuidanceSpec, resolve_guidance
from omg_core.runtime.options import _json_decay
from omg_core.runtime.results import GeneratedMotion
from omg_core.runtime.streaming import (
    PlanContext,
    StreamChunk,
    Timeline,
    blend_plan_start,
    describe_input,
    ensemble_plans,
    window_condition,
)

if TYPE_CHECKING:
    from omg_core.runtime.pipeline import OMG

__all__ = ["DataRangeProjection", "generated_motion", "plan_motion", "stream_chunks"]


class DataRangeProjection:
    """Keeps every denoising step's x0 prediction inside the training data (``clip_x0``).

    Each normalized channel is clamped to the data's range (:meth:`Normalizer.normalized_range`) and the
    root's 6D rotation is put back on the rotations (:func:`features.orthonormalize_root_rotation`), in
    ``rounds`` alternations ending on a valid rotation. The clamp alone is not enough: decoding
    normalizes the 6D rows, and clamped but short ones decode into tilts no training frame has.
    """

    def __init__(self, normalizer: Normalizer, rounds: int = 3) -> None:
        if isinstance(rounds, bool) or not isinstance(rounds, int) or rounds < 1:
            raise ConfigError(f"DataRangeProjection: rounds must be a positive int, got {rounds!r}")
        self.range = normalizer.normalized_range()  # raises without low / high
        self.normalizer = normalizer
        self.rounds = rounds

    def __call__(self, x0: torch.Tensor) -> torch.Tensor:
        """[B,H,125] normalized x0 -> the same, projected."""
        for _ in range(self.rounds):
            clamped = self.normalizer.denormalize(clamp_to_range(x0, self.range))
            x0 = self.normalizer.normalize(features.orthonormalize_root_rotation(clamped))
        return x0

@dataclass
class _Plan:
    qpos: np.ndarray  # (H, 36) float64 world frame
    features: np.ndarray  # (H, 125) raw canonical
    features_normalized: np.ndarray  # (H, 125)
    conditions: list[str]
    guidance: Guidance
    stats: dict[str, Any]
    seconds: float


def plan_motion(
    pipe: OMG,
    history_qpos: np.ndarray,
    timeline: Timeline,
    *,
    start_frame: int,
    chunk_index: int,
    generator: torch.Generator,
    sampler: SamplerConfig,
    guidance: GuidanceSpec,
    acceleration: AccelerationConfig | None,
    seam_blend_frames: int,
    clip_x0: bool,
    initial_noise: Any = None,
) -> _Plan:
    """One plan: window every modality's input at ``start_frame``, sample, blend the seam, decode to qpos."""
    begin = time.perf_counter()
    fps, horizon = pipe.fps, pipe.horizon
    anchor = history_qpos[-1]
    conditions: dict[str, Condition] = {
        HISTORY_KEY: Condition(pipe.encode_history(history_qpos), torch.ones(1, dtype=torch.bool))
    }

    def plan_context(offset_s: float) -> PlanContext:
        return PlanContext(
            chunk_index=chunk_index,
            start_frame=start_frame,
            time_s=start_frame / fps,
            offset_s=offset_s,
            fps=fps,
            horizon=horizon,
            anchor_qpos=anchor.copy(),
            history_qpos=history_qpos.copy(),
        )

    for name in timeline.modalities:
        spec = get_modality(name)
        condition = window_condition(
            spec,
            pipe.model.modality_configs[name],
            timeline.segments_of(name),
            window_start=start_frame,
            horizon=horizon,
            fps=fps,
            context=plan_context,
        )
        if condition is not None:
            conditions[name] = condition
    present = [name for name in conditions if name != HISTORY_KEY]
    resolved = resolve_guidance(
        guidance,
        present,
        pipe.default_guidance_scales(),
        known=pipe.modalities,
        recommended=pipe.recommended_guidance,
        lone_modality_global=pipe.profile.lone_modality_global,
        solo_scales=pipe.solo_guidance_scales(),
    )
    shape = (1, horizon, pipe.model.config.feature_dim)
    x_T = None if initial_noise is None else torch.as_tensor(initial_noise, dtype=torch.float32).reshape(shape)
    result = pipe.sampler(acceleration).sample(
        conditions,
        guidance=resolved,
        num_inference_steps=sampler.steps,
        generator=generator,
        x_T=x_T,
        scheduler=make_scheduler(sampler, profile_spacing=pipe.profile.timestep_spacing),
        x0_projection=pipe._x0_projection if clip_x0 else None,
        guidance_interval=sampler.guidance_interval,
    )
    if pipe.profile.discard_step_noise and x_T is None:
        for _ in range(sampler.steps - 1):  # the release's sampler draws (and, at eta = 0, discards) one per step
            torch.randn(shape, generator=generator)
    x0 = result.x0[0]  # [1,H,F] -> [H,F] normalized
    raw = pipe.normalizer.denormalize(x0).double().cpu()
    if seam_blend_frames:
        raw = blend_plan_start(raw, pipe.history_features(history_qpos), seam_blend_frames)
        x0 = pipe.normalizer.normalize(raw.to(device=x0.device, dtype=x0.dtype))
    qpos = features.decode(raw, torch.from_numpy(anchor)).numpy()  # (H, 36) world frame
    return _Plan(
        qpos=qpos,
        features=raw.numpy(),
        features_normalized=x0.cpu().numpy(),
        conditions=present,
        guidance=resolved,
        stats=result.stats.to_dict(),
        seconds=time.perf_counter() - begin,
    )

def stream_chunks(
    pipe: OMG,
    history_qpos: np.ndarray,
    timeline: Timeline,
    *,
    plan_frames: int,
    execute_frames: int,
    total_frames: int | None,
    seed: int,
    sampler: SamplerConfig,
    guidance: GuidanceSpec,
    closed_loop: bool,
    tracker: str,
    acceleration: AccelerationConfig | None,
    seam_blend_frames: int,
    ensemble_decay: float,
    clip_x0: bool,
    initial_noise: np.ndarray | None = None,
) -> Iterator[StreamChunk]:
    """The chunks of :meth:`OMG.stream` (arguments checked there): plan, ensemble, execute, replan."""
    fps = pipe.fps
    generator = torch.Generator().manual_seed(int(seed))
    executor = None
    if closed_loop:
        from omg_core.sim.executor import Executor, ExecutorConfig

        executor = Executor(pipe.robot, ExecutorConfig(ground_offset="none"))

    frame, index = 0, 0
    sim_state: np.ndarray | None = None  # the closed loop's physics state between chunks
    plans: list[tuple[int, np.ndarray]] = []  # (start frame, planned qpos) of plans still covering what comes
    while total_frames is None or frame < total_frames:
        if initial_noise is not None and index >= initial_noise.shape[0]:
            raise ConfigError(f"initial_noise holds {initial_noise.shape[0]} plans' noise; plan {index} needs one more")
        plan = plan_motion(
    pipe,
            history_qpos,
            timeline,
            start_frame=frame,
            chunk_index=index,
            generator=generator,
            sampler=sampler,
            guidance=guidance,
            acceleration=acceleration,
            seam_blend_frames=seam_blend_frames,
            clip_x0=clip_x0,
            initial_noise=None if initial_noise is None else initial_noise[index],
        )
        count = execute_frames if total_frames is None else min(execute_frames, total_frames - frame)
        plans = [(b, q) for b, q in plans if b + q.shape[0] > frame] + [(frame, plan.qpos[:plan_frames])]
        if len(plans) > 1 and math.isfinite(ensemble_decay):
            executed = ensemble_plans(plans, frame, count, decay=ensemble_decay, step_frames=execute_frames)
        else:
            executed = plan.qpos[:count]
        sim_summary = None
        if executor is not None:
            reference = np.concatenate([history_qpos[-1:], executed], axis=0)  # (count+1, 36)
            result = executor.run(reference, fps, tracker, initial_state=sim_state)
            executed = result.qpos[1:].astype(np.float64)
            sim_state = result.extra["final_state"]
            sim_summary = result.summary()
        chunk = StreamChunk(
            index=index,
            start_frame=frame,
            fps=fps,
            planned_qpos=plan.qpos[:plan_frames].astype(np.float32),
            executed_qpos=executed.astype(np.float32),
            features=plan.features[:plan_frames].astype(np.float32),
            features_normalized=plan.features_normalized[:plan_frames].astype(np.float32),
            anchor_qpos=history_qpos[-1].astype(np.float32),
            conditions=plan.conditions,
            plan_seconds=plan.seconds,
            stats={**plan.stats, "guidance": plan.guidance.to_dict(), "sampler": sampler.describe()},
            sim=sim_summary,
        )
        yield chunk
        if not np.isfinite(executed).all():
            return  # the simulation diverged: there is no state to replan from
        history_qpos = np.concatenate([history_qpos, executed], axis=0)[-pipe.history_len :]
        frame += count
        index += 1


def generated_motion(
    pipe: OMG,
    chunks: list[StreamChunk],
    *,
    inputs: dict[str, Any],
    request: Any,
    history: Any,
    seed: int,
    sampling: SamplerConfig,
    seconds: float,
    closed_loop: bool,
    tracker: str,
    acceleration: AccelerationConfig | None,
    seam_blend_frames: int | None,
    ensemble_decay: float | None,
    clip_x0: bool | None,
    elapsed: float,
) -> GeneratedMotion:
    """The executed chunks of :meth:`OMG.generate` joined into one motion, with the meta of the call."""
    fps = pipe.fps
    qpos = np.concatenate([chunk.executed_qpos for chunk in chunks], axis=0)
    raw = np.concatenate([chunk.features[: chunk.num_executed] for chunk in chunks], axis=0)
    normalized = np.concatenate([chunk.features_normalized[: chunk.num_executed] for chunk in chunks], axis=0)
    acc = acceleration if acceleration is not None else pipe.acceleration
    meta = {
        "generator": "omg_core.runtime.OMG.generate",
        "model": pipe.describe(),
        "conditions": {name: describe_input(value) for name, value in inputs.items()},
        "guidance": chunks[0].stats["guidance"],
        "guidance_request": request,
        "seed": int(seed),
        "steps": sampling.steps,
        "sampler": sampling.model_dump(mode="json"),
        "seconds": float(seconds),
        "fps": fps,
        "history": "stand_qpos" if history is None else f"given ({pipe.prepare_history(history).shape[0]} frames)",
        "closed_loop": bool(closed_loop),
        "tracker": tracker if closed_loop else None,
        "acceleration": pipe.sampler(acc).describe(),
        "acceleration_auto": None if pipe.sampler(acc).decision is None else pipe.sampler(acc).decision.chosen,
        "seam_blend_frames": pipe.seam_blend_frames if seam_blend_frames is None else int(seam_blend_frames),
        # JSON has no infinity: "inf" (the newest plan only) is written as the string.
        "ensemble_decay": _json_decay(pipe.ensemble_decay if ensemble_decay is None else float(ensemble_decay)),
        "clip_x0": pipe.clip_x0 if clip_x0 is None else bool(clip_x0),
        "sampling_profile": pipe.profile.name,
        "plans": [
            {
                "start_frame": chunk.start_frame,
                "frames": chunk.num_executed,
                "sampling_ms": chunk.stats["sampling_ms"],
                "plan_ms": 1e3 * chunk.plan_seconds,
                "nfe": chunk.stats["nfe"],
            }
            for chunk in chunks
        ],
        "wall_seconds": elapsed,
        "omg_version": __version__,
    }
    return GeneratedMotion(
        qpos=qpos.astype(np.float32),
        features=raw.astype(np.float32),
        features_normalized=normalized.astype(np.float32),
        fps=fps,
        meta=meta,
        anchors=np.stack([chunk.anchor_qpos for chunk in chunks]).astype(np.float32),
        plan_starts=[chunk.start_frame for chunk in chunks],
    )
