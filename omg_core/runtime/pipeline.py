"""The composition API: :class:`OMG` turns a checkpoint and raw modality inputs into G1 motion.

::

    from omg_core import OMG

    pipe = OMG.from_pretrained("runs/demo")                 # a checkpoint directory or hub id
    motion = pipe.generate(text="a karate front kick", seconds=4, seed=0)
    motion.qpos                                            # (T, 36) float32, world frame, wxyz
    motion.save("kick.npz")                                # MOTION.npz with meta

    for chunk in pipe.stream(history=motion.qpos[-10:], conditions=timeline):
        send_to_tracker(chunk.executed_qpos)               # 0.5 s of motion per replan

Inputs are keyword arguments named after the model's modalities
(``text="..."``, ``audio="song.wav"``, ``human_ref={...}``, ``pico=...``,
``vision=...``); each goes through its plugin's ``preprocess``. Inputs that
live in the world frame (human reference joints, VR keypoints) receive the
anchor of every plan (the last history frame) from the pipeline; see
:mod:`omg_core.runtime.streaming` for how inputs are windowed in time.

The default history is the G1 standing pose (``G1.stand_qpos``: both soles on
the floor at the origin, facing +x) held for the model's history length.
Generation longer than the model's horizon replans autoregressively: by
default each plan is executed in full (2 s per plan), and ``execute_seconds``
makes it replan more often, as the real-time loop does.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from omg_core import limits
from omg_core.conditioning import HISTORY_KEY
from omg_core.diffusion.guidance import Guidance
from omg_core.diffusion.samplers import SamplerConfig, sampler_config
from omg_core.errors import CheckpointError, ConfigError, MotionFormatError
from omg_core.model.denoiser import OMGDenoiser
from omg_core.model.pretrained import CheckpointConfig
from omg_core.motion import features
from omg_core.motion.g1 import G1, QPOS_DIM
from omg_core.motion.io import Motion
from omg_core.motion.normalizer import Normalizer
from omg_core.motion.qpos import unit_root_qpos
from omg_core.plugins.manager import UnknownModalityError, get_modality
from omg_core.runtime.acceleration import AccelerationConfig, GuidedSampler
from omg_core.runtime.guidance_request import (  # re-exported: they were defined here
    GuidanceSpec,
    _guidance_request,
    _parse_guidance_text,  # noqa: F401 - omg_core.cli.generate reads it from here
    resolve_guidance,
)
from omg_core.runtime.loading import load_checkpoint
from omg_core.runtime.options import (
    _check_clip_x0,
    _check_ensemble_decay,
    _check_initial_noise,
    _check_seam_blend,
    check_seed,
)
from omg_core.runtime.planning import DataRangeProjection, generated_motion, stream_chunks
from omg_core.runtime.profiles import PROFILES, SamplingProfile, sampling_profile
from omg_core.runtime.results import GeneratedMotion  # re-exported: what OMG.generate returns
from omg_core.runtime.streaming import StreamChunk, Timeline

if TYPE_CHECKING:
    from omg_core.runtime.export import OnnxDenoiser

__all__ = [
    "DEFAULT_ENSEMBLE_DECAY",
    "DEFAULT_MODEL_DIR",
    "DEFAULT_SEAM_BLEND_FRAMES",
    "OMG",
    "DataRangeProjection",
    "GeneratedMotion",
    "GuidanceSpec",
    "resolve_guidance",
]

DEFAULT_MODEL_DIR = Path(__file__).resolve().parents[1] / "assets" / "models" / "default"
"""Where the small model shipped inside the package lives (``OMG.from_pretrained()`` loads it)."""

DEFAULT_SEAM_BLEND_FRAMES = PROFILES["omg"].seam_blend_frames
"""Frames over which a plan's jump away from its history fades out (:func:`blend_plan_start`)."""


DEFAULT_ENSEMBLE_DECAY = PROFILES["omg"].ensemble_decay
"""Weight decay per replan of overlapping plans' frames (:func:`ensemble_plans`); inf: the newest plan only."""


class OMG:
    """An inference pipeline: a denoiser, its feature normalizer, the robot, and a sampler.

    Build it with :meth:`from_pretrained`. ``acceleration`` chooses the sampler's
    accelerations (default: batched CFG + context caching, fp32, no DiT cache);
    every call may override it. ``onnx`` (an export of this model, see
    :func:`omg_core.runtime.export.export_onnx`) runs the denoiser steps in ONNX Runtime.
    """

    def __init__(
        self,
        model: OMGDenoiser,
        normalizer: Normalizer,
        *,
        config: CheckpointConfig | None = None,
        source: str | None = None,
        acceleration: AccelerationConfig | None = None,
        robot: G1 | None = None,
        onnx: str | os.PathLike | OnnxDenoiser | None = None,
        seam_blend_frames: int | None = None,
        ensemble_decay: float | None = None,
        clip_x0: bool | None = None,
        sampling_profile: str | None = None,
        sampler: str | SamplerConfig | None = None,
    ) -> None:
        if not isinstance(model, OMGDenoiser):
            raise ConfigError(f"OMG needs an OMGDenoiser, got {type(model).__name__}")
        if not isinstance(normalizer, Normalizer) or normalizer.num_channels != model.config.feature_dim:
            raise ConfigError(
                f"OMG needs the model's feature Normalizer with {model.config.feature_dim} channels, got {normalizer!r}"
            )
        self.model = model.eval()
        self.normalizer = normalizer.to(next(model.parameters()).device)
        self.config = config
        self.source = source
        self.acceleration = acceleration if acceleration is not None else AccelerationConfig.auto()
        self.robot = robot if robot is not None else G1.load()
        self.onnx = None
        if onnx is not None:
            from omg_core.runtime.export import OnnxDenoiser

            self.onnx = onnx if isinstance(onnx, OnnxDenoiser) else OnnxDenoiser(onnx)
        if sampling_profile is None:
            sampling_profile = config.sampling_profile if config is not None else "omg"
        self.profile: SamplingProfile = globals()["sampling_profile"](sampling_profile)
        profile = self.profile
        self.seam_blend_frames = _check_seam_blend(profile.seam_blend_frames if seam_blend_frames is None else seam_blend_frames)
        self.ensemble_decay = _check_ensemble_decay(profile.ensemble_decay if ensemble_decay is None else ensemble_decay)
        self.clip_x0 = _check_clip_x0(profile.clip_x0 if clip_x0 is None else clip_x0, self.normalizer)
        self._x0_projection = DataRangeProjection(self.normalizer) if self.normalizer.has_range else None
        self._samplers: dict[AccelerationConfig, GuidedSampler] = {}
        self.sampler_defaults: SamplerConfig = sampler_config(sampler, default=profile.sampler)

    @classmethod
    def from_pretrained(
        cls,
        path_or_hub_id: str | os.PathLike | None = None,
        *,
        device: torch.device | str = "cpu",
        dtype: torch.dtype | str | None = None,
        acceleration: AccelerationConfig | None = None,
        robot: G1 | str | os.PathLike | None = None,
        onnx: str | os.PathLike | None = None,
        seam_blend_frames: int | None = None,
        ensemble_decay: float | None = None,
        clip_x0: bool | None = None,
        sampling_profile: str | None = None,
        import_options: Mapping[str, Any] | None = None,
        sampler: str | SamplerConfig | None = None,
    ) -> OMG:
        """Load a checkpoint directory or Hugging Face hub id (None: the model shipped in the package).

        dtype: ``torch.float32`` (default) or ``torch.bfloat16``: the per-step backbone's
            precision (conditions are always encoded in fp32). Overrides ``acceleration.precision``.
        robot: the G1 description used for FK and decoding (a :class:`G1`, an MJCF path, or None).
        onnx: an ONNX export of this checkpoint to run the denoiser steps in ONNX Runtime.
        seam_blend_frames: every plan's jump away from its history fades out over this
            many frames (:func:`~omg_core.runtime.streaming.blend_plan_start`; 0: raw plans).
        ensemble_decay: when plans overlap (executing less than a plan), each executed
            frame averages the plans that cover it, weighted ``exp(-decay * replans ago)``
            (:func:`~omg_core.runtime.streaming.ensemble_plans`; inf: the newest plan only).
        clip_x0: keep every denoising step's x0 prediction inside the training data's per-channel
            range, the root rotation a rotation (:class:`DataRangeProjection`); None: on when the
            checkpoint's normalizer records that range (``low`` / ``high``), False: off (the paper).
        sampling_profile: ``"omg"`` or ``"official"`` (:mod:`omg_core.runtime.profiles`): the defaults of the
            three options above, the DDIM timesteps and the guidance defaults; None: the checkpoint's own
            (``official`` for imported official checkpoints). An explicit option above always wins.
        import_options: for an official ``.ckpt`` path (converted on the fly into the user cache, once):
            ``exp``, ``stats``, ``num_heads`` and the modalities' options (e.g. ``{"text-encoder": DIR}``),
            as ``omg import official`` takes them.
        sampler: the default sampler of :meth:`generate` / :meth:`stream` (a name or a
            :class:`~omg_core.diffusion.samplers.SamplerConfig`; None: the sampling profile's).
        acceleration: default :meth:`AccelerationConfig.auto` (the backend measured on this machine, once).
        """
        if path_or_hub_id is None:
            if not DEFAULT_MODEL_DIR.is_dir():
                raise CheckpointError(
                    "no default model shipped yet: pass a checkpoint directory or hub id, "
                    "e.g. OMG.from_pretrained('runs/demo') (train one with `omg train`)"
                )
            path_or_hub_id = DEFAULT_MODEL_DIR
        model, normalizer, config, path_or_hub_id, acceleration, g1 = load_checkpoint(
            path_or_hub_id,
            device=device,
            dtype=dtype,
            acceleration=acceleration,
            robot=robot,
            import_options=import_options,
        )
        return cls(
            model,
            normalizer,
            config=config,
            source=str(path_or_hub_id),
            acceleration=acceleration,
            robot=g1,
            onnx=onnx,
            seam_blend_frames=seam_blend_frames,
            ensemble_decay=ensemble_decay,
            clip_x0=clip_x0,
            sampling_profile=sampling_profile,
            sampler=sampler,
        )

    # ------------------------------------------------------------------ properties

    @property
    def modalities(self) -> list[str]:
        return self.model.modality_names

    @property
    def fps(self) -> float:
        return float(self.config.fps) if self.config is not None else 30.0

    @property
    def horizon(self) -> int:
        return self.model.config.horizon

    @property
    def history_len(self) -> int:
        return self.model.config.history_len

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    def resolve_sampler(
        self,
        sampler: str | SamplerConfig | None = None,
        *,
        steps: int | None = None,
        guidance_interval: tuple[int, int] | None = None,
    ) -> SamplerConfig:
        """The :class:`SamplerConfig` a call with these arguments uses (None: :attr:`sampler_defaults`)."""
        return sampler_config(sampler, steps=steps, default=self.sampler_defaults, guidance_interval=guidance_interval)

    def sampler(self, acceleration: AccelerationConfig | None = None) -> GuidedSampler:
        """The (cached) sampler for ``acceleration`` (default: the pipeline's; ``auto`` is resolved on first use)."""
        acceleration = acceleration if acceleration is not None else self.acceleration
        sampler = self._samplers.get(acceleration)
        if sampler is None:
            sampler = self._samplers[acceleration] = GuidedSampler(self.model, acceleration, onnx=self.onnx)
        return sampler

    def default_guidance_scales(self) -> dict[str, float]:
        """Each modality's configured scale (its branch's weight when several guide a plan)."""
        return {name: float(config.guidance_scale) for name, config in self.model.modality_configs.items()}

    def solo_guidance_scales(self) -> dict[str, float]:
        """The global scale of a plan each modality conditions alone, where its config sets one (else 2.5)."""
        return {
            name: float(config.solo_guidance_scale)
            for name, config in self.model.modality_configs.items()
            if config.solo_guidance_scale is not None
        }

    @property
    def recommended_guidance(self) -> dict[str, float]:
        """The scales the checkpoint was tuned for (``config.json: recommended_guidance``); {}: the paper's.

        Empty under the official sampling profile, which uses the release's defaults.
        """
        if self.config is None or not self.profile.recommended_guidance:
            return {}
        return dict(self.config.recommended_guidance)

    def describe(self) -> dict[str, Any]:
        return {
            "source": self.source,
            "preset": None if self.config is None else self.config.preset,
            "modalities": self.modalities,
            "trained_with_omg": None if self.config is None else self.config.omg_version,
            "recommended_guidance": self.recommended_guidance,
            "sampling_profile": self.profile.name,
            "parameters": self.model.num_parameters(),
        }

    # ------------------------------------------------------------------ history

    def default_history(self) -> np.ndarray:
        """(L, 36): the robot's standing pose held for the history length."""
        return np.repeat(np.asarray(self.robot.stand_qpos, dtype=np.float64)[None], self.history_len, axis=0)

    def prepare_history(self, history: Any) -> np.ndarray:
        """Validated (L, 36) float64 history; shorter ones are padded with their first frame, longer ones cut."""
        if history is None:
            return self.default_history()
        if isinstance(history, torch.Tensor):
            history = history.detach().cpu().numpy()
        elif isinstance(history, Motion):
            history = history.qpos
        array = np.asarray(history, dtype=np.float64)
        if array.ndim == 1:
            array = array[None]  # (36,) -> (1, 36)
        if array.ndim != 2 or array.shape[1] != QPOS_DIM or array.shape[0] < 1:
            raise MotionFormatError(
                f"history: expected G1 qpos of shape (L, {QPOS_DIM}) (root xyz, root quat wxyz, 29 joints), "
                f"got {array.shape}"
            )
        array = unit_root_qpos(array, "history")
        length = self.history_len
        if array.shape[0] < length:
            pad = np.repeat(array[:1], length - array.shape[0], axis=0)  # the robot held still before the history
            array = np.concatenate([pad, array], axis=0)
        return array[-length:]

    def history_features(self, history_qpos: np.ndarray) -> torch.Tensor:
        """(L, 36) world qpos -> (L, 125) float64 canonical features relative to its last frame."""
        qpos = torch.from_numpy(np.ascontiguousarray(history_qpos, dtype=np.float64))
        return features.encode(qpos, anchor=-1, g1=self.robot)

    def encode_history(self, history_qpos: np.ndarray) -> torch.Tensor:
        """(L, 36) world qpos -> [1, L, 125] normalized features relative to its last frame."""
        raw = self.history_features(history_qpos).float()  # (L, 125)
        return self.normalizer.normalize(raw.to(self.device))[None]  # (L,125) -> [1,L,125]

    # ------------------------------------------------------------------ inputs

    def _check_modalities(self, names: list[str], where: str) -> None:
        have = self.modalities
        for name in names:
            if name == HISTORY_KEY:
                raise ConfigError(f"{where}: {HISTORY_KEY!r} is not a modality; pass the motion history as history=")
            if name not in have:
                try:
                    get_modality(name)
                    installed = True
                except UnknownModalityError:
                    installed = False
                hint = (
                    f"; the '{name}' plugin is installed but this model was not trained with it "
                    f"(fine-tune: omg finetune --modality {name})"
                    if installed
                    else ""
                )
                raise ConfigError(
                    f"{where}: {name!r} is not a modality of this model (it has: {', '.join(have) or 'none'}){hint}"
                )

    # ------------------------------------------------------------------ streaming

    def stream(
        self,
        history: Any = None,
        conditions: Timeline | Mapping[str, Any] | list | None = None,
        *,
        plan_seconds: float = 2.0,
        execute_seconds: float = 0.5,
        seconds: float | None = None,
        seed: int = 0,
        steps: int | None = None,
        guidance: GuidanceSpec = None,
        closed_loop: bool = False,
        tracker: str = "wbc",
        acceleration: AccelerationConfig | None = None,
        seam_blend_frames: int | None = None,
        ensemble_decay: float | None = None,
        clip_x0: bool | None = None,
        initial_noise: Any = None,
        sampler: str | SamplerConfig | None = None,
        guidance_interval: tuple[int, int] | None = None,
    ) -> Iterator[StreamChunk]:
        """Online replanning: plan ``plan_seconds``, execute the first ``execute_seconds``, replan; yields chunks.

        history: (L, 36) qpos of the robot so far (None: standing).
        conditions: a :class:`Timeline`, or ``{modality: raw}`` held constant.
        seconds: total executed duration (default: the timeline's end; with an
            open-ended timeline and no ``seconds`` the stream runs until the caller stops).
        closed_loop: execute each chunk in MuJoCo with ``tracker`` and replan from the
            executed state instead of the planned one. The chunks are one continuous
            simulation: each starts from the physics state where the previous one ended
            (the first from the history's last pose, with the velocity of the plan).
        tracker: the tracker of the closed loop (default ``wbc``; ``pd`` is the paper's executor).
        seam_blend_frames: override the pipeline's ``seam_blend_frames`` (0: raw plans).
        ensemble_decay: override the pipeline's ``ensemble_decay`` (inf: the newest plan only).
        clip_x0: override the pipeline's ``clip_x0`` (data-range clipping of each step's x0).
        initial_noise: (plans, H, F) starting noise x_T of each plan instead of drawing it from ``seed``
            (e.g. to reproduce another implementation's sample exactly).
        sampler: ``"ddim"``, ``"dpmpp_2m"`` or a :class:`~omg_core.diffusion.samplers.SamplerConfig`
            (None: the pipeline's :attr:`sampler_defaults`); ``steps`` and ``guidance_interval`` override its own.
        """
        blend = self.seam_blend_frames if seam_blend_frames is None else _check_seam_blend(seam_blend_frames)
        noise = _check_initial_noise(initial_noise, self.horizon, self.model.config.feature_dim)
        clip = self.clip_x0 if clip_x0 is None else _check_clip_x0(clip_x0, self.normalizer)
        decay = self.ensemble_decay if ensemble_decay is None else _check_ensemble_decay(ensemble_decay)
        timeline = Timeline.coerce(conditions)
        self._check_modalities(timeline.modalities, "stream(conditions=...)")
        if isinstance(guidance, (Mapping, str)):
            request = _guidance_request(guidance)
            if isinstance(request, dict):
                self._check_modalities(list(request), "stream(guidance=...)")
        fps, horizon = self.fps, self.horizon
        plan_frames = round(plan_seconds * fps)
        execute_frames = round(execute_seconds * fps)
        if not 1 <= plan_frames <= horizon:
            raise ConfigError(
                f"plan_seconds={plan_seconds:g}: must give 1..{horizon} frames at {fps:g} FPS "
                f"(the model plans at most {horizon / fps:g} s)"
            )
        if not 1 <= execute_frames <= plan_frames:
            raise ConfigError(
                f"execute_seconds={execute_seconds:g}: must give 1..{plan_frames} frames (at most plan_seconds)"
            )
        sampling = self.resolve_sampler(sampler, steps=steps, guidance_interval=guidance_interval)
        seed = check_seed(seed)
        end_s = seconds if seconds is not None else timeline.end
        if end_s is not None:
            limits.check_seconds(end_s, "seconds (motion to generate)")  # an open-ended stream is the caller's to stop
        total_frames = None if end_s is None else round(end_s * fps)
        if total_frames is not None and total_frames < 1:
            raise ConfigError(f"seconds={end_s!r}: must cover at least one frame at {fps:g} FPS")
        history_qpos = self.prepare_history(history)
        return stream_chunks(
            self,
            history_qpos,
            timeline,
            plan_frames=plan_frames,
            execute_frames=execute_frames,
            total_frames=total_frames,
            seed=seed,
            sampler=sampling,
            guidance=guidance,
            closed_loop=closed_loop,
            tracker=tracker,
            acceleration=acceleration,
            seam_blend_frames=blend,
            ensemble_decay=decay,
            clip_x0=clip,
            initial_noise=noise,
        )


    # ------------------------------------------------------------------ generation

    def generate(
        self,
        history: Any = None,
        seconds: float = 2.0,
        seed: int = 0,
        steps: int | None = None,
        guidance: GuidanceSpec = None,
        *,
        execute_seconds: float | None = None,
        closed_loop: bool = False,
        tracker: str = "wbc",
        acceleration: AccelerationConfig | None = None,
        seam_blend_frames: int | None = None,
        ensemble_decay: float | None = None,
        clip_x0: bool | None = None,
        initial_noise: Any = None,
        sampler: str | SamplerConfig | None = None,
        guidance_interval: tuple[int, int] | None = None,
        **modality_inputs: Any,
    ) -> GeneratedMotion:
        """Generate ``seconds`` of motion conditioned on ``modality_inputs`` (keyword = modality name).

        history: (L, 36) qpos the motion continues from (None: the standing pose).
        guidance: None (paper defaults), a global scale, ``{modality: scale}`` or ``"text=3,audio=1.5"``.
        execute_seconds: with ``seconds`` beyond the horizon, how much of each plan is kept
            before replanning (default: the whole horizon).
        closed_loop: execute every plan in MuJoCo and continue from the executed state;
            ``qpos`` is then the executed motion (``features`` stay the plans').
        tracker: the tracker of the closed loop (default ``wbc``).
        seam_blend_frames: override the pipeline's ``seam_blend_frames`` (0: raw plans).
        ensemble_decay: override the pipeline's ``ensemble_decay`` (plans overlap only with
            ``execute_seconds`` shorter than the horizon).
        clip_x0: override the pipeline's ``clip_x0`` (data-range clipping of each step's x0).
        initial_noise: (plans, H, F) starting noise of each plan instead of drawing it from ``seed``.
        sampler, steps, guidance_interval: the sampler (see :meth:`stream`; default: :attr:`sampler_defaults`).
        """
        inputs = {name: value for name, value in modality_inputs.items() if value is not None}
        request = self._check_generate_request(inputs, guidance, seconds, seed)
        sampling = self.resolve_sampler(sampler, steps=steps, guidance_interval=guidance_interval)
        fps, horizon = self.fps, self.horizon
        plan_seconds = horizon / fps
        execute = plan_seconds if execute_seconds is None else execute_seconds
        begin = time.perf_counter()
        chunks = list(
            self.stream(
                history,
                Timeline.constant(inputs),
                plan_seconds=plan_seconds,
                execute_seconds=execute,
                seconds=seconds,
                seed=seed,
                sampler=sampling,
                guidance=guidance,
                closed_loop=closed_loop,
                tracker=tracker,
                acceleration=acceleration,
                seam_blend_frames=seam_blend_frames,
                ensemble_decay=ensemble_decay,
                clip_x0=clip_x0,
                initial_noise=initial_noise,
            )
        )
        elapsed = time.perf_counter() - begin
        return generated_motion(
            self,
            chunks,
            inputs=inputs,
            request=request,
            history=history,
            seed=seed,
            sampling=sampling,
            seconds=seconds,
            closed_loop=closed_loop,
            tracker=tracker,
            acceleration=acceleration,
            seam_blend_frames=seam_blend_frames,
            ensemble_decay=ensemble_decay,
            clip_x0=clip_x0,
            elapsed=elapsed,
        )

    def _check_generate_request(self, inputs: dict[str, Any], guidance: GuidanceSpec, seconds: Any, seed: Any) -> Any:
        """Check :meth:`generate`'s inputs, guidance, duration and seed; returns the guidance request (for meta)."""
        self._check_modalities(list(inputs), "generate()")
        request = _guidance_request(guidance)
        if isinstance(request, dict) and not isinstance(guidance, Guidance):
            self._check_modalities(list(request), "generate(guidance=...)")
            missing = [name for name in request if name not in inputs]
            if missing:
                raise ConfigError(
                    f"generate(guidance=...): a scale is given for {', '.join(map(repr, missing))} but no such input "
                    f"(inputs: {', '.join(inputs) or 'none'})"
                )
        if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds > 0):
            raise ConfigError(f"seconds must be a positive number, got {seconds!r}")
        limits.check_seconds(seconds, "seconds (motion to generate)")
        check_seed(seed)
        return request

    def __repr__(self) -> str:
        return (
            f"OMG(source={self.source!r}, modalities={self.modalities}, horizon={self.horizon}, "
            f"fps={self.fps:g}, acceleration={self.acceleration.describe()!r})"
        )
