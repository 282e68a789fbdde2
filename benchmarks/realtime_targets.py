"""The real-time targets of issue 23, measured: plan latency, 60 s streaming deadlines, peak RSS.

    python benchmarks/realtime_targets.py plan   [--preset B | --model default] [--sampler ddim-10:official@0-700]
                                                 [--acceleration auto|exact|CANDIDATE] [--repeats 20] [--threads 2]
    python benchmarks/realtime_targets.py stream [--model default] [--seconds 60] [--execute 0.5] [--sampler ...]
    python benchmarks/realtime_targets.py memory [--presets tiny,S,B] [--paths torch-fp32,torch-int8,...]

``plan`` times one 2 s plan with 2-branch CFG (global 2.5): on a random preset through the sampler with the
benchmark's cached text-like tokens (as ``omg bench``), or on a checkpoint through ``OMG.generate`` (text
prompt, everything a plan does: text encoding, sampling, decoding). ``stream`` replans every ``execute``
seconds over ``seconds`` of text-conditioned motion and counts the plans that took longer than ``execute``
(a missed deadline: the tracker would run out of plan). ``memory`` runs every (model, path) pair in a fresh
process and reports its peak RSS (``VmHWM``) after loading and after one plan.
Numbers are printed, not asserted; run with ``nice`` on a shared host and compare ratios within one run.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
PROMPT = "a person walks forward and waves with the right hand"


def _acceleration(text: str):  # noqa: ANN202 - AccelerationConfig
    from omg_core.runtime.acceleration import AccelerationConfig
    from omg_core.runtime.autotune import candidate_acceleration

    if text == "auto":
        return AccelerationConfig.auto()
    if text == "exact":
        return AccelerationConfig()
    return candidate_acceleration(text)


def _percentiles(values: list[float]) -> dict[str, float]:
    array = np.asarray(values)
    return {
        "p50_ms": 1e3 * float(np.percentile(array, 50)),
        "p95_ms": 1e3 * float(np.percentile(array, 95)),
        "p99_ms": 1e3 * float(np.percentile(array, 99)),
        "max_ms": 1e3 * float(array.max()),
        "min_ms": 1e3 * float(array.min()),
    }


def _plan(args: argparse.Namespace) -> dict[str, Any]:
    from omg_core.diffusion import HISTORY_KEY, Guidance
    from omg_core.diffusion.samplers import make_scheduler, parse_sampler
    from omg_core.conditioning import Condition
    from omg_core.model.denoiser import OMGDenoiser
    from omg_core.plugins import resolve_modalities
    from omg_core.runtime.acceleration import GuidedSampler
    from omg_core.runtime.bench import BENCH_MODALITY, BenchTextConfig, bench_modality, machine_info

    sampler = parse_sampler(args.sampler)
    acceleration = _acceleration(args.acceleration)
    result: dict[str, Any] = {"sampler": sampler.describe(), "machine": machine_info().model_dump()}
    latencies: list[float] = []
    if args.model is not None:
        from omg_core import OMG

        pipe = OMG.from_pretrained(None if args.model == "default" else args.model, acceleration=acceleration)
        for i in range(args.warmup + args.repeats):
            motion = pipe.generate(text=PROMPT, seconds=2.0, seed=i, sampler=sampler, guidance=args.guidance)
            if i >= args.warmup:
                latencies.append(motion.meta["plans"][0]["plan_ms"] / 1e3)
        chosen = pipe.sampler()
        result.update(model=args.model, nfe=motion.meta["plans"][0]["nfe"], parameters=pipe.model.num_parameters())
    else:
        with bench_modality():
            torch.manual_seed(0)
            model = OMGDenoiser(args.preset, resolve_modalities([BenchTextConfig()])).eval()
            model.requires_grad_(False)
            cfg = model.config
            g = torch.Generator().manual_seed(1)
            conditions = {
                HISTORY_KEY: Condition(torch.randn(1, cfg.history_len, cfg.feature_dim, generator=g),
                                       torch.ones(1, dtype=torch.bool)),
                BENCH_MODALITY: Condition(torch.randn(1, 50, 768, generator=g), torch.ones(1, 50, dtype=torch.bool)),
            }
            chosen = GuidedSampler(model, acceleration)
            guidance = Guidance.global_scale(args.guidance)
            for i in range(args.warmup + args.repeats):
                out = chosen.sample(
                    conditions, guidance=guidance, num_inference_steps=sampler.steps,
                    generator=torch.Generator().manual_seed(i), scheduler=make_scheduler(sampler),
                    guidance_interval=sampler.guidance_interval,
                )
                if i >= args.warmup:
                    latencies.append(out.stats.sampling_s)
            result.update(preset=args.preset, nfe=out.stats.nfe, parameters=model.num_parameters())
    result.update(
        acceleration=chosen.describe(),
        auto=None if chosen.decision is None else chosen.decision.model_dump(mode="json", include={"chosen", "reason", "results"}),
        runs=len(latencies),
        **_percentiles(latencies),
    )
    if not args.json:
        print(
            f"{result.get('preset') or result.get('model')}: {result['sampler']} on {result['acceleration']}: "
            f"p50 {result['p50_ms']:.0f} ms, p95 {result['p95_ms']:.0f} ms, min {result['min_ms']:.0f} ms "
            f"({result['runs']} plans, NFE {result['nfe']})"
        )
    return result


def _stream(args: argparse.Namespace) -> dict[str, Any]:
    from omg_core import OMG
    from omg_core.diffusion.samplers import parse_sampler
    from omg_core.runtime.bench import machine_info

    sampler = parse_sampler(args.sampler)
    pipe = OMG.from_pretrained(None if args.model == "default" else args.model,
                               acceleration=_acceleration(args.acceleration))
    pipe.generate(text=PROMPT, seconds=2.0, sampler=sampler, guidance=args.guidance)  # start-up: load, tune, warm
    begin = time.perf_counter()
    latencies = [
        chunk.plan_seconds
        for chunk in pipe.stream(
            conditions={"text": PROMPT}, seconds=args.seconds, execute_seconds=args.execute, sampler=sampler,
            guidance=args.guidance,
        )
    ]
    wall = time.perf_counter() - begin
    misses = sum(latency > args.execute for latency in latencies)
    result = {
        "model": args.model,
        "sampler": sampler.describe(),
        "acceleration": pipe.sampler().describe(),
        "guidance": args.guidance,
        "seconds": args.seconds,
        "execute_s": args.execute,
        "plans": len(latencies),
        "deadline_misses": misses,
        "wall_s": wall,
        "machine": machine_info().model_dump(),
        **_percentiles(latencies),
    }
    if not args.json:
        print(
            f"{args.seconds:g} s stream, a plan every {args.execute:g} s ({result['plans']} plans, {result['sampler']}, "
            f"{result['acceleration']}): {misses} missed deadlines; latency p50 {result['p50_ms']:.0f} ms, "
            f"p95 {result['p95_ms']:.0f} ms, p99 {result['p99_ms']:.0f} ms, max {result['max_ms']:.0f} ms"
        )
    return result


def _peak_rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _rss_child(args: argparse.Namespace) -> dict[str, Any]:
    """One (model, path) in this process: peak RSS after imports, after loading, after one plan."""
    import omg_core.runtime.pipeline  # noqa: F401 - the imports every plan needs (counted in import_mb)

    after_import = _peak_rss_mb()
    plan_args = argparse.Namespace(
        model=None if args.preset != "default" else "default", preset=args.preset, sampler=args.sampler,
        acceleration=args.path, guidance=2.5, repeats=1, warmup=0, json=True,
    )
    result = _plan(plan_args)
    return {"preset": args.preset, "path": args.path, "import_mb": after_import, "peak_mb": _peak_rss_mb(),
            "acceleration": result["acceleration"]}


def _memory(args: argparse.Namespace) -> dict[str, Any]:
    rows = []
    for preset in args.presets.split(","):
        for path in args.paths.split(","):
            command = [sys.executable, __file__, "_rss", "--preset", preset, "--path", path, "--sampler", args.sampler,
                       "--threads", str(args.threads or 1)]
            done = subprocess.run(command, capture_output=True, text=True, cwd=REPO)
            if done.returncode != 0:
                rows.append({"preset": preset, "path": path, "error": done.stderr.strip().splitlines()[-1:]})
            else:
                rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
            row = rows[-1]
            if not args.json:
                text = row.get("error") or f"peak RSS {row['peak_mb']:.0f} MB (after imports {row['import_mb']:.0f} MB)"
                print(f"{preset:>8} {path:>18}: {text}")
    return {"sampler": args.sampler, "rows": rows}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="mode", required=True)
    plan = sub.add_parser("plan", help="latency of one 2 s CFG plan")
    plan.add_argument("--preset", default="B")
    plan.add_argument("--model", default=None, help="a checkpoint instead of a random preset ('default')")
    plan.add_argument("--repeats", type=int, default=20)
    plan.add_argument("--warmup", type=int, default=2)
    stream = sub.add_parser("stream", help="deadline misses over a long stream")
    stream.add_argument("--model", default="default")
    stream.add_argument("--seconds", type=float, default=60.0)
    stream.add_argument("--execute", type=float, default=0.5)
    memory = sub.add_parser("memory", help="peak RSS per model and path")
    memory.add_argument("--presets", default="default,tiny,S,B")
    memory.add_argument("--paths", default="torch-fp32,torch-int8,onnxruntime-fp32,onnxruntime-int8,torch-bf16")
    child = sub.add_parser("_rss", help=argparse.SUPPRESS)
    child.add_argument("--preset", required=True)
    child.add_argument("--path", required=True)
    for sub_parser in (plan, stream, memory, child):
        sub_parser.add_argument("--sampler", default="ddim-10:official@0-700")
        sub_parser.add_argument("--threads", type=int, default=None)
        sub_parser.add_argument("--json", action="store_true")
    for sub_parser in (plan, stream):
        sub_parser.add_argument("--acceleration", default="auto", help="auto, exact or an autotune candidate name")
        sub_parser.add_argument("--guidance", type=float, default=2.5)
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    runner = {"plan": _plan, "stream": _stream, "memory": _memory, "_rss": _rss_child}[args.mode]
    result = runner(args)
    if args.json or args.mode == "_rss":
        print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
