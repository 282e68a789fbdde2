"""MotionDiT backbone: presets, shapes, conditioning semantics, caching, freezing, gradients.

The properties checked here are architectural (they hold for any input), so the inputs are
seeded random tensors of the real shapes (H=60 future frames, L=10 history frames, 125-D).
"""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from omg_core.errors import ConfigError
from omg_core.model import (
    PRESETS,
    ContextTokens,
    FrameModulation,
    ModelInputError,
    MotionDiT,
    MotionDiTConfig,
)
from omg_core.model.layers import RotaryEmbedding, apply_rotary

B, H, L, F = 3, 60, 10, 125


def _tiny(**overrides) -> MotionDiT:
    torch.manual_seed(0)
    model = MotionDiT.from_preset("tiny", **overrides)
    # Move norms and biases off their init values so no test passes because of a special init.
    with torch.no_grad():
        for name, param in model.named_parameters():
            if name.endswith("bias") or "norm" in name:
                param.add_(0.1 * torch.randn_like(param))
    return model.eval()


def _inputs(batch: int = B, seed: int = 1, dtype: torch.dtype = torch.float32):
    gen = torch.Generator().manual_seed(seed)
    x_t = torch.randn(batch, H, F, generator=gen, dtype=dtype)
    t = torch.randint(0, 1000, (batch,), generator=gen)
    history = torch.randn(batch, L, F, generator=gen, dtype=dtype)
    return x_t, t, history


def _tokens(model: MotionDiT, n: int, batch: int = B, seed: int = 2, gate: float | None = None) -> ContextTokens:
    gen = torch.Generator().manual_seed(seed)
    tokens = torch.randn(batch, n, model.config.hidden_dim, generator=gen)
    mask = torch.ones(batch, n, dtype=torch.bool)
    return ContextTokens(tokens, mask, None if gate is None else torch.tensor(gate))


def _modulation(model: MotionDiT, kind: str, batch: int = B, seed: int = 3, scale: float = 0.5) -> FrameModulation:
    chunks = 2 if kind == "film" else 6
    gen = torch.Generator().manual_seed(seed)
    cfg = model.config
    params = scale * torch.randn(batch, cfg.num_layers, H, chunks * cfg.hidden_dim, generator=gen)
    return FrameModulation(kind, params, torch.ones(batch, H, dtype=torch.bool))  # type: ignore[arg-type]


def _expected_num_parameters(cfg: MotionDiTConfig) -> int:
    """Parameter count written out from the architecture, independently of the module code."""
    d, f, e, hd = cfg.hidden_dim, cfg.feature_dim, cfg.timestep_embed_dim, cfg.head_dim

    def linear(fan_in: int, fan_out: int) -> int:
        return fan_in * fan_out + fan_out

    layer_norm = 2 * d
    qk = 2 * hd if cfg.qk_norm == "rms" else 0  # the l2 norm has no parameters
    self_attn = linear(d, 3 * d) + linear(d, d) + qk
    cross_attn = linear(d, d) + linear(d, 2 * d) + linear(d, d) + qk
    mlp = linear(d, cfg.mlp_hidden_dim) + linear(cfg.mlp_hidden_dim, d)
    block = 3 * layer_norm + self_attn + cross_attn + mlp
    time_mlp = 2 * linear(e, e) if cfg.timestep_embedding == "sinusoidal_mlp" else 0
    if cfg.history_encoder == "projector":  # LayerNorm(F)-Linear-SiLU-Linear, then LayerNorm-Linear
        history = 2 * f + linear(f, d) + linear(d, d) + layer_norm + linear(d, d)
    else:
        history = linear(f, d) + linear(d, d) + cfg.history_len * d
    stem = time_mlp + linear(f + e, d) + history
    head = layer_norm + linear(d, f)
    return stem + cfg.num_layers * block + head


# ---------------------------------------------------------------------------- config & presets


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_preset_parameter_counts(name: str) -> None:
    with torch.device("meta"):  # no memory, no init cost: L/XL are only counted
        model = MotionDiT.from_preset(name)
    cfg = model.config
    assert model.num_parameters() == _expected_num_parameters(cfg)
    backbone = sum(p.numel() for p in model.blocks.parameters())
    assert backbone == pytest.approx(16 * cfg.hidden_dim**2 * cfg.num_layers, rel=0.03)
    assert len(model.blocks) == cfg.num_layers


def test_paper_presets_keep_paper_dims() -> None:
    dims = {name: (PRESETS[name]["hidden_dim"], PRESETS[name]["num_layers"], PRESETS[name]["num_heads"]) for name in ("B", "L", "XL")}
    assert dims == {"B": (512, 10, 8), "L": (1152, 14, 18), "XL": (1536, 13, 24)}
    with torch.device("meta"):
        counts = {name: MotionDiT.from_preset(name).num_parameters() for name in ("B", "L", "XL")}
    assert 40e6 < counts["B"] < 55e6 and 290e6 < counts["L"] < 310e6 and 480e6 < counts["XL"] < 510e6


def test_preset_overrides_and_errors() -> None:
    cfg = MotionDiTConfig.from_preset("tiny", qk_norm=True, x0_residual="last_history")
    assert cfg.qk_norm == "rms" and cfg.x0_residual == "last_history" and cfg.hidden_dim == 64
    with pytest.raises(ConfigError, match="unknown MotionDiT preset 'M'"):
        MotionDiT.from_preset("M")
    with pytest.raises(ConfigError, match="divisible by num_heads"):
        MotionDiTConfig.from_preset("tiny", num_heads=5)
    with pytest.raises(ConfigError, match="must be even"):
        MotionDiTConfig.from_preset("tiny", num_heads=64)  # head dim 1
    with pytest.raises(ConfigError, match="x0_residual"):
        MotionDiTConfig.from_preset("tiny", x0_residual="first_history")
    with pytest.raises(ValueError, match="Extra inputs are not permitted"):
        MotionDiTConfig(hidden_dim=64, num_layers=2, num_heads=4, depth=3)


def test_config_round_trips_through_json() -> None:
    cfg = MotionDiTConfig.from_preset("S", dropout=0.1, qk_norm=True)
    assert MotionDiTConfig.model_validate_json(cfg.model_dump_json()) == cfg


# ---------------------------------------------------------------------------- forward


@pytest.mark.parametrize("name", ["tiny", "S"])
def test_forward_shape_and_dtype(name: str) -> None:
    torch.manual_seed(0)
    model = MotionDiT.from_preset(name).eval()
    x_t, t, history = _inputs()
    with torch.no_grad():
        x0_hat = model(x_t, t, history)
    assert x0_hat.shape == (B, H, F) and x0_hat.dtype == torch.float32
    assert torch.isfinite(x0_hat).all()


def test_preset_B_forward_once() -> None:
    torch.manual_seed(0)
    model = MotionDiT.from_preset("B").eval()
    x_t, t, history = _inputs(batch=1)
    with torch.no_grad():
        x0_hat = model(x_t, t, history, context=[_tokens(model, 8, batch=1)])
    assert x0_hat.shape == (1, H, F) and torch.isfinite(x0_hat).all()


def test_output_depends_on_every_input() -> None:
    model = _tiny()
    x_t, t, history = _inputs()
    with torch.no_grad():
        base = model(x_t, t, history)
        assert not torch.allclose(base, model(x_t + 0.1, t, history))
        assert not torch.allclose(base, model(x_t, (t + 100) % 1000, history))
        assert not torch.allclose(base, model(x_t, t, history + 0.1))
        # History order matters through the learned positions (cross-attention has none otherwise).
        assert not torch.allclose(base, model(x_t, t, history.flip(1)))
        # Frame order matters through RoPE (attention alone would be permutation-equivariant).
        assert not torch.allclose(base.flip(1), model(x_t.flip(1), t, history), rtol=1e-3, atol=1e-3)


def test_scalar_timestep_broadcasts() -> None:
    model = _tiny()
    x_t, _, history = _inputs()
    with torch.no_grad():
        assert torch.equal(model(x_t, torch.tensor(500), history), model(x_t, torch.full((B,), 500), history))


def test_samples_are_independent_of_the_rest_of_the_batch() -> None:
    model = _tiny()
    x_t, t, history = _inputs()
    with torch.no_grad():
        batched = model(x_t, t, history)
        alone = model(x_t[1:2], t[1:2], history[1:2])
    torch.testing.assert_close(batched[1:2], alone, rtol=1e-5, atol=1e-6)


def test_cached_and_uncached_are_identical() -> None:
    model = _tiny(qk_norm=True)
    x_t, _, history = _inputs()
    context = [_tokens(model, 7), _tokens(model, 4, seed=5, gate=0.3)]
    modulations = [_modulation(model, "film"), _modulation(model, "adaln", seed=4, scale=0.2)]
    with torch.no_grad():
        cache = model.encode_context(history, context)
        # the gated tokens have their own attention: not in the shared context
        assert cache.num_tokens == L + 7 and cache.bias.shape == (B, 1, 1, L + 7)
        assert cache.gated_bias is not None and cache.gated_bias.shape == (B, 1, 1, 4)
        assert len(cache.kv) == len(cache.gated_kv) == model.config.num_layers
        for step, tau in enumerate((999, 500, 20, 0)):
            noisy = x_t * (1 - step / 4)
            t_step = torch.full((B,), tau)
            assert torch.equal(
                model.denoise(noisy, t_step, cache, modulations),
                model(noisy, t_step, history, context, modulations),
            )


def test_float64() -> None:
    model = _tiny()
    x_t, t, history = _inputs()
    context = [_tokens(model, 5, gate=0.5)]
    modulation = [_modulation(model, "film", scale=0.1)]
    with torch.no_grad():
        out32 = model(x_t, t, history, context, modulation)
        model64 = copy.deepcopy(model).double()
        ctx64 = [ContextTokens(c.tokens.double(), c.mask, c.gate.double()) for c in context]
        mod64 = [FrameModulation(m.kind, m.params.double(), m.mask) for m in modulation]
        out64 = model64(x_t.double(), t, history.double(), ctx64, mod64)
    assert out64.dtype == torch.float64
    torch.testing.assert_close(out64.float(), out32, rtol=1e-4, atol=1e-4)


def test_bf16_autocast_forward_and_backward() -> None:
    model = _tiny(qk_norm=True).train()
    x_t, t, history = _inputs()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(x_t, t, history, [_tokens(model, 5, gate=0.05)], [_modulation(model, "adaln", scale=0.1)])
    with torch.no_grad():
        reference = model.eval()(x_t, t, history, [_tokens(model, 5, gate=0.05)], [_modulation(model, "adaln", scale=0.1)])
    assert out.dtype == torch.bfloat16
    out.float().square().mean().backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters())
    torch.testing.assert_close(out.float(), reference, rtol=0.05, atol=0.05)


def test_deterministic_under_seed() -> None:
    x_t, t, history = _inputs()
    outputs = []
    for seed in (7, 7, 8):
        torch.manual_seed(seed)
        model = MotionDiT.from_preset("tiny").eval()
        with torch.no_grad():
            outputs.append(model(x_t, t, history))
    assert torch.equal(outputs[0], outputs[1])
    assert not torch.allclose(outputs[0], outputs[2])


def test_dropout_only_in_training_mode() -> None:
    model = _tiny(dropout=0.2)
    x_t, t, history = _inputs()
    with torch.no_grad():
        model.train()
        assert not torch.equal(model(x_t, t, history), model(x_t, t, history))
        model.eval()
        assert torch.equal(model(x_t, t, history), model(x_t, t, history))


def test_x0_residual_adds_last_history_frame() -> None:
    model = _tiny(x0_residual="last_history")
    x_t, t, history = _inputs()
    with torch.no_grad():
        plain = copy.deepcopy(model)
        plain.config = plain.config.model_copy(update={"x0_residual": "none"})
        residual_out = model(x_t, t, history)
        torch.testing.assert_close(residual_out, plain(x_t, t, history) + history[:, -1:, :], rtol=0, atol=1e-6)
        nn.init.zeros_(model.output_proj.weight)
        nn.init.zeros_(model.output_proj.bias)
        assert torch.equal(model(x_t, t, history), history[:, -1:, :].expand(B, H, F))


# ---------------------------------------------------------------------------- context tokens


def test_masked_context_tokens_have_no_effect() -> None:
    model = _tiny()
    x_t, t, history = _inputs()
    tokens = _tokens(model, 9)
    mask = torch.ones(B, 9, dtype=torch.bool)
    mask[0, 2:5] = False
    mask[2, :] = False  # a whole sample without this modality
    altered = tokens.tokens.clone()
    altered[~mask] = torch.randn(int((~mask).sum()), model.config.hidden_dim) * 100
    with torch.no_grad():
        out = model(x_t, t, history, [ContextTokens(tokens.tokens, mask)])
        assert torch.equal(out, model(x_t, t, history, [ContextTokens(altered, mask)]))
        without = model(x_t, t, history)
    # A fully masked sample == no such modality. Not bit-for-bit: attention over 19 vs 10 keys
    # reduces in a different order (the masked keys' terms are exact zeros), hence ~1 ulp.
    torch.testing.assert_close(out[2], without[2], rtol=1e-6, atol=1e-6)
    assert not torch.allclose(out[1], without[1], rtol=1e-3, atol=1e-3)  # the tokens do act where valid


def test_gate_zero_equals_not_passing_tokens() -> None:
    model = _tiny()
    x_t, t, history = _inputs()
    text = _tokens(model, 6, seed=11)
    extra = _tokens(model, 4)
    with torch.no_grad():
        reference = model(x_t, t, history, [text])
        # Gated tokens get their own attention, added to the shared one: gate 0 adds exactly nothing,
        # and neither do gated tokens that are all masked.
        assert torch.equal(model(x_t, t, history, [text, _tokens(model, 4, gate=0.0)]), reference)
        masked = ContextTokens(extra.tokens, torch.zeros_like(extra.mask), torch.tensor(0.5))
        assert torch.equal(model(x_t, t, history, [text, masked]), reference)
        small = model(x_t, t, history, [text, _tokens(model, 4, gate=0.05)])
        large = model(x_t, t, history, [text, _tokens(model, 4, gate=5.0)])
        ungated = model(x_t, t, history, [text, _tokens(model, 4)])
    # A larger gate moves the output further; gated (separate softmax) is not the shared attention.
    assert 0 < (small - reference).abs().mean() < (large - reference).abs().mean()
    assert not torch.allclose(model(x_t, t, history, [text, _tokens(model, 4, gate=1.0)]), ungated)


def test_gated_context_is_a_separate_scaled_attention() -> None:
    """Output = shared cross-attention + gate x an attention over the gated tokens alone (one out_proj)."""
    model = _tiny()
    _, _, history = _inputs()
    block = model.blocks[0]
    text, vision = _tokens(model, 6, seed=11), _tokens(model, 5, seed=3, gate=0.05)
    x = torch.randn(B, H, model.config.hidden_dim)
    with torch.no_grad():
        cache = model.encode_context(history, [text, vision])
        key, value = cache.kv[0]
        gated_key, gated_value = cache.gated_kv[0]
        got = block.cross_attn(x, key, value, cache.bias, gated_key, gated_value, cache.gated_bias)
        attn = block.cross_attn
        q = attn.q_proj(x).view(B, H, attn.num_heads, attn.head_dim).transpose(1, 2)
        shared = torch.nn.functional.scaled_dot_product_attention(q, key, value, attn_mask=cache.bias)
        own_key, own_value = attn.project_kv(vision.tokens)  # the vision tokens alone, ungated
        visual = torch.nn.functional.scaled_dot_product_attention(q, own_key, own_value)
        expected = attn.out_proj((shared + 0.05 * visual).transpose(1, 2).reshape(B, H, -1))
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)


def test_gate_receives_gradient() -> None:
    model = _tiny()
    x_t, t, history = _inputs()
    gate = torch.tensor(0.05, requires_grad=True)
    tokens = _tokens(model, 4)
    model(x_t, t, history, [ContextTokens(tokens.tokens, tokens.mask, gate)]).square().mean().backward()
    assert gate.grad is not None and gate.grad.abs() > 0


@pytest.mark.parametrize("bad_gate", [float("nan"), float("inf")])
def test_invalid_gate_is_rejected(bad_gate: float) -> None:
    model = _tiny()
    x_t, t, history = _inputs()
    with pytest.raises(ModelInputError, match=r"context\[0\]\.gate"):
        model(x_t, t, history, [_tokens(model, 4, gate=bad_gate)])


# ---------------------------------------------------------------------------- frame modulation


@pytest.mark.parametrize("kind", ["film", "adaln"])
def test_zero_modulation_is_exact_identity(kind: str) -> None:
    model = _tiny()
    x_t, t, history = _inputs()
    zero = _modulation(model, kind, scale=0.0)
    with torch.no_grad():
        assert torch.equal(model(x_t, t, history, modulations=[zero]), model(x_t, t, history))


@pytest.mark.parametrize("kind", ["film", "adaln"])
def test_masked_samples_get_no_modulation(kind: str) -> None:
    model = _tiny()
    x_t, t, history = _inputs()
    modulation = _modulation(model, kind)
    modulation.mask[0] = False
    with torch.no_grad():
        with_modality = model(x_t, t, history, modulations=[modulation])
        without = model(x_t, t, history)
    assert torch.equal(with_modality[0], without[0])
    assert not torch.allclose(with_modality[1], without[1])


@pytest.mark.parametrize("kind", ["film", "adaln"])
def test_masked_frames_get_no_modulation(kind: str) -> None:
    model = _tiny()
    x_t, t, history = _inputs()
    modulation = _modulation(model, kind)
    frame_mask = torch.ones(B, H, dtype=torch.bool)
    frame_mask[0, 40:] = False  # e.g. audio shorter than the horizon
    frame_mask[1, ::3] = False
    params = modulation.params.clone()
    garbage = params.clone()
    garbage[~frame_mask[:, None, :].expand(B, model.config.num_layers, H)] = float("nan")
    zeroed = params * frame_mask[:, None, :, None]
    with torch.no_grad():
        masked = model(x_t, t, history, modulations=[FrameModulation(kind, params, frame_mask)])
        # ...whatever the masked frames' params hold (even NaN)...
        assert torch.equal(masked, model(x_t, t, history, modulations=[FrameModulation(kind, garbage, frame_mask)]))
        # ...is exactly as if those frames had been given zero params.
        all_valid = torch.ones(B, H, dtype=torch.bool)
        assert torch.equal(masked, model(x_t, t, history, modulations=[FrameModulation(kind, zeroed, all_valid)]))
        # All frames masked == no such modality at all.
        none_valid = FrameModulation(kind, garbage, torch.zeros(B, H, dtype=torch.bool))
        assert torch.equal(model(x_t, t, history, modulations=[none_valid]), model(x_t, t, history))


def test_several_modulations_add_up() -> None:
    model = _tiny()
    x_t, t, history = _inputs()
    first, second = _modulation(model, "film", seed=3), _modulation(model, "film", seed=4)
    adaln = _modulation(model, "adaln", seed=5, scale=0.2)
    summed = FrameModulation("film", first.params + second.params, first.mask)
    with torch.no_grad():
        assert torch.equal(model(x_t, t, history, modulations=[first, second, adaln]),
                           model(x_t, t, history, modulations=[summed, adaln]))


def test_film_scales_and_shifts_the_block_input() -> None:
    # scale = -1, shift = 0 at layer 0 zeroes h before the first block, erasing x_t and t.
    model = _tiny()
    x_t, t, history = _inputs()
    cfg = model.config
    params = torch.zeros(B, cfg.num_layers, H, 2 * cfg.hidden_dim)
    params[:, 0, :, : cfg.hidden_dim] = -1.0
    erase = [FrameModulation("film", params, torch.ones(B, H, dtype=torch.bool))]
    other_x, other_t, _ = _inputs(seed=9)
    with torch.no_grad():
        torch.testing.assert_close(
            model(x_t, t, history, modulations=erase), model(other_x, other_t, history, modulations=erase)
        )


def test_adaln_gate_scales_sublayer_outputs() -> None:
    # gate = -1 on self-attention and MLP == a model whose two sublayers output exactly zero.
    model = _tiny()
    x_t, t, history = _inputs()
    cfg = model.config
    d = cfg.hidden_dim
    params = torch.zeros(B, cfg.num_layers, H, 6 * d)
    params[..., 2 * d : 3 * d] = -1.0  # gate_attn
    params[..., 5 * d : 6 * d] = -1.0  # gate_mlp
    params[..., 0:2 * d] = torch.randn(B, cfg.num_layers, H, 2 * d)  # shift/scale of a silenced sublayer: no effect
    silenced = copy.deepcopy(model)
    with torch.no_grad():
        for block in silenced.blocks:
            for linear in (block.self_attn.out_proj, block.mlp.fc2):
                nn.init.zeros_(linear.weight)
                nn.init.zeros_(linear.bias)
        modulated = model(x_t, t, history, modulations=[FrameModulation("adaln", params, torch.ones(B, H, dtype=torch.bool))])
        assert torch.equal(modulated, silenced(x_t, t, history))


# ---------------------------------------------------------------------------- RoPE


def test_rope_scores_depend_only_on_relative_position() -> None:
    rope = RotaryEmbedding(head_dim=16)
    gen = torch.Generator().manual_seed(0)
    q = torch.randn(16, generator=gen, dtype=torch.float64)
    k = torch.randn(16, generator=gen, dtype=torch.float64)
    cos, sin = rope.cos_sin(200, dtype=torch.float64)  # [200,16]

    def score(m: int, n: int) -> torch.Tensor:
        return apply_rotary(q, cos[m], sin[m]) @ apply_rotary(k, cos[n], sin[n])

    for m, n, shift in [(3, 10, 50), (0, 59, 100), (42, 7, 120)]:
        torch.testing.assert_close(score(m, n), score(m + shift, n + shift), rtol=0, atol=1e-10)
    assert not torch.isclose(score(0, 1), score(0, 20))
    # Rotation preserves norms, and position 0 is the identity.
    torch.testing.assert_close(apply_rotary(q, cos[37], sin[37]).norm(), q.norm())
    torch.testing.assert_close(apply_rotary(q, cos[0], sin[0]), q)


def test_self_attention_is_shift_equivariant_with_rope() -> None:
    # With RoPE the attention pattern cannot see absolute positions: a cyclic shift of
    # queries/keys/values is equivariant when the positions are shifted by the same amount.
    model = _tiny()
    attention = model.blocks[0].self_attn
    rope = model.rope
    x = torch.randn(2, 20, model.config.hidden_dim)
    cos, sin = rope.cos_sin(20)
    cos_shift, sin_shift = rope.cos_sin(torch.arange(20) + 33)
    with torch.no_grad():
        torch.testing.assert_close(attention(x, cos, sin), attention(x, cos_shift, sin_shift), rtol=1e-4, atol=1e-5)


# ---------------------------------------------------------------------------- training support


@pytest.mark.parametrize("qk_norm", [False, True])
def test_gradients_reach_every_parameter(qk_norm: bool) -> None:
    model = _tiny(qk_norm=qk_norm).train()
    x_t, t, history = _inputs()
    context = [_tokens(model, 5, gate=0.5)]
    modulations = [_modulation(model, "film", scale=0.1), _modulation(model, "adaln", scale=0.1)]
    model(x_t, t, history, context, modulations).square().mean().backward()
    for name, param in model.named_parameters():
        assert param.grad is not None, name
        assert param.grad.abs().sum() > 0, name
        assert torch.isfinite(param.grad).all(), name


def test_freeze_backbone() -> None:
    from omg_core.model import ContextProjector, FiLMAdapter

    model = _tiny()
    total = model.num_parameters()
    assert model.num_parameters(trainable_only=True) == total
    assert model.freeze_backbone() == total
    assert model.num_parameters(trainable_only=True) == 0
    assert all(not p.requires_grad for p in model.parameters())

    cfg = model.config
    adapter = FiLMAdapter(18, cfg.hidden_dim, cfg.num_layers, mlp_hidden=32)
    projector = ContextProjector(12, cfg.hidden_dim, gate_init=0.05)
    x_t, t, history = _inputs()
    gen = torch.Generator().manual_seed(4)
    modulation = adapter(torch.randn(B, H, 18, generator=gen), torch.ones(B, H, dtype=torch.bool))
    tokens = projector(torch.randn(B, 6, 12, generator=gen), torch.ones(B, dtype=torch.bool))
    model(x_t, t, history, [tokens], [modulation]).square().mean().backward()

    assert all(p.grad is None for p in model.parameters())
    for module in (adapter, projector):
        for name, param in module.named_parameters():
            assert param.grad is not None, name
    # The zero-initialized layer gets the gradient first (the layers before it see W=0).
    assert adapter.fc2.weight.grad.abs().sum() > 0
    assert projector.proj.weight.grad.abs().sum() > 0 and projector.gate.grad.abs() > 0


def test_optimizer_groups_partition_trainable_parameters() -> None:
    model = _tiny(qk_norm=True)
    decay, no_decay = model.optimizer_groups(weight_decay=0.01)
    assert decay["weight_decay"] == 0.01 and no_decay["weight_decay"] == 0.0
    ids = [id(p) for group in (decay, no_decay) for p in group["params"]]
    assert len(ids) == len(set(ids)) == len(list(model.parameters()))
    decay_ids = {id(p) for p in decay["params"]}
    linear_weights = {id(m.weight) for m in model.modules() if isinstance(m, nn.Linear)}
    assert decay_ids == linear_weights
    no_decay_ids = {id(p) for p in no_decay["params"]}
    assert id(model.history_pos) in no_decay_ids
    assert id(model.final_norm.weight) in no_decay_ids and id(model.input_proj.bias) in no_decay_ids
    assert id(model.blocks[0].self_attn.q_norm.weight) in no_decay_ids
    model.freeze_backbone()
    assert all(len(group["params"]) == 0 for group in model.optimizer_groups(0.01))


# ---------------------------------------------------------------------------- input validation


def test_bad_inputs_raise_clear_errors() -> None:
    model = _tiny()
    x_t, t, history = _inputs()
    with pytest.raises(ModelInputError, match=r"x_t: expected \[B,H,125\], got \[3,60,124\]"):
        model(x_t[..., :124], t, history)
    with pytest.raises(ModelInputError, match=r"history: expected \[B,10,125\].*got \[3,9,125\]"):
        model(x_t, t, history[:, 1:])
    with pytest.raises(ModelInputError, match=r"t: expected \[B\] = \[3\]"):
        model(x_t, t[:2], history)
    with pytest.raises(ModelInputError, match="does not match the context cache's batch 2"):
        model.denoise(x_t, t, model.encode_context(history[:2]))
    bad_tokens = ContextTokens(torch.randn(B, 4, 32), torch.ones(B, 4, dtype=torch.bool))
    with pytest.raises(ModelInputError, match=r"context\[0\]\.tokens: expected \[3,N,64\]"):
        model(x_t, t, history, [bad_tokens])
    short = FrameModulation("film", torch.zeros(B, 2, 30, 128), torch.ones(B, 30, dtype=torch.bool))
    with pytest.raises(ModelInputError, match=r"modulations\[0\]\.params \(film\): expected \[3,2,60,128\]"):
        model(x_t, t, history, modulations=[short])
    with pytest.raises(ModelInputError, match=r"modulations\[0\]: expected FrameModulation"):
        model(x_t, t, history, modulations=[torch.zeros(1)])  # type: ignore[list-item]
    deeper = MotionDiT.from_preset("tiny", num_layers=3)
    with pytest.raises(ModelInputError, match="keys/values for 3 layers, the model has 2"):
        model.denoise(x_t, t, deeper.encode_context(history))
    with pytest.raises(TypeError, match="expects a MotionDiTConfig"):
        MotionDiT({"hidden_dim": 64})  # type: ignore[arg-type]
