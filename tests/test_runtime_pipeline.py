"""The composition API: OMG.from_pretrained / generate on a tiny checkpoint with real audio and the fixture plugin."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from plugin_fixtures import constant_plugin_module

from omg_core import OMG
from omg_core.diffusion import Guidance
from omg_core.errors import CheckpointError, ConfigError, MotionFormatError
from omg_core.model.denoiser import OMGDenoiser
from omg_core.motion import G1
from omg_core.motion.io import load_motion
from omg_core.motion.normalizer import Normalizer
from omg_core.runtime import pipeline as pipeline_module
from omg_core.runtime.acceleration import AccelerationConfig
from omg_core.runtime.pipeline import resolve_guidance
from omg_core.testing import registered_plugin
from omg_core.plugins import resolve_modalities
from omg_core.model.pretrained import save_pretrained

MUSIC = "trumpet_loop_90bpm.ogg"
STEPS = 4


def build_checkpoint(directory: Path, stats_path: Path, modalities=("audio", "tag", "constant")) -> Path:
    """A tiny OMGDenoiser with non-zero adapters and the official feature statistics, saved as a checkpoint."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = OMGDenoiser("tiny", resolve_modalities(list(modalities)))
        generator = torch.Generator().manual_seed(7)
        with torch.no_grad():
            for module in model.modality_modules.values():
                for param in module.parameters():
                    param.add_(0.05 * torch.randn(param.shape, generator=generator))
    save_pretrained(model, directory, normalizer=Normalizer.from_official_stats(stats_path))
    return directory


@pytest.fixture(scope="module")
def plugin():
    with registered_plugin(constant_plugin_module(), name="omg-constant-runtime-pipeline"):
        yield


@pytest.fixture(scope="module")
def run_dir(plugin, tmp_path_factory, g1_models_dir) -> Path:
    return build_checkpoint(tmp_path_factory.mktemp("run") / "tiny", g1_models_dir / "stats" / "g1_125d_stats.json")


@pytest.fixture(scope="module")
def pipe(run_dir) -> OMG:
    return OMG.from_pretrained(run_dir)


@pytest.fixture(scope="module")
def music(audio_dir) -> str:
    return str(audio_dir / MUSIC)


def test_generate_returns_world_frame_qpos_features_and_meta(pipe, music, tmp_path):
    motion = pipe.generate(tag="dance", audio=music, seconds=2.0, seed=3, steps=STEPS)
    assert motion.qpos.shape == (60, 36) and motion.qpos.dtype == np.float32
    assert np.isfinite(motion.qpos).all()
    np.testing.assert_allclose(np.linalg.norm(motion.qpos[:, 3:7], axis=1), 1.0, atol=1e-5)
    assert motion.features.shape == motion.features_normalized.shape == (60, 125)
    np.testing.assert_allclose(
        pipe.normalizer.normalize(torch.from_numpy(motion.features)).numpy(), motion.features_normalized, atol=1e-4
    )
    assert motion.fps == 30.0 and motion.duration == pytest.approx(2.0)
    meta = motion.meta
    assert meta["conditions"] == {"tag": "dance", "audio": music}
    # two modalities, no explicit guidance: per-modality branches at each modality's configured default
    assert meta["guidance"] == {"mode": "per_modality", "scales": {}, "default_scales": {"audio": 1.5, "tag": 3.0,
                                                                                          "constant": 2.0}}
    assert meta["seed"] == 3 and meta["steps"] == STEPS and meta["history"] == "stand_qpos"
    assert meta["model"]["source"] == str(pipe.source) and meta["model"]["modalities"] == ["audio", "tag", "constant"]
    # null + audio + tag branches, except at t = 999 (round(k·999/(n−1))): the default sampler guides below 700
    assert meta["sampler"]["guidance_interval"] == [0, 700] and meta["sampler"]["timestep_spacing"] == "official"
    assert meta["plans"][0]["nfe"] == 3 * (STEPS - 1) + 1
    np.testing.assert_allclose(motion.anchors[0], G1.load().stand_qpos, atol=1e-6)  # default history: standing

    written = motion.save(tmp_path / "motion.npz")
    loaded = load_motion(written)
    np.testing.assert_array_equal(loaded.qpos, motion.qpos)
    assert loaded.body_pos is not None and loaded.body_pos.shape == (60, 30, 3)
    assert loaded.meta["seed"] == 3 and "omg_version" in loaded.meta


def test_generate_is_deterministic_per_seed(pipe):
    first = pipe.generate(tag="walk", seconds=1.0, seed=11, steps=STEPS)
    again = pipe.generate(tag="walk", seconds=1.0, seed=11, steps=STEPS)
    other = pipe.generate(tag="walk", seconds=1.0, seed=12, steps=STEPS)
    np.testing.assert_array_equal(first.qpos, again.qpos)
    assert not np.allclose(first.qpos, other.qpos)
    assert first.meta["guidance"] == {"mode": "global", "scale": 2.5}  # one modality: the paper's global 2.5


def test_conditions_change_the_output(pipe, music):
    a = pipe.generate(tag="walk", seconds=1.0, seed=0, steps=STEPS)
    b = pipe.generate(tag="jump", seconds=1.0, seed=0, steps=STEPS)
    c = pipe.generate(seconds=1.0, seed=0, steps=STEPS)  # history only: no CFG
    assert not np.allclose(a.features, b.features) and not np.allclose(a.features, c.features)
    assert c.meta["guidance"] == {"mode": "none"} and c.meta["plans"][0]["nfe"] == STEPS


def test_generate_beyond_the_horizon_replans_from_its_own_motion(pipe, music):
    motion = pipe.generate(audio=music, seconds=3.5, seed=0, steps=STEPS)
    assert motion.qpos.shape == (105, 36)
    assert motion.plan_starts == [0, 60]
    # the second plan is anchored on the last frame the first plan produced
    np.testing.assert_allclose(motion.anchors[1], motion.qpos[59], atol=1e-6)
    assert [plan["frames"] for plan in motion.meta["plans"]] == [60, 45]

    often = pipe.generate(audio=music, seconds=1.0, seed=0, steps=STEPS, execute_seconds=0.5)
    assert often.plan_starts == [0, 15] and often.qpos.shape == (30, 36)
    np.testing.assert_array_equal(often.qpos[:15], motion.qpos[:15])  # same seed, same first plan


def test_history_is_validated_padded_and_continued(pipe):
    stand = G1.load().stand_qpos
    history = np.repeat(stand[None], 3, axis=0)
    history[:, 0] += np.array([0.0, 0.1, 0.2])  # walking forward
    motion = pipe.generate(history=history, tag="run", seconds=0.5, steps=STEPS)
    np.testing.assert_allclose(motion.anchors[0], history[-1], atol=1e-6)
    assert motion.meta["history"] == "given (10 frames)"
    padded = pipe.prepare_history(history)
    assert padded.shape == (10, 36)
    np.testing.assert_array_equal(padded[:8], np.repeat(history[:1], 8, axis=0))
    np.testing.assert_array_equal(pipe.prepare_history(np.tile(stand, (25, 1)))[-1], stand)

    with pytest.raises(MotionFormatError, match=r"expected G1 qpos of shape \(L, 36\)"):
        pipe.generate(history=np.zeros((10, 35)), seconds=0.5, steps=STEPS)
    bad = np.repeat(stand[None], 10, axis=0)
    bad[4, 12] = np.nan
    with pytest.raises(MotionFormatError, match="frame 4, column 12"):
        pipe.generate(history=bad, seconds=0.5, steps=STEPS)
    bad = np.repeat(stand[None], 10, axis=0)
    bad[2, 3:7] = 0.0
    with pytest.raises(MotionFormatError, match="frame 2 has a zero root quaternion"):
        pipe.generate(history=bad, seconds=0.5, steps=STEPS)


def test_inputs_and_guidance_are_validated_against_the_model(pipe, music):
    with pytest.raises(ConfigError, match=r"'text' is not a modality of this model \(it has: audio, tag, constant\)"):
        pipe.generate(text="a person waves", seconds=0.5, steps=STEPS)
    with pytest.raises(ConfigError, match="plugin is installed but this model was not trained with it"):
        pipe.generate(pico={"path": "x.npz"}, seconds=0.5, steps=STEPS)
    with pytest.raises(ConfigError, match="'history' is not a modality"):
        pipe.stream(conditions={"history": np.zeros((10, 36))}, seconds=0.5)  # validated before iterating
    with pytest.raises(ConfigError, match="a scale is given for 'audio' but no such input"):
        pipe.generate(tag="walk", guidance={"audio": 2.0}, seconds=0.5, steps=STEPS)
    with pytest.raises(ConfigError, match="'vision' is not a modality of this model"):
        pipe.generate(tag="walk", guidance="vision=2", seconds=0.5, steps=STEPS)
    with pytest.raises(ConfigError, match="seconds must be a positive number"):
        pipe.generate(tag="walk", seconds=0.0)
    with pytest.raises(ConfigError, match="steps must be a positive int"):
        pipe.generate(tag="walk", seconds=0.5, steps=0)
    motion = pipe.generate(tag="walk", audio=music, guidance="tag=3,audio=1", seconds=0.5, steps=STEPS)
    assert motion.meta["guidance"]["scales"] == {"tag": 3.0, "audio": 1.0}
    assert motion.meta["guidance_request"] == {"tag": 3.0, "audio": 1.0}


def test_resolve_guidance_follows_the_paper_defaults():
    defaults = {"text": 3.0, "audio": 1.5}
    assert resolve_guidance(None, [], defaults) == Guidance.none()
    assert resolve_guidance(None, ["text"], defaults) == Guidance.global_scale(2.5)
    assert resolve_guidance(None, ["text", "audio"], defaults).plan(["text", "audio"]).scales == (3.0, 1.5)
    assert resolve_guidance(2, ["audio"], defaults) == Guidance.global_scale(2.0)
    assert resolve_guidance("4.5", ["audio"], defaults) == Guidance.global_scale(4.5)
    per = resolve_guidance("text=2,audio=0.5", ["text", "audio"], defaults)
    assert per.plan(["text", "audio"]).scales == (2.0, 0.5)
    # a scale for a modality absent from this plan is dropped (streams switch modalities on and off)
    assert resolve_guidance({"text": 2.0, "audio": 1.0}, ["audio"], defaults).plan(["audio"]).nfe == 1
    for bad, message in (("text=", "not a number"), ("=2", "not name=scale"), ("fast", "neither a number"),
                         ("text=1,text=2", "given twice"), ("", "empty string")):
        with pytest.raises(ConfigError, match=message):
            resolve_guidance(bad, ["text"], defaults)
    with pytest.raises(ConfigError, match="not a modality of this model"):
        resolve_guidance({"video": 1.0}, ["text"], defaults, known=["text", "audio"])


def test_resolve_guidance_paper_scales_for_each_lone_modality():
    """Paper app. "Classifier-Free Guidance": human reference alone 2.0, any other single modality 2.5,
    text 3.0 + audio 1.5 composed; a checkpoint's recommendation and an explicit scale still win."""
    defaults = {"text": 3.0, "audio": 1.5, "human_ref": 2.0, "pico": 2.0}
    assert resolve_guidance(None, ["human_ref"], defaults) == Guidance.global_scale(2.0)  # registered default
    for name in ("text", "audio", "pico"):
        assert resolve_guidance(None, [name], defaults) == Guidance.global_scale(2.5)
    composed = resolve_guidance(None, ["text", "audio"], defaults).plan(["text", "audio"])
    assert composed.scales == (3.0, 1.5)
    assert resolve_guidance(None, ["human_ref"], defaults, solo_scales={}) == Guidance.global_scale(2.5)
    assert resolve_guidance(None, ["audio"], defaults, solo_scales={"audio": 1.7}) == Guidance.global_scale(1.7)
    assert resolve_guidance(None, ["human_ref"], defaults, recommended={"human_ref": 1.5}) == Guidance.global_scale(1.5)
    assert resolve_guidance(3.0, ["human_ref"], defaults) == Guidance.global_scale(3.0)
    # the official profile keeps the release's per-modality defaults for a lone modality
    official = resolve_guidance(None, ["human_ref"], defaults, lone_modality_global=False)
    assert official.plan(["human_ref"]).scales == (2.0,)
    with pytest.raises(ConfigError, match="expected a number"):
        resolve_guidance(True, ["text"], defaults)


def test_resolve_guidance_prefers_the_models_recommended_scales():
    defaults, recommended = {"text": 3.0, "audio": 1.5}, {"text": 1.0}
    assert resolve_guidance(None, ["text"], defaults, recommended=recommended) == Guidance.global_scale(1.0)
    # a lone modality the model has no recommendation for keeps the paper's 2.5
    assert resolve_guidance(None, ["audio"], defaults, recommended=recommended) == Guidance.global_scale(2.5)
    both = resolve_guidance(None, ["text", "audio"], defaults, recommended=recommended)
    assert both.plan(["text", "audio"]).scales == (1.0, 1.5)
    # explicit requests win; modalities they leave out fall back to the recommendation
    assert resolve_guidance(4, ["text"], defaults, recommended=recommended) == Guidance.global_scale(4.0)
    partial = resolve_guidance({"audio": 2.0}, ["text", "audio"], defaults, recommended=recommended)
    assert partial.plan(["text", "audio"]).scales == (1.0, 2.0)


def test_checkpoint_recommended_guidance_reaches_generate(plugin, run_dir, tmp_path):
    import json
    import shutil

    from omg_core.model.pretrained import CONFIG_NAME, load_pretrained

    tuned = tmp_path / "tuned"
    shutil.copytree(run_dir, tuned)
    config = json.loads((tuned / CONFIG_NAME).read_text())
    assert config["recommended_guidance"] == {}
    config["recommended_guidance"] = {"tag": 1.25}
    (tuned / CONFIG_NAME).write_text(json.dumps(config))
    pipe = OMG.from_pretrained(tuned)
    assert pipe.recommended_guidance == {"tag": 1.25}
    motion = pipe.generate(tag="dance", seconds=1.0, seed=0, steps=STEPS)
    assert motion.meta["guidance"] == Guidance.global_scale(1.25).to_dict()
    assert motion.meta["model"]["recommended_guidance"] == {"tag": 1.25}
    # the tuned default equals asking for that scale explicitly
    explicit = OMG.from_pretrained(run_dir).generate(tag="dance", seconds=1.0, seed=0, steps=STEPS, guidance=1.25)
    np.testing.assert_array_equal(motion.features_normalized, explicit.features_normalized)
    # save_pretrained writes it; names outside the model's modalities are rejected with the file named
    model, normalizer, _ = load_pretrained(tuned)
    resaved = save_pretrained(model, tmp_path / "resaved", normalizer=normalizer, recommended_guidance={"audio": 1.0})
    assert OMG.from_pretrained(resaved).recommended_guidance == {"audio": 1.0}
    config["recommended_guidance"] = {"video": 1.0}
    (tuned / CONFIG_NAME).write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match=r"config\.json.*video.*not a modality"):
        OMG.from_pretrained(tuned)


def test_data_range_projection_clamps_then_ends_on_a_rotation(run_dir):
    """A short, out-of-range 6D (which decoding would normalize into a large tilt) comes back a rotation whose
    entries are within the range after the clamp-and-project rounds; other channels are just clamped."""
    from omg_core.motion.features import ROOT_ROT6D
    from omg_core.runtime import DataRangeProjection

    base = Normalizer.load(run_dir / "normalizer.safetensors")
    low, high = base.mean - 2 * base.std, base.mean + 2 * base.std
    low[ROOT_ROT6D], high[ROOT_ROT6D] = torch.tensor([0.5, -0.5, -0.5, -0.5, 0.5, -0.5]), 1.0
    normalizer = base.with_range(low, high)
    projection = DataRangeProjection(normalizer)
    raw = normalizer.mean.expand(2, 3, 125).clone()
    raw[..., ROOT_ROT6D] = torch.tensor([0.1, 0.0, 0.9, 0.0, 0.1, 0.9])  # short columns, tilted 80 deg if decoded
    raw[..., -1] = normalizer.mean[-1] + 5 * normalizer.std[-1]  # a body channel far out of range
    out = normalizer.denormalize(projection(normalizer.normalize(raw)))
    columns = out[..., ROOT_ROT6D].reshape(-1, 2, 3)
    torch.testing.assert_close(columns.norm(dim=-1), torch.ones(6, 2))
    assert float((columns[:, 0] * columns[:, 1]).sum(-1).abs().max()) < 1e-5
    assert float(columns[:, 0, 0].min()) >= 0.5 - 1e-3  # the pelvis' forward axis stays within 60 deg of level
    torch.testing.assert_close(out[..., -1], high[-1].expand(2, 3))
    with pytest.raises(ConfigError, match="no data range"):
        DataRangeProjection(base)


def test_x0_is_clipped_to_the_data_range_when_the_normalizer_has_one(run_dir, pipe, tmp_path):
    """A normalizer with low/high turns clipping on (every plan's features stay inside the range); without one
    it stays off and clip_x0=True is refused; the guided sampler and the plain DDIM loop clip alike."""
    import shutil

    assert not pipe.clip_x0 and pipe.generate(seed=1, steps=STEPS).meta["clip_x0"] is False
    with pytest.raises(ConfigError, match="no data range"):
        pipe.generate(seed=1, steps=STEPS, clip_x0=True)
    from omg_core.model.pretrained import seal_checkpoint

    narrow = tmp_path / "narrow"
    shutil.copytree(run_dir, narrow)
    normalizer = Normalizer.load(narrow / "normalizer.safetensors")
    spread = 0.1 * normalizer.std  # a tenth of σ either side of the mean: the tiny model's output leaves it
    normalizer.with_range(normalizer.mean - spread, normalizer.mean + spread).save(narrow / "normalizer.safetensors")
    seal_checkpoint(narrow)  # a weights file replaced by hand: record its new hash
    clipped = OMG.from_pretrained(narrow, seam_blend_frames=0)
    assert clipped.clip_x0
    motion = clipped.generate(seed=1, steps=STEPS, seconds=3.0)
    assert motion.meta["clip_x0"] is True
    # Every executed frame of both plans: each channel in the range, the root's 6D a rotation (two orthonormal
    # columns: the projection ends on a rotation, which may leave the box slightly for those six channels).
    from omg_core.motion.features import ROOT_ROT6D

    others = np.delete(motion.features_normalized, np.r_[ROOT_ROT6D], axis=-1)
    assert np.abs(others).max() <= 0.1 + 1e-5
    columns = motion.features[:, ROOT_ROT6D].reshape(-1, 2, 3)  # (T, 6) -> (T, 2 columns, 3)
    np.testing.assert_allclose(np.linalg.norm(columns, axis=-1), 1.0, atol=1e-5)
    np.testing.assert_allclose((columns[:, 0] * columns[:, 1]).sum(-1), 0.0, atol=1e-5)
    free = clipped.generate(seed=1, steps=STEPS, seconds=3.0, clip_x0=False)
    assert free.meta["clip_x0"] is False and np.abs(free.features_normalized).max() > 0.2
    assert not OMG.from_pretrained(narrow, clip_x0=False).clip_x0
    with pytest.raises(ConfigError, match="clip_x0 must be True, False or None"):
        OMG.from_pretrained(narrow, clip_x0="yes")


def test_bf16_pipeline_stays_close_to_fp32(run_dir, pipe):
    fp32 = pipe.generate(tag="walk", seconds=1.0, seed=0, steps=STEPS)
    bf16_pipe = OMG.from_pretrained(run_dir, dtype=torch.bfloat16)
    assert bf16_pipe.acceleration.precision == "bf16"
    bf16 = bf16_pipe.generate(tag="walk", seconds=1.0, seed=0, steps=STEPS)
    assert "bf16" in bf16.meta["acceleration"]
    deviation = np.abs(bf16.features_normalized - fp32.features_normalized).max()
    assert 0 < deviation < 0.05 * np.abs(fp32.features_normalized).max()
    with pytest.raises(ConfigError, match="dtype"):
        OMG.from_pretrained(run_dir, dtype=torch.float16)


def test_per_call_acceleration_override_matches(pipe):
    cached = pipe.generate(tag="jump", seconds=1.0, seed=5, steps=STEPS)
    naive = pipe.generate(tag="jump", seconds=1.0, seed=5, steps=STEPS, acceleration=AccelerationConfig.naive())
    np.testing.assert_allclose(naive.features_normalized, cached.features_normalized, atol=2e-5)
    assert naive.meta["acceleration"] == "naive"


def test_from_pretrained_default_model_and_errors(run_dir, tmp_path, monkeypatch, plugin):
    monkeypatch.setattr(pipeline_module, "DEFAULT_MODEL_DIR", tmp_path / "absent")
    with pytest.raises(CheckpointError, match="no default model shipped yet"):
        OMG.from_pretrained()
    monkeypatch.setattr(pipeline_module, "DEFAULT_MODEL_DIR", run_dir)
    shipped = OMG.from_pretrained()
    assert shipped.modalities == ["audio", "tag", "constant"] and shipped.source == str(run_dir)

    save_pretrained(OMGDenoiser("tiny"), tmp_path / "no-stats")
    with pytest.raises(CheckpointError, match="has no normalizer"):
        OMG.from_pretrained(tmp_path / "no-stats")
    with pytest.raises(CheckpointError, match="no such checkpoint directory"):
        OMG.from_pretrained(tmp_path / "missing" / "run")
