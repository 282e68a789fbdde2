"""What the DiT cache and bf16 cost on a trained model: reconstruction error, jerk and deviation per threshold.

    python benchmarks/dit_cache_quality.py --data DATASET [--model RUN] [--windows 24] [--thresholds 1.0,1.4,1.6,2.0]

For evenly spaced held-out windows the model continues the window's history
under its caption (2 s, 50 DDIM steps, the model's default guidance, seed =
window number) with exact fp32 sampling, with bf16, and with bf16 + the DiT
cache at each threshold. Reported per setting: NFE, GT MPJPE (mm,
30 FK bodies) against the real continuation, mean joint jerk (rad/s³) and the
largest deviation of the normalized output from the fp32 run.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="Dataset directory with a val split and captions.")
    parser.add_argument("--model", default=None, help="Checkpoint (default: the model shipped with omg).")
    parser.add_argument("--windows", type=int, default=24)
    parser.add_argument("--thresholds", default="1.0,1.4,1.6,2.0")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", action="store_true", help="Print the result as JSON.")
    args = parser.parse_args(argv)

    from omg_core import OMG
    from omg_core.data import WindowDataset
    from omg_core.eval.metrics import mpjpe
    from omg_core.runtime.acceleration import AccelerationConfig, DiTCacheConfig

    torch.set_num_threads(args.threads)
    pipe = OMG.from_pretrained(args.model)
    val = WindowDataset(args.data, split="val")
    chosen = np.linspace(0, len(val) - 1, args.windows).round().astype(np.int64)
    batch = val.get_batch(chosen)
    settings = {"fp32": AccelerationConfig(), "bf16": AccelerationConfig(precision="bf16")}
    for threshold in (float(t) for t in args.thresholds.split(",")):
        settings[f"bf16 + DiT cache {threshold:g}"] = AccelerationConfig(
            precision="bf16", dit_cache=DiTCacheConfig(threshold=threshold)
        )
    reference: list[np.ndarray] = []
    rows = {}
    for name, acceleration in settings.items():
        errors, jerks, deviations, steps = [], [], [], []
        for i in range(len(chosen)):
            qpos = batch["qpos"][i].double().numpy()  # (70, 36): 10 history + 60 real future frames
            motion = pipe.generate(
                history=qpos[:10], text=batch["text"][i], seconds=2.0, seed=i, acceleration=acceleration
            )
            generated = pipe.robot.fk(torch.as_tensor(motion.qpos, dtype=torch.float64)).numpy()
            real = pipe.robot.fk(torch.as_tensor(qpos[10:])).numpy()
            errors.append(mpjpe(generated[None], real[None]))
            jerks.append(np.abs(np.diff(motion.qpos[:, 7:], n=3, axis=0)).mean() * pipe.fps**3)
            steps.append(motion.meta["plans"][0]["nfe"])  # denoiser evaluations (branches x computed steps)
            if name == "fp32":
                reference.append(motion.features_normalized)
            deviations.append(float(np.abs(motion.features_normalized - reference[i]).max()))
        rows[name] = {
            "nfe": float(np.mean(steps)),
            "gt_mpjpe_mm": float(np.mean(errors)),
            "joint_jerk": float(np.mean(jerks)),
            "max_abs_dev": float(np.max(deviations)),
        }
    result = {"model": args.model or "default", "windows": len(chosen), "rows": rows}
    if args.json:
        print(json.dumps(result))
    else:
        for name, row in rows.items():
            print(f"{name:>22}: " + ", ".join(f"{key} {value:.3g}" for key, value in row.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
