"""Training throughput: samples/s of the Trainer for the tiny and S presets, 1 vs 2 DDP processes.

    python benchmarks/train.py [--data DATASET] [--presets tiny,S] [--processes 1,2]
                               [--batch-size 32] [--steps 8] [--warmup 3] [--json]

Every configuration runs the real ``omg_core.train.Trainer`` on real g1-moves
windows in a fresh process (``torch.distributed.run --standalone`` for more
than one), and reports the median step time over the steps after
``--warmup``. ``--batch-size`` is per process, so N processes train a global
batch N times larger; threads per process default to cores / processes.
For S on one process it also compares the precisions: bf16 autocast with
the attention core in fp32 (the CPU default), plain bf16 autocast, fp32.

Without ``--data`` a small dataset is built from four g1-moves clips in a
temporary directory. Numbers are printed, not asserted: shared hosts are
noisy (2-3x swings), so compare ratios measured in one invocation.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("OMG_SHARED", REPO.parent / "shared"))
G1_MOVES = SHARED / "data" / "g1-moves"
CLIPS = ("M_ShortMove14", "M_ShortMove15", "B_HandsUp", "M_ShortMove16", "M_ShortMove12", "M_ShortMove13")


def _build_dataset(root: Path) -> Path:
    from omg_core.data import BuildOptions, build_dataset

    source = root / "g1-moves"
    source.mkdir(parents=True)
    for clip in CLIPS:
        os.symlink(G1_MOVES / f"{clip}.csv", source / f"{clip}.csv")
    out = root / "dataset"
    build_dataset([source], out, BuildOptions(format="g1-csv", captions=G1_MOVES / "captions.json", val_fraction=0.0))
    return out


def _worker(args: argparse.Namespace) -> None:
    """One measurement (inside its own process group under torchrun): prints a JSON line on rank 0."""
    import torch

    torch.set_num_threads(args.threads)
    from omg_core.train import TrainConfig, Trainer

    run = Path(tempfile.mkdtemp(prefix="omg-bench-train-"))
    config = TrainConfig.load(
        None,
        overrides={
            "preset": args.preset,
            "steps": args.warmup + args.steps,
            "batch_size": args.batch_size,
            "precision": args.precision,
            "attention_fp32": args.attention_fp32,
            "data.path": args.data,
            "data.val_split": None,
            "logging.every": 1,
            "checkpoint.every": 10**9,
            "lr_schedule.warmup_steps": 1,
        },
    )
    trainer = Trainer(config, run / "run")
    rank, world = trainer.ctx.rank, trainer.ctx.world_size
    parameters = trainer.trainable_parameters
    trainer.fit()
    if rank == 0:
        lines = (run / "run" / "metrics.jsonl").read_text().splitlines()
        elapsed = [json.loads(line)["elapsed_s"] for line in lines if json.loads(line)["type"] == "train"]
        step_times = [b - a for a, b in itertools.pairwise(elapsed)][args.warmup - 1 :]
        median = statistics.median(step_times)
        global_batch = args.batch_size * world
        print(
            json.dumps(
                {
                    "preset": args.preset,
                    "parameters": parameters,
                    "processes": world,
                    "threads_per_process": args.threads,
                    "precision": args.precision,
                    "attention_fp32": args.attention_fp32,
                    "batch_per_process": args.batch_size,
                    "global_batch": global_batch,
                    "median_step_s": median,
                    "min_step_s": min(step_times),
                    "samples_per_s": global_batch / median,
                    "steps_timed": len(step_times),
                }
            ),
            flush=True,
        )
    shutil.rmtree(run, ignore_errors=True)


def _measure(args: argparse.Namespace, preset: str, processes: int, precision: str, attention: str) -> dict[str, Any]:
    threads = args.threads or max(1, (os.cpu_count() or 1) // processes)
    worker = [
        str(Path(__file__).resolve()), "--worker", "--data", str(args.data), "--preset", preset,
        "--batch-size", str(args.batch_size), "--steps", str(args.steps), "--warmup", str(args.warmup),
        "--precision", precision, "--attention-fp32", attention, "--threads", str(threads),
    ]
    if processes == 1:
        command = [sys.executable, *worker]
    else:
        command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(processes),
                   *worker]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "HF_HUB_OFFLINE": "1"}
    result = subprocess.run(command, capture_output=True, text=True, env=env, check=False)
    if result.returncode != 0:
        raise SystemExit(f"benchmark worker failed ({' '.join(command)}):\n{result.stderr[-4000:]}")
    lines = [line for line in result.stdout.splitlines() if line.startswith("{")]
    return json.loads(lines[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=None, help="Dataset directory (default: build a small one).")
    parser.add_argument("--presets", default="tiny,S")
    parser.add_argument("--processes", default="1,2")
    parser.add_argument("--batch-size", type=int, default=32, help="Per-process batch.")
    parser.add_argument("--steps", type=int, default=8, help="Timed steps per configuration.")
    parser.add_argument("--warmup", type=int, default=3, help="Untimed steps first.")
    parser.add_argument("--threads", type=int, default=0, help="Threads per process (0: cores / processes).")
    parser.add_argument("--no-precision", action="store_true", help="Skip the S precision comparison.")
    parser.add_argument("--json", action="store_true")
    # worker mode (internal)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--preset", default="tiny", help=argparse.SUPPRESS)
    parser.add_argument("--precision", default="bf16", help=argparse.SUPPRESS)
    parser.add_argument("--attention-fp32", default="auto", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        args.data = str(args.data)
        _worker(args)
        return

    scratch = None
    if args.data is None:
        scratch = Path(tempfile.mkdtemp(prefix="omg-bench-data-"))
        args.data = _build_dataset(scratch)
    try:
        rows = []
        for preset in args.presets.split(","):
            for processes in (int(n) for n in args.processes.split(",")):
                rows.append(_measure(args, preset, processes, "bf16", "auto"))
        if not args.no_precision and "S" in args.presets.split(","):
            rows.append(_measure(args, "S", 1, "bf16", "never"))
            rows.append(_measure(args, "S", 1, "fp32", "auto"))
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)
    report = {
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
        "results": rows,
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return
    print(f"{'preset':>6} {'procs':>5} {'thr':>3} {'precision':>16} {'global batch':>12} {'step s':>8} {'samples/s':>10}")
    for row in rows:
        precision = row["precision"] + ("+fp32 attn" if row["precision"] == "bf16" and row["attention_fp32"] != "never" else "")
        print(
            f"{row['preset']:>6} {row['processes']:>5} {row['threads_per_process']:>3} {precision:>16} "
            f"{row['global_batch']:>12} {row['median_step_s']:>8.3f} {row['samples_per_s']:>10.1f}"
        )


if __name__ == "__main__":
    main()
