"""Pictures for the perceptive-locomotion experiment: rollout GIFs (egocentric inset) and success vs training step.

    python experiments/perceptive_locomotion/pictures.py --work /tmp/perceptive --model /tmp/perceptive/pretrained/final \
        --out docs/assets/perceptive [--max-rollouts 12] [--sampler-steps 10]

GIFs: the first successful and the first failed physics rollout of the model on the
held-out layouts (at most ``--max-rollouts`` tried), plus one recorded demonstration.
Plot: ``WORK/results.json``'s curve, one line per setting, physics and blank-image rows.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))


def plot_curve(results: dict, path: Path) -> None:
    """Success rate vs steps per setting and row, drawn by benchmarks/plot_results.py (matplotlib or Pillow)."""
    import datetime
    import platform

    sys.path.insert(0, str(REPO / "benchmarks"))
    from plot_results import render

    rows_wanted = ("physics", "blank_image")
    settings = sorted({point["setting"] for point in results["curve"]})
    columns = ["steps", *(f"{s} {r}" for s in settings for r in rows_wanted)]
    table: dict[int, dict[str, float]] = {}
    for point in results["curve"]:
        for row in rows_wanted:
            if row in point:
                table.setdefault(point["steps"], {})[f"{point['setting']} {row}"] = point[row]
    rows = [[step, *(table[step].get(name) for name in columns[1:])] for step in sorted(table)]
    result = {
        "benchmark": "perceptive_locomotion", "title": "Perceptive locomotion: success rate vs training steps",
        "command": "python experiments/perceptive_locomotion/run.py", "date": str(datetime.date.today()),
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count()},
        "columns": columns, "rows": rows, "plot": {"kind": "line", "x": "steps", "values": columns[1:], "unit": "success rate"},
    }
    path.write_bytes(render(result))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", type=Path, required=True)
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--max-rollouts", type=int, default=12)
    parser.add_argument("--sampler-steps", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    from omg_core.runtime import OMG
    from omg_modalities.vision.perceptive.evaluate import PerceptiveEvalConfig, perceptive_rollout
    from omg_modalities.vision.perceptive.layout import layout_seeds, sample_layout
    from omg_modalities.vision.perceptive.pictures import demo_gif, rollout_frames, write_gif

    args.out.mkdir(parents=True, exist_ok=True)
    results_path = args.work / "results.json"
    if results_path.exists():
        plot_curve(json.loads(results_path.read_text()), args.out / "success_vs_steps.png")
    demos = args.work / "demos"
    index = json.loads((demos / "vision" / "index.json").read_text())
    demo_gif(demos, sorted(index)[0], args.out / "demo.gif")
    pipe = OMG.from_pretrained(args.model)
    config = PerceptiveEvalConfig(steps=args.sampler_steps, seed=args.seed)
    colors = config.layout.colors
    wanted = {True: "success.gif", False: "failure.gif"}
    for index_, seed in enumerate(layout_seeds(args.seed, args.max_rollouts, split="eval")):
        layout, command = sample_layout(seed), colors[index_ % len(colors)]
        result = perceptive_rollout(pipe, layout, command, config=config, seed=args.seed * 100_003 + index_,
                                    keep_images=True)
        name = wanted.pop(result["success"], None)
        print(f"layout {seed} {command}: success {result['success']}", file=sys.stderr, flush=True)
        if name is None:
            continue
        import numpy as np

        plans = np.repeat(result["images"], 15, axis=0)  # the image each executed frame was planned from
        write_gif(args.out / name, rollout_frames(layout, result["qpos"], plans, command=command))
        if not wanted:
            break


if __name__ == "__main__":
    main()
