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
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from omg_core import limits
from omg_core._version import __version__
from omg_core.conditioning import HISTORY_KEY, Condition
from omg_core.diffusion.guidance import DEFAULT_GUIDANCE_SCALE, Guidance, ModalityGuidanceConfig
from omg_core.diffusion.samplers import SamplerConfig, make_scheduler, sampler_config
from omg_core.diffusion.sampling import clip_x0 as clamp_to_range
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
from omg_core.runtime.profiles import PROFILES, SamplingProfile, sampling_profile
from omg_core.runtime.results import GeneratedMotion  # re-exported: what OMG.generate returns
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

GuidanceSpec = Guidance | float | int | str | Mapping[str, float] | None

DEFAULT_SEAM_BLEND_FRAMES = PROFILES["omg"].seam_blend_frames
"""Frames over which a plan's jump away from its history fades out (:func:`blend_plan_start`)."""


DEFAULT_ENSEMBLE_DECAY = PROFILES["omg"].ensemble_decay
"""Weight decay per replan of overlapping plans' frames (:func:`ensemble_plans`); inf: the newest plan only."""


def _check_ensemble_decay(decay: Any) -> float:
    if isinstance(decay, bool) or not isinstance(decay, (int, float)) or not decay >= 0:
        raise ConfigError(f"ensemble_decay must be a number >= 0 (inf: the newest plan only), got {decay!r}")
    return float(decay)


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


def _check_clip_x0(clip: Any, normalizer: Normalizer) -> bool:
    """``clip_x0`` resolved: None is on exactly when the normalizer knows its data's range."""
    if clip is None:
        return normalizer.has_range
    if not isinstance(clip, bool):
        raise ConfigError(f"clip_x0 must be True, False or None (on when the normalizer has a data range), got {clip!r}")
    if clip and not normalizer.has_range:
        raise ConfigError(
            "clip_x0=True: this checkpoint's normalizer has no data range (low/high), so there is nothing to clip "
            "to; a normalizer computed by `omg data build` has one (docs/formats.md, normalizer.safetensors)"
        )
    return clip


def _check_initial_noise(noise: Any, horizon: int, feature_dim: int) -> np.ndarray | None:
    """(plans, H, F) float32 starting noise, or None."""
    if noise is None:
        return None
    if isinstance(noise, torch.Tensor):
        noise = noise.detach().cpu().numpy()
    array = np.asarray(noise, dtype=np.float32)
    if array.ndim != 3 or array.shape[1:] != (horizon, feature_dim) or not np.isfinite(array).all():
        raise ConfigError(
            f"initial_noise: expected finite (plans, {horizon}, {feature_dim}) starting noise, got {array.shape}"
        )
    return array


def _json_decay(decay: float) -> float | str:
    return decay if math.isfinite(decay) else "inf"


def _check_seam_blend(frames: Any) -> int:
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 0:
        raise ConfigError(f"seam_blend_frames must be an int >= 0 (0: no blending), got {frames!r}")
    return frames


@dataclass
class _Plan:
    qpos: np.ndarray  # (H, 36) float64 world frame
    features: np.ndarray  # (H, 125) raw canonical
    features_normalized: np.ndarray  # (H, 125)
    conditions: list[str]
    guidance: Guidance
    stats: dict[str, Any]
    seconds: float


# --------------------------------------------------------------------------- guidance


def _check_scale(value: float, where: str) -> float:
    """A user's guidance scale: finite and >= 0 (a negative scale would steer *away* from the condition)."""
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(f"guidance: {where} must be finite, got {value}")
    if value < 0:
        raise ConfigError(
            f"guidance: {where} is {value:g}; scales must be >= 0 (0: the condition is ignored, 1: plain "
            "conditional sampling, above 1: stronger guidance)"
        )
    return value


def check_seed(seed: Any) -> int:
    """A sampling seed: an int in 0 .. 2**64-1 (what a torch generator accepts)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ConfigError(f"seed must be an integer, got {seed!r}")
    if not 0 <= int(seed) < 2**64:
        raise ConfigError(f"seed {seed} is out of range: it must be in 0 .. 2**64-1")
    return int(seed)


def _parse_guidance_text(text: str) -> float | dict[str, float]:
    """``"2.5"`` -> 2.5; ``"text=3,audio=1.5"`` -> {"text": 3.0, "audio": 1.5}."""
    text = text.strip()
    if not text:
        raise ConfigError("guidance: empty string; give a scale (2.5) or name=scale pairs (text=3,audio=1.5)")
    if "=" not in text:
        try:
            value = float(text)
        except ValueError:
            raise ConfigError(f"guidance: {text!r} is neither a number nor name=scale pairs") from None
        return _check_scale(value, "the scale")
    scales: dict[str, float] = {}
    for part in text.split(","):
        name, sep, value = part.partition("=")
        name = name.strip()
        if not sep or not name:
            raise ConfigError(f"guidance: {part!r} in {text!r} is not name=scale (e.g. text=3,audio=1.5)")
        if name in scales:
            raise ConfigError(f"guidance: {name!r} is given twice in {text!r}")
        try:
            scales[name] = float(value)
        except ValueError:
            raise ConfigError(f"guidance: the scale of {name!r} in {text!r} is not a number: {value!r}") from None
        _check_scale(scales[name], f"the scale of {name!r}")
    return scales


def resolve_guidance(
    spec: GuidanceSpec,
    present: list[str],
    default_scales: Mapping[str, float],
    *,
    known: list[str] | None = None,
    recommended: Mapping[str, float] | None = None,
    lone_modality_global: bool = True,
    solo_scales: Mapping[str, float] | None = None,
) -> Guidance:
    """The :class:`Guidance` for a plan whose conditions are ``present``.

    spec: None -> the paper's defaults: no CFG without modalities, one global scale for a
        single modality (its ``solo_scales`` entry, e.g. human_ref 2.0, else 2.5),
        per-modality scales (each modality's configured default, e.g. text 3.0 + audio 1.5)
        for several; ``recommended`` scales (the checkpoint's ``recommended_guidance``)
        replace both for the modalities they name;
        a number -> one global scale;
        ``{name: scale}`` or ``"text=3,audio=1.5"`` -> per-modality branches (scales
        for modalities absent from this plan are ignored, the others fall back to
        their recommended or configured defaults); a :class:`Guidance` as is.
    known: modality names that may appear in a mapping (default: any).
    lone_modality_global: False (the official profile): a lone modality without a scale is guided by
        its configured per-modality scale, as the official release does, not by the global 2.5.
    solo_scales: per modality, the global scale of a plan it conditions alone (the model's modality
        configs' ``solo_guidance_scale``; None: the registered plugins' default configs); modalities
        without one get :data:`DEFAULT_GUIDANCE_SCALE`.
    """
    recommended = dict(recommended or {})
    solo = dict(solo_scales) if solo_scales is not None else _registered_solo_scales(present)
    if isinstance(spec, str):
        spec = _parse_guidance_text(spec)
    if isinstance(spec, Guidance):
        config = spec.config
        if isinstance(config, ModalityGuidanceConfig):
            return Guidance.per_modality(
                {k: v for k, v in config.scales.items() if k in present},
                {**default_scales, **recommended, **config.default_scales},
            )
        return spec
    if spec is None:
        if not present:
            return Guidance.none()
        if len(present) == 1 and lone_modality_global:
            lone = present[0]
            return Guidance.global_scale(recommended.get(lone, solo.get(lone, DEFAULT_GUIDANCE_SCALE)))
        return Guidance.from_modality_defaults({**default_scales, **recommended})
    if isinstance(spec, bool):
        raise ConfigError(f"guidance: expected a number, a {{modality: scale}} mapping or a Guidance, got {spec!r}")
    if isinstance(spec, (int, float)):
        _check_scale(spec, "the scale")
        return Guidance.global_scale(float(spec)) if present else Guidance.none()
    if isinstance(spec, Mapping):
        if known is not None:
            unknown = [name for name in spec if name not in known]
            if unknown:
                raise ConfigError(
                    f"guidance names {', '.join(map(repr, unknown))}, which {'is' if len(unknown) == 1 else 'are'} "
                    f"not a modality of this model (it has: {', '.join(known) or 'none'})"
                )
        for name, value in spec.items():
            _check_scale(value, f"the scale of {name!r}")
        return Guidance.per_modality(
            {k: float(v) for k, v in spec.items() if k in present}, {**default_scales, **recommended}
        )
    raise ConfigError(
        f"guidance: expected None, a number, a {{modality: scale}} mapping, 'text=3,audio=1.5' or a Guidance, "
        f"got {type(spec).__name__}"
    )


def _registered_solo_scales(names: list[str]) -> dict[str, float]:
    """``solo_guidance_scale`` of the registered default config of each of ``names`` that sets one."""
    scales = {}
    for name in names:
        try:
            scale = get_modality(name).default_config().solo_guidance_scale
        except Exception:  # not a registered modality (a test spec, a broken plugin): the paper's 2.5
            continue
        if scale is not None:
            scales[name] = float(scale)
    return scales


def _guidance_request(spec: GuidanceSpec) -> Any:
    if isinstance(spec, Guidance):
        return spec.to_dict()
    if isinstance(spec, str):
        return _parse_guidance_text(spec)
    if isinstance(spec, Mapping):
        return {str(k): float(v) for k, v in spec.items()}
    return spec


# --------------------------------------------------------------------------- the pipeline


def _parse_dtype(dtype: torch.dtype | str | None) -> str:
    if dtype is None:
        return "fp32"
    aliases = {"fp32": "fp32", "float32": "fp32", "float": "fp32", "bf16": "bf16", "bfloat16": "bf16"}
    if isinstance(dtype, torch.dtype):
        if dtype == torch.float32:
            return "fp32"
        if dtype == torch.bfloat16:
            return "bf16"
    elif isinstance(dtype, str) and dtype.lower() in aliases:
        return aliases[dtype.lower()]
    raise ConfigError(f"dtype: expected torch.float32 or torch.bfloat16 ('fp32' / 'bf16'), got {dtype!r}")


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
        from omg_core.model.pretrained import load_pretrained

        if path_or_hub_id is None:
            if not DEFAULT_MODEL_DIR.is_dir():
                raise CheckpointError(
                    "no default model shipped yet: pass a checkpoint directory or hub id, "
                    "e.g. OMG.from_pretrained('runs/demo') (train one with `omg train`)"
                )
            path_or_hub_id = DEFAULT_MODEL_DIR
        from omg_core.devices import parse_device

        device = parse_device(device)  # a bad --device is a one-line error before any loading
        if str(path_or_hub_id).endswith(".ckpt"):
            from omg_core.official.cache import imported_checkpoint_dir

            path_or_hub_id = imported_checkpoint_dir(path_or_hub_id, **dict(import_options or {}))
        elif import_options:
            raise ConfigError("import_options apply to an official .ckpt file only")
        model, normalizer, config = load_pretrained(path_or_hub_id, device=device)
        if normalizer is None:
            raise CheckpointError(
                f"{path_or_hub_id}: the checkpoint has no normalizer.safetensors; generation needs the feature "
                "statistics the model was trained with (save_pretrained(..., normalizer=...))"
            )
        acceleration = acceleration if acceleration is not None else AccelerationConfig.auto()
        if dtype is not None:
            # An explicit dtype is a choice of the PyTorch backend's precision: auto does not override it.
            update: dict[str, Any] = {"precision": _parse_dtype(dtype)}
            if acceleration.backend == "auto":
                update["backend"] = "torch"
            acceleration = acceleration.model_copy(update=update)
        g1 = robot if isinstance(robot, G1) or robot is None else G1.load(robot)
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

    def _plan(
        self,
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
        begin = time.perf_counter()
        fps, horizon = self.fps, self.horizon
        anchor = history_qpos[-1]
        conditions: dict[str, Condition] = {
            HISTORY_KEY: Condition(self.encode_history(history_qpos), torch.ones(1, dtype=torch.bool))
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
                self.model.modality_configs[name],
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
            self.default_guidance_scales(),
            known=self.modalities,
            recommended=self.recommended_guidance,
            lone_modality_global=self.profile.lone_modality_global,
            solo_scales=self.solo_guidance_scales(),
        )
        shape = (1, horizon, self.model.config.feature_dim)
        x_T = None if initial_noise is None else torch.as_tensor(initial_noise, dtype=torch.float32).reshape(shape)
        result = self.sampler(acceleration).sample(
            conditions,
            guidance=resolved,
            num_inference_steps=sampler.steps,
            generator=generator,
            x_T=x_T,
            scheduler=make_scheduler(sampler, profile_spacing=self.profile.timestep_spacing),
            x0_projection=self._x0_projection if clip_x0 else None,
            guidance_interval=sampler.guidance_interval,
        )
        if self.profile.discard_step_noise and x_T is None:
            for _ in range(sampler.steps - 1):  # the release's sampler draws (and, at eta = 0, discards) one per step
                torch.randn(shape, generator=generator)
        x0 = result.x0[0]  # [1,H,F] -> [H,F] normalized
        raw = self.normalizer.denormalize(x0).double().cpu()
        if seam_blend_frames:
            raw = blend_plan_start(raw, self.history_features(history_qpos), seam_blend_frames)
            x0 = self.normalizer.normalize(raw.to(device=x0.device, dtype=x0.dtype))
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
        return self._stream_chunks(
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

    def _stream_chunks(
        self,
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
        fps = self.fps
        generator = torch.Generator().manual_seed(int(seed))
        executor = None
        if closed_loop:
            from omg_core.sim.executor import Executor, ExecutorConfig

            executor = Executor(self.robot, ExecutorConfig(ground_offset="none"))

        frame, index = 0, 0
        sim_state: np.ndarray | None = None  # the closed loop's physics state between chunks
        plans: list[tuple[int, np.ndarray]] = []  # (start frame, planned qpos) of plans still covering what comes
        while total_frames is None or frame < total_frames:
            if initial_noise is not None and index >= initial_noise.shape[0]:
                raise ConfigError(f"initial_noise holds {initial_noise.shape[0]} plans' noise; plan {index} needs one more")
            plan = self._plan(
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
            history_qpos = np.concatenate([history_qpos, executed], axis=0)[-self.history_len :]
            frame += count
            index += 1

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
        qpos = np.concatenate([chunk.executed_qpos for chunk in chunks], axis=0)
        raw = np.concatenate([chunk.features[: chunk.num_executed] for chunk in chunks], axis=0)
        normalized = np.concatenate([chunk.features_normalized[: chunk.num_executed] for chunk in chunks], axis=0)
        acc = acceleration if acceleration is not None else self.acceleration
        meta = {
            "generator": "omg_core.runtime.OMG.generate",
            "model": self.describe(),
            "conditions": {name: describe_input(value) for name, value in inputs.items()},
            "guidance": chunks[0].stats["guidance"],
            "guidance_request": request,
            "seed": int(seed),
            "steps": sampling.steps,
            "sampler": sampling.model_dump(mode="json"),
            "seconds": float(seconds),
            "fps": fps,
            "history": "stand_qpos" if history is None else f"given ({self.prepare_history(history).shape[0]} frames)",
            "closed_loop": bool(closed_loop),
            "tracker": tracker if closed_loop else None,
            "acceleration": self.sampler(acc).describe(),
            "acceleration_auto": None if self.sampler(acc).decision is None else self.sampler(acc).decision.chosen,
            "seam_blend_frames": self.seam_blend_frames if seam_blend_frames is None else int(seam_blend_frames),
            # JSON has no infinity: "inf" (the newest plan only) is written as the string.
            "ensemble_decay": _json_decay(self.ensemble_decay if ensemble_decay is None else float(ensemble_decay)),
            "clip_x0": self.clip_x0 if clip_x0 is None else bool(clip_x0),
            "sampling_profile": self.profile.name,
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

    def __repr__(self) -> str:
        return (
            f"OMG(source={self.source!r}, modalities={self.modalities}, horizon={self.horizon}, "
            f"fps={self.fps:g}, acceleration={self.acceleration.describe()!r})"
        )
