"""Few-step samplers and fast backends measured for quality on held-out real histories with a trained model.

    python benchmarks/sampler_quality.py --data DATASET [--model RUN] [--windows 32] [--guidance 2.5]
        [--settings ddim-50,dpmpp_2m-10,...] [--threads 1] [--json] [--out FILE.json]

DATASET is the default model's dataset (``experiments/default_model/build_dataset.py WORK`` writes
``WORK/dataset``). Every setting continues the same held-out windows with the same seeds
(:mod:`omg_core.runtime.quality`); the first setting is the reference (50-step DDIM, PyTorch fp32).
A setting is ``SAMPLER-STEPS[:SPACING][@LOW-HIGH][/BACKEND]``: e.g. ``dpmpp_2m-10:official``,
``ddim-10:official``, ``dpmpp_2m-10@0-800`` (CFG only at t in [0, 800]), ``dpmpp_2m-10/onnxruntime-int8``
(BACKEND: an ``omg_core.runtime.autotune`` candidate name, or ``auto``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

DEFAULT_SETTINGS = (
    "ddim-50,ddim-25,ddim-25:official,ddim-10,ddim-10:official,"
    "dpmpp_2m-25:official,dpmpp_2m-15:official,dpmpp_2m-10:official,dpmpp_2m-10:linspace,dpmpp_2m-10:leading,"
    "dpmpp_2m-8:official,dpmpp_2m-6:official,dpmpp_2m-5:official,dpmpp_2m-4:official"
)


def parse_setting(text: str):  # noqa: ANN201 - QualitySetting
    from omg_core.diffusion.samplers import parse_sampler
    from omg_core.runtime.acceleration import AccelerationConfig
    from omg_core.runtime.autotune import candidate_acceleration
    from omg_core.runtime.quality import QualitySetting

    spec, _, backend = text.partition("/")
    if not backend:
        acceleration = AccelerationConfig()
    elif backend == "auto":
        acceleration = AccelerationConfig.auto()
    else:
        acceleration = candidate_acceleration(backend)
    return QualitySetting(sampler=parse_sampler(spec), acceleration=acceleration)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="Dataset directory with a val split and captions.")
    parser.add_argument("--model", default=None, help="Checkpoint (default: the model shipped with omg).")
    parser.add_argument("--windows", type=int, default=32)
    parser.add_argument("--guidance", default=None, help="CFG scale or name=scale pairs (default: the model's).")
    parser.add_argument("--settings", default=DEFAULT_SETTINGS)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", action="store_true", help="Print the result as JSON.")
    parser.add_argument("--out", type=Path, default=None, help="Also write the JSON here.")
    args = parser.parse_args(argv)

    from dataclasses import replace

    from omg_core import OMG
    from omg_core.runtime.bench import machine_info
    from omg_core.runtime.quality import real_reference, sampling_quality

    torch.set_num_threads(args.threads)
    pipe = OMG.from_pretrained(args.model)
    guidance = args.guidance
    if guidance is not None and "=" not in guidance:
        guidance = float(guidance)
    settings = {text: replace(parse_setting(text), guidance=guidance) for text in args.settings.split(",")}
    rows = sampling_quality(
        pipe,
        args.data,
        settings,
        windows=args.windows,
        seed_spread=True,
        progress=None if args.json else lambda message: print(message, file=sys.stderr),
    )
    result = {
        "model": args.model or "default",
        "guidance": args.guidance,
        "windows": rows[0].windows,
        "machine": machine_info().model_dump(),
        "real": real_reference(pipe, args.data, args.windows),
        "seed_spread_mm": rows[0].seed_spread_mm,
        "rows": [row.model_dump() for row in rows],
    }
    if args.out is not None:
        args.out.write_text(json.dumps(result, indent=1))
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"reference with other seeds: {rows[0].seed_spread_mm:.1f} mm from its own motions (sampling variety)")
    header = f"{'setting':34s} {'NFE':>5s} {'plan ms':>8s} {'p95':>6s} {'GT MPJPE':>9s} {'jerk x':>7s} " \
             f"{'c-slide':>8s} {'to ref mm':>9s} within 5 %"
    print(header)
    for row in rows:
        within = ",".join(key for key, ok in row.within.items() if not ok)
        print(
            f"{row.name:34s} {row.nfe:5.1f} {1e3 * row.plan_s_median:8.0f} {1e3 * row.plan_s_p95:6.0f} "
            f"{row.gt_mpjpe_mm:9.1f} {row.jerk_ratio:7.2f} {row.c_slide or float('nan'):8.3f} "
            f"{row.ref_mpjpe_mm or 0.0:9.1f} {'all' if row.within and not within else ('-' if not row.within else 'not ' + within)}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
