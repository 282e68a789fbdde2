"""Runtime benchmarks: the acceleration table, real-time replanning latency, and transition smoothness.

    python benchmarks/runtime.py table [--preset B] [--steps 50] [--repeats 3] [--threads N] [--json]
    python benchmarks/runtime.py realtime [--preset S] [--chunks 8] [--threads N] [--json]
    python benchmarks/runtime.py transitions [--model RUN] [--seconds 8] [--json]

``table`` is ``omg bench`` (see ``omg_core.runtime.bench``). ``realtime``
streams on a randomly initialized model of ``--preset`` with a text-like
context condition and real music (``../shared/data/audio``; 3 CFG branches:
null, text, audio) with the default setting, the fastest PyTorch setting
(bf16 + DiT cache) and ONNX Runtime + DiT cache, and reports the planning
latency per replan against the 0.5 s execution budget.
``transitions`` streams a timeline whose conditions switch every 2 s and
reports joint jerk at the switches and at the replanning seams against
inside the segments, next to the same statistic of real g1-moves clips. With
no ``--model`` it uses an untrained tiny model: the numbers then only show
that the measurement runs (an untrained model's motion is noise).

Numbers are printed, not asserted: shared machines are noisy, so timings are medians.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("OMG_SHARED", REPO.parent / "shared"))
AUDIO = SHARED / "data" / "audio"
G1_MOVES = SHARED / "data" / "g1-moves"
STATS = SHARED / "g1" / "stats" / "g1_125d_stats.json"


def _table(args: argparse.Namespace) -> dict[str, Any]:
    from omg_core.runtime.bench import format_report, run_bench

    report = run_bench(
        args.preset,
        steps=args.steps,
        repeats=args.repeats,
        warmup=args.warmup,
        rows=None if args.rows is None else args.rows.split(","),
        progress=None if args.json else lambda message: print(message, file=sys.stderr),
    )
    if not args.json:
        print(format_report(report))
    return report.model_dump(mode="json")


def _random_pipeline(preset: str, modalities: list[Any], directory: Path):
    """A randomly initialized checkpoint of ``preset`` (adapters perturbed so conditions matter), loaded as OMG."""
    from omg_core.model.denoiser import OMGDenoiser
    from omg_core.model.pretrained import save_pretrained
    from omg_core.motion.normalizer import Normalizer
    from omg_core.plugins import resolve_modalities
    from omg_core.runtime.pipeline import OMG

    torch.manual_seed(0)
    model = OMGDenoiser(preset, resolve_modalities(modalities))
    generator = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for module in model.modality_modules.values():
            for param in module.parameters():
                param.add_(0.02 * torch.randn(param.shape, generator=generator))
    save_pretrained(model, directory, normalizer=Normalizer.from_official_stats(STATS))
    return OMG.from_pretrained(directory)


def _realtime(args: argparse.Namespace) -> dict[str, Any]:
    from omg_core.runtime.acceleration import AccelerationConfig, DiTCacheConfig
    from omg_core.runtime.bench import (
        BENCH_MODALITY,
        BenchTextConfig,
        bench_modality,
        machine_info,
    )
    from omg_core.runtime.export import export_onnx, onnx_available
    from omg_core.runtime.pipeline import OMG

    music = str(AUDIO / "brahms_hungarian_dance_5.ogg")
    tokens = np.random.default_rng(0).standard_normal((50, 768)).astype(np.float32)  # cached T5-like embeddings
    results: dict[str, Any] = {"preset": args.preset, "random_init": True, "machine": machine_info().model_dump()}
    with bench_modality(), tempfile.TemporaryDirectory() as scratch:
        run = Path(scratch) / "run"
        pipe = _random_pipeline(args.preset, [BenchTextConfig(), "audio"], run)
        settings = [
            ("context_cache", pipe, AccelerationConfig()),
            ("fastest", pipe, AccelerationConfig.fastest()),
        ]
        if onnx_available()[0]:
            onnx_path = Path(scratch) / "step.onnx"
            export_onnx(pipe.model, onnx_path, verify=False)
            onnx_pipe = OMG.from_pretrained(run, onnx=onnx_path)
            settings.append(("onnxruntime_dit_cache", onnx_pipe, AccelerationConfig(dit_cache=DiTCacheConfig())))
        for name, runner, acceleration in settings:
            stream = runner.stream(
                conditions={BENCH_MODALITY: tokens, "audio": music},
                seconds=0.5 * (args.chunks + 1),
                steps=args.steps,
                acceleration=acceleration,
            )
            chunks = list(stream)
            latencies = [chunk.plan_seconds for chunk in chunks][1:]  # the first plan includes warm-up
            median = statistics.median(latencies)
            label = runner.sampler(acceleration).describe()
            results[name] = {
                "acceleration": label,
                "branches": chunks[-1].stats["branches"],
                "backend_calls": chunks[-1].stats["backend_calls"],
                "plan_s_median": median,
                "plan_s_min": min(latencies),
                "plan_s_max": max(latencies),
                "budget_s": 0.5,
                "keeps_up": median <= 0.5,
            }
            if not args.json:
                print(
                    f"{args.preset} {label:58s} plan {median * 1e3:7.1f} ms median, {min(latencies) * 1e3:7.1f} "
                    f"min, {max(latencies) * 1e3:7.1f} max per replan (budget 500 ms per 0.5 s executed)"
                )
    return results


def _real_clip_jerk() -> dict[str, float]:
    from omg_core.motion.io import load_motion
    from omg_core.runtime.streaming import joint_jerk

    values = []
    for path in sorted(G1_MOVES.glob("*.csv"))[::6]:
        values.append(float(joint_jerk(load_motion(path).qpos, 30.0).mean()))
    return {"clips": len(values), "mean_joint_jerk": float(np.mean(values)), "median": float(np.median(values))}


def _transitions(args: argparse.Namespace) -> dict[str, Any]:
    from omg_core.runtime.pipeline import OMG
    from omg_core.runtime.streaming import Timeline, transition_report

    songs = [str(AUDIO / name) for name in ("brahms_hungarian_dance_5.ogg", "vibe_ace.ogg", "trumpet_loop_90bpm.ogg")]
    with tempfile.TemporaryDirectory() as scratch:
        if args.model is None:
            pipe = _random_pipeline("tiny", ["audio"], Path(scratch) / "run")
            model_label = "untrained tiny (random init)"
        else:
            pipe = OMG.from_pretrained(args.model)
            model_label = args.model
        segments = []
        switch_every = 2.0
        count = int(np.ceil(args.seconds / switch_every))
        for index in range(count):
            inputs: dict[str, Any] = {}
            if "audio" in pipe.modalities:
                inputs["audio"] = songs[index % len(songs)]
            if "text" in pipe.modalities:
                inputs["text"] = ("a person walks forward", "a person dances", "a karate kick")[index % 3]
            if not inputs:
                sys.exit(f"error: the model has neither text nor audio (it has {pipe.modalities})")
            segments.append((index * switch_every, (index + 1) * switch_every, inputs))
        timeline = Timeline(segments)
        chunks = list(pipe.stream(conditions=timeline, seconds=args.seconds, steps=args.steps))
        qpos = np.concatenate([chunk.executed_qpos for chunk in chunks])
        report = transition_report(
            qpos,
            pipe.fps,
            switch_frames=timeline.switch_frames(pipe.fps),
            seam_frames=[chunk.start_frame for chunk in chunks[1:]],
        )
    results = {"model": model_label, "report": report, "real_g1_moves": _real_clip_jerk()}
    if not args.json:
        real = results["real_g1_moves"]["mean_joint_jerk"]
        print(f"model: {model_label}; {report['frames']} frames, {len(chunks)} replans")
        for key in ("switch", "seam", "inside"):
            value = report[f"{key}_mean"]
            print(f"  joint jerk at {key:7s}: {value:10.1f} rad/s^3" if value is not None else f"  {key}: n/a")
        print(f"  switch / inside = {report['switch_ratio']:.2f}, seam / inside = {report['seam_ratio']:.2f}")
        print(f"  real g1-moves clips: {real:.1f} rad/s^3 mean joint jerk")
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="mode", required=True)
    table = sub.add_parser("table", help="the acceleration table (omg bench)")
    table.add_argument("--preset", default="B")
    table.add_argument("--steps", type=int, default=50)
    table.add_argument("--repeats", type=int, default=3)
    table.add_argument("--warmup", type=int, default=1)
    table.add_argument("--rows", default=None)
    realtime = sub.add_parser("realtime", help="planning latency per replan")
    realtime.add_argument("--preset", default="S")
    realtime.add_argument("--chunks", type=int, default=8)
    realtime.add_argument("--steps", type=int, default=50)
    transitions = sub.add_parser("transitions", help="jerk at condition switches vs inside segments")
    transitions.add_argument("--model", default=None)
    transitions.add_argument("--seconds", type=float, default=8.0)
    transitions.add_argument("--steps", type=int, default=50)
    for sub_parser in (table, realtime, transitions):
        sub_parser.add_argument("--threads", type=int, default=None)
        sub_parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    runner = {"table": _table, "realtime": _realtime, "transitions": _transitions}[args.mode]
    result = runner(args)
    if args.json:
        print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
