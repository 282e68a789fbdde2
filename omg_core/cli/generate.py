"""``omg generate``: sample G1 motion from a checkpoint and raw modality inputs, write a MOTION.npz and/or a render.

Every installed modality — built-in or a third party's, all plugins alike — is
reachable from the command line as ``--NAME VALUE`` (underscores as dashes, e.g.
``--text "a karate kick"``, ``--human-ref joints.npy``) or ``--input NAME=VALUE``;
the value goes through the modality's ``from_cli``. A modality may declare
options of its own (:attr:`~omg_core.plugins.ModalitySpec.cli_options`), given
as ``--NAME-OPTION VALUE`` (e.g. ``--human-ref-fps 60``). Those options cannot be
typer parameters (plugins are only known at run time), so the command accepts
extra options and parses them itself against the registry; ``--help`` lists them
in its epilog.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer
from typer.core import TyperCommand

from omg_core.cli.options import JsonOption, RobotOption, SamplerOption

def register(app: typer.Typer) -> None:
    app.command(
        "generate",
        cls=_GenerateCommand,
        context_settings={"allow_extra_args": True, "ignore_unknown_options": True},
    )(generate)


def plugin_options(command_options: set[str] | frozenset[str] = frozenset()) -> dict[str, tuple[str, str | None]]:
    """``{"--flag": (modality, option)}`` for every registered modality (option None) and each of its ``cli_options``.

    A flag that would shadow one of the command's own options (``command_options``) is left out: the modality
    stays reachable as ``--input NAME=VALUE``.
    """
    from omg_core.plugins import list_modalities

    flags: dict[str, tuple[str, str | None]] = {}
    for name, spec in list_modalities().items():
        flag = "--" + name.replace("_", "-")
        if flag in command_options:
            continue
        flags[flag] = (name, None)
        for option, _ in spec.cli_options:
            flags[f"{flag}-{option.replace('_', '-')}"] = (name, option)
    return flags


def _command_options(command: Any) -> set[str]:
    return {opt for param in command.params for opt in (*getattr(param, "opts", ()), *getattr(param, "secondary_opts", ()))}


_PLUGIN_INPUTS = "omg.generate.plugin_inputs"


class _GenerateCommand(TyperCommand):
    """``generate`` that parses the plugin modality options itself and lists them in its help.

    The checks run in ``parse_args`` (not in the command body), so a misspelt option or a
    command that would write nothing is a usage error before any model loads, and also
    when the command is only parsed (``make_context``).
    """

    def format_help(self, ctx: Any, formatter: Any) -> None:
        self.epilog = _plugin_epilog(self)  # computed when shown: plugins are known only at run time
        super().format_help(ctx, formatter)

    def parse_args(self, ctx: Any, args: list[str]) -> list[str]:
        rest = super().parse_args(ctx, args)
        if not ctx.resilient_parsing:
            ctx.meta[_PLUGIN_INPUTS] = _parse_plugin_args(ctx, list(ctx.args))
            if ctx.params.get("out") is None and ctx.params.get("render") is None:
                ctx.fail("give --out MOTION.npz, --render FILE.gif|.mp4|.png, or both (nothing would be written)")
        return rest


def _plugin_epilog(command: Any) -> str:
    from omg_core.plugins import get_modality, modality_provider

    try:
        flags = plugin_options(_command_options(command))
    except Exception as exc:  # help must work even when the plugin registry cannot load
        return f"Modality options unavailable: {exc}"
    if not flags:
        return "Modality options: none installed (omg plugins list)."
    lines = []
    for flag, (name, option) in flags.items():
        spec = get_modality(name)
        if option is not None:
            text = dict(spec.cli_options)[option]
            lines.append(f"{flag} VALUE: {text} (modality '{name}')")
            continue
        info = modality_provider(name)
        package = info.package or info.name
        what = f"{spec.cli_help}; " if spec.cli_help else ""
        lines.append(f"{flag} VALUE: {what}modality '{name}' from {package} (same as --input {name}=VALUE)")
    return "Modality options (from the installed plugins):\n\n" + "\n\n".join(lines)


def _parse_plugin_args(ctx: typer.Context, args: list[str]) -> list[tuple[str, str, str, str | None]]:
    """``[(modality, value, how it was given, option)]`` from the extra arguments ``--NAME VALUE`` / ``--NAME=VALUE``."""
    flags = plugin_options(_command_options(ctx.command))
    parsed: list[tuple[str, str, str, str | None]] = []
    index = 0
    while index < len(args):
        arg = args[index]
        flag, sep, value = arg.partition("=")
        if not arg.startswith("--") or flag == "--":
            ctx.fail(f"unexpected argument {arg!r} (omg generate takes options only; see --help)")
        if flag not in flags:
            available = ", ".join(flags) or "none installed"
            ctx.fail(f"No such option: {flag}. Modality options: {available} (see omg generate --help)")
        if not sep:
            index += 1
            if index >= len(args):
                ctx.fail(f"Option '{flag}' requires a VALUE")
            value = args[index]
        name, option = flags[flag]
        parsed.append((name, value, flag, option))
        index += 1
    return parsed


def _parse_inputs(pairs: list[str]) -> list[tuple[str, str, str, str | None]]:
    from omg_core.errors import ConfigError

    inputs: list[tuple[str, str, str, str | None]] = []
    for pair in pairs:
        name, sep, value = pair.partition("=")
        name = name.strip()
        if not sep or not name:
            raise ConfigError(f"--input {pair!r}: expected NAME=VALUE, e.g. --input vision=frame.png")
        inputs.append((name, value, "--input", None))
    return inputs


def _raw_inputs(given: list[tuple[str, str, str, str | None]]) -> dict[str, Any]:
    """``{modality: raw input}``: each command-line value (and its options) through its spec's ``from_cli``."""
    from omg_core.errors import ConfigError, OMGError
    from omg_core.plugins import get_modality

    values: dict[str, tuple[str, str]] = {}
    options: dict[str, dict[str, tuple[str, str]]] = {}
    for name, value, how, option in given:
        if option is not None:
            if option in options.setdefault(name, {}):
                raise ConfigError(f"{how} is given twice")
            options[name][option] = (value, how)
            continue
        if name in values:
            raise ConfigError(f"modality {name!r} is given twice ({values[name][1]} and {how})")
        get_modality(name)  # unknown names: the registry's message lists the available ones
        values[name] = (value, how)
    inputs: dict[str, Any] = {}
    for name, extra in options.items():
        if name not in values:
            flag = next(iter(extra.values()))[1]
            raise ConfigError(f"{flag} needs --{name.replace('_', '-')} (or --input {name}=VALUE)")
    for name, (value, how) in values.items():
        spec = get_modality(name)
        given_options = {option: text for option, (text, _) in options.get(name, {}).items()}
        try:
            inputs[name] = spec.from_cli_options(value, given_options) if given_options else spec.from_cli(value)
        except OMGError:
            raise
        except Exception as exc:
            raise ConfigError(f"{how} {name}: {type(exc).__name__}: {exc}") from exc
    return inputs


def generate(
    ctx: typer.Context,
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="MOTION.npz to write (qpos, fps, body_pos, meta); optional with --render."),
    ] = None,
    model: Annotated[
        str | None,
        typer.Option("--model", "-m", help="Checkpoint directory or hub id (default: the model shipped with omg)."),
    ] = None,
    inputs: Annotated[
        list[str] | None,
        typer.Option("--input", help="Raw input of any modality as NAME=VALUE (a string or a path); repeatable."),
    ] = None,
    guidance: Annotated[
        str | None,
        typer.Option(
            "--guidance",
            help="CFG: one global scale (2.5) or per-modality scales (text=3,audio=1.5). "
            "Default: the model's recommended scales (config.json: recommended_guidance), else the paper's: "
            "2.5 for one modality (human_ref alone 2.0) and each modality's default for several (text 3 + audio 1.5).",
        ),
    ] = None,
    condition_sequence: Annotated[
        str | None,
        typer.Option(
            "--condition-sequence",
            help="One condition per plan in the official syntax, e.g. 'text[2]: walk forward | text: turn around | "
            "audio: song.wav' (plans of the model's horizon; --seconds defaults to the sequence's length). "
            "Not combined with the per-modality options.",
        ),
    ] = None,
    seconds: Annotated[
        float | None,
        typer.Option(
            "--seconds",
            min=1e-3,
            help="Duration to generate (s; default 2, or the sequence's; at most 3600 unless OMG_MAX_GENERATE_SECONDS "
            "is set).",
        ),
    ] = None,
    seed: Annotated[
        int, typer.Option("--seed", min=0, max=2**64 - 1, help="Seed of the sampling noise (0 .. 2**64-1).")
    ] = 0,
    steps: Annotated[
        int | None, typer.Option("--steps", min=1, max=1000, help="Denoising steps (default: the sampler's).")
    ] = None,
    sampler: SamplerOption = None,
    execute_seconds: Annotated[
        float | None,
        typer.Option("--execute-seconds", min=1e-3, help="Replan after this much of each plan (default: whole plan)."),
    ] = None,
    history: Annotated[
        Path | None,
        typer.Option("--history", help="Motion file to continue from (its last frames; default: standing)."),
    ] = None,
    seam_blend: Annotated[
        int | None,
        typer.Option(
            "--seam-blend",
            min=0,
            help="Frames over which each plan's jump away from the motion it continues fades out "
            "(0: raw plans; default: the sampling profile's: 8 for omg, 0 for official).",
        ),
    ] = None,
    ensemble_decay: Annotated[
        float | None,
        typer.Option(
            "--ensemble-decay",
            min=0.0,
            help="With --execute-seconds shorter than a plan: each executed frame averages the plans covering it, "
            "weighted exp(-decay x replans ago) (inf: the newest plan only; default: the profile's: 0.5 for omg, "
            "inf for official).",
        ),
    ] = None,
    clip_x0: Annotated[
        bool | None,
        typer.Option(
            "--clip-x0/--no-clip-x0",
            help="Keep every denoising step's x0 prediction inside the training data's per-channel range, the "
            "root rotation a rotation (default: on when the checkpoint's normalizer records that range).",
        ),
    ] = None,
    sampling_profile: Annotated[
        str | None,
        typer.Option(
            "--sampling-profile",
            help="omg (our DDIM spacing, clip_x0, seam blending, plan ensembling, recommended guidance) or official "
            "(the release's sampler and guidance defaults, none of our extras); default: the checkpoint's.",
        ),
    ] = None,
    device: Annotated[str, typer.Option("--device", help="torch device (cpu, cuda, cuda:1).")] = "cpu",
    bf16: Annotated[bool, typer.Option("--bf16", help="Run the denoiser steps in bfloat16 (PyTorch backend).")] = False,
    backend: Annotated[
        str,
        typer.Option(
            "--backend",
            help="auto (measured on this machine once, cached), torch or onnxruntime (exported into the cache).",
        ),
    ] = "auto",
    int8: Annotated[
        bool, typer.Option("--int8", help="int8 dynamic quantization of the denoiser (torch or onnxruntime backend).")
    ] = False,
    dit_cache: Annotated[
        float | None,
        typer.Option("--dit-cache", min=0.0, help="Enable the DiT timestep cache with this threshold (e.g. 1.0)."),
    ] = None,
    onnx: Annotated[
        Path | None, typer.Option("--onnx", help="Run the denoiser steps in ONNX Runtime from this export.")
    ] = None,
    render: Annotated[
        Path | None, typer.Option("--render", help="Draw the motion to this .gif / .mp4 / .png (with --out, or instead of it).")
    ] = None,
    robot: RobotOption = None,
    json_output: JsonOption = False,
) -> None:
    """Generate motion with MODEL conditioned on the given inputs; write it to OUT and/or draw it to RENDER.

    Motion longer than the model's 2 s horizon is generated by replanning from the generated motion.
    Every installed modality NAME takes --NAME VALUE (`omg generate --help` lists them): the built-in plugins
    add --text PROMPT, --audio FILE, --human-ref FILE (with --human-ref-fps FPS), --pico FILE and
    --vision IMAGE:COMMAND; a plugin's modality comes with its own.
    """
    from omg_core import limits
    from omg_core.errors import ConfigError
    from omg_core.fileio import check_output_file
    from omg_core.motion.io import load_motion
    from omg_core.runtime.acceleration import AccelerationConfig, DiTCacheConfig
    from omg_core.runtime.pipeline import OMG, check_seed

    # everything that can be checked before the model loads and samples is checked here: no lost work
    if out is not None:
        check_output_file(out, what="--out", suffixes=(".npz",))
    if render is not None:
        from omg_core.sim.render import OUTPUT_SUFFIXES

        check_output_file(render, what="--render", suffixes=OUTPUT_SUFFIXES)
    if seconds is not None:
        limits.check_seconds(seconds, "--seconds")
    check_seed(seed)
    if guidance is not None:
        from omg_core.runtime.pipeline import _parse_guidance_text

        _parse_guidance_text(guidance)
    plugin_given = ctx.meta.get(_PLUGIN_INPUTS)
    if plugin_given is None:  # invoked without _GenerateCommand's parsing (e.g. registered elsewhere)
        plugin_given = _parse_plugin_args(ctx, list(ctx.args))
    modality_inputs: dict[str, Any] = _raw_inputs(_parse_inputs(inputs or []) + plugin_given)
    from omg_core.diffusion.samplers import parse_sampler

    if backend not in ("auto", "torch", "onnxruntime"):
        raise ConfigError(f"--backend must be auto, torch or onnxruntime, got {backend!r}")
    if bf16 and int8:
        raise ConfigError("give --bf16 or --int8, not both")
    if (bf16 or int8) and backend == "auto":
        backend = "torch"  # an explicit precision is a PyTorch choice unless --backend onnxruntime says otherwise
    acceleration = AccelerationConfig(
        backend=backend,
        precision="bf16" if bf16 else ("int8" if int8 else "fp32"),
        dit_cache=None if dit_cache is None else DiTCacheConfig(threshold=dit_cache),
    )
    pipe = OMG.from_pretrained(
        model, device=device, acceleration=acceleration, robot=robot, onnx=onnx, sampling_profile=sampling_profile,
        sampler=None if sampler is None else parse_sampler(sampler),
    )
    history_qpos = None
    if history is not None:
        history_qpos = load_motion(history, fps=pipe.fps).qpos[-pipe.history_len :]
    if condition_sequence is not None:
        motion = _generate_sequence(
            pipe,
            condition_sequence,
            modality_inputs,
            history=history_qpos,
            seconds=seconds,
            seed=seed,
            steps=steps,
            guidance=guidance,
            execute_seconds=execute_seconds,
            seam_blend_frames=seam_blend,
            ensemble_decay=ensemble_decay,
            clip_x0=clip_x0,
        )
    else:
        motion = pipe.generate(
            history=history_qpos,
            seconds=2.0 if seconds is None else seconds,
            seed=seed,
            steps=steps,
            guidance=guidance,
            execute_seconds=execute_seconds,
            seam_blend_frames=seam_blend,
            ensemble_decay=ensemble_decay,
            clip_x0=clip_x0,
            **modality_inputs,
        )
    written = None if out is None else motion.save(out, robot=pipe.robot)
    summary: dict[str, Any] = {
        "out": None if written is None else str(written),
        "frames": motion.num_frames,
        "fps": motion.fps,
        "seconds": motion.duration,
        "model": motion.meta["model"],
        "conditions": motion.meta["conditions"],
        "guidance": motion.meta.get("guidance"),
        "seed": seed,
        "steps": motion.meta.get("steps"),
        "sampler": motion.meta.get("sampler"),
        "acceleration": motion.meta.get("acceleration"),
        "plans": motion.meta["plans"],
        "wall_seconds": motion.meta["wall_seconds"],
    }
    if render is not None:
        from omg_core.sim.render import render_motion

        summary["render"] = str(render_motion(render, motion.qpos, motion.fps, pipe.robot))
    if json_output:
        typer.echo(json.dumps(summary, indent=2))
        return
    plans = summary["plans"]
    sampling = sum(plan["sampling_ms"] for plan in plans)
    typer.echo(
        f"{'generated' if written is None else f'wrote {written}:'} {motion.num_frames} frames ({motion.duration:.2f} s at {motion.fps:g} FPS), "
        f"{len(plans)} plan(s), sampling {sampling:.0f} ms ({summary['acceleration']})"
    )
    conditions = ", ".join(f"{k}={json.dumps(v)}" for k, v in summary["conditions"].items()) or "none"
    typer.echo(f"conditions: {conditions}; guidance: {json.dumps(summary['guidance'])}")
    if render is not None:
        typer.echo(f"rendered {summary['render']}")


def _generate_sequence(pipe: Any, sequence: str, modality_inputs: dict[str, Any], **options: Any) -> Any:
    """``omg generate --condition-sequence``: one plan per chunk of the official condition sequence."""
    from omg_core.errors import ConfigError
    from omg_core.runtime.condition_sequence import generate_timeline
    from omg_core.runtime.streaming import Timeline

    if modality_inputs:
        raise ConfigError(
            f"--condition-sequence sets every condition; drop the modality options ({', '.join(modality_inputs)})"
        )
    timeline = Timeline.from_condition_sequence(
        sequence, modalities=pipe.modalities, fps=pipe.fps, frames_per_chunk=pipe.horizon
    )
    motion = generate_timeline(
        pipe,
        timeline,
        description={"condition_sequence": sequence, "segments": timeline.describe()},
        **options,
    )
    motion.meta["acceleration"] = pipe.sampler().describe()
    return motion
