"""Fine-tuning stages of the default model, with the clips' openings oversampled so that it reads the text.

    python experiments/default_model/openings.py --base RUN --data DATASET --out RUN3 [--steps 2500]
        [--modality text|audio|pico|...] [--modality-config '{"dropout": 0.5}']

``--modality`` is the modality the stage adds (zero-initialized adapter, as
``omg finetune --modality NAME``) or, when the base has it, continues; every
other modality of the base trains along. ``--modality-config`` overrides fields
of its config (e.g. its dropout).

Every g1-moves clip starts at rest in the same ready pose, and that is also
where ``omg generate --text ...`` starts (the standing pose). There the
history says nothing about what comes next; only the caption does. Elsewhere
in a clip the 10 history frames all but identify the clip, so a model trained
on uniformly drawn windows learns to ignore the caption: after stages 1–2 the
held-out validation x0-MSE was 0.0925 with text against 0.0945 without, and
from standing every prompt gave the same motion. Windows whose history starts
in a clip's first ``--opening-frames`` frames are ~3 % of the data; here each
is repeated so that they make up ``--opening-share`` of the samples. The rest
of the run is the stage-2 recipe (``omg finetune --modality text``: history
noise, EMA, cosine decay), through the same Trainer as ``omg train``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def opening_windows(dataset, opening_frames: int) -> np.ndarray:  # dataset: a WindowDataset
    """Indices of the windows whose first history frame lies in the first ``opening_frames`` of its clip."""
    indices = np.arange(len(dataset), dtype=np.int64)
    _, start, _ = dataset.locate(indices)
    return indices[start < opening_frames]


def oversampled(dataset, opening_frames: int, share: float) -> tuple[list[int], dict[str, float]]:
    """All window indices, with the openings repeated so that they are about ``share`` of the list."""
    openings = opening_windows(dataset, opening_frames)
    total = len(dataset)
    # openings * r / (total + openings * (r - 1)) = share  ->  r = share (total - openings) / (openings (1 - share))
    repeats = max(1, round(share * (total - len(openings)) / (len(openings) * (1.0 - share))))
    indices = list(range(total)) + openings.tolist() * (repeats - 1)
    return indices, {
        "windows": total,
        "opening_windows": int(len(openings)),
        "repeats": repeats,
        "opening_share": len(openings) * repeats / len(indices),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--base", type=Path, required=True, help="Run to continue (stage 2: omg finetune --out).")
    parser.add_argument("--data", type=Path, required=True, help="The dataset (build_dataset.py).")
    parser.add_argument("--out", type=Path, required=True, help="Run directory to write (resumed if it exists).")
    parser.add_argument("--steps", type=int, default=2500)
    parser.add_argument("--opening-frames", type=int, default=30, help="History starting in these first frames.")
    parser.add_argument("--opening-share", type=float, default=0.25, help="Share of samples that are openings.")
    parser.add_argument("--history-noise", type=float, default=0.3)
    parser.add_argument("--modality", default="text", help="Modality to add (or continue): `omg finetune --modality`.")
    parser.add_argument(
        "--modality-config", type=json.loads, default=None, help="JSON object of config fields of that modality."
    )
    parser.add_argument("--lr", type=float, default=2e-4)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (1 is fastest on a busy 2-core host).")
    parser.add_argument(
        "--precision", choices=("bf16", "fp32"), default="bf16",
        help="bf16 autocast is fast only where the CPU has bf16 matmuls (AMX / AVX-512 BF16); fp32 elsewhere.",
    )
    args = parser.parse_args(argv)

    from torch.utils.data import Subset

    from omg_core.data import WindowDataset
    from omg_core.train import TrainConfig, Trainer

    train = WindowDataset(args.data, split="train")
    indices, summary = oversampled(train, args.opening_frames, args.opening_share)
    print(json.dumps({"oversampling": summary}), file=sys.stderr, flush=True)
    config = TrainConfig.load(
        None,
        overrides={
            "finetune": {"base": str(args.base), "modality": args.modality},
            **({f"modalities.{args.modality}": args.modality_config} if args.modality_config else {}),
            "data.path": str(args.data),
            "steps": args.steps,
            "batch_size": 64,
            "optimizer.lr": args.lr,
            "lr_schedule.warmup_steps": 50,
            "lr_schedule.min_lr": 1e-5,
            "ema.enabled": True,
            "ema.decay": 0.999,
            "history_noise": args.history_noise,
            "checkpoint.every": 250,
            "checkpoint.keep_last": 4,
            "validation.every": 500,
            "validation.max_batches": 8,
            "num_threads": args.threads,
            "precision": args.precision,
        },
    )
    resume = (args.out / "checkpoints").is_dir()
    result = Trainer(config, args.out, train_dataset=Subset(train, indices), resume=resume).fit().to_dict()
    result["oversampling"] = summary
    (args.out / "openings.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
