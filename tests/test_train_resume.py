"""SIGKILL a real ``omg train`` after a checkpoint, ``--resume`` it, and get the uninterrupted run's losses bit-for-bit."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch
from test_train_batching import train_dataset_dir  # noqa: F401  (shared session fixture)

from omg_core.cli.main import main
from omg_core.model.pretrained import load_pretrained

STEPS, CHECKPOINT_EVERY = 30, 10


def _command(dataset: Path, run: Path, encoder: Path, *extra: str) -> list[str]:
    return [
        sys.executable, "-m", "omg_core.cli.main", "train",
        "--data", str(dataset), "--out", str(run),
        "--preset", "tiny", "--steps", str(STEPS), "--batch-size", "8", "--modalities", "text,human_ref",
        "--set", f"modalities.text.encoder={encoder}", "--set", "modalities.text.embed_dim=32",
        "--set", "logging.every=1",
        "--set", f"checkpoint.every={CHECKPOINT_EVERY}",
        "--set", "checkpoint.keep_last=2",
        "--set", "validation.every=12",
        "--set", "validation.max_batches=1",
        "--set", "lr_schedule.warmup_steps=5",
        "--set", "optimizer.lr=1e-3",
        *extra,
    ]


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}


def _records(run: Path) -> list[tuple]:
    out = []
    for line in (run / "metrics.jsonl").read_text().splitlines():
        record = json.loads(line)
        if record["type"] == "train":
            out.append(("train", record["step"], record["loss"], record["lr"], record["grad_norm"], record["loss_avg"]))
        elif record["type"] == "val":
            out.append(("val", record["step"], record["loss"], record["loss_null"]))
    return out


def test_sigkill_after_a_checkpoint_then_resume_matches_the_uninterrupted_run(
    tmp_path, train_dataset_dir, g1_moves_dir  # noqa: F811
):
    # bf16 autocast (the default), text (a tiny offline T5) and human_ref: the full training path
    from text_fixtures import build_tiny_t5, g1_moves_captions

    encoder = build_tiny_t5(tmp_path / "t5", g1_moves_captions(g1_moves_dir))
    killed = tmp_path / "killed"
    process = subprocess.Popen(
        _command(train_dataset_dir, killed, encoder), env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    first = killed / "checkpoints" / f"step-{CHECKPOINT_EVERY:08d}" / "state.json"
    deadline = time.monotonic() + 240
    while not first.exists():
        if process.poll() is not None:
            raise AssertionError(f"training exited early ({process.returncode}): {process.stderr.read().decode()}")
        if time.monotonic() > deadline:
            process.kill()
            raise AssertionError("no checkpoint within 240 s")
        time.sleep(0.02)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert process.returncode == -signal.SIGKILL
    assert not (killed / "final").exists(), "the run finished before it could be killed"
    logged = [record for record in _records(killed) if record[0] == "train"]
    assert CHECKPOINT_EVERY <= len(logged) < STEPS

    resumed = subprocess.run(
        _command(train_dataset_dir, killed, encoder, "--resume", "--json"),
        env=_env(), capture_output=True, text=True, check=False,
    )
    assert resumed.returncode == 0, resumed.stderr
    summary = json.loads(resumed.stdout)
    assert summary["steps"] == STEPS and summary["resumed_from"] >= CHECKPOINT_EVERY

    # the uninterrupted reference runs in this process (one thread, as the subprocesses): same code, no start-up
    straight = tmp_path / "straight"
    assert torch.get_num_threads() == 1
    assert main(_command(train_dataset_dir, straight, encoder)[3:]) == 0

    assert _records(killed) == _records(straight)  # every train and val record, bit-for-bit
    assert len(_records(straight)) == STEPS + 3  # val at 12, 24 and the end
    a, _, _ = load_pretrained(killed)
    b, _, _ = load_pretrained(straight)
    for (name, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(x, y), name
    kept = sorted(path.name for path in (killed / "checkpoints").iterdir())
    assert kept == [f"step-{STEPS - CHECKPOINT_EVERY:08d}", f"step-{STEPS:08d}"]  # keep_last=2, no partials left
