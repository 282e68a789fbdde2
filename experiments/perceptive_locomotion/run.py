"""The paper's perceptive-locomotion experiment at CPU scale: scratch vs pretrained fine-tune, then closed-loop eval.

    python experiments/perceptive_locomotion/run.py --work /tmp/perceptive \
        [--episodes-per-color 300] [--steps 2000] [--eval-every 0] [--layouts-per-color 30] [--json]

1. **Demonstrations** (``omg data perceptive-demos``): N episodes per colour
   executed in MuJoCo by the holosoma walking policy under a go-to-target
   controller, kept when the pelvis ends inside the commanded square.
2. **Training**, the same task architecture twice, equal steps and
   hyper-parameters (paper: batch 16, lr 6e-5): (a) from scratch, with the
   shipped model's backbone *configuration*; (b) fine-tuning the shipped
   model's weights with a fresh vision module (patch encoder, gated visual
   cross-attention at 0.05, colour-command embedding). Text is disabled.
   ``--eval-every K`` also evaluates both at every K steps (the success-vs-step
   curve; each point is a separate run continued from the previous one's
   checkpoint — so points share their prefix).
3. **Evaluation** (``omg eval --task perceptive-locomotion``) on held-out
   layouts: physics, kinematic, wrong-command and blank-image rows with the
   first of ``--trackers`` (default ``holosoma_loco``: the walking policy
   executing the plan's root path — the whole-body ``wbc`` tracker cannot keep
   even the demonstrations' walking upright), and the physics row with each
   other tracker (default: ``wbc``, the default tracker).

Results go to ``WORK/results.json``; every stage resumes when rerun.
The numbers are what CPU minutes buy, not the paper's (GPU hours): report them as they are.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", type=Path, required=True, help="Scratch folder (demos, runs, results).")
    parser.add_argument("--episodes-per-color", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=2000, help="Optimizer steps of each run (scratch and fine-tune).")
    parser.add_argument("--eval-every", type=int, default=0, help="Also evaluate every K steps (0: the end only).")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--lr", type=float, default=6e-5)
    parser.add_argument("--base", default=None, help="Pretrained checkpoint (default: the shipped model).")
    parser.add_argument("--layouts-per-color", type=int, default=30)
    parser.add_argument("--rows", default="physics,kinematic,wrong_command,blank_image")
    parser.add_argument("--sampler-steps", type=int, default=None, help="Sampler steps per plan (default: the model's).")
    parser.add_argument("--settings", default="scratch,pretrained")
    parser.add_argument(
        "--trackers",
        default="holosoma_loco,wbc",
        help="Physics trackers: the first runs every row, the others the physics row only (as physics[NAME]).",
    )
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("MUJOCO_GL", "egl")

    from omg_core.runtime.pipeline import DEFAULT_MODEL_DIR
    from omg_modalities.vision.perceptive.demos import DemoConfig, generate_demos
    from omg_modalities.vision.perceptive.evaluate import PerceptiveEvalConfig, evaluate_perceptive, success_rate_interval
    from omg_modalities.vision.perceptive.finetune import base_backbone, train_perceptive

    args.work.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    demos_dir = args.work / "demos"
    demos = generate_demos(demos_dir, DemoConfig(episodes_per_color=args.episodes_per_color, seed=args.seed))
    print(f"demos: kept {demos['kept']}/{demos['attempted']} (discard rate {demos['discard_rate']:.1%}), "
          f"{demos['episodes_per_minute'] or 0:.1f} episodes/min", file=sys.stderr, flush=True)
    base = Path(args.base or DEFAULT_MODEL_DIR)
    eval_config = PerceptiveEvalConfig(
        layouts_per_color=args.layouts_per_color, seed=args.seed, rows=tuple(args.rows.split(",")), steps=args.sampler_steps
    )
    points = list(range(args.eval_every, args.steps, args.eval_every)) if args.eval_every > 0 else []
    points.append(args.steps)
    results: dict[str, Any] = {"demos": demos, "runs": {}, "curve": []}
    results_path = args.work / "results.json"
    if results_path.exists():
        results.update({k: v for k, v in json.loads(results_path.read_text()).items() if k in ("runs", "curve")})
    for setting in args.settings.split(","):
        for step in points:
            key = f"{setting}@{step}"
            if key in results["runs"]:
                continue
            run = args.work / f"{setting}"
            kwargs: dict[str, Any] = {"base": base} if setting == "pretrained" else {"preset": "S", "backbone": base_backbone(base)}
            train = train_perceptive(demos_dir, run, steps=step, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                                     checkpoint_every=max(1, min(step, 50)), **kwargs)
            trackers = args.trackers.split(",")
            report = evaluate_perceptive(Path(train["export_dir"]), eval_config.model_copy(update={"tracker": trackers[0]}))
            for other in trackers[1:]:
                extra = evaluate_perceptive(
                    Path(train["export_dir"]), eval_config.model_copy(update={"tracker": other, "rows": ("physics",)})
                )
                report["rows"][f"physics[{other}]"] = extra["rows"]["physics"]
                report["rollouts"] += [{**r, "row": f"physics[{other}]"} for r in extra["rollouts"]]
            rows = {name: {**row, "wilson95": success_rate_interval(row["successes"], row["rollouts"])}
                    for name, row in report["rows"].items()}
            results["runs"][key] = {"setting": setting, "steps": step, "train": train, "rows": rows,
                                    "eval_seconds": report["seconds"]}
            results["curve"].append({"setting": setting, "steps": step,
                                     **{name: row["success_rate"] for name, row in rows.items()}})
            (args.work / f"eval-{setting}-{step}.json").write_text(json.dumps(report, indent=1))
            results["seconds"] = time.perf_counter() - started
            results_path.write_text(json.dumps(results, indent=2))
            line = ", ".join(f"{n} {r['successes']}/{r['rollouts']}" for n, r in rows.items())
            print(f"{key}: loss {train['final_loss']:.3f}; {line}", file=sys.stderr, flush=True)
    results["seconds"] = time.perf_counter() - started
    results_path.write_text(json.dumps(results, indent=2))
    if args.json:
        print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
