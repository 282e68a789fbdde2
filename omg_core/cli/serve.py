"""``omg serve``: the planner as a service (official realtime protocol v1 over ZeroMQ), a live viewer, offline-track."""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from omg_core.cli.options import JsonOption, RobotOption, SamplerOption


def register(app: typer.Typer) -> None:
    app.command("serve")(serve)


def _echo_plan(plan: Any) -> None:
    omg = plan.metadata.get("omg", {})
    typer.echo(
        f"[plan {plan.plan_id:04d}] session={str(omg.get('session', ''))[:8]} frame={plan.request_tracker_frame:05d} "
        f"frames={plan.qpos_36.shape[0]} latency={plan.planning_latency_seconds * 1000:.0f}ms "
        f"skipped={omg.get('skipped_tracker_frames', 0)} prompt={plan.prompt!r}"
    )


def serve(
    model: Annotated[
        str | None,
        typer.Option("--model", "-m", help="Checkpoint directory or hub id (default: the model shipped with omg)."),
    ] = None,
    bind: Annotated[
        str,
        typer.Option(
            "--bind",
            help="ZeroMQ endpoint to serve on. Loopback by default; tcp://0.0.0.0:5555 (or an interface address) "
            "serves the network, without authentication.",
        ),
    ] = "tcp://127.0.0.1:5555",
    mode: Annotated[
        str,
        typer.Option(
            "--mode",
            help="sync: plan every request; async: a planner thread replans at the buffer threshold and skips the "
            "frames executed while planning; offline-track: generate the whole timeline, execute it in MuJoCo and "
            "write both to --out (no server).",
        ),
    ] = "sync",
    condition_sequence: Annotated[
        str | None,
        typer.Option(
            "--condition-sequence",
            help="Conditions in the official syntax, e.g. 'text[2]: walk forward | audio: song.wav': the default for "
            "requests that bring none (plan k of a session uses chunk k), and the timeline of offline-track.",
        ),
    ] = None,
    text: Annotated[str | None, typer.Option("--text", help="Default prompt for requests without conditions.")] = None,
    steps: Annotated[
        int | None, typer.Option("--steps", min=1, max=1000, help="Denoising steps per plan (default: the sampler's).")
    ] = None,
    sampler: SamplerOption = None,
    seed: Annotated[int, typer.Option("--seed", help="Seed of a session's plan 0 (plan k: seed + k).")] = 0,
    guidance: Annotated[
        str | None, typer.Option("--guidance", help="CFG: one scale (2.5) or per-modality scales (text=3,audio=1.5).")
    ] = None,
    replan_threshold: Annotated[
        int,
        typer.Option("--replan-threshold", min=0, help="async: replan when this many tracker frames are buffered."),
    ] = 40,
    tracker_fps: Annotated[
        float, typer.Option("--tracker-fps", min=1e-3, help="Tracker rate when a request does not say (Hz).")
    ] = 50.0,
    include_features: Annotated[
        bool, typer.Option("--include-features", help="Send the plans' 125-D motion features too.")
    ] = False,
    audio_type: Annotated[
        str, typer.Option("--audio-type", help="Condition-sequence audio: audio (per replan) or feature (precomputed).")
    ] = "audio",
    audio_step_frames: Annotated[
        int | None, typer.Option("--audio-step-frames", min=1, help="Audio frames advanced per repeated chunk.")
    ] = None,
    media_root: Annotated[
        Path | None,
        typer.Option("--media-root", help="Where relative paths of condition sequences are read (default: cwd)."),
    ] = None,
    max_payload_mb: Annotated[
        float, typer.Option("--max-payload-mb", min=0.01, help="Largest request payload answered (MiB, compressed).")
    ] = 16.0,
    viewer: Annotated[
        bool, typer.Option("--viewer", help="Also serve a live web page: the robot in MuJoCo executing the plans.")
    ] = False,
    viewer_host: Annotated[str, typer.Option("--viewer-host", help="Address of the web page.")] = "127.0.0.1",
    viewer_port: Annotated[int, typer.Option("--viewer-port", min=0, max=65535, help="Port of the web page.")] = 7860,
    tracker: Annotated[
        str, typer.Option("--tracker", help="Tracker executing the plans (viewer, offline-track): pd or a plugin's.")
    ] = "pd",
    root_assist: Annotated[
        float | None,
        typer.Option(
            "--root-assist",
            min=0.0,
            max=1.0,
            help="Bounded virtual root wrench (fraction of body weight) for the viewer / offline-track; 0: none. "
            "Default: 0.3 in the viewer (plain PD cannot balance a G1 for long), none in offline-track.",
        ),
    ] = None,
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="offline-track: directory for plan.npz, tracked.npz, summary.json.")
    ] = None,
    seconds: Annotated[
        float | None, typer.Option("--seconds", min=1e-3, help="offline-track: duration (default: the sequence's).")
    ] = None,
    run_seconds: Annotated[
        float | None, typer.Option("--run-seconds", min=0.0, help="Stop serving after this long (default: never).")
    ] = None,
    device: Annotated[str, typer.Option("--device", help="torch device (cpu, cuda, cuda:1).")] = "cpu",
    robot: RobotOption = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Print every plan sent.")] = False,
    json_output: JsonOption = False,
) -> None:
    """Serve plans to trackers over the official realtime protocol v1 (ZeroMQ REQ/REP), or run offline-track.

    A tracker sends robot_state_request messages (its history, tracker frame, buffered frames, optional prompt and
    condition-sequence metadata) and receives motion_plan_chunk replies; malformed requests get an error reply.
    """
    from omg_core.errors import ConfigError

    if mode not in ("sync", "async", "offline-track"):
        raise ConfigError(f"--mode must be sync, async or offline-track, got {mode!r}")
    if audio_type not in ("audio", "feature"):
        raise ConfigError(f"--audio-type must be audio or feature, got {audio_type!r}")
    from omg_core.runtime.pipeline import OMG

    from omg_core.diffusion.samplers import parse_sampler

    pipe = OMG.from_pretrained(
        model, device=device, robot=robot, sampler=None if sampler is None else parse_sampler(sampler)
    )
    if mode == "offline-track":
        _offline_track(
            pipe,
            condition_sequence=condition_sequence,
            text=text,
            out=out,
            seconds=seconds,
            seed=seed,
            steps=steps,
            guidance=guidance,
            tracker=tracker,
            root_assist=root_assist or None,
            audio_type=audio_type,
            audio_step_frames=audio_step_frames,
            media_root=media_root,
            json_output=json_output,
        )
        return
    from omg_core.serve.planner import PipelinePlanner, ServeConfig
    from omg_core.serve.server import PlanServer

    # Resolve AccelerationConfig.auto() before the first request: its one-time tuning must not eat a deadline.
    backend = pipe.sampler().describe()

    from pydantic import ValidationError

    try:
        config = ServeConfig(
            mode=mode,
            bind=bind,
            steps=steps,
            seed=seed,
            guidance=guidance,
            tracker_fps=tracker_fps,
            replan_threshold_frames=replan_threshold,
            include_motion_features=include_features,
            condition_sequence=condition_sequence,
            text=text,
            audio_type=audio_type,
            audio_step_frames=audio_step_frames,
            media_root=media_root,
            max_payload_bytes=int(max_payload_mb * (1 << 20)),
        )
    except ValidationError as exc:
        details = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
        raise ConfigError(f"omg serve: {details}") from None
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    server = PlanServer(PipelinePlanner(pipe, steps=steps, guidance=guidance), config, on_plan=_echo_plan if verbose else None)
    server.start()
    typer.echo(
        f"omg serve: {mode} planner on {server.endpoint} ({pipe.source}; modalities: {', '.join(pipe.modalities) or 'none'}; "
        f"{pipe.sampler_defaults.describe()} on {backend})"
    )
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set()) if threading.current_thread() is threading.main_thread() else None
    live = None
    try:
        if viewer:
            live = _start_viewer(
                pipe,
                server.endpoint,
                mode=mode,
                tracker=tracker,
                root_assist=0.3 if root_assist is None else (root_assist or None),
                host=viewer_host,
                port=viewer_port,
                replan_threshold=replan_threshold,
            )
            typer.echo(f"viewer: {live[0].url}")
        deadline = None if run_seconds is None else time.monotonic() + run_seconds
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            stop.wait(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        if live is not None:
            live[0].stop()
            live[1].close()
        server.close()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    counters = server.counters
    if json_output:
        typer.echo(json.dumps({"endpoint": server.endpoint, "mode": mode, "counters": counters}, indent=2))
    else:
        typer.echo(f"omg serve: stopped ({', '.join(f'{k}={v}' for k, v in sorted(counters.items())) or 'no requests'})")


def _start_viewer(
    pipe: Any, endpoint: str, *, mode: str, tracker: str, root_assist: float | None, host: str, port: int,
    replan_threshold: int,
) -> tuple[Any, Any]:
    from omg_core.serve.client import PlanClient
    from omg_core.serve.live import LiveTracker, LiveTrackerConfig
    from omg_core.serve.viewer import Viewer

    client = PlanClient(endpoint, timeout_s=60.0)
    live = LiveTracker(
        client,
        pipe.robot,
        LiveTrackerConfig(tracker=tracker, root_assist=root_assist, replan_threshold_frames=replan_threshold),
    )
    return Viewer(live, modalities=pipe.modalities, host=host, port=port, mode=mode).start(), client


def _offline_track(
    pipe: Any,
    *,
    condition_sequence: str | None,
    text: str | None,
    out: Path | None,
    seconds: float | None,
    seed: int,
    steps: int | None,
    guidance: str | None,
    tracker: str,
    root_assist: float | None,
    audio_type: str,
    audio_step_frames: int | None,
    media_root: Path | None,
    json_output: bool,
) -> None:
    from omg_core.errors import ConfigError
    from omg_core.motion.io import Motion, atomic_write, save_motion
    from omg_core.runtime.condition_sequence import generate_timeline
    from omg_core.runtime.streaming import Timeline
    from omg_core.sim.executor import Executor

    if out is None:
        raise ConfigError("--mode offline-track needs --out DIR (plan.npz, tracked.npz and summary.json go there)")
    if condition_sequence is not None and text is not None:
        raise ConfigError("give --condition-sequence or --text, not both")
    if condition_sequence is not None:
        timeline = Timeline.from_condition_sequence(
            condition_sequence,
            modalities=pipe.modalities,
            fps=pipe.fps,
            frames_per_chunk=pipe.horizon,
            audio_step_frames=audio_step_frames,
            audio_type=audio_type,
            base_dir=media_root,
        )
        description: Any = {"condition_sequence": condition_sequence, "segments": timeline.describe()}
    else:
        timeline = Timeline.constant({"text": text} if text else {})
        description = {"text": text}
        if seconds is None:
            seconds = pipe.horizon / pipe.fps
    motion = generate_timeline(
        pipe, timeline, seconds=seconds, seed=seed, steps=steps, guidance=guidance, description=description
    )
    result = Executor(pipe.robot).run(motion.qpos, motion.fps, tracker, root_assist=root_assist)
    out.mkdir(parents=True, exist_ok=True)
    plan_path = motion.save(out / "plan.npz", robot=pipe.robot)
    executed = result.qpos if result.diverged_frame is None else result.qpos[: max(result.diverged_frame, 1)]
    tracked_meta = {"source": str(plan_path), "tracker": result.tracker, "sim": result.summary()}
    tracked_path = save_motion(out / "tracked.npz", Motion(qpos=executed, fps=motion.fps, meta=tracked_meta))
    summary = {
        "plan": str(plan_path),
        "tracked": str(tracked_path),
        "frames": motion.num_frames,
        "seconds": motion.duration,
        "plans": len(motion.meta["plans"]),
        "tracker": result.tracker,
        "root_assist": root_assist,
        "sim": result.summary(),
        "generation_seconds": motion.meta["wall_seconds"],
    }
    with atomic_write(out / "summary.json") as handle:
        handle.write(json.dumps(summary, indent=2, default=float).encode())
    if json_output:
        typer.echo(json.dumps(summary, indent=2, default=float))
        return
    sim = summary["sim"]
    typer.echo(
        f"wrote {plan_path} ({motion.num_frames} frames, {summary['plans']} plans) and {tracked_path} "
        f"(tracker {result.tracker}: fallen={sim.get('fallen')}, joint-limit={sim.get('joint_limit_violated')})"
    )
