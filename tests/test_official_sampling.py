"""Full sampling equals the official ``MotionGenerator.generate`` (fixture ``../shared/official/sampling``).

Each scenario: 50 DDIM steps on the release's timesteps ``round(k·999/49)`` and its float32 respaced
alphas, the release's classifier-free guidance (global, or per modality), two 60-frame chunks with
the FK-recanonicalized history between them, the official noise injected. Checked ≤ 1e-4: the first
step's branch predictions, every chunk's final normalized and denormalized features, the decoded
world-frame qpos, and the history of the second chunk. Once through our sampler directly, once through
``OMG.generate`` with the official sampling profile.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from omg_core.conditioning import Condition, drop
from omg_core.diffusion.guidance import Guidance
from omg_core.diffusion.scheduler import DDIMScheduler, official_respaced_alphas_cumprod, official_timesteps
from omg_core.motion import features
from omg_core.official import import_official
from omg_core.runtime import OMG
from omg_core.runtime.acceleration import AccelerationConfig, GuidedSampler
from official_fixtures import load_table, text_condition, use_table

TOL = 1e-4
# ../shared/official (or $OMG_SHARED/official): the scenarios are parametrized from the files found there.
OFFICIAL_DIR = Path(os.environ.get("OMG_SHARED", Path(__file__).resolve().parents[2] / "shared")) / "official"
SCENARIOS = sorted(path.stem.removeprefix("sampling_") for path in (OFFICIAL_DIR / "sampling").glob("sampling_*.json"))


def _scenario(official_dir: Path, name: str) -> tuple[dict, dict[str, np.ndarray], dict[str, np.ndarray]]:
    folder = official_dir / "sampling"
    meta = json.loads((folder / f"sampling_{name}.json").read_text())
    with np.load(folder / f"sampling_{name}.npz", allow_pickle=False) as data:
        arrays = {key: data[key] for key in data.files}
    return meta, arrays, load_table(folder / f"sampling_{name}_text_table.npz")


@pytest.fixture(scope="module")
def checkpoint(official_dir: Path) -> Path:
    return official_dir / "checkpoint_tiny_film" / "sstep=000010.ckpt"


def _import(checkpoint: Path, g1_models_dir: Path):
    return import_official(checkpoint, stats=g1_models_dir / "stats" / "g1_125d_stats.json", num_heads=4)


def _guidance(meta: dict) -> Guidance:
    """The release's call as our Guidance: cfg_scale -> global; cfg_*_scale -> per modality (defaults 2.5/1/1)."""
    kwargs = meta["scenario"]["kwargs"]
    if kwargs.get("cfg_scale") is not None:
        return Guidance.global_scale(kwargs["cfg_scale"])
    names = {"cfg_text_scale": "text", "cfg_audio_scale": "audio", "cfg_human_scale": "human_ref"}
    return Guidance.per_modality({}, {"text": 2.5, "audio": 1.0, "human_ref": 1.0} | {names[k]: v for k, v in kwargs.items()})


def test_official_timesteps_and_alphas(official_dir: Path) -> None:
    for name in SCENARIOS:
        _, a, _ = _scenario(official_dir, name)
        assert official_timesteps(1000, 50) == a["ddim_timesteps"].tolist()
        np.testing.assert_array_equal(np.float32(official_respaced_alphas_cumprod(1000, a["ddim_timesteps"].tolist())), a["sample_alphas_cumprod"])
        scheduler = DDIMScheduler(timestep_spacing="official")
        scheduler.set_timesteps(50)
        assert scheduler.timesteps.tolist() == a["ddim_timesteps"].tolist()[::-1]


@pytest.mark.parametrize("name", SCENARIOS)
def test_sampler_matches_the_official_generate(name: str, official_dir: Path, checkpoint: Path, g1_models_dir: Path) -> None:
    meta, a, table = _scenario(official_dir, name)
    imported = _import(checkpoint, g1_models_dir)
    model, normalizer = imported.model, imported.normalizer
    encoder = use_table(model, table)
    inputs = set(meta["scenario"]["inputs"])
    batch, chunks, horizon = a["history_qpos_36"].shape[0], meta["chunks"], 60
    guidance = _guidance(meta)
    sampler = GuidedSampler(model, AccelerationConfig())
    history_qpos = torch.from_numpy(a["history_qpos_36"])  # (B, 10, 36)
    qpos_chunks = []
    for chunk in range(chunks):
        raw_history = features.encode(history_qpos, anchor=9)  # the release's re-canonicalized history
        if chunk == 1:
            assert np.abs(raw_history.numpy() - a["chunk1_history_features"]).max() <= TOL
        else:
            assert np.abs(raw_history.numpy() - a["history_features"]).max() <= 1e-5
        frames = slice(chunk * horizon, (chunk + 1) * horizon)
        conditions = {"history": Condition(normalizer.normalize(raw_history), torch.ones(batch, dtype=torch.bool))}
        if "text" in inputs:
            conditions["text"] = text_condition(encoder, meta["captions"], a["has_text"])
        if "audio" in inputs:
            conditions["audio"] = Condition(torch.from_numpy(a["audio_features"][:, frames]), torch.from_numpy(a["mask_has_audio"][:, frames] & a["mask_valid"][:, frames]))
        if "human" in inputs:
            conditions["human_ref"] = Condition(torch.from_numpy(a["human_motion"][:, frames]), torch.from_numpy(a["mask_has_human_motion"][:, frames] & a["mask_valid"][:, frames]))
        x_T = torch.from_numpy(a["initial_noise"][chunk])
        if chunk == 0:  # the first step's branch predictions, before guidance combines them
            t = torch.full((batch,), 999)
            off = torch.zeros(batch, dtype=torch.bool)
            null = {k: (v if k == "history" else drop(v, off)) for k, v in conditions.items()}
            with torch.no_grad():
                assert np.abs(model(x_T, t, null).numpy() - a["chunk0_step0_raw_null"]).max() <= TOL
                if "chunk0_step0_raw_cond" in a:
                    assert np.abs(model(x_T, t, conditions).numpy() - a["chunk0_step0_raw_cond"]).max() <= TOL
                # The release's per-modality branches: text (always), then audio and human when given.
                order = ["text"] + ["audio"] * ("audio" in inputs) + ["human_ref"] * ("human" in inputs)
                for index, modality in enumerate(order if meta["cfg_mode"] != "global" else []):
                    branch = {k: (v if k in ("history", modality) else drop(v, off)) for k, v in conditions.items()}
                    expected = a[f"chunk0_step0_raw_branch{index}"]
                    assert np.abs(model(x_T, t, branch).numpy() - expected).max() <= TOL, (index, modality)
        result = sampler.sample(
            conditions, guidance=guidance, num_inference_steps=50, x_T=x_T, scheduler=DDIMScheduler(timestep_spacing="official")
        )
        assert np.abs(result.x0.numpy() - a["final_features_norm"][chunk]).max() <= TOL, chunk
        raw = normalizer.denormalize(result.x0)
        assert np.abs(raw.numpy() - a["final_features"][chunk]).max() <= TOL, chunk
        qpos = features.decode(raw, history_qpos[:, -1])
        qpos_chunks.append(qpos)
        history_qpos = qpos[:, -10:]
    qpos = torch.cat(qpos_chunks, dim=1)
    assert np.abs(qpos.numpy() - a["qpos_36"]).max() <= TOL


class _TableTokenizer:
    """A tokenizer for the fixture captions: caption -> the table's ids (test-only, as the encoder)."""

    def __init__(self, encoder) -> None:
        self.encoder = encoder
        self.pad_token_id = 0

    def __call__(self, text: str, truncation: bool = True, max_length: int = 50) -> dict:
        return {"input_ids": list(self.encoder.ids(text))}


def test_pipeline_official_profile_matches(official_dir: Path, checkpoint: Path, g1_models_dir: Path, monkeypatch) -> None:
    """OMG.generate on an imported checkpoint: the official profile reproduces the release, sample by sample."""
    name = next(n for n in SCENARIOS if n.startswith("b_"))
    meta, a, table = _scenario(official_dir, name)
    imported = _import(checkpoint, g1_models_dir)
    encoder = use_table(imported.model, table)
    monkeypatch.setattr("omg_modalities.text.spec.load_tokenizer", lambda _encoder: _TableTokenizer(encoder))
    pipe = OMG(imported.model, imported.normalizer, config=imported.config, source=str(checkpoint))
    assert pipe.profile.name == "official" and pipe.seam_blend_frames == 0 and not pipe.clip_x0
    kwargs = meta["scenario"]["kwargs"]
    for sample in range(a["history_qpos_36"].shape[0]):
        motion = pipe.generate(
            history=a["history_qpos_36"][sample],
            seconds=meta["num_frames"] / 30.0,
            guidance={"text": kwargs["cfg_text_scale"], "audio": kwargs["cfg_audio_scale"]},
            text=meta["captions"][sample],
            audio=a["audio_features"][sample],
            initial_noise=a["initial_noise"][:, sample],
        )
        assert np.abs(motion.features_normalized - a["final_features_norm"][:, sample].reshape(-1, 125)).max() <= TOL
        assert np.abs(motion.qpos - a["qpos_36"][sample]).max() <= TOL
        assert motion.meta["sampling_profile"] == "official"


def test_official_profile_reproduces_the_release_noise_from_a_seed(official_dir: Path) -> None:
    """torch.manual_seed(seed); per chunk randn(B,60,125) then 49 discarded draws: our profile's stream."""
    for name in SCENARIOS:
        meta, a, _ = _scenario(official_dir, name)
        generator = torch.Generator().manual_seed(meta["scenario"]["seed"])
        batch = a["history_qpos_36"].shape[0]
        for chunk in range(meta["chunks"]):
            noise = torch.randn((batch, 60, 125), generator=generator)
            assert torch.equal(noise, torch.from_numpy(a["initial_noise"][chunk]))
            for _ in range(49):
                torch.randn((batch, 60, 125), generator=generator)
