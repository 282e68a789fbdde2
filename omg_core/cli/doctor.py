"""``omg doctor``: what this machine can run fast, and what ``AccelerationConfig.auto()`` chose here."""

from __future__ import annotations

import json
import time
from typing import Annotated, Any

import typer

from omg_core.cli.options import JsonOption


def register(app: typer.Typer) -> None:
    app.command("doctor")(doctor)


_HINTS = (
    ("amx_bf16", "AMX: bf16 matrix tiles (bf16 is ~2x fp32)"),
    ("avx512_bf16", "AVX-512 BF16: bf16 dot products"),
    ("avx512_vnni", "AVX-512 VNNI: int8 dot products"),
    ("avx_vnni", "AVX-VNNI: int8 dot products"),
    ("asimddp", "ARM dot products: int8"),
)


def doctor(
    model: Annotated[
        str | None,
        typer.Option("--model", help="Resolve auto() for this checkpoint ('default': the shipped one); tunes if needed."),
    ] = None,
    retune: Annotated[bool, typer.Option("--retune", help="With --model: measure again even if a decision is cached.")] = False,
    threads: Annotated[
        int | None, typer.Option("--threads", min=1, help="torch intra-op threads (part of the decision's key).")
    ] = None,
    json_output: JsonOption = False,
) -> None:
    """Print the CPU's kernel-relevant features, the library versions and the cached auto-acceleration decisions.

    The auto-tuner times PyTorch fp32 / bf16 / int8 and ONNX Runtime fp32 / int8 denoiser calls on first use of a
    model on a machine and caches the fastest within its accuracy bound (never slower than fp32 eager).
    """
    import torch

    from omg_core.runtime.autotune import cache_root, cached_decisions, machine_fingerprint

    if threads is not None:
        torch.set_num_threads(threads)
    machine = machine_fingerprint()
    flags = set(machine["kernel_flags"])
    hints = [text for flag, text in _HINTS if flag in flags]
    if not flags & {"amx_bf16", "avx512_bf16"} and machine["arch"] in ("x86_64", "AMD64"):
        hints.append("no bf16 matrix units: expect bf16 to run 3-8x slower than fp32 here (auto() measures it)")
    payload: dict[str, Any] = {"machine": machine, "hints": hints, "cache": str(cache_root())}
    decision = None
    if model is not None:
        from omg_core.runtime.autotune import resolve_auto
        from omg_core.runtime.pipeline import OMG

        pipe = OMG.from_pretrained(None if model == "default" else model)

        def progress(message: str) -> None:
            if not json_output:
                typer.echo(f"  {message}", err=True)

        decision = resolve_auto(pipe.model, refresh=retune, progress=progress)
        payload["decision"] = decision.model_dump(mode="json")
    decisions = cached_decisions()
    payload["cached"] = [
        {
            "key": item.key,
            "chosen": item.chosen,
            "speedup": item.speedup,
            "parameters": item.model.get("parameters"),
            "weights": item.model.get("weights"),
            "torch_threads": item.machine.get("torch_threads"),
            "tuned_at": item.tuned_at,
        }
        for item in decisions
    ]
    if json_output:
        typer.echo(json.dumps(payload, indent=2))
        return
    typer.echo(f"cpu: {machine['cpu']} ({machine['arch']}, {machine['logical_cores']} logical cores)")
    typer.echo(f"kernel flags: {' '.join(machine['kernel_flags']) or 'none of interest'}; torch capability "
               f"{machine['torch_cpu_capability']}")
    typer.echo(f"torch {machine['torch']} ({machine['torch_threads']} threads), onnxruntime "
               f"{machine['onnxruntime'] or 'not installed'}, omg {machine['omg']}")
    for hint in hints:
        typer.echo(f"  - {hint}")
    if decision is not None:
        from omg_core.runtime.bench import format_decision

        state = "cached" if decision.from_cache else f"measured now in {decision.tuning_s:.1f} s"
        typer.echo(f"auto for {model}: {decision.summary()} [{state}]")
        for line in format_decision(decision):
            typer.echo(line)
    typer.echo(f"cached decisions ({cache_root() / 'auto'}): {len(decisions)}")
    for item in payload["cached"]:
        when = time.strftime("%Y-%m-%d %H:%M", time.localtime(item["tuned_at"]))
        speed = "" if item["speedup"] is None else f" {item['speedup']:.2f}x fp32"
        typer.echo(
            f"  {item['chosen']}{speed}: {(item['parameters'] or 0) / 1e6:.1f} M parameters, weights "
            f"{str(item['weights'])[:12]}, {item['torch_threads']} threads, {when}"
        )
