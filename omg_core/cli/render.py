"""``omg render``: draw a motion headlessly to .gif / .mp4 / .png."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from omg_core.cli.options import JsonOption, RobotOption


def register(app: typer.Typer) -> None:
    app.command("render")(render)


def render(
    motion: Annotated[Path, typer.Argument(help="MOTION.npz, qpos .npz or g1-moves .csv to draw.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output file: .gif, .mp4 (needs imageio-ffmpeg) or .png.")],
    width: Annotated[int, typer.Option("--width", min=16, max=4096, help="Width of one panel (px).")] = 640,
    height: Annotated[int, typer.Option("--height", min=16, max=4096, help="Height of one panel (px).")] = 480,
    fps: Annotated[
        float | None, typer.Option("--fps", min=0.1, help="Output frame rate (default 30 for MP4, 25 for GIF).")
    ] = None,
    side_by_side: Annotated[
        bool,
        typer.Option("--side-by-side", help="Execute the motion in MuJoCo and show reference | executed."),
    ] = False,
    overlay: Annotated[
        bool,
        typer.Option("--overlay", help="Execute the motion and draw the reference as a translucent ghost."),
    ] = False,
    root_assist: Annotated[
        float | None,
        typer.Option(
            "--root-assist", min=0.0, max=1.0, help="Root assist for the execution (fraction of body weight)."
        ),
    ] = None,
    tracker: Annotated[
        str, typer.Option("--tracker", help="Tracker of --side-by-side / --overlay (built-in: wbc, pd; plugins).")
    ] = "wbc",
    frame: Annotated[
        int | None, typer.Option("--frame", min=0, help="For .png: the frame to draw (default: the middle one).")
    ] = None,
    seconds: Annotated[
        float | None, typer.Option("--seconds", min=0.1, help="Only draw the first SECONDS of the motion.")
    ] = None,
    robot: RobotOption = None,
    json_output: JsonOption = False,
) -> None:
    """Render MOTION headlessly (EGL, else OSMesa) with a tracking camera over a grid floor.

    Plain rendering draws the motion kinematically.

    With --side-by-side or --overlay the motion is first executed with --tracker (default wbc, as `omg track`).
    """
    from omg_core.errors import ConfigError
    from omg_core.fileio import check_output_file
    from omg_core.motion.g1 import G1
    from omg_core.motion.io import load_motion
    from omg_core.sim.render import OUTPUT_SUFFIXES, RenderConfig, render_motion

    if side_by_side and overlay:
        raise ConfigError("choose one of --side-by-side and --overlay")
    check_output_file(out, what="--out", suffixes=OUTPUT_SUFFIXES)
    loaded = load_motion(motion)
    qpos = loaded.qpos
    if seconds is not None:
        qpos = qpos[: max(2, int(round(seconds * loaded.fps)) + 1)]
    g1 = G1.load(robot)
    config = RenderConfig(width=width, height=height, fps=fps)
    summary: dict[str, object] = {"motion": str(motion), "out": str(out), "frames_in": int(qpos.shape[0])}
    if side_by_side or overlay:
        from omg_core.sim.executor import execute

        result = execute(qpos, loaded.fps, g1, tracker=tracker, root_assist=root_assist or None)
        render_motion(
            out,
            result.qpos,
            loaded.fps,
            g1,
            reference_qpos=result.reference_qpos,
            layout="side_by_side" if side_by_side else "overlay",
            config=config,
            frame=frame,
        )
        summary.update({"kept": result.kept, "fall_frame": result.fall_frame})
    else:
        render_motion(out, qpos, loaded.fps, g1, config=config, frame=frame)
    summary["bytes"] = out.stat().st_size
    if json_output:
        typer.echo(json.dumps(summary, indent=2))
    else:
        typer.echo(f"wrote {out} ({summary['bytes'] / 1024:.0f} KiB)")
