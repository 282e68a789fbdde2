"""From a dataset batch dict to the model's ``{name: Condition}`` (plus the clean target).

The batch contract (``omg_core.data.WindowDataset``): ``history`` [B,L,125] and
``future`` [B,H,125] normalized features, the recorded signals a modality declares
(``SIGNAL`` [B,H,C] + ``SIGNAL_mask`` [B,H], turned into its Condition by the spec's
``from_signals``), and per modality ``NAME`` either

- a **tensor** (already-preprocessed frame features, e.g. ``audio`` [B,H,35],
  ``human_ref`` [B,H,66]) with an optional bool ``NAME_mask`` [B,H] or [B]:
  it becomes ``Condition(value, mask)`` directly; or
- a **list of raw inputs**, one per sample (e.g. ``text``: list[str]) with an
  optional bool ``NAME_mask`` [B]: each valid sample goes through the spec's
  ``preprocess``, invalid ones (mask False, ``None`` or ``""``) get the spec's
  null condition, and ``collate`` batches them; the mask is then ANDed in
  through the one drop path (``omg_core.conditioning.drop``).

A modality of the model that the batch lacks is **derived from the motion**
when its spec implements ``from_motion`` (a proxy computed from the window's
world-frame ``qpos`` [B,L+H,36] and ``anchor_qpos`` [B,36], e.g. the Pico
devices a G1 would wear, or its root path as waypoints), else it gets
``spec.null_condition``; either way every modality module runs every step
(DDP sees the same graph on every rank). Training dropout then applies to a
derived condition like to any other.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Hashable, Mapping
from typing import Any

import torch
from torch import Tensor

from omg_core.conditioning import HISTORY_KEY, Condition, ModelInputError, drop
from omg_core.errors import PluginError
from omg_core.model.denoiser import OMGDenoiser
from omg_core.motion.normalizer import Normalizer
from omg_core.plugins.spec import MotionWindow, derives_from_motion, validate_derived_condition

__all__ = ["MOTION_KEYS", "ConditionBuilder", "FeatureRenormalizer", "mask_key"]

MOTION_KEYS = ("history", "future")


def mask_key(name: str) -> str:
    """The batch key of modality ``name``'s validity mask."""
    return f"{name}_mask"


def _shape(tensor: Tensor) -> list[int]:
    return list(tensor.shape)


def _provider(name: str) -> str:
    """``plugin 'X' from package 'P'`` for error messages (empty if the registry does not know it)."""
    from omg_core.plugins.manager import modality_provider

    try:
        info = modality_provider(name)
    except Exception:  # a model built from a spec that is not registered (tests, notebooks)
        return ""
    package = f" from package {info.package!r}" if info.package else ""
    return f"plugin {info.name!r}{package}"


class ConditionBuilder:
    """Turns batch dicts into ``(conditions, future)`` for one model.

    Args:
        model: the (unwrapped) denoiser whose modalities to build.
        fps: motion frame rate handed to ``preprocess``.
        cache_size: preprocessed raw inputs kept per modality (an LRU keyed by the
            raw value; captions repeat every epoch, so tokenizing each once pays).
    """

    def __init__(self, model: OMGDenoiser, *, fps: float = 30.0, cache_size: int = 4096) -> None:
        self.model = model
        self.fps = float(fps)
        self.cache_size = int(cache_size)
        self._cache: dict[str, OrderedDict[Hashable, Condition]] = {}

    @property
    def horizon(self) -> int:
        return self.model.config.horizon

    def motion(self, batch: Mapping[str, Any], device: torch.device) -> tuple[Tensor, Tensor]:
        """``(history [B,L,F], future [B,H,F])`` float32 on ``device``, shape-checked against the model."""
        config = self.model.config
        expected = {"history": (config.history_len, config.feature_dim), "future": (config.horizon, config.feature_dim)}
        out = []
        for key in MOTION_KEYS:
            if key not in batch:
                raise ModelInputError(
                    f"batch: missing {key!r} (float32 [B,{expected[key][0]},{expected[key][1]}] normalized features); "
                    f"got keys {sorted(batch)}"
                )
            value = batch[key]
            if not isinstance(value, Tensor) or value.dim() != 3 or tuple(value.shape[1:]) != expected[key]:
                shape = _shape(value) if isinstance(value, Tensor) else type(value).__name__
                raise ModelInputError(
                    f"batch[{key!r}]: expected [B,{expected[key][0]},{expected[key][1]}], got {shape}"
                )
            out.append(value.to(device=device, dtype=torch.float32, non_blocking=True))
        history, future = out
        if history.shape[0] != future.shape[0]:
            raise ModelInputError(f"batch: history has {history.shape[0]} samples, future {future.shape[0]}")
        return history, future

    def __call__(self, batch: Mapping[str, Any], device: torch.device) -> tuple[dict[str, Condition], Tensor]:
        """``({"history": ..., modality: ...}, future)`` for ``batch`` on ``device``."""
        history, future = self.motion(batch, device)
        size = history.shape[0]
        conditions: dict[str, Condition] = {
            HISTORY_KEY: Condition(history, torch.ones(size, dtype=torch.bool, device=device))
        }
        for name in self.model.modality_names:
            conditions[name] = self.modality(name, batch, size).to(device)
        return conditions, future

    def provides(self, name: str, batch: Mapping[str, Any]) -> bool:
        """Whether ``batch`` carries modality ``name``: its own key, or every recorded signal its spec declares."""
        signals = {signal.name for signal in self.model.spec(name).signals}
        return name in batch or bool(signals) and signals <= set(batch)

    def derives(self, name: str) -> bool:
        """Whether modality ``name`` is derived from the motion when a batch lacks it (its spec has ``from_motion``)."""
        return derives_from_motion(self.model.spec(name))

    def modality(self, name: str, batch: Mapping[str, Any], size: int) -> Condition:
        """The batched Condition of modality ``name`` (derived from the motion, or null, when the batch lacks it)."""
        spec, config = self.model.spec(name), self.model.modality_configs[name]
        signals = {signal.name for signal in spec.signals}
        # the stored signals, unless the batch carries this modality's own input under its name (a signal may
        # share the modality's name: then the batch key is the signal)
        if signals and signals <= set(batch) and (name in signals or name not in batch):
            return self._from_signals(name, batch, size)
        value = batch.get(name)
        mask = batch.get(mask_key(name))
        if mask is not None:
            if not isinstance(mask, Tensor) or mask.dtype != torch.bool or mask.dim() not in (1, 2):
                got = f"{mask.dtype} {_shape(mask)}" if isinstance(mask, Tensor) else type(mask).__name__
                raise ModelInputError(f"batch[{mask_key(name)!r}]: expected a bool tensor [B] or [B,T], got {got}")
            if mask.shape[0] != size:
                raise ModelInputError(f"batch[{mask_key(name)!r}]: {mask.shape[0]} samples, the batch has {size}")
        if value is None:
            derived = self._derive(name, batch, size) if derives_from_motion(spec) else None
            return derived if derived is not None else spec.null_condition(config, size, self.horizon)
        if isinstance(value, Tensor):
            if value.dim() == 0 or value.shape[0] != size:
                raise ModelInputError(f"batch[{name!r}]: expected batch-first [B={size},...], got {_shape(value)}")
            if mask is None:
                mask = torch.ones(size, dtype=torch.bool)
            return Condition(value=value.to(torch.float32) if value.is_floating_point() else value, mask=mask)
        if isinstance(value, (list, tuple)):
            return self._from_raw(name, list(value), mask, size)
        raise ModelInputError(
            f"batch[{name!r}]: expected a tensor of preprocessed features or a list of raw inputs, "
            f"got {type(value).__name__}"
        )

    def _from_signals(self, name: str, batch: Mapping[str, Any], size: int) -> Condition:
        """``spec.from_signals`` on the batch's stored signals of modality ``name`` (null where it returns None)."""
        spec, config = self.model.spec(name), self.model.modality_configs[name]
        signals: dict[str, Condition] = {}
        for signal in spec.signals:
            value, mask = batch[signal.name], batch.get(mask_key(signal.name))
            expected = (size, self.horizon, signal.channels)
            if not isinstance(value, Tensor) or tuple(value.shape) != expected:
                got = _shape(value) if isinstance(value, Tensor) else type(value).__name__
                raise ModelInputError(f"batch[{signal.name!r}]: expected signal {list(expected)}, got {got}")
            if not isinstance(mask, Tensor) or mask.dtype != torch.bool or tuple(mask.shape) != expected[:2]:
                got = f"{mask.dtype} {_shape(mask)}" if isinstance(mask, Tensor) else type(mask).__name__
                raise ModelInputError(f"batch[{mask_key(signal.name)!r}]: expected bool {list(expected[:2])}, got {got}")
            signals[signal.name] = Condition(value=value.to(torch.float32), mask=mask)
        condition = spec.from_signals(signals, self._window(batch, size), config)
        if condition is None:
            return spec.null_condition(config, size, self.horizon)
        try:
            validate_derived_condition(spec, config, condition, batch_size=size, horizon=self.horizon)
        except PluginError:
            validate_derived_condition(
                spec, config, condition, batch_size=size, horizon=self.horizon, where=_provider(name)
            )
        return condition

    def _window(self, batch: Mapping[str, Any], size: int) -> MotionWindow | None:
        """The batch's window motion (None when the batch has no ``qpos``/``anchor_qpos``)."""
        qpos, anchor = batch.get("qpos"), batch.get("anchor_qpos")
        if qpos is None or anchor is None:
            return None
        config = self.model.config
        length = config.history_len + config.horizon
        if not isinstance(qpos, Tensor) or tuple(qpos.shape) != (size, length, 36):
            got = _shape(qpos) if isinstance(qpos, Tensor) else type(qpos).__name__
            raise ModelInputError(f"batch['qpos']: expected [B={size},{length},36] world-frame window qpos, got {got}")
        if not isinstance(anchor, Tensor) or tuple(anchor.shape) != (size, 36):
            got = _shape(anchor) if isinstance(anchor, Tensor) else type(anchor).__name__
            raise ModelInputError(f"batch['anchor_qpos']: expected [B={size},36], got {got}")
        return MotionWindow(
            qpos=qpos.to(torch.float32), anchor_qpos=anchor.to(torch.float32), history_len=config.history_len, fps=self.fps
        )

    def _derive(self, name: str, batch: Mapping[str, Any], size: int) -> Condition | None:
        """``spec.from_motion`` on the batch's window motion (None when the batch has no ``qpos``/``anchor_qpos``)."""
        qpos, anchor = batch.get("qpos"), batch.get("anchor_qpos")
        if qpos is None or anchor is None:
            return None
        config = self.model.config
        length = config.history_len + config.horizon
        if not isinstance(qpos, Tensor) or tuple(qpos.shape) != (size, length, 36):
            got = _shape(qpos) if isinstance(qpos, Tensor) else type(qpos).__name__
            raise ModelInputError(f"batch['qpos']: expected [B={size},{length},36] world-frame window qpos, got {got}")
        if not isinstance(anchor, Tensor) or tuple(anchor.shape) != (size, 36):
            got = _shape(anchor) if isinstance(anchor, Tensor) else type(anchor).__name__
            raise ModelInputError(f"batch['anchor_qpos']: expected [B={size},36], got {got}")
        spec, modality_config = self.model.spec(name), self.model.modality_configs[name]
        window = MotionWindow(
            qpos=qpos.to(torch.float32), anchor_qpos=anchor.to(torch.float32), history_len=config.history_len, fps=self.fps
        )
        condition = spec.from_motion(window, modality_config)
        if condition is None:
            return None
        try:
            validate_derived_condition(spec, modality_config, condition, batch_size=size, horizon=self.horizon)
        except PluginError:  # again, naming the plugin (looked up only when something is wrong)
            validate_derived_condition(
                spec, modality_config, condition, batch_size=size, horizon=self.horizon, where=_provider(name)
            )
        return condition

    def _from_raw(self, name: str, raws: list[Any], mask: Tensor | None, size: int) -> Condition:
        if len(raws) != size:
            raise ModelInputError(f"batch[{name!r}]: {len(raws)} raw inputs, the batch has {size} samples")
        if mask is not None and mask.dim() != 1:
            raise ModelInputError(
                f"batch[{mask_key(name)!r}]: a list modality takes a per-sample mask [B], got {_shape(mask)}"
            )
        spec, config = self.model.spec(name), self.model.modality_configs[name]
        valid = [
            raw is not None and not (isinstance(raw, str) and not raw.strip()) and (mask is None or bool(mask[i]))
            for i, raw in enumerate(raws)
        ]
        null_one = spec.null_condition(config, 1, self.horizon)
        parts = [self._preprocess(name, raw) if ok else null_one for raw, ok in zip(raws, valid)]
        condition = spec.collate(parts)
        return drop(condition, torch.tensor(valid, dtype=torch.bool))

    def _preprocess(self, name: str, raw: Any) -> Condition:
        spec, config = self.model.spec(name), self.model.modality_configs[name]
        if not isinstance(raw, Hashable) or self.cache_size == 0:
            return spec.preprocess(raw, config, horizon=self.horizon, fps=self.fps)
        cache = self._cache.setdefault(name, OrderedDict())
        hit = cache.get(raw)
        if hit is not None:
            cache.move_to_end(raw)
            return hit
        condition = spec.preprocess(raw, config, horizon=self.horizon, fps=self.fps)
        cache[raw] = condition
        if len(cache) > self.cache_size:
            cache.popitem(last=False)
        return condition


class FeatureRenormalizer:
    """Maps features normalized with the dataset's statistics to a pretrained model's statistics.

    Fine-tuning must feed the model features in *its* normalization; when the
    dataset's normalizer differs (another corpus), ``x_model = (x·σ_d + μ_d − μ_m) / σ_m``.
    Identity (and free) when the two agree.
    """

    def __init__(self, source: Normalizer | None, target: Normalizer | None) -> None:
        self.scale: Tensor | None = None
        self.shift: Tensor | None = None
        if source is None or target is None:
            return
        if source.num_channels != target.num_channels:
            raise ModelInputError(
                f"dataset normalizer has {source.num_channels} channels, the model's has {target.num_channels}"
            )
        same = torch.equal(source.mean, target.mean) and torch.equal(source.std, target.std)
        if not same:
            self.scale = source.std / target.std  # (C,)
            self.shift = (source.mean - target.mean) / target.std  # (C,)

    @property
    def is_identity(self) -> bool:
        return self.scale is None

    def __call__(self, features: Tensor) -> Tensor:
        if self.scale is None or self.shift is None:
            return features
        scale = self.scale.to(features.device, features.dtype)
        shift = self.shift.to(features.device, features.dtype)
        return features * scale + shift
