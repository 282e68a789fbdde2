"""torchrun DDP on 2 CPU processes (gloo) computes the gradients of one process with the same global batch."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from test_train_batching import train_dataset_dir  # noqa: F401  (shared session fixture)

from omg_core.model.pretrained import load_pretrained

# Trains 2 steps and saves the last step's gradients (rank 0: after DDP's all-reduce, the global mean).
SCRIPT = textwrap.dedent(
    """
    import sys
    import torch
    from safetensors.torch import save_file
    from omg_core.train import TrainConfig, Trainer

    dataset, run, batch_size, out = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
    config = TrainConfig.load(None, overrides={
        "preset": "tiny", "steps": 2, "batch_size": batch_size, "precision": "fp32", "data.path": dataset,
        "modalities": {"human_ref": {}}, "logging.every": 1, "validation.every": 2, "validation.max_batches": 2,
        "lr_schedule.warmup_steps": 1, "optimizer.lr": 1e-3,
    })
    trainer = Trainer(config, run)
    rank, world = trainer.ctx.rank, trainer.ctx.world_size
    trainer.fit()
    if rank == 0:
        grads = {name: p.grad.contiguous() for name, p in trainer.model.named_parameters() if p.grad is not None}
        save_file(grads, out, metadata={"world_size": str(world)})
    """
)


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _records(run: Path, kind: str) -> list[dict]:
    return [r for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines()) if r["type"] == kind]


def _run(command: list[str]) -> subprocess.CompletedProcess:
    result = subprocess.run(command, env=_env(), capture_output=True, text=True, timeout=600, check=False)
    assert result.returncode == 0, f"{' '.join(command)}\n{result.stdout}\n{result.stderr}"
    return result


def test_two_process_ddp_matches_one_process_with_the_same_global_batch(tmp_path, train_dataset_dir):  # noqa: F811
    script = tmp_path / "train_and_dump.py"
    script.write_text(SCRIPT)
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]

    _run([sys.executable, str(script), str(train_dataset_dir), str(tmp_path / "one"), "8", str(tmp_path / "one.st")])
    _run([*torchrun, str(script), str(train_dataset_dir), str(tmp_path / "two"), "4", str(tmp_path / "two.st")])

    single, ddp = load_file(tmp_path / "one.st"), load_file(tmp_path / "two.st")
    assert single.keys() == ddp.keys() and len(single) > 10
    assert any(name.startswith("modality_modules.human_ref") for name in single)
    worst = max((single[name] - ddp[name]).abs().max().item() for name in single)
    assert worst <= 1e-6, f"largest gradient difference {worst:.3g}"
    print(f"largest |grad(1 process, batch 8) - grad(2 processes, batch 4)| = {worst:.3g}")
    for kind in ("train", "val"):
        a, b = _records(tmp_path / "one", kind), _records(tmp_path / "two", kind)
        assert [r["step"] for r in a] == [r["step"] for r in b]
        for x, y in zip(a, b):
            assert abs(x["loss"] - y["loss"]) <= 1e-6 * max(1.0, abs(x["loss"]))
    assert _records(tmp_path / "two", "val")[0]["samples"] == 16  # 2 batches x 4 x 2 ranks


@pytest.mark.slow
def test_omg_train_under_torchrun_matches_the_trainer_run(tmp_path, train_dataset_dir):  # noqa: F811
    script = tmp_path / "train_and_dump.py"
    script.write_text(SCRIPT)
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    _run([*torchrun, str(script), str(train_dataset_dir), str(tmp_path / "two"), "4", str(tmp_path / "two.st")])
    # the same run through `torchrun -m omg_core.cli.main train`: rank 0 alone reports
    cli = _run([
        *torchrun, "-m", "omg_core.cli.main", "train", "--data", str(train_dataset_dir), "--out", str(tmp_path / "cli"),
        "--preset", "tiny", "--steps", "2", "--batch-size", "4", "--modalities", "human_ref", "--json",
        "--set", "precision=fp32", "--set", "logging.every=1", "--set", "validation.every=2",
        "--set", "validation.max_batches=2", "--set", "lr_schedule.warmup_steps=1", "--set", "optimizer.lr=1e-3",
    ])
    summary = json.loads(cli.stdout)  # one JSON document: only rank 0 prints
    assert summary["world_size"] == 2 and summary["steps"] == 2 and summary["samples"] == 16
    assert [r["loss"] for r in _records(tmp_path / "cli", "train")] == [r["loss"] for r in _records(tmp_path / "two", "train")]
    model, _, _ = load_pretrained(tmp_path / "cli")
    reference, _, _ = load_pretrained(tmp_path / "two")
    for (name, x), (_, y) in zip(model.state_dict().items(), reference.state_dict().items()):
        assert torch.equal(x, y), name
