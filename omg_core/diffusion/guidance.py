"""Classifier-free guidance and its composition over modalities.

A *branch* is one denoiser prediction in which a chosen set of modalities is
kept and every other modality goes through the null path
(:func:`omg_core.conditioning.drop`, mask = False). The motion history
is always kept: it is the model's state, not a guidable modality.

Modes (paper, app. "Classifier-Free Guidance and Composition"):

- ``none``:          x = x_all                                 (1 branch)
- ``global`` (ω):    x = x_null + ω (x_all - x_null)           (2 branches; 1 if ω = 1)
- ``per_modality``:  x = x_null + Σ_m ω_m (x_m - x_null),  x_m keeps only m
                     (k + 1 branches for k guided modalities; 1 if k = 1 and ω = 1)

A per-modality scale of exactly 0 contributes nothing, so its branch is not run.
With ``batched=True`` all branches of a step go through one model call with
the batch repeated per branch (the paper's "CFG parallelism"): NFE counts
branch predictions, calls count forward passes.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Annotated, Literal

import torch
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, TypeAdapter
from torch import Tensor

from omg_core.conditioning import HISTORY_KEY, Condition, ModelInputError, drop
from omg_core.diffusion.schedule import as_timestep_batch
from omg_core.errors import ConfigError

__all__ = [
    "HISTORY_KEY",
    "DEFAULT_GUIDANCE_SCALE",
    "ModelFn",
    "NoGuidanceConfig",
    "GlobalGuidanceConfig",
    "ModalityGuidanceConfig",
    "GuidanceConfig",
    "GuidancePlan",
    "Guidance",
]

# The paper's global scale for single-modality generation.
DEFAULT_GUIDANCE_SCALE = 2.5

# model_fn(x_t [N,H,C], t [N] int64, conditions) -> x0_hat [N,H,C]
ModelFn = Callable[[Tensor, Tensor, dict[str, Condition]], Tensor]

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]


def _check_names(scales: dict[str, float]) -> dict[str, float]:
    for name in scales:
        if not name:
            raise ValueError("modality names in guidance scales must be non-empty")
        if name == HISTORY_KEY:
            raise ValueError(f"'{HISTORY_KEY}' is always kept and cannot have a guidance scale")
    return scales


# {modality name: ω_m}
ScaleDict = Annotated[dict[str, FiniteFloat], AfterValidator(_check_names)]


class NoGuidanceConfig(BaseModel):
    """No CFG: one conditional branch with every given modality."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    mode: Literal["none"] = "none"


class GlobalGuidanceConfig(BaseModel):
    """One scale ω over the all-conditions branch."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    mode: Literal["global"] = "global"
    # ω in x_null + ω (x_all - x_null); 1 = plain conditional, 0 = unconditional.
    scale: FiniteFloat = DEFAULT_GUIDANCE_SCALE


class ModalityGuidanceConfig(BaseModel):
    """One scale ω_m per modality, each over a branch that keeps only that modality."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    mode: Literal["per_modality"] = "per_modality"
    # Explicit scales (e.g. from --guidance text=3,audio=1.5): every name must
    # be among the conditions given at prediction time.
    scales: ScaleDict = Field(default_factory=dict)
    # Fallback scales for given modalities without an explicit one, normally
    # each registered modality's configured default; unused names are fine.
    default_scales: ScaleDict = Field(default_factory=dict)


AnyGuidanceConfig = NoGuidanceConfig | GlobalGuidanceConfig | ModalityGuidanceConfig
# The stored form of a Guidance (e.g. in a motion file's meta), chosen by "mode".
GuidanceConfig = Annotated[AnyGuidanceConfig, Field(discriminator="mode")]
_CONFIG_ADAPTER: TypeAdapter[AnyGuidanceConfig] = TypeAdapter(GuidanceConfig)


@dataclass(frozen=True)
class GuidancePlan:
    """Which branches one guided prediction runs and how they are combined.

    branches: modalities kept per branch; with ``null_base`` the first one is
        the null branch (keeps none) and ``scales[i]`` weighs ``branches[i + 1]``.
    Without ``null_base`` there is exactly one branch and it is the result.
    """

    branches: tuple[frozenset[str], ...]
    scales: tuple[float, ...]
    null_base: bool

    @property
    def nfe(self) -> int:
        """Denoiser predictions per sampling step (branches), whether batched or not."""
        return len(self.branches)

    def combine(self, predictions: Sequence[Tensor]) -> Tensor:
        """Guided x0 from one prediction per branch, in ``branches`` order."""
        if len(predictions) != len(self.branches):
            raise ModelInputError(f"expected {len(self.branches)} branch predictions, got {len(predictions)}")
        if not self.null_base:
            return predictions[0]
        null = predictions[0]
        guided = null
        for scale, prediction in zip(self.scales, predictions[1:], strict=True):
            guided = guided + scale * (prediction - null)
        return guided


def _validated(config: object) -> AnyGuidanceConfig:
    try:
        return _CONFIG_ADAPTER.validate_python(config)
    except ValueError as error:  # pydantic.ValidationError is a ValueError
        raise ConfigError(f"invalid guidance config: {error}") from error


def _format_names(names: Sequence[str]) -> str:
    return ", ".join(names) if names else "(none)"


class Guidance:
    """Classifier-free guidance over a dict of modality conditions.

    Build with :meth:`global_scale` (default: ω = 2.5, the paper's default),
    :meth:`per_modality`, :meth:`from_modality_defaults` or :meth:`none`, or
    from a config (dict or model) as stored in a motion file's metadata.
    """

    def __init__(self, config: AnyGuidanceConfig | Mapping | None = None) -> None:
        if config is None:
            config = GlobalGuidanceConfig()
        elif isinstance(config, Mapping):
            config = _validated(dict(config))
        elif not isinstance(config, (NoGuidanceConfig, GlobalGuidanceConfig, ModalityGuidanceConfig)):
            raise ConfigError(f"Guidance expects a guidance config or a dict, got {type(config).__name__}")
        self.config = config

    @classmethod
    def none(cls) -> Guidance:
        """No CFG: a single conditional branch (1 NFE per step)."""
        return cls(NoGuidanceConfig())

    @classmethod
    def global_scale(cls, scale: float = DEFAULT_GUIDANCE_SCALE) -> Guidance:
        """x_null + ω (x_all - x_null)."""
        return cls(_validated({"mode": "global", "scale": scale}))

    @classmethod
    def per_modality(cls, scales: Mapping[str, float], default_scales: Mapping[str, float] | None = None) -> Guidance:
        """x_null + Σ_m ω_m (x_m - x_null) with explicit ``scales``, falling back to ``default_scales``."""
        return cls(
            _validated({"mode": "per_modality", "scales": dict(scales), "default_scales": dict(default_scales or {})})
        )

    @classmethod
    def from_modality_defaults(
        cls, defaults: Mapping[str, float], overrides: Mapping[str, float] | None = None
    ) -> Guidance:
        """Per-modality guidance from each modality's configured default scale.

        defaults: {name: ω_m} of every registered modality (e.g. text 3.0,
            audio 1.5, human_ref 2.0); only the modalities actually given are used.
        overrides: user-chosen scales; each must name a given modality.
        """
        return cls.per_modality(overrides or {}, default_scales=defaults)

    def __repr__(self) -> str:
        fields = ", ".join(f"{key}={value!r}" for key, value in self.config.model_dump().items())
        return f"Guidance({fields})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Guidance) and self.config == other.config

    def __hash__(self) -> int:
        return hash(self.config.model_dump_json())

    def to_dict(self) -> dict:
        """JSON-ready config; ``Guidance(guidance.to_dict())`` rebuilds it."""
        return self.config.model_dump(mode="json")

    def plan(self, present: Sequence[str]) -> GuidancePlan:
        """The branches and weights for the given modalities (``history`` ignored)."""
        names = [name for name in present if name != HISTORY_KEY]
        if len(set(names)) != len(names):
            raise ConfigError(f"modality names must be unique, got {list(present)}")
        everything = frozenset(names)
        config = self.config
        if isinstance(config, NoGuidanceConfig):
            return GuidancePlan(branches=(everything,), scales=(), null_base=False)
        if isinstance(config, GlobalGuidanceConfig):
            # With nothing to guide (history only) or ω = 1 the formula reduces
            # to the conditional branch: skip the null branch.
            if not names or config.scale == 1.0:
                return GuidancePlan(branches=(everything,), scales=(), null_base=False)
            return GuidancePlan(branches=(frozenset(), everything), scales=(config.scale,), null_base=True)
        unknown = [name for name in config.scales if name not in everything]
        if unknown:
            raise ConfigError(
                f"guidance scales name modalities that are not given: {_format_names(unknown)}; "
                f"given modalities: {_format_names(names)}"
            )
        guided: list[tuple[str, float]] = []
        for name in names:
            scale = config.scales.get(name, config.default_scales.get(name))
            if scale is None:
                raise ConfigError(
                    f"no guidance scale for modality '{name}': give one (e.g. {name}=2.0) or a default for it; "
                    f"scales given for: {_format_names(sorted(config.scales))}, "
                    f"defaults for: {_format_names(sorted(config.default_scales))}"
                )
            if scale != 0.0:
                guided.append((name, scale))
        if len(guided) == 1 and guided[0][1] == 1.0:
            return GuidancePlan(branches=(frozenset({guided[0][0]}),), scales=(), null_base=False)
        return GuidancePlan(
            branches=(frozenset(),) + tuple(frozenset({name}) for name, _ in guided),
            scales=tuple(scale for _, scale in guided),
            null_base=True,
        )

    def branches(self, present: Sequence[str]) -> list[frozenset[str]]:
        """Modalities kept by each branch (the null branch, if run, is first and keeps none)."""
        return list(self.plan(present).branches)

    def nfe(self, present: Sequence[str]) -> int:
        """Denoiser predictions per sampling step for these modalities."""
        return self.plan(present).nfe

    def predict(
        self,
        model_fn: ModelFn,
        x_t: Tensor,
        t: Tensor | int,
        conditions: Mapping[str, Condition] | None = None,
        batched: bool = True,
    ) -> Tensor:
        """Guided x0 prediction for ``x_t`` [B,H,C] at timesteps ``t`` (int, 0-dim or [B]).

        conditions: {modality name: Condition} (batch-first, batch B); the key
            ``history`` is passed through to every branch unchanged.
        batched: True -> all branches in one ``model_fn`` call on a batch of
            ``nfe * B``; False -> one call per branch. Both give the same result
            for any model whose samples do not interact.
        """
        if x_t.dim() < 1:
            raise ModelInputError("x_t must have a batch dimension, got a 0-dim tensor")
        batch = x_t.shape[0]
        timesteps = as_timestep_batch(t, batch, None, device=x_t.device)
        conditions = dict(conditions or {})
        _check_condition_batch(conditions, batch)
        plan = self.plan(list(conditions))
        if batched:
            return plan.combine(_run_batched(model_fn, x_t, timesteps, conditions, plan.branches))
        predictions = []
        for keep in plan.branches:
            branch_conditions = _branch_conditions(conditions, keep, batch)
            predictions.append(_checked(model_fn(x_t, timesteps, branch_conditions), x_t.shape))
        return plan.combine(predictions)


def _check_condition_batch(conditions: Mapping[str, Condition], batch: int) -> None:
    for name, condition in conditions.items():
        if not isinstance(condition, Condition):
            raise ModelInputError(f"condition '{name}' must be a Condition, got {type(condition).__name__}")
        if condition.mask.dtype != torch.bool:
            raise ModelInputError(f"condition '{name}': mask must be bool (True = valid), got {condition.mask.dtype}")
        fields = {"value": condition.value, "mask": condition.mask}
        fields.update({f"extra['{key}']": tensor for key, tensor in (condition.extra or {}).items()})
        for field, tensor in fields.items():
            if tensor.dim() == 0 or tensor.shape[0] != batch:
                raise ModelInputError(
                    f"condition '{name}': {field} has shape {list(tensor.shape)}, "
                    f"expected batch-first with batch {batch}"
                )


def _branch_conditions(conditions: Mapping[str, Condition], keep: frozenset[str], batch: int) -> dict[str, Condition]:
    out: dict[str, Condition] = {}
    for name, condition in conditions.items():
        if name == HISTORY_KEY or name in keep:
            out[name] = condition
        else:
            out[name] = drop(condition, torch.zeros(batch, dtype=torch.bool))
    return out


def _repeat(tensor: Tensor, copies: int) -> Tensor:
    return torch.cat([tensor] * copies, dim=0)  # [B,...] -> [copies*B,...]


def _run_batched(
    model_fn: ModelFn,
    x_t: Tensor,
    timesteps: Tensor,
    conditions: Mapping[str, Condition],
    branches: Sequence[frozenset[str]],
) -> list[Tensor]:
    copies = len(branches)
    batch = x_t.shape[0]
    if copies == 1:
        return [_checked(model_fn(x_t, timesteps, _branch_conditions(conditions, branches[0], batch)), x_t.shape)]
    stacked: dict[str, Condition] = {}
    for name, condition in conditions.items():
        repeated = Condition(
            value=_repeat(condition.value, copies),
            mask=_repeat(condition.mask, copies),
            extra=None if condition.extra is None else {k: _repeat(v, copies) for k, v in condition.extra.items()},
        )
        kept_by_branch = [name == HISTORY_KEY or name in keep for keep in branches]
        if not all(kept_by_branch):
            keep = torch.tensor(kept_by_branch, dtype=torch.bool).repeat_interleave(batch)  # [copies] -> [copies*B]
            repeated = drop(repeated, keep)
        stacked[name] = repeated
    output = model_fn(_repeat(x_t, copies), _repeat(timesteps, copies), stacked)
    output = _checked(output, (copies * batch,) + tuple(x_t.shape[1:]))
    return list(output.reshape((copies, batch) + tuple(x_t.shape[1:])).unbind(0))  # [copies*B,H,C] -> [copies,B,H,C]


def _checked(prediction: Tensor, expected: Sequence[int]) -> Tensor:
    if not isinstance(prediction, Tensor) or tuple(prediction.shape) != tuple(expected):
        got = list(prediction.shape) if isinstance(prediction, Tensor) else type(prediction).__name__
        raise ModelInputError(f"model_fn returned {got}, expected an x0 prediction of shape {list(expected)}")
    return prediction
