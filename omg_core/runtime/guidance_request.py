"""What a user asks of classifier-free guidance (a scale, ``{modality: scale}``, ``"text=3,audio=1.5"``)
resolved into the :class:`~omg_core.diffusion.guidance.Guidance` of one plan."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from omg_core.diffusion.guidance import DEFAULT_GUIDANCE_SCALE, Guidance, ModalityGuidanceConfig
from omg_core.errors import ConfigError
from omg_core.plugins.manager import get_modality

__all__ = ["GuidanceSpec", "resolve_guidance"]


GuidanceSpec = Guidance | float | int | str | Mapping[str, float] | None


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
