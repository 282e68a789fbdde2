"""Does the model follow the caption? Generate each clip's opening from its rest pose with its own caption or another's.

    python experiments/default_model/text_openings.py --model RUN --data DATASET [--split train] [--guidance G] [--json]

Every g1-moves clip starts at rest in the same ready pose, so from its first 10
frames only the caption can tell which motion follows. For every clip of the
split this samples the next 2 s three times — with the clip's own caption,
with another clip's caption (each clip takes the caption of the clip after
it), and with no text — and reports GT MPJPE (mm, 30 FK bodies, root-relative)
against the clip's real opening. A model that reads the text has
own < other ≈ none; one that ignores it has all three equal.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

HISTORY, HORIZON = 10, 60


def openings(data: Path, split: str) -> list[dict]:
    """Per clip of ``split``: its id, a caption (the dataset's choice) and its opening window's qpos.

    The opening window's future starts at the clip's first frame, which is also its whole (clamped) history:
    the robot starts from rest in the clip's first pose.
    """
    from omg_core.data import WindowDataset

    dataset = WindowDataset(data, split=split)
    indices = np.arange(len(dataset), dtype=np.int64)
    clips, start, _ = dataset.locate(indices)
    firsts = [int(indices[clips == clip][np.argmin(start[clips == clip])]) for clip in np.unique(clips)]
    batch = dataset.get_batch(firsts)
    return [
        {"clip": batch["clip"][i], "caption": batch["text"][i], "qpos": batch["qpos"][i].double().numpy()}
        for i in range(len(firsts))
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", required=True, help="Checkpoint or run directory.")
    parser.add_argument("--data", type=Path, required=True, help="The dataset (build_dataset.py).")
    parser.add_argument("--split", default="train", choices=["train", "val", "all"])
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--guidance", type=float, help="Text guidance scale (default: the model's recommended).")
    parser.add_argument("--json", action="store_true", help="Print the result as JSON.")
    args = parser.parse_args(argv)

    from omg_core import OMG
    from omg_core.eval.metrics import mpjpe

    torch.set_num_threads(1)
    pipe = OMG.from_pretrained(args.model)
    clips = openings(args.data, args.split)
    rows: dict[str, list[float]] = {"own caption": [], "another clip's caption": [], "no text": []}
    for index, clip in enumerate(clips):
        history, real = clip["qpos"][:HISTORY], clip["qpos"][HISTORY:]
        reference = pipe.robot.fk(torch.as_tensor(real)).numpy()  # (60, 30, 3)
        other = clips[(index + 1) % len(clips)]["caption"]
        for name, text in (("own caption", clip["caption"]), ("another clip's caption", other), ("no text", None)):
            motion = pipe.generate(
                history=history,
                text=text,
                seconds=HORIZON / pipe.fps,
                seed=index,
                steps=args.steps,
                guidance=args.guidance if text is not None else None,
            )
            generated = pipe.robot.fk(torch.as_tensor(motion.qpos, dtype=torch.float64)).numpy()
            rows[name].append(float(mpjpe(generated[None], reference[None])))
    result = {
        "model": str(args.model),
        "split": args.split,
        "guidance": args.guidance,
        "clips": len(clips),
        "gt_mpjpe_mm": {name: float(np.mean(values)) for name, values in rows.items()},
        "own_caption_wins": float(np.mean(np.array(rows["own caption"]) < np.array(rows["another clip's caption"]))),
    }
    if args.json:
        print(json.dumps(result))
    else:
        for name, value in result["gt_mpjpe_mm"].items():
            print(f"{name:>24}: {value:6.1f} mm")
        print(f"own caption closer than another's in {result['own_caption_wins']:.0%} of {len(clips)} clips")
    return 0


if __name__ == "__main__":
    sys.exit(main())
