"""``omg track``: execute a motion in MuJoCo and report fall / joint-limit / tracking error."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from omg_core.cli.options import JsonOption, RobotOption


def register(app: typer.Typer) -> None:
    app.command("track")(track)


def track(
    motion: Annotated[Path, typer.Argument(help="MOTION.npz, qpos .npz or g1-moves .csv to execute.")],
    json_output: JsonOption = False,
    robot: RobotOption = None,
    root_assist: Annotated[
        float | None,
        typer.Option(
            "--root-assist",
            min=0.0,
            max=1.0,
            help="Aid, not physics: pull the pelvis toward the reference with a wrench capped at this "
            "fraction of body weight (default off).",
        ),
    ] = None,
    tracker: Annotated[
        str, typer.Option("--tracker", help="Tracker name (built-in: wbc, pd = the paper's PD executor; more from plugins).")
    ] = "wbc",
    reject_joint_limits: Annotated[
        bool, typer.Option("--reject-joint-limits", help="Also reject when executed joints leave their range.")
    ] = False,
    feasibility_score: Annotated[
        bool, typer.Option("--feasibility", help="Also compute the tracker-free feasibility score of the reference.")
    ] = False,
    out: Annotated[Path | None, typer.Option("--out", help="Write the executed motion to this MOTION.npz.")] = None,
) -> None:
    """Execute MOTION in MuJoCo with a tracker (default wbc; 50 Hz control, 500 Hz physics) and report the outcome.

    Fall rule: root height / tilt for >= 10 frames (paper). Joint limits: eps 1e-4 rad.

    Metrics vs the reference: MPJPE, g-MPJPE (mm), E_vel (mm/frame), E_acc (mm/frame²), jerk (m/s³), c-slide (m/s).
    """
    from omg_core.motion.g1 import G1
    from omg_core.motion.io import Motion, load_motion, save_motion
    from omg_core.sim.executor import Executor, ExecutorConfig
    from omg_core.sim.falls import FallCriteria
    from omg_core.sim.report import tracking_report

    if root_assist is not None and root_assist == 0.0:
        root_assist = None
    if out is not None:
        from omg_core.fileio import check_output_file

        check_output_file(out, what="--out", suffixes=(".npz",))
    loaded = load_motion(motion)
    g1 = G1.load(robot)
    config = ExecutorConfig(criteria=FallCriteria(reject_joint_limits=reject_joint_limits))
    executor = Executor(g1, config)
    result = executor.run(loaded.qpos, loaded.fps, tracker, root_assist=root_assist)
    report: dict[str, Any] = {"motion": str(motion), "robot": str(g1.mjcf_path)}
    report.update(tracking_report(result, g1))
    if feasibility_score:
        from omg_core.sim.feasibility import feasibility

        report["feasibility"] = feasibility(loaded.qpos, loaded.fps, scene=executor.scene).summary()
    if out is not None:
        meta = dict(loaded.meta)
        meta["omg_track"] = {
            "source": str(motion),
            "tracker": result.tracker,
            "root_assist": root_assist,
            "kept": result.kept,
            "fall_frame": result.fall_frame,
        }
        save_motion(out, Motion(qpos=result.qpos, fps=result.fps, meta=meta))
        report["out"] = str(out)
    if json_output:
        typer.echo(json.dumps(report, indent=2))
        return
    _print_report(report)


def _fmt(value: Any, unit: str = "", digits: int = 1) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.{digits}f}{(' ' + unit) if unit else ''}"
    return f"{value}{(' ' + unit) if unit else ''}"


def _print_report(report: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    metrics = report["metrics"]
    table = Table(title=f"omg track {report['motion']}", title_justify="left", show_header=False)
    table.add_column("what")
    table.add_column("value", justify="right")
    verdict = "kept" if report["kept"] else f"rejected ({report['reject_reason']})"
    rows = [
        ("verdict", verdict),
        ("frames / fps", f"{report['frames']} @ {report['fps']:g}"),
        ("fall", "no" if not report["fallen"] else f"frame {report['fall_frame']} ({report['fall_time_s']:.2f} s)"),
        ("non-finite state", _fmt(report["nonfinite"])),
        (
            "joint limits",
            "ok"
            if not report["joint_limit_violated"]
            else f"violated from frame {report['joint_limit_frame']} "
            f"(max {report['joint_limit_max_excess_rad']:.4f} rad)",
        ),
        ("MPJPE", _fmt(metrics["mpjpe_mm"], "mm")),
        ("g-MPJPE", _fmt(metrics["g_mpjpe_mm"], "mm")),
        ("E_vel", _fmt(metrics["e_vel_mm_per_frame"], "mm/frame", 2)),
        ("E_acc", _fmt(metrics["e_acc_mm_per_frame2"], "mm/frame²", 2)),
        (
            "jerk (executed / reference)",
            f"{_fmt(metrics['jerk_m_per_s3'])} / {_fmt(metrics['reference_jerk_m_per_s3'])} m/s³",
        ),
        (
            "c-slide (executed / reference)",
            f"{_fmt(metrics.get('c_slide_m_per_s'), digits=3)} / "
            f"{_fmt(metrics.get('reference_c_slide_m_per_s'), digits=3)} m/s",
        ),
        ("ground offset", _fmt(report["ground_offset_m"], "m", 3)),
    ]
    if report["root_assist"] is not None:
        rows.append(
            (
                "root assist force (mean / max)",
                f"{100 * report['assist_force_mean_bw']:.1f} / {100 * report['assist_force_max_bw']:.1f} % body weight",
            )
        )
    if "feasibility" in report:
        feasibility = report["feasibility"]
        rows.append(
            (
                "feasibility residual (mean / p95)",
                f"{feasibility['score_pct_bw']:.1f} / {feasibility['residual_pct_bw_p95']:.1f} % body weight",
            )
        )
    rows.append(("speed", f"{report['realtime_factor']:.1f}x real time"))
    if "out" in report:
        rows.append(("executed motion", report["out"]))
    for name, value in rows:
        table.add_row(name, value)
    Console().print(table)
