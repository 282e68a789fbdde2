"""``omg motion``: inspect and validate G1 motion files."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import numpy as np
import typer

from omg_core.cli.options import JsonOption, RobotOption

if TYPE_CHECKING:
    from omg_core.motion.g1 import G1
    from omg_core.motion.io import Motion
    from omg_core.motion.validation import ValidationReport

motion_app = typer.Typer(
    name="motion",
    help="Inspect and validate G1 motion files (g1-moves CSV, qpos36 .npz, MOTION.npz).",
    no_args_is_help=True,
)


def register(app: typer.Typer) -> None:
    app.add_typer(motion_app, name="motion")


def _range(values: np.ndarray) -> dict[str, float]:
    return {"min": float(values.min()), "mean": float(values.mean()), "max": float(values.max())}


def _fk_checks(robot: G1, motion: Motion) -> tuple[dict[str, dict[str, Any]], np.ndarray]:
    """Per foot: height ranges of its sole (lowest corner) and ankle-roll link; plus FK positions (T, 30, 3)."""
    import torch

    qpos = torch.from_numpy(motion.qpos.astype(np.float64))  # (T, 36)
    body_pos = robot.fk(qpos).numpy()  # (T, 30, 3)
    sole_height = robot.sole_points(qpos)[..., 2].amin(dim=-1).numpy()  # (T, 2 feet): lowest of 4 corners
    feet: dict[str, dict[str, Any]] = {}
    for index, foot in enumerate(robot.feet):
        feet[foot.side] = {
            "body": foot.body,
            "sole_height": _range(sole_height[:, index]),
            "link_height": _range(body_pos[:, foot.body_index, 2]),
        }
    return feet, body_pos


def _check_window_length(native: Motion, report: ValidationReport) -> None:
    """A warning when the clip cannot give one training window (``omg data build`` would drop it).

    A window is ``history`` frames then ``future`` frames at the training rate (30 FPS); the history is
    clamped at the clip's first frame (the official codec), so a clip needs only the ``future`` frames.
    """
    from omg_core.data.options import WindowOptions
    from omg_core.motion.io import DEFAULT_FPS
    from omg_core.motion.validation import IssueKind, Severity, ValidationIssue

    window = WindowOptions()
    training_fps = DEFAULT_FPS
    frames = int(np.floor((native.num_frames - 1) * training_fps / native.fps + 1e-9)) + 1 if native.num_frames else 0
    if frames >= window.future:
        return
    report.add(
        ValidationIssue(
            IssueKind.TOO_FEW_FRAMES,
            f"{native.num_frames} frames at {native.fps:g} fps ({native.duration:.2f} s, {frames} frames at "
            f"{training_fps:g} fps) is too short for one training window: a window predicts {window.future} frames "
            f"({window.future / training_fps:g} s at {training_fps:g} fps) after {window.history} history frames "
            "(clamped at the clip's start), so a clip needs at least "
            f"{window.future} frames at {training_fps:g} fps; `omg data build` drops it",
            severity=Severity.WARNING,
            count=native.num_frames,
        )
    )


def motion_summary(
    native: Motion,
    robot: G1,
    report: ValidationReport,
    *,
    file_format: str,
    fps: float | None = None,
) -> dict[str, Any]:
    """Everything ``omg motion info`` shows, as JSON-ready data.

    ``native`` is the motion at the file's own rate; it is inspected at ``fps``
    (None: as is). Joint-limit findings are added to ``report``.
    """
    from omg_core.motion.validation import check_joint_limits

    motion = native.resample(fps) if fps is not None else native
    limits, names = np.asarray(robot.joint_limits, dtype=np.float64), list(robot.joint_names)
    _, violations = check_joint_limits(motion.qpos.astype(np.float64), robot, report=report, source=motion.source)
    by_joint = {violation.joint: violation for violation in violations}
    joints = []
    for index, name in enumerate(names):
        values = motion.joint_pos[:, index]
        violation = by_joint.get(name)
        joints.append(
            {
                "name": name,
                "min": float(values.min()),
                "max": float(values.max()),
                "lower": float(limits[index, 0]),
                "upper": float(limits[index, 1]),
                "violation_frames": violation.num_frames if violation else 0,
                "max_excess": violation.max_excess if violation else 0.0,
            }
        )
    _check_window_length(native, report)
    feet, _ = _fk_checks(robot, motion)
    summary: dict[str, Any] = {
        "file": str(native.source) if native.source is not None else None,
        "format": file_format,
        "frames": motion.num_frames,
        "fps": motion.fps,
        "duration_s": motion.duration,
        "source_frames": native.num_frames,
        "source_fps": native.fps,
        "robot": str(robot.mjcf_path),
        "root_height": _range(motion.root_pos[:, 2]),
        "feet": feet,
        "joints": joints,
        "limit_violations": {
            "joints": len(violations),
            "frames": int(sum(v.num_frames for v in violations)),
            "per_joint": {v.joint: v.num_frames for v in violations},
        },
    }
    if native.body_pos is not None:
        # A MOTION.npz may carry its own FK points: compare them with this robot's FK.
        native_body_pos = robot.fk(native.qpos.astype(np.float64))  # (T, 30, 3)
        summary["body_pos_fk_error_m"] = float(np.abs(native.body_pos - native_body_pos).max())
    summary["validation"] = report.to_dict()
    return summary


@motion_app.command("info")
def info(
    file: Annotated[
        Path,
        typer.Argument(help="Motion file: a g1-moves .csv, a qpos36 .npz, or an OMG MOTION.npz.", show_default=False),
    ],
    json_output: JsonOption = False,
    robot: RobotOption = None,
    fps: Annotated[
        float,
        typer.Option(
            "--fps", min=0.0, help="Frame rate to inspect the motion at (resampled); 0 keeps the file's rate."
        ),
    ] = 30.0,
    source_fps: Annotated[
        float | None,
        typer.Option(
            "--source-fps",
            help="Frame rate of a file that records none (default: 60 for g1-moves CSV, 30 for qpos36 .npz).",
            show_default=False,
        ),
    ] = None,
    motion_format: Annotated[
        str | None,
        typer.Option(
            "--format",
            help="File format instead of detecting it from the name: g1-csv, qpos-npz or motion-npz.",
            show_default=False,
        ),
    ] = None,
) -> None:
    """Frames, fps, duration, joint ranges vs limits, FK foot and root heights, and validation issues."""
    from omg_core.errors import ConfigError
    from omg_core.motion.g1 import G1
    from omg_core.motion.io import MOTION_FORMATS, detect_format, load_motion
    from omg_core.motion.validation import ValidationReport

    if motion_format is not None and motion_format not in MOTION_FORMATS:
        raise ConfigError(f"--format must be one of {', '.join(MOTION_FORMATS)}, got {motion_format!r}")
    if source_fps is not None and not source_fps > 0:
        raise ConfigError(f"--source-fps must be a positive frame rate, got {source_fps:g}")
    file_format = motion_format or detect_format(file)
    report = ValidationReport(source=str(file))
    native = load_motion(file, format=file_format, fps=None, source_fps=source_fps, report=report)  # type: ignore[arg-type]
    g1 = G1.load(robot)
    summary = motion_summary(native, g1, report, file_format=file_format, fps=fps or None)
    if json_output:
        typer.echo(json.dumps(summary, indent=2))
        return
    _print_summary(summary)


def _print_summary(summary: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    overview = Table(title=f"Motion {summary['file']}", title_justify="left", show_header=False)
    overview.add_column("Field", style="bold")
    overview.add_column("Value")
    overview.add_row("format", str(summary["format"]))
    overview.add_row("frames", f"{summary['frames']} at {summary['fps']:g} fps")
    if summary["source_fps"] != summary["fps"]:
        overview.add_row("in file", f"{summary['source_frames']} frames at {summary['source_fps']:g} fps")
    overview.add_row("duration", f"{summary['duration_s']:.2f} s")
    root = summary["root_height"]
    overview.add_row("root height", f"{root['min']:.3f} … {root['max']:.3f} m (mean {root['mean']:.3f})")
    for side, foot in summary["feet"].items():
        sole, link = foot["sole_height"], foot["link_height"]
        overview.add_row(
            f"{side} sole height",
            f"{sole['min']:.3f} … {sole['max']:.3f} m (mean {sole['mean']:.3f}; {foot['body']} "
            f"{link['min']:.3f} … {link['max']:.3f} m)",
        )
    if "body_pos_fk_error_m" in summary:
        overview.add_row("body_pos vs FK", f"max {summary['body_pos_fk_error_m']:.2e} m")
    violations = summary["limit_violations"]
    overview.add_row(
        "limit violations",
        "none" if not violations["joints"] else f"{violations['joints']} joints, {violations['frames']} joint-frames",
    )
    overview.add_row("robot", str(summary["robot"]))
    console.print(overview)

    joints = Table(title="Joints (rad)", title_justify="left")
    for column in ("Joint", "Min", "Max", "Lower", "Upper", "Frames out", "Max excess"):
        joints.add_column(column, justify="left" if column == "Joint" else "right")
    for joint in summary["joints"]:
        out = joint["violation_frames"]
        style = "red" if out else None
        joints.add_row(
            joint["name"],
            f"{joint['min']:+.3f}",
            f"{joint['max']:+.3f}",
            f"{joint['lower']:+.3f}",
            f"{joint['upper']:+.3f}",
            str(out) if out else "-",
            f"{joint['max_excess']:.4f}" if out else "-",
            style=style,
        )
    console.print(joints)

    issues = summary["validation"]["issues"]
    if not issues:
        console.print("Validation: no issues.")
        return
    table = Table(title="Validation issues", title_justify="left")
    for column in ("Severity", "Kind", "Frames", "Message"):
        table.add_column(column)
    for issue in issues:
        frames = str(issue.get("frame", ""))
        if issue.get("frame_end") not in (None, issue.get("frame")):
            frames += f"-{issue['frame_end']}"
        table.add_row(
            issue["severity"],
            issue["kind"],
            frames,
            issue["message"],
            style="yellow" if issue["severity"] == "warning" else None,
        )
    console.print(table)


def _at_origin(qpos: np.ndarray) -> np.ndarray:
    """qpos (T, 36) moved so that frame 0's root stands over the origin, heading +x (height kept)."""
    import torch

    from omg_core.motion.rotations import quat_conjugate, quat_heading, quat_mul, quat_rotate

    q = torch.as_tensor(qpos, dtype=torch.float64).clone()
    heading_inverse = quat_conjugate(quat_heading(q[0, 3:7]))  # (4,)
    offset = q[0, :3].clone()
    offset[2] = 0.0
    q[:, :3] = quat_rotate(heading_inverse.expand(q.shape[0], 4), q[:, :3] - offset)
    q[:, 3:7] = quat_mul(heading_inverse.expand(q.shape[0], 4), q[:, 3:7])
    return q.numpy()


@motion_app.command("devices")
def devices(
    file: Annotated[Path, typer.Argument(help="Motion file (g1-moves CSV, qpos36 .npz, MOTION.npz).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Pico recording .npz to write (keypoints (T, 3, 7), fps).")],
    start: Annotated[float, typer.Option("--start", min=0.0, help="Seconds into the motion to start at.")] = 0.0,
    seconds: Annotated[
        float | None, typer.Option("--seconds", min=1e-3, help="Seconds to write (default: to the end).")
    ] = None,
    world: Annotated[
        bool,
        typer.Option(
            "--world/--at-origin",
            help="Keep the file's world frame, or (default) move the motion so that its first written frame stands "
            "at the origin facing +x, where `omg generate` starts without --history.",
        ),
    ] = False,
    robot: RobotOption = None,
    json_output: JsonOption = False,
) -> None:
    """The headset and controller poses a G1 performing this motion would have, as a Pico recording.

    The devices are G1 *proxies* (omg_core.motion.proxy_devices: headset on the head, controllers at the
    palms), at 30 FPS, in the format `omg generate --pico` and `load_pico_keypoints` read.
    """
    from omg_core.errors import ConfigError
    from omg_core.motion.proxy_devices import proxy_device_poses
    from omg_core.fileio import atomic_path, check_output_file
    from omg_core.motion.g1 import G1
    from omg_core.motion.io import load_motion

    check_output_file(out, what="--out", suffixes=(".npz",))
    motion = load_motion(file)  # 30 FPS
    first = int(round(start * motion.fps))
    last = motion.num_frames if seconds is None else min(motion.num_frames, first + int(round(seconds * motion.fps)))
    if last - first < 2:
        raise ConfigError(
            f"{file}: {motion.num_frames} frames at {motion.fps:g} fps; --start {start:g} s leaves "
            f"{max(0, last - first)} frame(s), at least 2 are needed"
        )
    qpos = motion.qpos[first:last].astype(np.float64)
    if not world:
        qpos = _at_origin(qpos)
    keypoints = proxy_device_poses(qpos, G1.load(robot)).astype(np.float32)  # (T, 3, 7)
    with atomic_path(out) as staging:
        with open(staging, "wb") as handle:
            np.savez(handle, keypoints=keypoints, fps=np.float64(motion.fps))
    summary = {
        "out": str(out),
        "frames": int(keypoints.shape[0]),
        "fps": motion.fps,
        "devices": ["head", "left_hand", "right_hand"],
        "frame": "world" if world else "first frame at the origin, heading +x",
    }
    if json_output:
        typer.echo(json.dumps(summary, indent=2))
        return
    typer.echo(f"wrote {out}: {summary['frames']} frames at {motion.fps:g} fps of G1-proxy devices ({summary['frame']})")
