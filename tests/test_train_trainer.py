"""The Trainer in-process on real g1-moves windows: run layout, randomness, accumulation, precision, EMA,
validation, resume, and fine-tuning (zero-init identity, frozen backbone)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from test_train_batching import train_dataset_dir  # noqa: F401  (shared session fixture)

from omg_core.errors import CheckpointError, ConfigError
from omg_core.model import Condition
from omg_core.model.pretrained import load_pretrained
from omg_core.train import (
    TrainConfig,
    Trainer,
    list_checkpoints,
    load_training_checkpoint,
    prepare_finetune,
)
from omg_core.train.precision import Float32Attention


def tiny_config(dataset: Path, **sets: object) -> TrainConfig:
    """A tiny, fast, fp32 run on the shared dataset; ``sets`` are dotted overrides."""
    base = {
        "preset": "tiny",
        "steps": 4,
        "batch_size": 4,
        "precision": "fp32",
        "data.path": str(dataset),
        "logging.every": 1,
        "checkpoint.every": 2,
        "checkpoint.keep_last": 2,
        "validation.every": 100,
        "validation.max_batches": 1,
        "lr_schedule.warmup_steps": 2,
        "optimizer.lr": 1e-3,
    }
    base.update({key.replace("__", "."): value for key, value in sets.items()})
    return TrainConfig.load(None, overrides=base)


def train_records(run: Path, kind: str = "train") -> list[dict]:
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return [record for record in map(json.loads, lines) if record["type"] == kind]


def pico_proxy(batch: dict) -> dict:
    """Pico keypoints derived from the window's own motion (G1 proxy devices, canonicalized by the anchor)."""
    from omg_modalities.pico import g1_proxy_pico_keypoints, pico_features

    qpos = batch["qpos"][:, 10:].double()  # (B, 60, 36) future frames
    positions, quaternions = g1_proxy_pico_keypoints(qpos)  # (B, 60, 3, 3), (B, 60, 3, 4)
    features = pico_features(positions, quaternions, batch["anchor_qpos"].double()).float()  # (B, 60, 18)
    return {**batch, "pico": features, "pico_mask": torch.ones(features.shape[:2], dtype=torch.bool)}


@pytest.fixture(scope="module")
def base_run(tmp_path_factory, train_dataset_dir) -> Path:  # noqa: F811
    """A finished tiny run (no modalities) the fine-tuning tests start from."""
    run = tmp_path_factory.mktemp("base") / "run"
    Trainer(tiny_config(train_dataset_dir, steps=3, **{"validation.every": 3}), run).fit()
    return run


# --------------------------------------------------------------------------- run layout


def test_run_directory_layout_metrics_and_export(base_run, train_dataset_dir):  # noqa: F811
    run = base_run
    model, normalizer, config = load_pretrained(run)  # through the top-level links
    again, _, _ = load_pretrained(run / "final")
    assert normalizer is not None and config.preset == "tiny"
    for (name, a), (_, b) in zip(model.state_dict().items(), again.state_dict().items()):
        assert torch.equal(a, b), name
    assert [step for step, _ in list_checkpoints(run)] == [2, 3]  # every 2 steps + the end, last 2 kept
    checkpoint = load_training_checkpoint(run / "checkpoints" / "step-00000003")
    assert checkpoint.step == 3 and checkpoint.state["data"]["position"] == 3
    checkpoint_model, _, _ = load_pretrained(checkpoint.model_dir)
    for (name, a), (_, b) in zip(model.state_dict().items(), checkpoint_model.state_dict().items()):
        assert torch.equal(a, b), name
    records = train_records(run)
    assert [r["step"] for r in records] == [1, 2, 3]
    assert [r["lr"] for r in records[:2]] == pytest.approx([5e-4, 1e-3])  # warm-up over 2 steps
    assert all(r["loss"] > 0 and r["grad_norm"] > 0 for r in records)
    val = train_records(run, "val")
    assert len(val) == 1 and val[0]["step"] == 3 and val[0]["samples"] == 4 and "loss_null" not in val[0]
    saved = TrainConfig.model_validate_json((run / "train_config.json").read_text())
    assert saved.data.path == str(train_dataset_dir)


def test_existing_run_needs_resume_and_resume_refuses_changed_batches(base_run, train_dataset_dir):  # noqa: F811
    with pytest.raises(ConfigError, match="already holds a training run"):
        Trainer(tiny_config(train_dataset_dir, steps=3), base_run)
    with pytest.raises(ConfigError, match=r"batch_size: 4 -> 8"):
        Trainer(tiny_config(train_dataset_dir, steps=3, batch_size=8), base_run, resume=True).fit()


# --------------------------------------------------------------------------- randomness


def test_modality_dropout_follows_each_plugin_config(tmp_path, train_dataset_dir):  # noqa: F811
    config = tiny_config(train_dataset_dir, modalities={"audio": {}, "human_ref": {}, "pico": {"dropout": 0.7}})
    trainer = Trainer(config, tmp_path / "run")
    total = 4000  # seeded draws: the rates below are fixed numbers, within ~3 standard errors of p
    _, _, keep = trainer.draw(total, torch.arange(total), 0, 0)
    rates = {name: 1 - kept.float().mean().item() for name, kept in keep.items()}
    assert rates["audio"] == pytest.approx(0.1, abs=0.015)  # paper: audio 0.1
    assert rates["human_ref"] == pytest.approx(0.5, abs=0.025)  # paper: human reference 0.5
    assert rates["pico"] == pytest.approx(0.7, abs=0.025)  # overridden in the run config
    # the same step draws the same values; draws are per sample, independent of the rows asked for
    t1, n1, k1 = trainer.draw(8, torch.arange(8), 0, 5)
    t2, n2, k2 = trainer.draw(8, torch.tensor([1, 3, 5, 7]), 0, 5)
    assert torch.equal(t1[1::2], t2) and torch.equal(n1[1::2], n2) and torch.equal(k1["pico"][1::2], k2["pico"])
    t3, _, _ = trainer.draw(8, torch.arange(8), 0, 6)
    assert not torch.equal(t1, t3)


def test_gradient_accumulation_equals_the_larger_batch(tmp_path, train_dataset_dir):  # noqa: F811
    grads = []
    for name, sets in (("big", {"batch_size": 8}), ("accum", {"batch_size": 4, "grad_accum": 2})):
        trainer = Trainer(tiny_config(train_dataset_dir, steps=1, modalities=["human_ref"], **sets), tmp_path / name)
        trainer.fit()
        grads.append({n: p.grad.clone() for n, p in trainer.model.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys() and len(grads[0]) > 10
    for name in grads[0]:
        torch.testing.assert_close(grads[1][name], grads[0][name], atol=1e-6, rtol=1e-5, msg=name)
    assert train_records(tmp_path / "accum")[0]["loss"] == pytest.approx(train_records(tmp_path / "big")[0]["loss"])


# --------------------------------------------------------------------------- precision


def test_fp32_attention_mode_runs_the_attention_core_in_fp32():
    generator = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 4, 60, 16, generator=generator).bfloat16() for _ in range(3))
    bias = torch.zeros(2, 1, 1, 60).bfloat16()
    expected = F.scaled_dot_product_attention(q.float(), k.float(), v.float(), attn_mask=bias.float()).bfloat16()
    with torch.autocast("cpu", dtype=torch.bfloat16), Float32Attention():
        kept = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
        projected = torch.nn.functional.linear(q.float(), torch.ones(16, 16))  # other ops stay under autocast
    assert kept.dtype == torch.bfloat16 and torch.equal(kept, expected)
    assert projected.dtype == torch.bfloat16


def test_bf16_training_with_fp32_attention_is_finite_and_learns(tmp_path, train_dataset_dir):  # noqa: F811
    config = tiny_config(train_dataset_dir, steps=12, precision="bf16", batch_size=8, **{"checkpoint.every": 100})
    trainer = Trainer(config, tmp_path / "run")
    assert trainer.fp32_attention  # auto: on CPU
    trainer.fit()
    losses = [r["loss"] for r in train_records(tmp_path / "run")]
    assert all(torch.isfinite(torch.tensor(losses)))
    assert sum(losses[-4:]) / 4 < sum(losses[:4]) / 4


# --------------------------------------------------------------------------- EMA and validation


def test_ema_weights_are_exported_and_validation_reports_the_null_branch(tmp_path, train_dataset_dir):  # noqa: F811
    config = tiny_config(
        train_dataset_dir, steps=3, modalities=["human_ref"], **{"ema.enabled": True, "ema.decay": 0.5,
                                                                  "validation.every": 3}
    )
    trainer = Trainer(config, tmp_path / "run")
    trainer.fit()
    exported, _, _ = load_pretrained(tmp_path / "run")
    raw, _, _ = load_pretrained(tmp_path / "run" / "checkpoints" / "step-00000003" / "model")
    name = "backbone.output_proj.weight"
    assert torch.allclose(exported.state_dict()[name], trainer.ema.shadow[name])
    assert not torch.allclose(exported.state_dict()[name], raw.state_dict()[name])
    assert torch.equal(raw.state_dict()[name], trainer.model.state_dict()[name])  # live weights untouched
    val = train_records(tmp_path / "run", "val")[-1]
    assert val["loss"] > 0 and val["loss_null"] > 0


# --------------------------------------------------------------------------- resume


class _Crash(Exception):
    pass


def test_crash_then_resume_replays_the_uninterrupted_run(tmp_path, train_dataset_dir):  # noqa: F811
    config = tiny_config(train_dataset_dir, steps=6, modalities=["human_ref"], **{"checkpoint.every": 3})
    Trainer(config, tmp_path / "straight").fit()

    calls = {"n": 0}

    def crash_after_step_four(batch: dict) -> dict:
        calls["n"] += 1
        if calls["n"] > 1 + 4:  # the first call is the startup probe; then one call per step
            raise _Crash
        return batch

    with pytest.raises(_Crash):
        Trainer(config, tmp_path / "crashed", batch_transform=crash_after_step_four).fit()
    assert [r["step"] for r in train_records(tmp_path / "crashed")] == [1, 2, 3, 4]
    result = Trainer(config, tmp_path / "crashed", resume=True).fit()
    assert result.resumed_from == 3
    fields = ("step", "loss", "loss_avg", "lr", "grad_norm", "samples")
    straight = [tuple(r[f] for f in fields) for r in train_records(tmp_path / "straight")]
    resumed = [tuple(r[f] for f in fields) for r in train_records(tmp_path / "crashed")]
    assert resumed == straight  # bit-for-bit
    a, _, _ = load_pretrained(tmp_path / "straight")
    b, _, _ = load_pretrained(tmp_path / "crashed")
    for (name, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(x, y), name


# --------------------------------------------------------------------------- fine-tuning


def test_added_modality_leaves_the_pretrained_output_unchanged(base_run, train_dataset_dir):  # noqa: F811
    from omg_core.data import WindowDataset
    from omg_core.train.batching import ConditionBuilder

    base, _, _ = load_pretrained(base_run)
    setup = prepare_finetune(base_run, "pico")
    assert setup.added and setup.model.modality_names == ["pico"]
    batch = pico_proxy(WindowDataset(train_dataset_dir).get_batch(list(range(0, 64, 8))))
    conditions, future = ConditionBuilder(setup.model)(batch, torch.device("cpu"))
    assert conditions["pico"].mask.all() and conditions["pico"].value.abs().sum() > 0
    t = torch.randint(0, 1000, (8,), generator=torch.Generator().manual_seed(0))
    noisy = future + torch.randn(future.shape, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        before = base(noisy, t, {"history": conditions["history"]})
        after = setup.model.eval()(noisy, t, conditions)
    assert torch.equal(after, before)


def test_finetune_trains_pico_with_a_frozen_backbone_and_saves_it(tmp_path, base_run, train_dataset_dir):  # noqa: F811
    config = tiny_config(
        train_dataset_dir, steps=2, finetune={"base": str(base_run), "modality": "pico", "freeze_backbone": True}
    )
    base, _, _ = load_pretrained(base_run)
    trainer = Trainer(config, tmp_path / "ft", batch_transform=pico_proxy)
    adapter_before = {n: p.detach().clone() for n, p in trainer.model.modality_modules["pico"].named_parameters()}
    result = trainer.fit()
    assert result.extra["finetune"]["step0_max_abs_change"] == 0.0
    assert all(not p.requires_grad and p.grad is None for p in trainer.model.backbone.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in trainer.model.modality_modules["pico"].parameters())
    tuned, _, checkpoint = load_pretrained(tmp_path / "ft")
    assert tuned.modality_names == ["pico"] and checkpoint.preset == "tiny"
    for (name, a), (_, b) in zip(base.backbone.state_dict().items(), tuned.backbone.state_dict().items()):
        assert torch.equal(a, b), f"frozen backbone changed: {name}"
    after = dict(tuned.modality_modules["pico"].named_parameters())
    assert any(not torch.equal(adapter_before[n], after[n]) for n in adapter_before)
    assert trainer.trainable_parameters == sum(p.numel() for p in tuned.modality_modules["pico"].parameters())


def test_full_finetune_updates_the_backbone_and_continues_an_existing_modality(tmp_path, base_run, train_dataset_dir):  # noqa: F811
    config = tiny_config(train_dataset_dir, steps=1, finetune={"base": str(base_run), "modality": "pico"})
    Trainer(config, tmp_path / "ft", batch_transform=pico_proxy).fit()
    base, _, _ = load_pretrained(base_run)
    tuned, _, _ = load_pretrained(tmp_path / "ft")
    assert not torch.equal(base.backbone.output_proj.weight, tuned.backbone.output_proj.weight)
    again = prepare_finetune(tmp_path / "ft", "pico", modality_overrides={"dropout": 0.2})
    assert not again.added and again.model.modality_configs["pico"].dropout == 0.2
    for (name, a), (_, b) in zip(tuned.state_dict().items(), again.model.state_dict().items()):
        assert torch.equal(a, b), name
    with pytest.raises(ConfigError, match="change the shape"):
        prepare_finetune(tmp_path / "ft", "pico", modality_overrides={"encoder_dim": 8})


def test_finetune_needs_the_modality_in_the_data(tmp_path, base_run, train_dataset_dir):  # noqa: F811
    config = tiny_config(train_dataset_dir, finetune={"base": str(base_run), "modality": "audio"})
    with pytest.raises(ConfigError, match=r"training batches have no 'audio'"):
        Trainer(config, tmp_path / "ft").fit()
    with pytest.raises(CheckpointError, match="--from"):
        prepare_finetune(tmp_path / "nowhere", "pico")


def test_fraction_keeps_the_papers_slices(tmp_path, train_dataset_dir):  # noqa: F811
    from omg_core.data import WindowDataset, fraction_subset

    trainer = Trainer(tiny_config(train_dataset_dir, **{"data.fraction": 0.1}), tmp_path / "run")
    expected = fraction_subset(WindowDataset(train_dataset_dir), 0.1, 0)
    assert len(trainer.train_dataset) == len(expected) < len(WindowDataset(train_dataset_dir)) // 10 + 1
    assert list(trainer.train_dataset.indices) == expected.tolist()
    shutil.rmtree(tmp_path / "run", ignore_errors=True)


def test_history_noise_augments_only_the_training_history(tmp_path, train_dataset_dir):  # noqa: F811
    from omg_core.diffusion import HISTORY_KEY

    clean = Trainer(tiny_config(train_dataset_dir, modalities={"human_ref": {}}), tmp_path / "clean")
    noisy = Trainer(tiny_config(train_dataset_dir, modalities={"human_ref": {}}, history_noise=0.5), tmp_path / "noisy")
    history = Condition(torch.zeros(4, 10, 125), torch.ones(4, dtype=torch.bool))
    rows = torch.arange(4)
    first = noisy._noisy_history(history, 4, rows, step=3)
    assert torch.equal(first.value, noisy._noisy_history(history, 4, rows, step=3).value)  # resume-safe
    assert not torch.equal(first.value, noisy._noisy_history(history, 4, rows, step=4).value)
    per_sample_std = first.value.flatten(1).std(dim=1)  # [4]: each sample's own noise level, at most 0.5
    assert bool((per_sample_std < 0.55).all()) and float(per_sample_std.max()) > 0.05
    assert torch.equal(first.mask, history.mask)
    # the second half of a 8-sample step is what rank 1 of 2 sees: the same numbers as in the whole batch
    whole = noisy._noisy_history(Condition(torch.zeros(8, 10, 125), torch.ones(8, dtype=torch.bool)), 8,
                                 torch.arange(8), step=3)
    half = noisy._noisy_history(history, 8, torch.arange(4, 8), step=3)
    assert torch.equal(whole.value[4:], half.value)
    # the diffusion draws do not move, and neither does validation (clean history)
    for a, b in zip(clean.draw(4, rows, 0, 3), noisy.draw(4, rows, 0, 3)):
        if isinstance(a, dict):
            assert all(torch.equal(a[k], b[k]) for k in a)
        else:
            assert torch.equal(a, b)
    noisy.model.load_state_dict(clean.model.state_dict())
    assert clean.validate() == noisy.validate()
    with pytest.raises(ConfigError, match="history_noise"):
        tiny_config(train_dataset_dir, history_noise=-0.1)
    assert HISTORY_KEY == "history"
