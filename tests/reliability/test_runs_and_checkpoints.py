"""One writer per run; resume only on the run's own data; damaged checkpoints fall back (issue 21)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest
import torch
from conftest import TRAIN_ARGS, assert_user_error, build_args, copy_clips, flip_bit, omg_command, omg_env


def _config(data: Path, steps: int, **extra):
    from omg_core.train.config import TrainConfig

    return TrainConfig.from_dict(
        {
            "preset": "tiny",
            "steps": steps,
            "batch_size": 4,
            "precision": "fp32",
            "data": {"path": str(data)},
            "checkpoint": {"every": 2, "keep_last": 3},
            "logging": {"progress": False, "every": 1},
            "validation": {"max_batches": 1, "every": 1000},
            "lr_schedule": {"warmup_steps": 2},
            **extra,
        }
    )


def _weights(run: Path) -> dict[str, torch.Tensor]:
    from omg_core.model.pretrained import load_pretrained

    model, _, _ = load_pretrained(run)
    return model.state_dict()


def _equal(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def straight(tmp_path_factory, rel_dataset) -> Path:
    """A 6-step run with EMA, checkpoints at 2, 4, 6: the reference the resumed runs must equal."""
    from omg_core.train.trainer import Trainer

    run = tmp_path_factory.mktemp("straight") / "run"
    Trainer(_config(rel_dataset, 6, ema={"enabled": True, "decay": 0.9}), run).fit()
    return run


def _resumed_from_damage(straight: Path, tmp_path: Path, rel_dataset: Path, damage) -> tuple[Path, list[str]]:
    from omg_core.train.trainer import Trainer

    run = tmp_path / "run"
    shutil.copytree(straight, run, symlinks=True)
    shutil.rmtree(run / "checkpoints" / "step-00000006")  # as if killed after the checkpoint of step 4
    shutil.rmtree(run / "final")
    damage(run / "checkpoints" / "step-00000004")
    notices: list[str] = []
    trainer = Trainer(_config(rel_dataset, 6, ema={"enabled": True, "decay": 0.9}), run, resume=True)
    trainer.notice = notices.append  # type: ignore[method-assign]
    result = trainer.fit()
    assert result.resumed_from == 2
    return run, notices


def test_bit_flipped_ema_falls_back_to_the_previous_checkpoint_bit_exactly(straight, tmp_path, rel_dataset):
    run, notices = _resumed_from_damage(
        straight, tmp_path, rel_dataset, lambda checkpoint: flip_bit(checkpoint / "ema.safetensors")
    )
    assert any("step-00000004 is damaged" in n and "ema.safetensors" in n for n in notices), notices
    assert any("resuming from step-00000002" in n for n in notices), notices
    damaged = [p.name for p in (run / "checkpoints").iterdir() if ".damaged-" in p.name]
    assert len(damaged) == 1  # kept aside, not deleted
    assert _equal(_weights(run), _weights(straight))  # the fallback run replays the lost steps exactly


def test_truncated_latest_weights_fall_back(straight, tmp_path, rel_dataset):
    def truncate(checkpoint: Path) -> None:
        weights = checkpoint / "model" / "model.safetensors"
        weights.write_bytes(weights.read_bytes()[:1000])

    run, notices = _resumed_from_damage(straight, tmp_path, rel_dataset, truncate)
    assert any("model.safetensors" in n for n in notices)
    assert _equal(_weights(run), _weights(straight))


def test_every_checkpoint_damaged_is_a_clear_error(cli, straight, tmp_path, rel_dataset):
    run = tmp_path / "run"
    shutil.copytree(straight, run, symlinks=True)
    for checkpoint in (run / "checkpoints").iterdir():
        flip_bit(checkpoint / "optimizer.safetensors")
    code, _, err = cli("train", "--data", rel_dataset, "--out", run, "--resume", *TRAIN_ARGS, "--steps", "8",
                       "--set", "ema.enabled=true", "--set", "ema.decay=0.9", "--set", "checkpoint.every=2",
                       "--set", "checkpoint.keep_last=3", "--set", "lr_schedule.warmup_steps=2",
                       "--set", "logging.every=1", "--set", "validation.every=1000")
    assert_user_error(code, err, "every checkpoint is damaged")


def test_a_bit_flipped_export_does_not_load(straight, tmp_path):
    from omg_core.errors import CheckpointCorruptError
    from omg_core.model.pretrained import load_pretrained

    export = tmp_path / "final"
    shutil.copytree(straight / "final", export)
    flip_bit(export / "model.safetensors", offset_from_end=8)
    with pytest.raises(CheckpointCorruptError, match="model.safetensors: content differs from its hash"):
        load_pretrained(export)


def test_two_trainings_of_one_run_directory_cannot_run_at_once(cli, tmp_path, rel_dataset):
    run = tmp_path / "run"
    first = subprocess.Popen(
        omg_command("train", "--data", rel_dataset, "--out", run, *TRAIN_ARGS, "--steps", "100000"),
        env=omg_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 120
        while not (run / "train_config.json").exists():  # written under the lock
            assert first.poll() is None, first.stderr.read().decode()
            assert time.monotonic() < deadline, "the first run never started"
            time.sleep(0.05)
        code, _, err = cli("train", "--data", rel_dataset, "--out", run, *TRAIN_ARGS, "--steps", "4")
        assert_user_error(code, err, "another omg process is writing this training run")
        code, _, err = cli("train", "--data", rel_dataset, "--out", run, *TRAIN_ARGS, "--steps", "4", "--resume")
        assert_user_error(code, err, "another omg process")
    finally:
        os.kill(first.pid, signal.SIGKILL)  # the lock goes with the process
        first.wait()
    code, _, err = cli("train", "--data", rel_dataset, "--out", run, *TRAIN_ARGS, "--steps", "2", "--resume")
    assert code == 0, err


def test_a_build_of_the_same_dataset_cannot_run_twice_and_a_killed_one_frees_it(cli, tmp_path, rel_source,
                                                                                 g1_moves_dir):
    out = tmp_path / "ds"
    (tmp_path / "ds.partial").mkdir()
    holder = subprocess.Popen(
        [*omg_command()[:1], "-c",
         "import sys,time; from omg_core.locking import DirectoryLock; "
         f"lock = DirectoryLock({str(tmp_path / 'ds.partial')!r}).acquire(); print('held', flush=True); "
         "time.sleep(120)"],
        env=omg_env(), stdout=subprocess.PIPE, text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        code, _, err = cli(*build_args(rel_source, out, g1_moves_dir))
        assert_user_error(code, err, "another omg process is writing this dataset build")
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait()
    assert cli(*build_args(rel_source, out, g1_moves_dir))[0] == 0


def test_resume_on_other_data_is_refused_unless_forced(cli, tmp_path, rel_source, g1_moves_dir):
    data, run = tmp_path / "ds", tmp_path / "run"
    assert cli(*build_args(rel_source, data, g1_moves_dir))[0] == 0
    args = ("train", "--data", data, "--out", run, *TRAIN_ARGS, "--set", "checkpoint.every=2")
    assert cli(*args, "--steps", "2")[0] == 0
    other = copy_clips(g1_moves_dir, tmp_path / "other", ("M_ShortMove16", "B_HandsUp", "M_ShortMove14"))
    assert cli(*build_args(other, data, g1_moves_dir, "--overwrite"))[0] == 0  # same path, other content
    code, _, err = cli(*args, "--steps", "4", "--resume")
    assert_user_error(code, err, "--resume on other data", "the dataset changed", "--force-resume")
    code, _, err = cli(*args, "--steps", "4", "--force-resume")
    assert code == 0, err
    assert "--force-resume: continuing although the dataset changed" in err
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    forced = [r for r in records if r["type"] == "force_resume"]
    assert len(forced) == 1 and forced[0]["step"] == 2 and "dataset changed" in forced[0]["differences"][0]
