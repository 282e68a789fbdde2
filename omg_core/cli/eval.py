"""``omg eval``: the paper's benchmark tables, and ``omg eval train-evaluator`` for the text-motion evaluator.

::

    omg eval --model RUN --data DATASET --task text --evaluator EVAL [--num-samples N] [--seed S] [--out DIR] [--json]
    omg eval --motions DIR --data DATASET --task audio         # a folder of MOTION.npz named by a manifest
    omg eval --model RUN --data DATASET --task rollout [--rollout-seconds 30] [--no-sim]   # 30 s of replanning
    omg eval train-evaluator --data DATASET --text-encoder ID --out EVAL
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, Any

import typer

from omg_core.cli.options import JsonOption, RobotOption, SamplerOption

__all__ = ["eval_app", "register"]

eval_app = typer.Typer(
    name="eval",
    help="Evaluate a model (or a folder of motions) on a dataset: the paper's table for one task.",
    invoke_without_command=True,
)


def register(app: typer.Typer) -> None:
    app.add_typer(eval_app, name="eval")


def _set_threads(threads: int | None) -> None:
    if threads is not None:
        import torch

        torch.set_num_threads(threads)


def _eval_threads(threads: int | None, device: str) -> None:
    """``omg eval`` on CPU runs one intra-op thread unless ``--threads`` says otherwise.

    Evaluation samples one window at a time (batch 1, small matrices), where
    torch's per-op thread hand-off costs more than it saves, and on a few
    shared cores (a training job beside it) extra threads oversubscribe them:
    a 32-sample text table took 34 s with 1 thread and 5.4 min with 2 on a
    2-core host (docs/evaluation.md, "Measured").
    """
    if threads is None and str(device).startswith("cpu"):
        threads = 1
    _set_threads(threads)


def _json_ready(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    return value


@eval_app.callback(invoke_without_command=True)
def evaluate(
    ctx: typer.Context,
    data: Annotated[
        Path | None, typer.Option("--data", "-d", help="Dataset directory (omg data build) whose windows are evaluated.")
    ] = None,
    task: Annotated[
        str | None,
        typer.Option(
            "--task",
            "-t",
            help="A task the installed plugins register (omg plugins list; built-in: text, audio, human_ref, pico), "
            "rollout (30 s of replanning per window), or a closed-loop plugin task (e.g. perceptive-locomotion).",
        ),
    ] = None,
    task_options: Annotated[
        list[str] | None,
        typer.Option(
            "--task-option",
            help="Closed-loop plugin tasks: KEY=VALUE option of the task (repeatable), e.g. layouts_per_color=30.",
            show_default=False,
        ),
    ] = None,
    model: Annotated[str | None, typer.Option("--model", "-m", help="Checkpoint directory or hub id to evaluate.")] = None,
    motions: Annotated[
        Path | None,
        typer.Option("--motions", help="Evaluate this folder of MOTION.npz (with manifest.json) instead of a model."),
    ] = None,
    evaluator: Annotated[
        Path | None,
        typer.Option(
            "--evaluator",
            help="Text-motion evaluator directory (task text; without it FID, Matching, R@K and Diversity are skipped).",
        ),
    ] = None,
    num_samples: Annotated[
        int | None,
        typer.Option(
            "--num-samples", "-n", min=2, help="Windows to evaluate (default: the paper's 1024 / 512; rollout 16)."
        ),
    ] = None,
    baseline: Annotated[
        str,
        typer.Option(
            "--baseline",
            help="Baseline row computed by the same code: repeat-last (last history frame held) or none.",
        ),
    ] = "repeat-last",
    rollout_seconds: Annotated[
        float, typer.Option("--rollout-seconds", min=0.1, help="Task rollout: seconds generated per window.")
    ] = 30.0,
    execute_seconds: Annotated[
        float,
        typer.Option("--execute-seconds", min=0.01, help="Task rollout: seconds kept of each 2 s plan before replanning."),
    ] = 0.5,
    upright_height: Annotated[
        float, typer.Option("--upright-height", min=0.01, help="Task rollout: upright needs the pelvis this high (m).")
    ] = 0.45,
    upright_tilt: Annotated[
        float,
        typer.Option("--upright-tilt", min=1.0, max=180.0, help="Task rollout: upright needs torso tilt at most (deg)."),
    ] = 100.0,
    closed_loop: Annotated[
        bool,
        typer.Option(
            "--closed-loop",
            help="Task rollout: the tracker executes every plan (one continuous simulation) and the stream replans "
            "from the executed state; real clips are executed by the same tracker.",
        ),
    ] = False,
    seed: Annotated[int, typer.Option("--seed", help="Seeds the window sample and the generations.")] = 0,
    split: Annotated[str, typer.Option("--split", help="val | train | all")] = "val",
    steps: Annotated[
        int | None, typer.Option("--steps", min=1, max=1000, help="Denoising steps per generation (default: the sampler's).")
    ] = None,
    sampler: SamplerOption = None,
    samples_per_window: Annotated[
        int,
        typer.Option(
            "--samples-per-window",
            min=1,
            max=64,
            help="Window tasks: draws per window. K > 1 adds best-of-K (minADE, minFDE), mean-of-K and all-draws "
            "GT MPJPE and the draws' spread (APD); the other columns stay on the first draw.",
        ),
    ] = 1,
    guidance: Annotated[
        str | None, typer.Option("--guidance", help="Global scale or per modality, e.g. 'text=3' (default: model's).")
    ] = None,
    clip_x0: Annotated[
        bool | None,
        typer.Option(
            "--clip-x0/--no-clip-x0",
            help="Keep each denoising step's x0 in the training data's range (default: the model's; see omg generate).",
        ),
    ] = None,
    pairing: Annotated[
        str,
        typer.Option(
            "--pairing",
            help="matched (each window's own condition) or shuffled (another window's condition, scored against its "
            "own: does the model follow the condition?).",
        ),
    ] = "matched",
    fid_std_floor: Annotated[
        float | None,
        typer.Option(
            "--fid-std-floor",
            min=0.0,
            help="Task audio: floor each feature's std at this fraction of the median std before FID_k / FID_g "
            "(default: none, the literature's std + 1e-10; 0.3 was our former default).",
        ),
    ] = None,
    no_sim: Annotated[bool, typer.Option("--no-sim", help="Skip the tracker (no tracker-executed columns).")] = False,
    tracker: Annotated[
        str, typer.Option("--tracker", help="Tracker that executes the motions (built-in: wbc, pd; more from plugins).")
    ] = "wbc",
    root_assist: Annotated[
        float | None,
        typer.Option("--root-assist", min=0.0, max=1.0, help="Executor root assist, fraction of body weight (aid)."),
    ] = None,
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="Write results.json, manifest.json, eval.png, motions/ here.")
    ] = None,
    manifest_only: Annotated[
        bool, typer.Option("--manifest-only", help="Only select the samples and write --out/manifest.json.")
    ] = False,
    device: Annotated[str, typer.Option("--device", help="Torch device of the model and the evaluator.")] = "cpu",
    threads: Annotated[
        int | None,
        typer.Option(
            "--threads", min=1, help="Torch CPU threads (default on CPU: 1, fastest for batch-1 sampling on shared cores)."
        ),
    ] = None,
    robot: RobotOption = None,
    json_output: JsonOption = False,
) -> None:
    """Evaluate a model or a motions folder on one task and print the paper's table for it."""
    if ctx.invoked_subcommand is not None:
        return
    _eval_threads(threads, device)
    from omg_core.errors import ConfigError
    from omg_core.eval.rollout import UprightCriteria
    from omg_core.eval.runner import (
        BASELINES,
        EvalConfig,
        run_eval,
        write_manifest_only,
    )

    from omg_core.eval.experiment_tasks import list_tasks

    if task is not None and task in list_tasks():  # a closed-loop task a plugin provides (experiment_tasks)
        from omg_core.cli.eval_tasks import run_plugin_task

        run_plugin_task(
            task, model=model, seed=seed, steps=steps, guidance=guidance, simulate=not no_sim, tracker=tracker,
            device=device, options=task_options, out=out, json_output=json_output,
        )
        return
    from omg_core.eval.tasks import ROLLOUT_TASK, get_eval_task

    if task is not None and task != ROLLOUT_TASK:
        get_eval_task(task)  # unknown names: the error lists the registered and the closed-loop tasks
    if task_options:
        raise ConfigError("omg eval: --task-option is for plugin tasks; the built-in tasks take their own options")
    if data is None:
        raise ConfigError("omg eval: --data DATASET is required (see `omg eval --help`)")
    if split not in ("val", "train", "all"):
        raise ConfigError(f"omg eval: --split must be val, train or all, got {split!r}")
    if baseline not in BASELINES:
        raise ConfigError(f"omg eval: --baseline must be one of {', '.join(BASELINES)}, got {baseline!r}")
    if pairing not in ("matched", "shuffled"):
        raise ConfigError(f"omg eval: --pairing must be matched or shuffled, got {pairing!r}")
    if fid_std_floor is not None and fid_std_floor <= 0:
        raise ConfigError(f"omg eval: --fid-std-floor must be > 0, got {fid_std_floor}")
    parsed_guidance: float | str | None = guidance
    if guidance is not None:
        try:
            parsed_guidance = float(guidance)
        except ValueError:
            parsed_guidance = guidance
    config = EvalConfig(
        task=task,  # type: ignore[arg-type]
        num_samples=num_samples,
        seed=seed,
        split=split,  # type: ignore[arg-type]
        steps=steps,
        sampler=sampler,
        samples_per_window=samples_per_window,
        clip_x0=clip_x0,
        guidance=parsed_guidance,
        simulate=not no_sim,
        tracker=tracker,
        root_assist=root_assist or None,
        baseline=baseline,  # type: ignore[arg-type]
        rollout_seconds=rollout_seconds,
        execute_seconds=execute_seconds,
        pairing=pairing,  # type: ignore[arg-type]
        fid_std_floor=fid_std_floor,
        upright=UprightCriteria(pelvis_height_min_m=upright_height, torso_tilt_max_deg=upright_tilt),
        closed_loop=closed_loop,
    )
    if manifest_only:
        if out is None:
            raise ConfigError("omg eval --manifest-only: --out DIR is required")
        samples = write_manifest_only(config, data, out)
        typer.echo(f"wrote {out / 'manifest.json'} ({len(samples)} samples)")
        return

    from omg_core.motion.g1 import G1

    g1 = G1.load(robot)
    progress_bar = None
    if not json_output:
        from rich.progress import Progress

        progress_bar = Progress(transient=True)
    tasks: dict[str, Any] = {}

    def progress(stage: str, done: int, total: int) -> None:
        if progress_bar is None:
            return
        if stage not in tasks:
            tasks[stage] = progress_bar.add_task(stage, total=total)
        progress_bar.update(tasks[stage], completed=done)

    if progress_bar is not None:
        progress_bar.start()
    try:
        result = run_eval(
            config,
            data,
            model=model,
            motions_dir=motions,
            evaluator=evaluator,
            out_dir=out,
            robot=g1,
            device=device,
            progress=progress,
        )
    finally:
        if progress_bar is not None:
            progress_bar.stop()
    if json_output:
        from omg_core.eval.report import columns_payload

        payload = result.to_dict()
        payload["columns"] = columns_payload(result)
        typer.echo(json.dumps(_json_ready(payload), indent=2))
        return
    from omg_core.eval.report import print_table

    print_table(result)
    if out is not None:
        typer.echo(f"wrote {out}/results.json, manifest.json, eval.png")


@eval_app.command("train-evaluator")
def train_evaluator_command(
    data: Annotated[Path, typer.Option("--data", "-d", help="Dataset directory with captions (omg data build).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Directory to write the evaluator to.")],
    text_encoder: Annotated[
        str,
        typer.Option("--text-encoder", help="Frozen HF text encoder: hub id or local directory (paper: T5-3B)."),
    ] = "google-t5/t5-3b",
    preset: Annotated[str, typer.Option("--preset", help="paper (512 wide, 4 layers) | small (CPU)")] = "paper",
    steps: Annotated[int, typer.Option("--steps", min=1, help="Optimizer steps.")] = 2000,
    batch_size: Annotated[int, typer.Option("--batch-size", min=2, help="Pairs per InfoNCE batch.")] = 32,
    learning_rate: Annotated[float, typer.Option("--lr", min=0.0, help="AdamW learning rate.")] = 1e-4,
    stride: Annotated[int, typer.Option("--stride", min=1, help="Frames between training windows.")] = 15,
    split: Annotated[str, typer.Option("--split", help="Split to train on: train | all")] = "train",
    seed: Annotated[int, typer.Option("--seed", help="Seed of initialization and batches.")] = 0,
    device: Annotated[str, typer.Option("--device", help="Torch device to train on.")] = "cpu",
    threads: Annotated[int | None, typer.Option("--threads", min=1, help="Torch CPU threads.")] = None,
    robot: RobotOption = None,
    json_output: JsonOption = False,
) -> None:
    """Train the contrastive text-motion evaluator (symmetric InfoNCE) on a dataset's captioned windows."""
    _set_threads(threads)
    from omg_core.errors import ConfigError
    from omg_core.eval.evaluator import (
        EVALUATOR_PRESETS,
        EvaluatorConfig,
        EvaluatorTrainingConfig,
        retrieval_check,
        samples_from_dataset,
        train_evaluator,
    )
    from omg_core.motion.g1 import G1

    if preset not in EVALUATOR_PRESETS:
        raise ConfigError(f"--preset must be one of {', '.join(EVALUATOR_PRESETS)}, got {preset!r}")
    if split not in ("train", "all"):
        raise ConfigError(f"--split must be train or all, got {split!r}")
    g1 = G1.load(robot)
    samples = samples_from_dataset(data, split=split, stride=stride, g1=g1)  # type: ignore[arg-type]
    config = EvaluatorConfig(text_encoder=text_encoder, **EVALUATOR_PRESETS[preset])
    training = EvaluatorTrainingConfig(
        steps=steps, batch_size=batch_size, learning_rate=learning_rate, seed=seed, warmup_steps=min(100, steps // 10)
    )

    def log(entry: dict[str, Any]) -> None:
        if not json_output:
            typer.echo(
                f"step {entry['step']:5d}  loss {entry['loss']:.4f}  temperature {entry['temperature']:.4f}  "
                f"lr {entry['lr']:.2e}"
            )

    result = train_evaluator(samples, config, training, device=device, log=log)
    summary = result.summary()
    summary["windows"] = len(samples)
    summary["data"] = str(data)
    summary["split"] = split
    held_out = None
    if split == "train":
        try:
            held_out = samples_from_dataset(data, split="val", stride=stride, g1=g1)
        except ConfigError:
            held_out = None
    if held_out is not None and len(dict.fromkeys(held_out.groups)) >= 2:
        summary["val_retrieval"] = retrieval_check(result.evaluator, held_out, seed=seed)
    result.evaluator.save_pretrained(out, metadata=_json_ready(summary))
    if json_output:
        typer.echo(json.dumps(_json_ready({**summary, "out": str(out)}), indent=2))
        return
    retrieval = summary["retrieval"]
    typer.echo(
        f"trained on {len(samples)} windows in {summary['wall_time_s']:.1f} s: loss {summary['first_loss']:.3f} -> "
        f"{summary['final_loss']:.3f}; training-pair R@1 {retrieval['r@1']:.3f} "
        f"(chance {retrieval['chance_r1']:.3f}), R@3 {retrieval['r@3']:.3f}"
    )
    if "val_retrieval" in summary:
        val = summary["val_retrieval"]
        typer.echo(f"val R@1 {val['r@1']:.3f} (chance {val['chance_r1']:.3f}), R@3 {val['r@3']:.3f}")
    typer.echo(f"wrote {out}")
