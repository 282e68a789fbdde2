"""Evaluate finished perceptive-locomotion checkpoints with several trackers (what run.py does after training).

    python experiments/perceptive_locomotion/evaluate.py --model NAME=DIR [--model NAME=DIR ...] --out results.json \
        [--layouts-per-color 3] [--trackers holosoma_loco,wbc] [--sampler-steps 10]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", action="append", required=True, help="NAME=CHECKPOINT_DIR (repeatable).")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--layouts-per-color", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--trackers", default="holosoma_loco,wbc")
    parser.add_argument("--rows", default="physics,kinematic,wrong_command,blank_image")
    parser.add_argument("--sampler-steps", type=int, default=None)
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    from omg_modalities.vision.perceptive.evaluate import PerceptiveEvalConfig, evaluate_perceptive, success_rate_interval

    results = json.loads(args.out.read_text()) if args.out.exists() else {}
    trackers = args.trackers.split(",")
    for entry in args.model:
        name, _, path = entry.partition("=")
        for index, tracker in enumerate(trackers):
            rows = tuple(args.rows.split(",")) if index == 0 else ("physics",)
            key = f"{name}[{tracker}]"
            if key in results:
                continue
            config = PerceptiveEvalConfig(layouts_per_color=args.layouts_per_color, seed=args.seed, tracker=tracker,
                                          rows=rows, steps=args.sampler_steps)
            report = evaluate_perceptive(Path(path), config)
            for row in report["rows"].values():
                row["wilson95"] = success_rate_interval(row["successes"], row["rollouts"])
            results[key] = {"model": path, "tracker": tracker, "rows": report["rows"], "rollouts": report["rollouts"],
                            "seconds": report["seconds"]}
            args.out.write_text(json.dumps(results, indent=1))
            line = ", ".join(f"{n} {r['successes']}/{r['rollouts']}" for n, r in report["rows"].items())
            print(f"{key}: {line} ({report['seconds']:.0f} s)", file=sys.stderr, flush=True)


if __name__ == "__main__":
    main()
