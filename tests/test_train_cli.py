"""``omg train`` and ``omg finetune`` in-process: options, config precedence, JSON output, errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from test_train_batching import train_dataset_dir  # noqa: F401  (shared session fixture)

from omg_core.cli.main import main
from omg_core.model.pretrained import load_pretrained
from omg_core.train import TrainConfig

FAST = [
    "--set", "precision=fp32", "--set", "logging.every=1", "--set", "validation.max_batches=1",
    "--set", "lr_schedule.warmup_steps=1", "--set", "checkpoint.every=100",
]


def _train(capsys, *args: str) -> tuple[int, str, str]:
    code = main(["train", *args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.fixture(scope="module")
def pretrained_run(tmp_path_factory, train_dataset_dir) -> Path:  # noqa: F811
    run = tmp_path_factory.mktemp("cli") / "base"
    assert main(["train", "--data", str(train_dataset_dir), "--out", str(run), "--preset", "tiny", "--steps", "2",
                 "--batch-size", "4", *FAST]) == 0
    return run


def test_train_prints_json_and_writes_a_loadable_run(tmp_path, capsys, train_dataset_dir):  # noqa: F811
    run = tmp_path / "run"
    code, out, _ = _train(
        capsys, "--data", str(train_dataset_dir), "--out", str(run), "--preset", "tiny", "--steps", "3",
        "--batch-size", "4", "--modalities", "human_ref", "--lr", "2e-4", "--seed", "3", "--json", *FAST,
    )
    assert code == 0
    summary = json.loads(out)
    assert summary["steps"] == 3 and summary["samples"] == 12 and summary["world_size"] == 1
    assert summary["val_loss"] > 0 and summary["val_loss_null"] > 0 and summary["final_loss"] > 0
    model, normalizer, checkpoint = load_pretrained(run)
    assert model.modality_names == ["human_ref"] and normalizer is not None
    assert checkpoint.metadata["training"]["steps"] == 3
    config = TrainConfig.model_validate_json((run / "train_config.json").read_text())
    assert (config.optimizer.lr, config.seed, config.preset) == (2e-4, 3, "tiny")


def test_config_file_then_options_then_set(tmp_path, capsys, train_dataset_dir):  # noqa: F811
    config_file = tmp_path / "run.yaml"
    config_file.write_text(
        "preset: tiny\nsteps: 50\nbatch_size: 4\nprecision: fp32\n"
        "modalities:\n  human_ref: {dropout: 0.25}\n  audio: {}\n"
        "checkpoint: {every: 100}\nvalidation: {max_batches: 1}\n"
    )
    run = tmp_path / "run"
    code, out, _ = _train(
        capsys, "--config", str(config_file), "--data", str(train_dataset_dir), "--out", str(run),
        "--steps", "2", "--modalities", "human_ref", "--set", "steps=1", "--json",
    )
    assert code == 0 and json.loads(out)["steps"] == 1  # --set beats --steps beats the file
    config = TrainConfig.model_validate_json((run / "train_config.json").read_text())
    assert config.modalities == {"human_ref": {"dropout": 0.25}}  # --modalities picks, the file configures
    model, _, _ = load_pretrained(run)
    assert model.modality_configs["human_ref"].dropout == 0.25


def test_finetune_adds_a_modality_with_a_fraction_and_frozen_backbone(tmp_path, capsys, pretrained_run, train_dataset_dir):  # noqa: F811
    run = tmp_path / "ft"
    code = main([
        "finetune", "--modality", "human_ref", "--from", str(pretrained_run), "--data", str(train_dataset_dir),
        "--out", str(run), "--fraction", "0.5", "--freeze-backbone", "--steps", "2", "--batch-size", "4",
        "--json", *FAST,
    ])
    out = capsys.readouterr().out
    assert code == 0
    summary = json.loads(out)
    info = summary["extra"]["finetune"]
    assert info["modality"] == "human_ref" and info["added"] and info["freeze_backbone"]
    assert info["step0_max_abs_change"] == 0.0
    base, _, _ = load_pretrained(pretrained_run)
    tuned, _, _ = load_pretrained(run)
    assert tuned.modality_names == ["human_ref"]
    assert summary["trainable_parameters"] == sum(p.numel() for p in tuned.modality_modules["human_ref"].parameters())
    for (name, a), (_, b) in zip(base.backbone.state_dict().items(), tuned.backbone.state_dict().items()):
        assert torch.equal(a, b), name
    config = TrainConfig.model_validate_json((run / "train_config.json").read_text())
    assert config.data.fraction == 0.5 and config.finetune.base == str(pretrained_run)


def test_errors_are_one_line_messages(tmp_path, capsys, pretrained_run, train_dataset_dir):  # noqa: F811
    code, _, err = _train(capsys, "--data", str(train_dataset_dir), "--out", str(pretrained_run), "--preset", "tiny")
    assert code == 2 and "already holds a training run; pass --resume" in err
    code, _, err = _train(capsys, "--out", str(tmp_path / "x"), "--preset", "tiny")
    assert code == 2 and "no training data" in err
    code, _, err = _train(capsys, "--data", str(train_dataset_dir), "--out", str(tmp_path / "x"), "--set", "lr=1")
    assert code == 2 and "lr: Extra inputs are not permitted" in err
    code, _, err = _train(
        capsys, "--data", str(train_dataset_dir), "--out", str(tmp_path / "x"), "--modalities", "smell"
    )
    assert code == 2 and "smell" in err
    # audio cannot be derived from motion (pico can: its G1 proxy devices), so only its null branch would train
    code = main(["finetune", "--modality", "audio", "--from", str(pretrained_run), "--data", str(train_dataset_dir),
                 "--out", str(tmp_path / "ft"), "--steps", "1", "--batch-size", "4", *FAST])
    err = capsys.readouterr().err
    assert code == 2 and "training batches have no 'audio'" in err


def test_help_lists_the_options(capsys):
    assert main(["train", "--help"]) == 0
    text = capsys.readouterr().out
    for option in ("--data", "--out", "--preset", "--steps", "--modalities", "--batch-size", "--lr", "--config",
                   "--set", "--resume", "--json"):
        assert option in text
    assert main(["finetune", "--help"]) == 0
    text = capsys.readouterr().out
    for option in ("--modality", "--from", "--fraction", "--freeze-backbone"):
        assert option in text


def test_resume_needs_only_the_run_directory(tmp_path, capsys, train_dataset_dir):  # noqa: F811
    run = tmp_path / "run"
    assert main(["train", "--data", str(train_dataset_dir), "--out", str(run), "--preset", "tiny", "--steps", "2",
                 "--batch-size", "4", "--modalities", "human_ref", *FAST]) == 0
    capsys.readouterr()
    code, out, _ = _train(capsys, "--out", str(run), "--resume", "--steps", "3", "--json")  # the rest: the saved config
    assert code == 0
    summary = json.loads(out)
    assert summary["resumed_from"] == 2 and summary["steps"] == 3
    model, _, _ = load_pretrained(run)
    assert model.modality_names == ["human_ref"]
