"""How much attaching the (untrained) vision plugin changes a trained model's x0 prediction.

    python experiments/default_model/vision_x0_change.py --data DATASET [--model MODEL] [--windows 64] [--json]

The paper initializes the visual patch gate to 0.05 "so that visual conditioning
is active from the start of finetuning": the fresh plugin should move the
prediction a little, not replace it. For ``--windows`` held-out windows (val
split), at diffusion steps t in {999, 500, 100, 20}, this compares the model's
x0 with an egocentric frame + command against the same model without the
plugin's input: mean over windows and steps of ``‖x0_vision − x0‖ / ‖x0‖``
(normalized feature space). The frame is the plugin's example image (three
coloured squares), the command cycles through the plugin's commands.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="Dataset whose val windows give the histories.")
    parser.add_argument("--model", default=None, help="Checkpoint (default: the shipped model).")
    parser.add_argument("--windows", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)

    from omg_core.data import WindowDataset
    from omg_core.diffusion import HISTORY_KEY
    from omg_core.diffusion.schedule import CosineSchedule
    from omg_core.conditioning import Condition
    from omg_core.model.pretrained import load_pretrained
    from omg_core.plugins import get_modality
    from omg_core.runtime.pipeline import DEFAULT_MODEL_DIR
    from omg_core.train.batching import FeatureRenormalizer

    torch.manual_seed(args.seed)
    model, normalizer, _ = load_pretrained(args.model or DEFAULT_MODEL_DIR)
    model.eval()
    model.add_modality(get_modality("vision"))  # fresh encoder + gated projector (gate 0.05)
    spec, config = get_modality("vision"), model.modality_configs["vision"]
    dataset = WindowDataset(args.data, split="val")
    picks = np.linspace(0, len(dataset) - 1, args.windows).round().astype(int)
    batch = [dataset[int(i)] for i in picks]
    renormalize = FeatureRenormalizer(getattr(dataset, "normalizer", None), normalizer)
    history = torch.stack([item["history"] for item in batch]).float()
    future = torch.stack([item["future"] for item in batch]).float()
    history, future = renormalize(history), renormalize(future)
    size = history.shape[0]
    frames = [
        spec.preprocess(
            {"image": spec.example_input(config, 60, 30.0).image, "command": config.commands[i % len(config.commands)]},
            config,
            horizon=60,
            fps=30.0,
        )
        for i in range(size)
    ]
    vision = spec.collate(frames)
    base = {HISTORY_KEY: Condition(history, torch.ones(size, dtype=torch.bool))}
    base.update(model.null_conditions(size, [name for name in model.modality_names if name != "vision"]))
    schedule = CosineSchedule()
    generator = torch.Generator().manual_seed(args.seed)
    rows = {}
    with torch.no_grad():
        for step in (999, 500, 100, 20):
            t = torch.full((size,), step)
            x_t = schedule.add_noise(future, torch.randn(future.shape, generator=generator), t)
            without = model(x_t, t, {**base, "vision": model.null_conditions(size, ["vision"])["vision"]})
            with_vision = model(x_t, t, {**base, "vision": vision})
            change = (with_vision - without).flatten(1).norm(dim=1) / without.flatten(1).norm(dim=1)
            rows[str(step)] = float(change.mean())
    result = {
        "mean_relative_x0_change": float(np.mean(list(rows.values()))),
        "per_timestep": rows,
        "windows": size,
        "gate_init": config.gate_init,
    }
    print(json.dumps(result, indent=None if args.json else 2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
