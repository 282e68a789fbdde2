"""Adapters (FiLM / AdaLN / context projector) and the conditioning contract types.

Inputs are seeded random tensors of the real modality shapes (Pico keypoints 18-D, audio
35-D per frame; image-patch features for a context modality); the properties are
input-independent.
"""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from omg_core.errors import ConfigError
from omg_core.model import (
    AdaLNAdapter,
    Condition,
    ContextProjector,
    ContextTokens,
    FiLMAdapter,
    FrameModulation,
    ModelInputError,
    MotionDiT,
    drop,
    weight_decay_groups,
    zero_module,
)

B, H, L, F = 3, 60, 10, 125
ADAPTERS = [FiLMAdapter, AdaLNAdapter]


@pytest.fixture(scope="module")
def model() -> MotionDiT:
    torch.manual_seed(0)
    model = MotionDiT.from_preset("tiny").eval()
    with torch.no_grad():  # move norms/biases off their init values (a "trained" backbone)
        for name, param in model.named_parameters():
            if name.endswith("bias") or "norm" in name:
                param.add_(0.1 * torch.randn_like(param))
    return model


def _motion_inputs(seed: int = 1):
    gen = torch.Generator().manual_seed(seed)
    return (
        torch.randn(B, H, F, generator=gen),
        torch.randint(0, 1000, (B,), generator=gen),
        torch.randn(B, L, F, generator=gen),
    )


def _features(dim: int, length: int = H, seed: int = 5) -> torch.Tensor:
    return torch.randn(B, length, dim, generator=torch.Generator().manual_seed(seed))


# ---------------------------------------------------------------------------- frame adapters


def test_zero_module_zeroes_every_parameter() -> None:
    module = nn.Sequential(nn.Linear(4, 8), nn.LayerNorm(8), nn.Linear(8, 2))
    assert zero_module(module) is module
    assert all(torch.count_nonzero(p) == 0 for p in module.parameters())


@pytest.mark.parametrize("adapter_cls", ADAPTERS)
def test_adapter_output_layout(adapter_cls, model: MotionDiT) -> None:
    cfg = model.config
    adapter = adapter_cls(18, cfg.hidden_dim, cfg.num_layers, mlp_hidden=48)
    modulation = adapter(_features(18), torch.ones(B, dtype=torch.bool))  # per-sample mask
    chunks = 2 if adapter_cls is FiLMAdapter else 6
    assert modulation.kind == adapter_cls.kind
    assert modulation.params.shape == (B, cfg.num_layers, H, chunks * cfg.hidden_dim)
    assert modulation.mask.shape == (B, H) and modulation.mask.all()
    assert torch.count_nonzero(modulation.params) == 0  # zero-init last layer
    assert adapter.fc1.weight.abs().sum() > 0  # only the last layer is zero


@pytest.mark.parametrize("adapter_cls", ADAPTERS)
def test_adapter_layer_and_frame_order(adapter_cls) -> None:
    # params[b, layer, frame] must come from frame `frame` and the `layer`-th slice of fc2.
    adapter = adapter_cls(4, 8, 3, mlp_hidden=16)
    with torch.no_grad():
        adapter.fc2.weight.normal_()
    features = _features(4, length=5)
    params = adapter(features, torch.ones(B, 5, dtype=torch.bool)).params
    width = adapter.num_chunks * 8
    for layer in range(3):
        rows = slice(layer * width, (layer + 1) * width)
        hidden = torch.nn.functional.gelu(adapter.fc1(features[1, 2]))
        expected = adapter.fc2.weight[rows] @ hidden + adapter.fc2.bias[rows]
        torch.testing.assert_close(params[1, layer, 2], expected)


@pytest.mark.parametrize("adapter_cls", ADAPTERS)
def test_new_adapter_leaves_model_output_bit_identical(adapter_cls, model: MotionDiT) -> None:
    cfg = model.config
    torch.manual_seed(3)
    adapter = adapter_cls(35, cfg.hidden_dim, cfg.num_layers, input_norm=True)
    x_t, t, history = _motion_inputs()
    with torch.no_grad():
        reference = model(x_t, t, history)
        modulation = adapter(_features(35) * 10, torch.ones(B, H, dtype=torch.bool))
        assert torch.equal(model(x_t, t, history, modulations=[modulation]), reference)

    # One optimizer step later the adapter does change the output (the check above can fail).
    optimizer = torch.optim.SGD(adapter.parameters(), lr=0.1)
    model(x_t, t, history, modulations=[adapter(_features(35), torch.ones(B, H, dtype=torch.bool))]).sum().backward()
    optimizer.step()
    with torch.no_grad():
        modulation = adapter(_features(35), torch.ones(B, H, dtype=torch.bool))
        assert not torch.allclose(model(x_t, t, history, modulations=[modulation]), reference)


@pytest.mark.parametrize("adapter_cls", ADAPTERS)
def test_masked_frames_with_nan_stay_harmless(adapter_cls, model: MotionDiT) -> None:
    cfg = model.config
    torch.manual_seed(4)
    adapter = adapter_cls(35, cfg.hidden_dim, cfg.num_layers)
    with torch.no_grad():
        adapter.fc2.weight.normal_(std=0.01)
    features = _features(35)
    mask = torch.ones(B, H, dtype=torch.bool)
    mask[:, 45:] = False  # audio padded to the horizon
    features[:, 45:] = float("nan")
    x_t, t, history = _motion_inputs()
    out = model(x_t, t, history, modulations=[adapter(features, mask)])
    out.square().mean().backward()
    assert torch.isfinite(out).all()
    assert all(torch.isfinite(p.grad).all() for p in adapter.parameters())


def test_adapter_rejects_bad_inputs() -> None:
    adapter = FiLMAdapter(18, 64, 2)
    with pytest.raises(ModelInputError, match=r"FiLMAdapter: expected features \[B,H,18\], got \[3,60,17\]"):
        adapter(_features(17), torch.ones(B, H, dtype=torch.bool))
    with pytest.raises(ModelInputError, match="expected bool"):
        adapter(_features(18), torch.ones(B, H))
    with pytest.raises(ModelInputError, match=r"expected \[3\] or \[3,60\], got \[3,59\]"):
        adapter(_features(18), torch.ones(B, 59, dtype=torch.bool))
    with pytest.raises(ConfigError, match="num_layers: expected a positive integer"):
        AdaLNAdapter(18, 64, 0)
    with pytest.raises(ConfigError, match="mlp_hidden"):
        FiLMAdapter(18, 64, 2, mlp_hidden=-4)


# ---------------------------------------------------------------------------- context projector


def test_context_projector_tokens_and_gate(model: MotionDiT) -> None:
    d = model.config.hidden_dim
    projector = ContextProjector(48, d, gate_init=0.05, norm=True)
    mask = torch.ones(B, 16, dtype=torch.bool)
    mask[1, 8:] = False
    tokens = projector(_features(48, length=16), mask)
    assert isinstance(tokens, ContextTokens)
    assert tokens.tokens.shape == (B, 16, d) and torch.equal(tokens.mask, mask)
    assert tokens.gate is not None and tokens.gate.shape == ()
    assert math.isclose(tokens.gate.item(), 0.05, rel_tol=1e-6)
    # LayerNorm output: zero mean, unit variance per token.
    torch.testing.assert_close(tokens.tokens.mean(-1), torch.zeros(B, 16), rtol=0, atol=1e-5)
    assert ContextProjector(48, d).gate is None and ContextProjector(48, d)(_features(48, 4), mask[:, :4]).gate is None


def test_context_projector_gate_is_a_plain_learnable_scalar() -> None:
    projector = ContextProjector(8, 16, gate_init=0.05)
    assert isinstance(projector.gate, torch.nn.Parameter) and projector.gate.item() == pytest.approx(0.05)
    optimizer = torch.optim.SGD(projector.parameters(), lr=0.1)
    optimizer.zero_grad()
    projector(_features(8, length=4), torch.ones(B, 4, dtype=torch.bool)).gate.backward()
    optimizer.step()  # d(gate)/d(gate) = 1: one step of lr 0.1 moves it by exactly 0.1 (no log parametrization)
    assert projector.gate.item() == pytest.approx(-0.05)


@pytest.mark.parametrize("gate_init", [float("nan"), float("inf")])
def test_context_projector_rejects_bad_gate_init(gate_init: float) -> None:
    with pytest.raises(ConfigError, match="gate_init: expected a finite value"):
        ContextProjector(8, 16, gate_init=gate_init)


def test_context_projector_in_the_model(model: MotionDiT) -> None:
    d = model.config.hidden_dim
    torch.manual_seed(6)
    projector = ContextProjector(48, d, gate_init=0.05)
    x_t, t, history = _motion_inputs()
    patches = _features(48, length=16)
    mask = torch.ones(B, 16, dtype=torch.bool)
    mask[0] = False
    garbage = patches.clone()
    garbage[0] = float("nan")  # a sample without a camera frame
    with torch.no_grad():
        out = model(x_t, t, history, [projector(patches, mask)])
        assert torch.equal(out, model(x_t, t, history, [projector(garbage, mask)]))
        torch.testing.assert_close(out[0], model(x_t, t, history)[0], rtol=1e-6, atol=1e-6)
        projector.gate.fill_(0.0)  # gate 0: the gated attention adds exactly nothing
        assert torch.equal(model(x_t, t, history, [projector(patches, mask)]), model(x_t, t, history))


def test_weight_decay_groups_across_backbone_and_adapters(model: MotionDiT) -> None:
    cfg = model.config
    adapter = FiLMAdapter(18, cfg.hidden_dim, cfg.num_layers, input_norm=True)
    projector = ContextProjector(48, cfg.hidden_dim, gate_init=0.05, norm=True)
    decay, no_decay = weight_decay_groups([model, adapter, projector, adapter], weight_decay=0.05)
    decay_ids = {id(p) for p in decay["params"]}
    no_decay_ids = {id(p) for p in no_decay["params"]}
    assert not decay_ids & no_decay_ids
    every = {id(p) for m in (model, adapter, projector) for p in m.parameters()}
    assert decay_ids | no_decay_ids == every and len(decay["params"]) + len(no_decay["params"]) == len(every)
    assert {id(adapter.fc1.weight), id(adapter.fc2.weight), id(projector.proj.weight)} <= decay_ids
    assert {id(projector.gate), id(projector.norm.weight), id(adapter.input_norm.bias)} <= no_decay_ids


# ---------------------------------------------------------------------------- contract types


def test_drop_masks_per_sample_and_per_frame() -> None:
    keep = torch.tensor([True, False, True])
    per_frame = Condition(_features(35), torch.ones(B, H, dtype=torch.bool))
    dropped = drop(per_frame, keep)
    assert torch.equal(dropped.mask, keep[:, None].expand(B, H))
    assert dropped.value is per_frame.value and per_frame.mask.all()  # the input is not modified
    per_sample = Condition(torch.zeros(B, 50, dtype=torch.long), torch.tensor([True, True, False]))
    assert torch.equal(drop(per_sample, keep).mask, torch.tensor([True, False, False]))
    with pytest.raises(ModelInputError, match=r"drop: expected keep \[B\] with B=3"):
        drop(per_sample, torch.ones(2, dtype=torch.bool))


def test_contract_types_validate_shapes() -> None:
    with pytest.raises(ModelInputError, match="Condition.mask: expected a bool mask"):
        Condition(torch.zeros(B, 4), torch.ones(B))
    with pytest.raises(ModelInputError, match=r"Condition.mask: expected \[B\] or \[B,T\] with B=3"):
        Condition(torch.zeros(B, 4), torch.ones(2, dtype=torch.bool))
    with pytest.raises(ModelInputError, match=r"Condition.extra\['ids'\]"):
        Condition(torch.zeros(B, 4), torch.ones(B, dtype=torch.bool), {"ids": torch.zeros(2)})
    with pytest.raises(ModelInputError, match=r"ContextTokens.tokens: expected \[B,N,D\]"):
        ContextTokens(torch.zeros(B, 4), torch.ones(B, 4, dtype=torch.bool))
    with pytest.raises(ModelInputError, match=r"ContextTokens.mask: expected \[B,N\] = \[3,4\]"):
        ContextTokens(torch.zeros(B, 4, 8), torch.ones(B, 5, dtype=torch.bool))
    with pytest.raises(ModelInputError, match="ContextTokens.gate: expected a scalar"):
        ContextTokens(torch.zeros(B, 4, 8), torch.ones(B, 4, dtype=torch.bool), torch.ones(2))
    assert ContextTokens(torch.zeros(B, 4, 8), torch.ones(B, 4, dtype=torch.bool), torch.ones(1)).gate.shape == ()
    with pytest.raises(ModelInputError, match="FrameModulation.kind"):
        FrameModulation("scale", torch.zeros(B, 2, H, 8), torch.ones(B, H, dtype=torch.bool))  # type: ignore[arg-type]
    with pytest.raises(ModelInputError, match=r"expected \[B,layers,H,6\*D\]"):
        FrameModulation("adaln", torch.zeros(B, 2, H, 8), torch.ones(B, H, dtype=torch.bool))
    with pytest.raises(ModelInputError, match=r"FrameModulation.mask: expected \[B,H\] = \[3,60\]"):
        FrameModulation("film", torch.zeros(B, 2, H, 8), torch.ones(B, dtype=torch.bool))
