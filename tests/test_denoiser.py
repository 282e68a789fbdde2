"""OMGDenoiser: backbone + plugin modules, one dropout/null path, checkpoints."""

from __future__ import annotations

import json

import pytest
import torch

from omg_core.diffusion import HISTORY_KEY, Guidance
from omg_core.errors import CheckpointError, ConfigError
from omg_core.model import Condition, ModelInputError, drop
from omg_core.model.denoiser import OMGDenoiser
from omg_core.model.pretrained import load_pretrained, save_pretrained
from omg_core.motion.normalizer import Normalizer
from omg_core.testing import registered_plugin
from plugin_fixtures import constant_plugin_module
from omg_core.plugins import UnknownModalityError, get_modality, resolve_modalities

H, L, F = 60, 10, 125


@pytest.fixture()
def plugin():
    with registered_plugin(constant_plugin_module(), name="omg-constant-test"):
        yield


def _inputs(batch: int = 3, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x_t = torch.randn(batch, H, F, generator=g)
    t = torch.randint(0, 1000, (batch,), generator=g)
    conditions = {
        HISTORY_KEY: Condition(torch.randn(batch, L, F, generator=g), torch.ones(batch, dtype=torch.bool)),
        "constant": Condition(torch.randn(batch, H, 3, generator=g), torch.ones(batch, H, dtype=torch.bool)),
        "tag": Condition(torch.randint(0, 4, (batch, 1), generator=g), torch.ones(batch, dtype=torch.bool)),
    }
    return x_t, t, conditions


def _perturb_adapters(model: OMGDenoiser) -> None:
    """Give the zero-initialized adapters non-zero weights, as training would."""
    g = torch.Generator().manual_seed(7)
    with torch.no_grad():
        for module in model.modality_modules.values():
            for p in module.parameters():
                p.add_(0.05 * torch.randn(p.shape, generator=g))


def test_adding_a_modality_leaves_outputs_identical(plugin):
    torch.manual_seed(0)
    model = OMGDenoiser("tiny").eval()
    x_t, t, conditions = _inputs()
    history_only = {HISTORY_KEY: conditions[HISTORY_KEY]}
    before = model(x_t, t, history_only)
    model.add_modality(get_modality("constant"))  # frame modality: zero-init FiLM adapter
    after = model(x_t, t, {HISTORY_KEY: conditions[HISTORY_KEY], "constant": conditions["constant"]})
    assert torch.equal(before, after)


def test_dropped_modality_equals_absent_and_null(plugin):
    torch.manual_seed(0)
    model = OMGDenoiser("tiny", resolve_modalities(["constant", "tag"])).eval()
    _perturb_adapters(model)
    x_t, t, conditions = _inputs()
    keep = torch.tensor([True, False, True])
    dropped = dict(conditions, constant=drop(conditions["constant"], keep))
    out = model(x_t, t, dropped)
    absent = model(x_t[1:2], t[1:2], {HISTORY_KEY: Condition(conditions[HISTORY_KEY].value[1:2], keep[1:2]),
                                        "tag": Condition(conditions["tag"].value[1:2], conditions["tag"].mask[1:2])})
    null = model.null_conditions(1, ["constant"])
    with_null = model(
        x_t[1:2], t[1:2],
        {HISTORY_KEY: Condition(conditions[HISTORY_KEY].value[1:2], keep[1:2]),
         "tag": Condition(conditions["tag"].value[1:2], conditions["tag"].mask[1:2]), **null},
    )
    # batch 3 vs batch 1 reorders float sums: equal up to rounding; same-batch comparisons are exact
    assert torch.allclose(out[1:2], absent, atol=1e-6, rtol=0)
    assert torch.equal(with_null, absent)
    # the kept samples really are conditioned
    full = model(x_t, t, conditions)
    assert torch.equal(full[0], out[0]) and not torch.allclose(full[1], out[1])


def test_training_dropout_rates_follow_plugin_configs(plugin):
    model = OMGDenoiser("tiny", resolve_modalities(["constant", "tag"]))
    g = torch.Generator().manual_seed(0)
    n = 20000
    kept_constant = model.dropout_keep("constant", n, g).float().mean().item()
    kept_tag = model.dropout_keep("tag", n, g).float().mean().item()
    assert kept_constant == pytest.approx(1 - 0.25, abs=0.015)
    assert kept_tag == pytest.approx(1 - 0.3, abs=0.015)
    _, _, conditions = _inputs(batch=4)
    dropped = model.apply_modality_dropout(conditions, torch.Generator().manual_seed(1))
    assert torch.equal(dropped[HISTORY_KEY].mask, conditions[HISTORY_KEY].mask)  # history is never dropped


def test_batched_guidance_equals_sequential_on_real_model(plugin):
    torch.manual_seed(0)
    model = OMGDenoiser("tiny", resolve_modalities(["constant", "tag"])).eval()
    _perturb_adapters(model)
    x_t, t, conditions = _inputs()
    guidance = Guidance.per_modality({"constant": 2.0, "tag": 3.0})
    with torch.no_grad():
        batched = guidance.predict(model, x_t, t, conditions, batched=True)
        sequential = guidance.predict(model, x_t, t, conditions, batched=False)
    assert torch.allclose(batched, sequential, atol=1e-5)


def test_cached_encoding_matches_forward(plugin):
    torch.manual_seed(0)
    model = OMGDenoiser("tiny", resolve_modalities(["constant", "tag"])).eval()
    _perturb_adapters(model)
    x_t, t, conditions = _inputs()
    encoded = model.encode_conditions(conditions)
    assert torch.equal(model.denoise(x_t, t, encoded), model(x_t, t, conditions))


def test_unknown_condition_and_duplicate_modality_errors(plugin):
    model = OMGDenoiser("tiny", resolve_modalities(["constant"]))
    x_t, t, conditions = _inputs()
    with pytest.raises(ModelInputError, match="'tag' is not a modality of this model"):
        model(x_t, t, conditions)
    with pytest.raises(ConfigError, match="already part"):
        model.add_modality(get_modality("constant"))
    with pytest.raises(ModelInputError, match="missing 'history'"):
        model(x_t, t, {"constant": conditions["constant"]})


def test_freeze_backbone_keeps_plugins_trainable(plugin):
    model = OMGDenoiser("tiny", resolve_modalities(["constant", "tag"]))
    frozen = model.freeze_backbone()
    assert frozen == model.backbone.num_parameters()
    x_t, t, conditions = _inputs()
    model(x_t, t, conditions).square().mean().backward()
    assert all(p.grad is None for p in model.backbone.parameters())
    # the zero-init last layer receives gradient first; its input layers follow after one step
    grads = [p.grad for p in model.modality_modules.parameters() if p.grad is not None]
    assert grads and any(g.abs().sum() > 0 for g in grads)


# ------------------------------------------------------------------ checkpoints


def _trained_like(model: OMGDenoiser) -> OMGDenoiser:
    _perturb_adapters(model)
    return model.eval()


def test_save_load_round_trip_identical_outputs(plugin, tmp_path):
    torch.manual_seed(0)
    model = _trained_like(OMGDenoiser("tiny", resolve_modalities(["constant", "tag"])))
    normalizer = Normalizer.from_data(torch.randn(500, F, dtype=torch.float64))
    out_dir = save_pretrained(model, tmp_path / "run", normalizer=normalizer, metadata={"steps": 3})
    assert sorted(p.name for p in out_dir.iterdir()) == ["SHA256SUMS", "config.json", "modalities",
                                                           "model.safetensors", "normalizer.safetensors"]
    loaded, loaded_norm, config = load_pretrained(out_dir)
    assert config.preset == "tiny" and config.metadata == {"steps": 3}
    assert [m.kind for m in config.modalities] == ["constant", "tag"]
    x_t, t, conditions = _inputs()
    with torch.no_grad():
        assert torch.equal(model(x_t, t, conditions), loaded(x_t, t, conditions))
    assert torch.equal(normalizer.mean, loaded_norm.mean) and torch.equal(normalizer.std, loaded_norm.std)
    # the class-level aliases
    again = load_pretrained(out_dir)[0]
    with torch.no_grad():
        assert torch.equal(again(x_t, t, conditions), loaded(x_t, t, conditions))


def test_half_precision_storage_halves_the_file_and_loads_as_fp32(plugin, tmp_path):
    torch.manual_seed(0)
    model = _trained_like(OMGDenoiser("tiny", resolve_modalities(["constant", "tag"])))
    full = save_pretrained(model, tmp_path / "fp32")
    half = save_pretrained(model, tmp_path / "fp16", weights_dtype="float16")
    size = {path: (path / "model.safetensors").stat().st_size for path in (full, half)}
    assert size[half] < 0.55 * size[full]
    loaded, _, _ = load_pretrained(half)
    assert all(p.dtype == torch.float32 for p in loaded.parameters())
    for key, value in model.state_dict().items():
        if value.is_floating_point():  # exactly the float16 rounding of the weight, nothing else
            assert torch.equal(loaded.state_dict()[key], value.half().float()), key
    x_t, t, conditions = _inputs()
    with torch.no_grad():
        reference, out = model(x_t, t, conditions), loaded(x_t, t, conditions)
    assert not torch.equal(reference, out) and torch.allclose(reference, out, atol=1e-2)
    with pytest.raises(ValueError, match="weights_dtype"):
        save_pretrained(model, tmp_path / "bad", weights_dtype="int8")


def test_save_is_atomic_and_replaces_previous(plugin, tmp_path):
    model = OMGDenoiser("tiny", resolve_modalities(["constant"]))
    target = save_pretrained(model, tmp_path / "run")
    save_pretrained(model, target)  # overwrite an existing checkpoint
    leftovers = [p.name for p in tmp_path.iterdir() if p.name != "run"]
    assert leftovers == []
    (tmp_path / "not_a_ckpt").mkdir()
    (tmp_path / "not_a_ckpt" / "precious.txt").write_text("keep me")
    with pytest.raises(CheckpointError, match="not an omg checkpoint"):
        save_pretrained(model, tmp_path / "not_a_ckpt")
    assert (tmp_path / "not_a_ckpt" / "precious.txt").read_text() == "keep me"


def test_load_errors_are_clear(plugin, tmp_path):
    model = OMGDenoiser("tiny", resolve_modalities(["constant"]))
    ckpt = save_pretrained(model, tmp_path / "run")

    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_pretrained(tmp_path / "missing")

    # truncated weights
    weights = ckpt / "model.safetensors"
    data = weights.read_bytes()
    weights.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="model.safetensors: content differs from its hash"):
        load_pretrained(ckpt)

    # config that does not match the weights
    ckpt = save_pretrained(model, tmp_path / "run2")
    config = json.loads((ckpt / "config.json").read_text())
    config["backbone"]["hidden_dim"] = 128
    (ckpt / "config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match="shape mismatch"):
        load_pretrained(ckpt)

    # unknown field and unknown modality
    config["backbone"]["hidden_dim"] = 64
    config["surprise"] = 1
    (ckpt / "config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match="surprise"):
        load_pretrained(ckpt)
    del config["surprise"]
    config["modalities"][0]["kind"] = "telepathy"
    (ckpt / "config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match="telepathy"):
        load_pretrained(ckpt)

    # missing plugin weights
    ckpt = save_pretrained(model, tmp_path / "run3")
    (ckpt / "modalities" / "constant.safetensors").unlink()
    with pytest.raises(CheckpointError, match="constant.safetensors: missing"):
        load_pretrained(ckpt)


# ----------------------------------------------------------------- specs are passed in, never looked up


def test_the_denoiser_keeps_the_specs_it_was_given_not_the_registrys():
    """Built from resolved specs, the model works on after the plugin is gone from the global registry."""
    torch.manual_seed(0)
    with registered_plugin(constant_plugin_module(), name="omg-constant-test"):
        specs = resolve_modalities(["constant", {"kind": "tag", "dropout": 0.5}])
        model = OMGDenoiser("tiny", specs).eval()
        x_t, t, conditions = _inputs()
        expected = model(x_t, t, conditions)
    with pytest.raises(UnknownModalityError):
        get_modality("constant")  # unregistered now
    assert model.spec("constant") is specs[0][0] and model.modality_configs["tag"].dropout == 0.5
    null = model.null_conditions(3)
    assert set(null) == {"constant", "tag"} and not any(c.mask.any() for c in null.values())
    assert torch.equal(model(x_t, t, conditions), expected)


def test_names_and_config_dicts_must_be_resolved_first(plugin):
    with pytest.raises(ConfigError, match="resolve_modalities"):
        OMGDenoiser("tiny", ["constant"])
    with pytest.raises(ConfigError, match=r"modality 'constant': expected a \w+, got \w+"):
        OMGDenoiser("tiny", [(get_modality("constant"), get_modality("tag").default_config())])
    (spec, config), = resolve_modalities([get_modality("constant")])
    assert config == spec.default_config()


def test_the_conditioning_vocabulary_has_one_home():
    import omg_core.conditioning as ground
    import omg_core.diffusion as diffusion
    import omg_core.model as model
    import omg_core.model.conditioning as deprecated_alias

    for name in ("Condition", "ContextTokens", "FrameModulation", "ModelInputError", "drop"):
        assert getattr(deprecated_alias, name) is getattr(ground, name) is getattr(model, name)
    assert diffusion.HISTORY_KEY is ground.HISTORY_KEY == "history"

