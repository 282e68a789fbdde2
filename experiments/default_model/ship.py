"""Copy a trained run into the package as the default model (``omg_core/assets/models/default``).

    python experiments/default_model/ship.py RUN [--eval-dir DIR]... [--guidance text=1.0] [--data DATASET]
        [--dest DIR] [--max-mb 20] [--weights-dtype float16]

Loads RUN's exported model (the EMA weights), checks that it names its text
encoder portably (``pkg://`` or a hub id, never this machine's absolute path),
re-saves it with ``save_pretrained`` (config.json + safetensors, atomic) and
records in ``config.json``'s metadata how it was trained (the run's resolved
config, steps, wall time, throughput, machine) and, with ``--eval-dir``, the
``results.json`` summaries of ``omg eval`` runs. ``--guidance`` stores the
guidance scales the model was tuned for (``recommended_guidance``), which
generation then uses by default. ``--data`` adds the training data's
per-channel range to a normalizer that has none (so generation clips x0 to
it, ``clip_x0``); its μ/σ must be the dataset's. The model card
(``MODEL_CARD.md`` next to this script) is copied in as ``README.md``.
Fails, leaving the previous default untouched, when the result exceeds
``--max-mb``.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import sys
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
DEFAULT_DEST = REPO / "omg_core" / "assets" / "models" / "default"


def _training_record(run: Path) -> dict[str, Any]:
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    train = [r for r in records if r.get("type") == "train"]
    val = [r for r in records if r.get("type") == "val"]
    last = train[-1]
    # elapsed_s restarts at 0 in each resumed segment: sum the segments
    wall, previous = 0.0, 0.0
    for record in train:
        if record["elapsed_s"] < previous:
            wall += previous
        previous = record["elapsed_s"]
    wall += previous
    return {
        "config": json.loads((run / "train_config.json").read_text()),
        "steps": last["step"],
        "samples": last["samples"],
        "wall_seconds": round(wall, 1),
        "samples_per_second": round(last["samples"] / wall, 1),
        "segments": 1 + sum(1 for a, b in zip(train, train[1:]) if b["elapsed_s"] < a["elapsed_s"]),
        "val_curve": [[r["step"], round(r["loss"], 5), round(r.get("loss_null", float("nan")), 5)] for r in val],
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip() + f", {_cpu_count()} logical CPUs",
    }


def _cpu_count() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _portable(value: Any) -> Any:
    """The record without this machine's absolute paths (a run's, a dataset's): each becomes its last component."""
    if isinstance(value, dict):
        return {key: _portable(item) for key, item in value.items()}
    if isinstance(value, list):
        return [_portable(item) for item in value]
    if isinstance(value, str) and value.startswith("/") and "\n" not in value and " " not in value:
        return Path(value).name
    return value


def _eval_summary(eval_dir: Path) -> dict[str, Any]:
    results = json.loads((eval_dir / "results.json").read_text())
    keep = ("task", "metrics", "reference", "baseline", "ratios", "summary", "config", "timings")
    return {key: results[key] for key in keep if key in results}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="Training run directory (omg train --out).")
    parser.add_argument("--eval-dir", type=Path, action="append", default=[], help="An `omg eval --out` directory.")
    parser.add_argument("--dest", type=Path, default=DEFAULT_DEST)
    parser.add_argument("--max-mb", type=float, default=20.0)
    parser.add_argument(
        "--weights-dtype", choices=("float32", "float16"), default="float32",
        help="Storage dtype of the weights (loading casts them to fp32): float16 halves the file.",
    )
    parser.add_argument(
        "--guidance",
        default="",
        help="Recommended guidance, 'NAME=SCALE,...' (e.g. text=1.0): the default when a call gives none.",
    )
    parser.add_argument(
        "--data", type=Path, help="The dataset RUN was trained on: adds its data range to a normalizer without one."
    )
    args = parser.parse_args(argv)
    recommended = {}
    for item in filter(None, (part.strip() for part in args.guidance.split(","))):
        name, _, scale = item.partition("=")
        try:
            recommended[name.strip()] = float(scale)
        except ValueError:
            raise SystemExit(f"--guidance: expected NAME=SCALE, got {item!r}") from None

    from omg_core.model.pretrained import load_pretrained, save_pretrained

    model, normalizer, checkpoint = load_pretrained(args.run)
    if args.data is not None and normalizer is not None and not normalizer.has_range:
        from omg_core.data.store import DatasetStore
        from omg_core.data.windows import normalizer_with_data_range

        normalizer = normalizer_with_data_range(normalizer, DatasetStore.open(args.data))
    for config in model.modality_configs.values():
        encoder = getattr(config, "encoder", None)
        if encoder is not None and Path(encoder).is_absolute():
            raise SystemExit(f"{args.run}: modality {config.kind!r} names a machine-specific encoder path {encoder!r}")
    metadata = dict(checkpoint.metadata)
    metadata["training"] = {**metadata.get("training", {}), **_training_record(args.run)}
    lineage = _lineage(args.run)
    if lineage:
        metadata["training"]["lineage"] = lineage
    metadata["training"]["total_steps"] = metadata["training"]["steps"] + sum(stage.get("steps", 0) for stage in lineage)
    metadata["data"] = {
        "dataset": "g1-moves (experientialtech/g1-moves), CC-BY-4.0: 52 clips at 30 FPS, plus a retimed copy of each "
        "dance clip dancing to real music (a proxy pairing: experiments/default_model/audio_proxy.py)",
        "split": "clip-level: sha256('0:<clip>') < 0.1 -> held out (val); a copy shares its clip's split",
        "held_out_clips": sorted(_held_out_clips(args.run)),
    }
    if args.eval_dir:
        metadata["evaluation"] = {d.name: _eval_summary(d) for d in args.eval_dir}
    metadata = _portable(metadata)

    staging = args.dest.parent / f".{args.dest.name}.ship"
    shutil.rmtree(staging, ignore_errors=True)
    save_pretrained(
        model,
        staging,
        normalizer=normalizer,
        fps=checkpoint.fps,
        metadata=metadata,
        recommended_guidance=recommended or dict(checkpoint.recommended_guidance),
        weights_dtype=args.weights_dtype,
    )
    shutil.copyfile(HERE / "MODEL_CARD.md", staging / "README.md")
    size_mb = sum(p.stat().st_size for p in staging.rglob("*") if p.is_file()) / 1e6
    if size_mb > args.max_mb:
        shutil.rmtree(staging)
        raise SystemExit(f"the model is {size_mb:.1f} MB, over --max-mb {args.max_mb}")
    backup = args.dest.parent / f".{args.dest.name}.old"
    shutil.rmtree(backup, ignore_errors=True)
    if args.dest.exists():
        args.dest.rename(backup)
    staging.rename(args.dest)
    shutil.rmtree(backup, ignore_errors=True)
    print(json.dumps({"dest": str(args.dest), "size_mb": round(size_mb, 2)}))
    return 0


def _lineage(run: Path) -> list[dict[str, Any]]:
    """The stages RUN was fine-tuned from, newest first: each earlier run's training record, down to a shipped
    checkpoint's own recorded training (and, for a model carried over by migrate_codec.py, its origin)."""
    stages: list[dict[str, Any]] = []
    config = json.loads((run / "train_config.json").read_text())
    base = (config.get("finetune") or {}).get("base")
    seen = {run.resolve()}
    while base:
        path = Path(base)
        if path.resolve() in seen:
            break
        seen.add(path.resolve())
        if (path / "metrics.jsonl").is_file() and (path / "train_config.json").is_file():  # an earlier stage's run
            record = _training_record(path)
            stages.append({"stage": f"fine-tune adding {(record['config'].get('finetune') or {}).get('modality')!r}",
                           **record})
            base = (record["config"].get("finetune") or {}).get("base")
            continue
        if (path / "config.json").is_file():  # a checkpoint: its own recorded training ends the chain
            meta = json.loads((path / "config.json").read_text()).get("metadata", {})
            training = dict(meta.get("training") or {})
            if training:
                steps = training.get("total_steps", training.get("steps", 0))
                stages.append({"stage": "the model this was fine-tuned from (its recorded training)",
                               "steps": steps, **{k: training[k] for k in ("config", "lineage") if k in training}})
            migrated = meta.get("migrated_from")
            if migrated and not training.get("lineage"):
                stages.append({"stage": "omg 0.1 default model, migrated to the official codec by migrate_codec.py",
                               **(migrated.get("training") or {})})
        break
    return stages


def _held_out_clips(run: Path) -> list[str]:
    config = json.loads((run / "train_config.json").read_text())
    clips = json.loads((Path(config["data"]["path"]) / "clips.json").read_text())
    return [clip["id"] for clip in clips if clip["split"] == config["data"]["val_split"]]


if __name__ == "__main__":
    sys.exit(main())
