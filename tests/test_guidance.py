"""Classifier-free guidance: branch planning, formulas, batched == sequential, call counts."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from omg_core.conditioning import Condition, ModelInputError
from omg_core.diffusion import (
    HISTORY_KEY,
    DDIMScheduler,
    GlobalGuidanceConfig,
    Guidance,
    ModalityGuidanceConfig,
    ddim_sample,
)
from omg_core.errors import ConfigError

HORIZON = 60
CHANNELS = 36
# Per-modality defaults as the first-party plugins configure them (paper, app. CFG).
PLUGIN_DEFAULTS = {"text": 3.0, "audio": 1.5, "human_ref": 2.0}


@pytest.fixture(autouse=True, scope="module")
def _single_thread():
    """Tiny tensors: on a busy 2-core host intra-op threads only add sync stalls."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def motion(g1_moves_csvs: list[Path]) -> torch.Tensor:
    """Real G1 motion, 4 windows [4,60,36] at 30 FPS, per-column standardized (stand-in for x_t)."""
    rows = np.loadtxt(g1_moves_csvs[5], delimiter=",", dtype=np.float64)[::2]  # 60 -> 30 FPS, [T,36]
    rows = (rows - rows.mean(axis=0)) / (rows.std(axis=0) + 1e-6)
    starts = np.linspace(0, rows.shape[0] - HORIZON, 4).astype(int)
    return torch.from_numpy(np.stack([rows[s : s + HORIZON] for s in starts])).float()  # [4,60,36]


def _conditions(batch: int, seed: int = 0) -> dict[str, Condition]:
    """Every kind of condition layout: per-token, per-frame with an extra, per-sample, and history."""
    generator = torch.Generator().manual_seed(seed)
    token_mask = torch.ones(batch, 7, dtype=torch.bool)
    token_mask[0, 4:] = False  # shorter prompt
    frame_mask = torch.ones(batch, HORIZON, dtype=torch.bool)
    frame_mask[1, 40:] = False  # audio ends early
    frame_mask[2] = False  # no audio for this sample at all
    human_mask = torch.ones(batch, dtype=torch.bool)
    human_mask[3] = False
    return {
        HISTORY_KEY: Condition(
            torch.randn(batch, 10, CHANNELS, generator=generator), torch.ones(batch, dtype=torch.bool)
        ),
        "text": Condition(torch.randint(0, 50, (batch, 7), generator=generator), token_mask),
        "audio": Condition(
            torch.randn(batch, HORIZON, 35, generator=generator),
            frame_mask,
            extra={"beat": torch.rand(batch, HORIZON, generator=generator)},
        ),
        "human_ref": Condition(torch.randn(batch, HORIZON, 66, generator=generator), human_mask),
    }


class MaskAwareModel:
    """A deterministic nonlinear x0 model that reads every condition only through its mask."""

    def __init__(self, seed: int = 0) -> None:
        generator = torch.Generator().manual_seed(seed)
        self.mix = torch.randn(CHANNELS, CHANNELS, generator=generator) / math.sqrt(CHANNELS)
        self.token_table = torch.randn(50, CHANNELS, generator=generator)
        self.audio_proj = torch.randn(35, CHANNELS, generator=generator) / math.sqrt(35)
        self.human_proj = torch.randn(66, CHANNELS, generator=generator) / math.sqrt(66)
        self.calls = 0
        self.batch_sizes: list[int] = []

    def __call__(self, x_t: torch.Tensor, t: torch.Tensor, conditions: dict[str, Condition]) -> torch.Tensor:
        self.calls += 1
        self.batch_sizes.append(x_t.shape[0])
        hidden = torch.tanh(x_t @ self.mix + (t.float() / 1000.0).view(-1, 1, 1))  # [N,H,C]
        history = conditions[HISTORY_KEY]
        hidden = hidden + 0.3 * history.value.mean(dim=1, keepdim=True) * history.mask.view(-1, 1, 1)
        if "text" in conditions:
            text = conditions["text"]
            valid = text.mask.unsqueeze(-1).float()  # [N,T] -> [N,T,1]
            pooled = (self.token_table[text.value] * valid).sum(1) / valid.sum(1).clamp_min(1.0)  # [N,C]
            hidden = hidden + torch.tanh(pooled).unsqueeze(1)  # [N,C] -> [N,1,C]
        if "audio" in conditions:
            audio = conditions["audio"]
            gate = (audio.mask.float() * audio.extra["beat"]).unsqueeze(-1)  # [N,H] -> [N,H,1]
            hidden = hidden * (1.0 + 0.5 * torch.tanh(audio.value @ self.audio_proj) * gate)
        if "human_ref" in conditions:
            human = conditions["human_ref"]
            hidden = hidden + torch.sin(human.value @ self.human_proj) * human.mask.view(-1, 1, 1)
        return hidden


CODES = {"text": 1.0, "audio": 10.0, "human_ref": 100.0}


def coded_model(x_t: torch.Tensor, t: torch.Tensor, conditions: dict[str, Condition]) -> torch.Tensor:
    """x0 = 0.5 x_t + Σ code_m over the modalities a sample still has: branch outputs are readable."""
    out = 0.5 * x_t
    for name, condition in conditions.items():
        if name in CODES:
            has_it = condition.mask.reshape(condition.mask.shape[0], -1).any(dim=1)  # [N,...] -> [N,rest] -> [N]
            out = out + CODES[name] * has_it.view(-1, 1, 1).to(x_t.dtype)
    return out


# ---------------------------------------------------------------- branch planning


def test_branches_per_mode() -> None:
    present = ["text", "audio", "human_ref"]
    every = frozenset(present)
    assert Guidance.none().branches(present) == [every]
    assert Guidance().branches(present) == [frozenset(), every]
    assert Guidance.global_scale(1.0).branches(present) == [every]
    per_modality = Guidance.from_modality_defaults(PLUGIN_DEFAULTS)
    assert per_modality.branches(present) == [
        frozenset(),
        frozenset({"text"}),
        frozenset({"audio"}),
        frozenset({"human_ref"}),
    ]
    assert per_modality.branches(["audio"]) == [frozenset(), frozenset({"audio"})]
    # history is state, not a modality: never a branch of its own, never dropped.
    assert per_modality.branches([HISTORY_KEY, "text"]) == [frozenset(), frozenset({"text"})]
    # Nothing to guide: the null branch is the only one (and equals the conditional).
    assert Guidance().branches([HISTORY_KEY]) == [frozenset()]
    assert per_modality.branches([]) == [frozenset()]
    # A single modality at scale 1 is the plain conditional: no null branch.
    assert Guidance.per_modality({"text": 1.0}).branches(["text"]) == [frozenset({"text"})]
    # A zero scale contributes nothing, so its branch is not run.
    assert Guidance.per_modality({"text": 3.0, "audio": 0.0}).branches(["text", "audio"]) == [
        frozenset(),
        frozenset({"text"}),
    ]


def test_nfe_per_step() -> None:
    two = ["text", "audio"]
    three = ["text", "audio", "human_ref"]
    assert Guidance.none().nfe(three) == 1
    assert Guidance().nfe(["text"]) == 2
    assert Guidance().nfe(three) == 2
    assert Guidance.global_scale(1.0).nfe(three) == 1
    defaults = Guidance.from_modality_defaults(PLUGIN_DEFAULTS)
    assert defaults.nfe(["text"]) == 2
    assert defaults.nfe(two) == 3
    assert defaults.nfe(three) == 4


def test_unknown_modality_in_scales_lists_present_ones() -> None:
    guidance = Guidance.per_modality({"txt": 3.0, "audio": 1.5})
    with pytest.raises(ConfigError, match=r"not given: txt; given modalities: text, audio"):
        guidance.branches(["text", "audio"])
    # User overrides must name given modalities; registry defaults need not.
    with pytest.raises(ConfigError, match=r"not given: human_ref; given modalities: text"):
        Guidance.from_modality_defaults(PLUGIN_DEFAULTS, overrides={"human_ref": 2.5}).branches(["text"])


def test_missing_scale_is_an_error() -> None:
    with pytest.raises(ConfigError, match=r"no guidance scale for modality 'audio'"):
        Guidance.per_modality({"text": 3.0}).branches(["text", "audio"])


def test_config_validation_and_round_trip() -> None:
    guidance = Guidance.from_modality_defaults(PLUGIN_DEFAULTS, overrides={"text": 4.0})
    assert isinstance(guidance.config, ModalityGuidanceConfig)
    assert Guidance(guidance.to_dict()) == guidance
    assert Guidance(Guidance.global_scale(3.5).to_dict()).config == GlobalGuidanceConfig(scale=3.5)
    assert Guidance().config.scale == 2.5
    with pytest.raises(ConfigError, match="scale"):
        Guidance.global_scale(float("nan"))
    with pytest.raises(ConfigError, match="history"):
        Guidance.per_modality({HISTORY_KEY: 2.0})
    with pytest.raises(ConfigError, match="mode"):
        Guidance({"mode": "sometimes"})
    with pytest.raises(ConfigError, match="Extra inputs"):
        Guidance({"mode": "global", "scale": 2.0, "scales": {"text": 1.0}})
    with pytest.raises(ConfigError, match="unique"):
        Guidance().branches(["text", "text"])


# ---------------------------------------------------------------- formulas


def _coded(batch_values: torch.Tensor, offset: float) -> torch.Tensor:
    return 0.5 * batch_values + offset


@pytest.mark.parametrize("batched", [True, False])
def test_guidance_formulas_by_hand(motion: torch.Tensor, batched: bool) -> None:
    x_t = motion
    t = torch.full((4,), 500)
    conditions = {name: cond for name, cond in _conditions(4).items() if name != HISTORY_KEY}
    for cond in conditions.values():  # every sample has every modality here
        cond.mask = torch.ones_like(cond.mask)
    all_codes = sum(CODES.values())  # x_all - x_null = 111

    def run(guidance: Guidance) -> torch.Tensor:
        return guidance.predict(coded_model, x_t, t, conditions, batched=batched)

    torch.testing.assert_close(run(Guidance.none()), _coded(x_t, all_codes))
    torch.testing.assert_close(run(Guidance()), _coded(x_t, 2.5 * all_codes))
    torch.testing.assert_close(run(Guidance.global_scale(1.0)), _coded(x_t, all_codes))
    torch.testing.assert_close(run(Guidance.global_scale(0.0)), _coded(x_t, 0.0))
    # x_null + 3.0 (x_text - x_null) + 1.5 (x_audio - x_null) + 2.0 (x_human - x_null)
    per_modality = Guidance.from_modality_defaults(PLUGIN_DEFAULTS)
    torch.testing.assert_close(run(per_modality), _coded(x_t, 3.0 * 1 + 1.5 * 10 + 2.0 * 100))
    overridden = Guidance.from_modality_defaults(PLUGIN_DEFAULTS, overrides={"audio": 4.0})
    torch.testing.assert_close(run(overridden), _coded(x_t, 3.0 * 1 + 4.0 * 10 + 2.0 * 100))


def test_per_sample_missing_modality_adds_no_direction(motion: torch.Tensor) -> None:
    """A sample whose audio mask is all False gets no audio term: x_audio == x_null for it."""
    conditions = {name: cond for name, cond in _conditions(4).items() if name in ("text", "audio")}
    conditions["text"].mask = torch.ones_like(conditions["text"].mask)
    guided = Guidance.from_modality_defaults(PLUGIN_DEFAULTS).predict(coded_model, motion, 100, conditions)
    expected_offsets = torch.tensor([3.0 + 15.0, 3.0 + 15.0, 3.0, 3.0 + 15.0])  # sample 2 has no audio
    torch.testing.assert_close(guided, 0.5 * motion + expected_offsets.view(-1, 1, 1))


def test_branch_inputs_go_through_the_null_path(motion: torch.Tensor) -> None:
    conditions = _conditions(4)
    seen: list[dict[str, torch.Tensor]] = []

    def recording_model(x_t: torch.Tensor, t: torch.Tensor, branch: dict[str, Condition]) -> torch.Tensor:
        seen.append({name: cond.mask.clone() for name, cond in branch.items()})
        for name, cond in branch.items():  # values and extras are never altered, only masks
            torch.testing.assert_close(cond.value, conditions[name].value)
        return x_t

    Guidance.from_modality_defaults(PLUGIN_DEFAULTS).predict(recording_model, motion, 10, conditions, batched=False)
    assert len(seen) == 4
    null, text_only, audio_only, human_only = seen
    for masks in seen:
        assert torch.equal(masks[HISTORY_KEY], conditions[HISTORY_KEY].mask)
    assert not any(bool(null[name].any()) for name in CODES)
    assert torch.equal(text_only["text"], conditions["text"].mask) and not bool(text_only["audio"].any())
    assert torch.equal(audio_only["audio"], conditions["audio"].mask) and not bool(audio_only["human_ref"].any())
    assert torch.equal(human_only["human_ref"], conditions["human_ref"].mask) and not bool(human_only["text"].any())


# ---------------------------------------------------------------- batched == sequential


@pytest.mark.parametrize(
    "guidance",
    [
        Guidance.none(),
        Guidance(),
        Guidance.global_scale(4.0),
        Guidance.from_modality_defaults(PLUGIN_DEFAULTS),
        Guidance.per_modality({"text": 2.0, "audio": 0.0, "human_ref": 1.0}),
    ],
    ids=["none", "global-2.5", "global-4", "per-modality", "per-modality-zero"],
)
def test_batched_equals_sequential(motion: torch.Tensor, guidance: Guidance) -> None:
    model = MaskAwareModel()
    conditions = _conditions(4, seed=1)
    t = torch.tensor([999, 500, 20, 0])
    batched = guidance.predict(model, motion, t, conditions, batched=True)
    assert model.calls == 1
    nfe = guidance.nfe(list(conditions))
    assert model.batch_sizes == [4 * nfe]
    sequential = guidance.predict(model, motion, t, conditions, batched=False)
    assert model.calls == 1 + nfe and model.batch_sizes[1:] == [4] * nfe
    torch.testing.assert_close(batched, sequential, atol=1e-5, rtol=0)
    # The guided result really depends on the conditions (the model is not trivially blind).
    unconditioned = Guidance.none().predict(model, motion, t, {HISTORY_KEY: conditions[HISTORY_KEY]})
    assert float((batched - unconditioned).abs().max()) > 1e-2


def test_masks_matter_in_the_model(motion: torch.Tensor) -> None:
    """Guards the equality test: flipping one mask changes MaskAwareModel's output."""
    model = MaskAwareModel()
    conditions = _conditions(4, seed=1)
    t = torch.full((4,), 300)
    reference = model(motion, t, conditions)
    for name in ("text", "audio", "human_ref"):
        changed = dict(conditions)
        cond = conditions[name]
        changed[name] = Condition(cond.value, torch.zeros_like(cond.mask), cond.extra)
        assert float((model(motion, t, changed) - reference).abs().max()) > 1e-3, name


def test_ddim_sample_batched_equals_sequential_and_counts_calls(motion: torch.Tensor) -> None:
    conditions = _conditions(4, seed=2)
    guidance = Guidance.from_modality_defaults(PLUGIN_DEFAULTS)
    steps = 10
    results = {}
    for batched in (True, False):
        model = MaskAwareModel(seed=3)
        results[batched] = ddim_sample(
            model,
            motion.shape,
            DDIMScheduler(),
            guidance=guidance,
            conditions=conditions,
            num_inference_steps=steps,
            generator=torch.Generator().manual_seed(0),
            batched=batched,
        )
        nfe_per_step = guidance.nfe(list(conditions))
        assert nfe_per_step == 4
        assert model.calls == (steps if batched else steps * nfe_per_step)
        assert sum(model.batch_sizes) == steps * nfe_per_step * 4  # NFE x batch either way
    torch.testing.assert_close(results[True], results[False], atol=1e-5, rtol=0)
    again = ddim_sample(
        MaskAwareModel(seed=3),
        motion.shape,
        DDIMScheduler(),
        guidance=guidance,
        conditions=conditions,
        num_inference_steps=steps,
        generator=torch.Generator().manual_seed(0),
    )
    assert torch.equal(again, results[True])


def test_ddim_sample_default_guidance_is_one_conditional_call(motion: torch.Tensor) -> None:
    model = MaskAwareModel()
    ddim_sample(model, motion.shape, DDIMScheduler(), conditions=_conditions(4), num_inference_steps=5)
    assert model.calls == 5 and model.batch_sizes == [4] * 5


# ---------------------------------------------------------------- input checks


def test_predict_rejects_bad_input(motion: torch.Tensor) -> None:
    guidance = Guidance()
    conditions = _conditions(4)
    short = dict(conditions)
    short["audio"] = Condition(conditions["audio"].value[:3], conditions["audio"].mask[:3], None)
    with pytest.raises(
        ModelInputError, match=r"condition 'audio': value has shape \[3, 60, 35\], expected batch-first with batch 4"
    ):
        guidance.predict(MaskAwareModel(), motion, 10, short)
    mutated = _conditions(4)
    mutated["text"].mask = mutated["text"].mask.float()  # dataclass fields can be reassigned after the checks ran
    with pytest.raises(ModelInputError, match="condition 'text': mask must be bool"):
        guidance.predict(MaskAwareModel(), motion, 10, mutated)
    with pytest.raises(ModelInputError, match=r"model_fn returned \[8, 60, 35\], expected .*\[8, 60, 36\]"):
        guidance.predict(lambda x, t, c: x[..., :35], motion, 10, conditions)
    with pytest.raises(ModelInputError, match=r"shape \[\] or \[4\]"):
        guidance.predict(MaskAwareModel(), motion, torch.zeros(2, dtype=torch.long), conditions)
    with pytest.raises(ModelInputError, match="must be a Condition"):
        guidance.predict(MaskAwareModel(), motion, 10, {"text": torch.zeros(4, 7)})  # type: ignore[dict-item]


def test_predict_timestep_forms_agree(motion: torch.Tensor) -> None:
    guidance = Guidance()
    conditions = _conditions(4)
    model = MaskAwareModel()
    as_int = guidance.predict(model, motion, 250, conditions)
    torch.testing.assert_close(as_int, guidance.predict(model, motion, torch.tensor(250), conditions))
    torch.testing.assert_close(as_int, guidance.predict(model, motion, torch.full((4,), 250), conditions))
