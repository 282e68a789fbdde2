"""Simulation benchmarks: execution speed, and how many real clips the PD tracker keeps.

    python benchmarks/sim.py speed [--workers 2] [--clips 6] [--seconds 8] [--json]
    python benchmarks/sim.py keep-rate [--caps 0,0.05,0.1,0.2,0.3,0.5] [--workers 2] [--json]
    python benchmarks/sim.py trackers [--variants pd,wbc,holosoma-ppo,...] [--out FILE.json] [--json]
    python benchmarks/sim.py qp-solvers [--clips 4] [--seconds 5] [--json]
    python benchmarks/sim.py feasibility [--seconds 20] [--json]

``speed`` reports seconds of motion executed per wall-clock second (the
real-time factor) and per CPU second (the speed of one core, unaffected by
other load on a shared host) for one process, a thread pool, a process pool,
and, as an upper bound for the physics alone, ``mujoco.rollout`` driving the
same PD targets open loop. ``keep-rate`` executes every g1-moves clip with the
plain PD tracker and with the root assist at several caps and reports how
many pass the paper's fall rule (and the assist actually used).
``trackers`` executes every clip, full length, with each tracker variant
(PD, PD + root assist, ``wbc``, the ``holosoma`` policies and their
variants) and reports clips kept, time to the first fall, MPJPE and root
drift on kept clips, joint-limit and torque-saturation shares and the speed
per core. ``feasibility`` scores every real clip and two impossible edits of it
(floated 15 cm, leaned 25°; see ``omg_core.sim.perturb``) with the
tracker-free feasibility score and reports how well the score separates them.

Numbers are printed, not asserted: shared machines are noisy, so each speed
mode reports the median and the best of ``--repeats`` runs.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import multiprocessing
import os
import platform
import statistics
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("OMG_SHARED", REPO.parent / "shared"))
G1_MOVES = SHARED / "data" / "g1-moves"


def _clips(count: int | None, seconds: float | None) -> list[tuple[str, np.ndarray, float]]:
    from omg_core.motion.io import load_motion

    paths = sorted(G1_MOVES.glob("*.csv"))
    if not paths:
        sys.exit(f"error: no g1-moves clips in {G1_MOVES} (set OMG_SHARED)")
    if count is not None:
        # Spread the selection over the categories (files are sorted by performer/category).
        paths = [paths[i] for i in np.linspace(0, len(paths) - 1, count).round().astype(int)]
    out = []
    for path in paths:
        motion = load_motion(path)
        qpos = motion.qpos.astype(np.float64)
        if seconds is not None:
            qpos = qpos[: int(seconds * motion.fps) + 1]
        out.append((path.stem, qpos, motion.fps))
    return out


def _robot(path: str | None):
    from omg_core.motion.g1 import G1

    return G1.load(path)


# --------------------------------------------------------------------------- speed

_thread_state = threading.local()
# Fresh interpreters: forking after torch has started its thread pool can deadlock the children.
_SPAWN = multiprocessing.get_context("spawn")
_process_executor = None


def _motion_seconds(clips) -> float:
    return sum((qpos.shape[0] - 1) / fps for _, qpos, fps in clips)


# Each mode returns (wall seconds, CPU seconds spent simulating, seconds of motion simulated).
# CPU time is what the work cost a core; on a shared host the wall time also holds time others took.


def _sequential(clips, robot_path: str | None, workers: int) -> tuple[float, float, float]:
    from omg_core.sim.executor import Executor

    executor = Executor(_robot(robot_path))
    start, cpu = time.perf_counter(), time.process_time()
    for _, qpos, fps in clips:
        executor.run(qpos, fps)
    return time.perf_counter() - start, time.process_time() - cpu, _motion_seconds(clips)


def _thread_run(robot_path: str | None, qpos: np.ndarray, fps: float) -> None:
    from omg_core.sim.executor import Executor

    if not hasattr(_thread_state, "executor"):
        _thread_state.executor = Executor(_robot(robot_path))
    _thread_state.executor.run(qpos, fps)


def _threads(clips, robot_path: str | None, workers: int) -> tuple[float, float, float]:
    with concurrent.futures.ThreadPoolExecutor(workers) as pool:
        # Warm up: every worker builds its scene before the clock starts.
        list(pool.map(lambda _: _thread_run(robot_path, clips[0][1][:3], clips[0][2]), range(workers * 2)))
        start, cpu = time.perf_counter(), time.process_time()
        list(pool.map(lambda clip: _thread_run(robot_path, clip[1], clip[2]), clips))
        return time.perf_counter() - start, time.process_time() - cpu, _motion_seconds(clips)


def _process_init(robot_path: str | None) -> None:
    global _process_executor
    from omg_core.sim.executor import Executor

    _process_executor = Executor(_robot(robot_path))


def _process_run(qpos: np.ndarray, fps: float) -> float:
    """Execute one clip in a worker; returns the CPU seconds it took."""
    assert _process_executor is not None
    cpu = time.thread_time()
    _process_executor.run(qpos, fps)
    return time.thread_time() - cpu


def _processes(clips, robot_path: str | None, workers: int) -> tuple[float, float, float]:
    with concurrent.futures.ProcessPoolExecutor(
        workers, mp_context=_SPAWN, initializer=_process_init, initargs=(robot_path,)
    ) as pool:
        list(pool.map(_process_run, [clips[0][1][:3]] * workers, [clips[0][2]] * workers))
        start = time.perf_counter()
        cpu = sum(pool.map(_process_run, [c[1] for c in clips], [c[2] for c in clips]))
        return time.perf_counter() - start, cpu, _motion_seconds(clips)


def _rollout(clips, robot_path: str | None, workers: int) -> tuple[float, float, float]:
    """Open-loop PD targets through mujoco.rollout: the physics-only upper bound."""
    import mujoco
    from mujoco import rollout

    from omg_core.sim.executor import Executor
    from omg_core.sim.reference import Reference

    executor = Executor(_robot(robot_path))
    scene, config = executor.scene, executor.config
    model = scene.model
    substeps = config.control_substeps
    nstep = max(int(np.ceil(((q.shape[0] - 1) / fps) * config.control_hz - 1e-9)) * substeps for _, q, fps in clips)
    controls = np.zeros((len(clips), nstep, model.nu))
    states = []
    data = mujoco.MjData(model)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    for index, (_, qpos, fps) in enumerate(clips):
        reference = Reference(qpos, fps)
        times = np.arange(nstep // substeps) / config.control_hz
        targets = np.stack([reference.qpos_at(t)[7:] for t in times])
        targets = np.clip(targets, executor.joint_limits[:, 0], executor.joint_limits[:, 1])
        controls[index] = np.repeat(targets, substeps, axis=0)  # (steps, 29) -> (steps * substeps, 29)
        mujoco.mj_resetData(model, data)
        scene.write_state(data, reference.qpos[0], reference.qvel[0])
        mujoco.mj_forward(model, data)
        state = np.zeros(mujoco.mj_stateSize(model, spec))
        mujoco.mj_getState(model, data, state, spec)
        states.append(state)
    datas = [mujoco.MjData(model) for _ in range(max(workers, 1))]
    start, cpu = time.perf_counter(), time.process_time()
    rollout.rollout(model, datas if workers > 1 else datas[0], np.stack(states), controls)
    # Every clip is rolled out for the longest clip's steps.
    return time.perf_counter() - start, time.process_time() - cpu, len(clips) * nstep * model.opt.timestep


SPEED_MODES = {"sequential": _sequential, "threads": _threads, "processes": _processes, "rollout": _rollout}


def run_speed(args: argparse.Namespace) -> dict[str, Any]:
    clips = _clips(args.clips, args.seconds)
    motion_s = _motion_seconds(clips)
    results: dict[str, Any] = {}
    for mode, function in SPEED_MODES.items():
        workers = 1 if mode == "sequential" else args.workers
        runs = [function(clips, args.robot, workers) for _ in range(args.repeats)]
        simulated = runs[0][2]
        wall = statistics.median(run[0] for run in runs)
        best = min(run[0] for run in runs)
        cpu = statistics.median(run[1] for run in runs)
        results[mode] = {
            "workers": workers,
            "motion_seconds": simulated,
            "wall_s": wall,
            "wall_s_best": best,
            "cpu_s": cpu,
            "realtime_factor": simulated / wall,
            "realtime_factor_per_worker": simulated / wall / workers,
            # The least-disturbed run: on a shared host, the closest to what the code can do.
            "realtime_factor_best": simulated / best,
            # Seconds of motion per CPU second: the speed of one core, whatever else the host runs.
            "realtime_factor_per_cpu_second": simulated / cpu if cpu > 0 else None,
        }
    return {
        "benchmark": "sim-speed",
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "processor": platform.processor()},
        "robot": str(_robot(args.robot).mjcf_path),
        "clips": len(clips),
        "motion_seconds": motion_s,
        "control": "50 Hz PD targets, 10 physics substeps of 2 ms",
        "repeats": args.repeats,
        "modes": results,
    }


# --------------------------------------------------------------------------- keep rate

_keep_executor = None


def _keep_init(robot_path: str | None) -> None:
    global _keep_executor
    from omg_core.sim.executor import Executor, ExecutorConfig

    _keep_executor = Executor(_robot(robot_path), ExecutorConfig(stop_on_reject=True))


def _keep_run(name: str, qpos: np.ndarray, fps: float, cap: float) -> dict[str, Any]:
    assert _keep_executor is not None
    result = _keep_executor.run(qpos, fps, root_assist=cap if cap > 0 else None)
    return {
        "clip": name,
        "cap": cap,
        "kept": result.kept,
        "reason": result.screen.reason,
        "fall_time_s": None if result.fall_frame is None else result.fall_frame / fps,
        "duration_s": (qpos.shape[0] - 1) / fps,
        "assist_force_mean_bw": result.summary()["assist_force_mean_bw"],  # over the simulated frames
        "joint_limit_violated": result.joint_limit_violated,
    }


def run_keep_rate(args: argparse.Namespace) -> dict[str, Any]:
    clips = _clips(args.clips, args.seconds)
    caps = [float(c) for c in args.caps.split(",")]
    jobs = [(name, qpos, fps, cap) for cap in caps for name, qpos, fps in clips]
    start = time.perf_counter()
    with concurrent.futures.ProcessPoolExecutor(
        args.workers, mp_context=_SPAWN, initializer=_keep_init, initargs=(args.robot,)
    ) as pool:
        rows = list(pool.map(_keep_run, *zip(*jobs, strict=True)))
    wall = time.perf_counter() - start
    per_cap = {}
    for cap in caps:
        subset = [row for row in rows if row["cap"] == cap]
        falls = [row["fall_time_s"] for row in subset if row["fall_time_s"] is not None]
        per_cap[str(cap)] = {
            "kept": sum(row["kept"] for row in subset),
            "clips": len(subset),
            "fall_time_s_median": statistics.median(falls) if falls else None,
            "fall_time_s_range": [min(falls), max(falls)] if falls else None,
            "assist_force_mean_bw": float(np.mean([row["assist_force_mean_bw"] for row in subset])),
            "joint_limit_violations": sum(row["joint_limit_violated"] for row in subset),
        }
    return {
        "benchmark": "sim-keep-rate",
        "robot": str(_robot(args.robot).mjcf_path),
        "rule": "fall if h<0.20 or tilt>85 or (h<0.35 and tilt>60) for >=10 frames at 30 FPS; non-finite rejects",
        "caps_fraction_of_body_weight": caps,
        "wall_s": wall,
        "per_cap": per_cap,
        "per_clip": rows if args.per_clip else None,
    }


# --------------------------------------------------------------------------- trackers

# name -> (tracker, tracker options, root-assist cap or None)
TRACKER_VARIANTS: dict[str, tuple[str, dict[str, Any], float | None]] = {
    "pd": ("pd", {}, None),
    "pd+assist0.3": ("pd", {}, 0.3),
    "wbc": ("wbc", {}, None),
    "wbc-impedance-ref": ("wbc", {"command": "impedance_reference"}, None),
    "wbc-torques": ("wbc", {"command": "torques"}, None),
    "holosoma-ppo": ("holosoma", {"policy": "ppo"}, None),
    "holosoma-fastsac": ("holosoma", {"policy": "fastsac"}, None),
    "holosoma-ppo+heading": ("holosoma", {"policy": "ppo", "heading_correction_gain": 0.5}, None),
    "holosoma-ppo+wbc": ("holosoma", {"policy": "ppo", "balance": "wbc"}, None),
    "holosoma-ppo+heading1": ("holosoma", {"policy": "ppo", "heading_correction_gain": 1.0}, None),
    "holosoma-ppo+heading+robot-limits": (
        "holosoma",
        {"policy": "ppo", "heading_correction_gain": 0.5, "effort_limits": "robot"},
        None,
    ),
}
DEFAULT_VARIANTS = "pd,pd+assist0.3,wbc,holosoma-ppo,holosoma-fastsac,holosoma-ppo+heading,holosoma-ppo+wbc"


def _tracker_init(robot_path: str | None) -> None:
    global _keep_executor
    from omg_core.sim.executor import Executor, ExecutorConfig
    from omg_core.sim.trackers import available_trackers, register_tracker

    if "holosoma" not in available_trackers():
        # The plugin registers through its entry point once omg is (re)installed; register it here otherwise.
        from omg_trackers.holosoma import create_holosoma_tracker

        register_tracker("holosoma", create_holosoma_tracker)
    _keep_executor = Executor(_robot(robot_path), ExecutorConfig(stop_on_reject=True))


def _tracker_run(variant: str, name: str, qpos: np.ndarray, fps: float) -> dict[str, Any]:
    from omg_core.sim.report import tracking_report

    assert _keep_executor is not None
    tracker, options, cap = TRACKER_VARIANTS[variant]
    cpu = time.process_time()
    result = _keep_executor.run(qpos, fps, tracker, root_assist=cap, tracker_options=options or None)
    cpu = time.process_time() - cpu
    row: dict[str, Any] = {
        "variant": variant,
        "clip": name,
        "kept": result.kept,
        "reason": result.screen.reason,
        "fall_time_s": None if result.fall_frame is None else result.fall_frame / fps,
        "duration_s": (qpos.shape[0] - 1) / fps,
        "simulated_s": result.sim_time_s,
        "cpu_s": cpu,
        "joint_limit_share": result.joint_limit_share,
        "torque_saturation_share": result.torque_saturation_share,
        "assist_force_mean_bw": result.summary()["assist_force_mean_bw"],
    }
    if result.kept:
        metrics = tracking_report(result, _keep_executor.robot)["metrics"]
        row["mpjpe_mm"] = metrics["mpjpe_mm"]
        row["g_mpjpe_mm"] = metrics["g_mpjpe_mm"]
        drift = np.linalg.norm(result.qpos[:, :2].astype(np.float64) - result.reference_qpos[:, :2], axis=1)
        row["root_drift_final_m"] = float(drift[-1])
        row["root_drift_max_m"] = float(np.max(drift))
    return row


def _median(values: list[float]) -> float | None:
    values = [v for v in values if v is not None and np.isfinite(v)]
    return float(statistics.median(values)) if values else None


def summarize_variant(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per-tracker totals of :func:`_tracker_run` rows (kept clips, falls, tracking, limits, speed)."""
    kept = [row for row in rows if row["kept"]]
    falls = [row["fall_time_s"] for row in rows if row["fall_time_s"] is not None]
    simulated = sum(row["simulated_s"] for row in rows)
    cpu = sum(row["cpu_s"] for row in rows)
    weights = [row["simulated_s"] for row in rows]
    return {
        "kept": len(kept),
        "clips": len(rows),
        "fall_time_s_median": _median(falls),
        "mpjpe_mm_median_kept": _median([row.get("mpjpe_mm") for row in kept]),
        "g_mpjpe_mm_median_kept": _median([row.get("g_mpjpe_mm") for row in kept]),
        "root_drift_final_m_median_kept": _median([row.get("root_drift_final_m") for row in kept]),
        # Shares pooled over every simulated second of every clip.
        "joint_limit_share": float(np.average([row["joint_limit_share"] for row in rows], weights=weights)),
        "torque_saturation_share": float(
            np.average([row["torque_saturation_share"] or 0.0 for row in rows], weights=weights)
        ),
        "simulated_s": simulated,
        "realtime_factor_per_core": simulated / cpu if cpu > 0 else None,
    }


def run_trackers(args: argparse.Namespace) -> dict[str, Any]:
    clips = _clips(args.clips, args.seconds)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in TRACKER_VARIANTS]
    if unknown:
        sys.exit(f"error: unknown variant(s) {unknown}; known: {', '.join(TRACKER_VARIANTS)}")
    jobs = [(variant, name, qpos, fps) for variant in variants for name, qpos, fps in clips]
    # Longest clips first, so that the pool does not end waiting on one of them.
    jobs.sort(key=lambda job: -job[2].shape[0])
    start = time.perf_counter()
    with concurrent.futures.ProcessPoolExecutor(
        args.workers, mp_context=_SPAWN, initializer=_tracker_init, initargs=(args.robot,)
    ) as pool:
        rows = list(pool.map(_tracker_run, *zip(*jobs, strict=True)))
    wall = time.perf_counter() - start
    per_variant = {}
    for variant in variants:
        subset = sorted((row for row in rows if row["variant"] == variant), key=lambda row: row["clip"])
        per_variant[variant] = summarize_variant(subset)
    return {
        "benchmark": "sim-trackers",
        "robot": str(_robot(args.robot).mjcf_path),
        "rule": "fall if h<0.20 or tilt>85 or (h<0.35 and tilt>60) for >=10 frames at 30 FPS; non-finite rejects",
        "variants": {name: {"tracker": t, "options": o, "root_assist": c} for name, (t, o, c) in TRACKER_VARIANTS.items()
                     if name in variants},
        "seconds_per_clip": args.seconds,
        "wall_s": wall,
        "per_variant": per_variant,
        "per_clip": sorted(rows, key=lambda row: (row["variant"], row["clip"])),
    }


def tracker_results(report: dict[str, Any], command: str, machine: dict[str, Any], date: str) -> dict[str, Any]:
    """The ``trackers`` report as a ``benchmarks/results`` table (see ``benchmarks/plot_results.py``)."""

    def rounded(value: float | None, digits: int) -> float | None:
        return None if value is None else round(float(value), digits)

    columns = [
        "tracker",
        "clips_kept",
        "median_first_fall_s",
        "median_mpjpe_mm_kept",
        "median_root_drift_m_kept",
        "joint_limit_pct",
        "torque_saturation_pct",
        "x_realtime_per_core",
    ]
    rows = []
    for variant, row in report["per_variant"].items():
        rows.append([
            variant,
            row["kept"],
            rounded(row["fall_time_s_median"], 1),
            rounded(row["mpjpe_mm_median_kept"], 0),
            rounded(row["root_drift_final_m_median_kept"], 2),
            rounded(100 * row["joint_limit_share"], 1),
            rounded(100 * row["torque_saturation_share"], 1),
            rounded(row["realtime_factor_per_core"], 1),
        ])
    clips = max(row["clips"] for row in report["per_variant"].values())
    return {
        "benchmark": "sim-trackers",
        "title": f"Real g1-moves clips kept under the paper's fall rule, full length, per tracker (of {clips})",
        "command": command,
        "date": date,
        "machine": machine,
        "source": "docs/physics.md#measured-trackers-on-the-52-real-clips",
        "columns": columns,
        "rows": rows,
        "plot": {"kind": "barh", "label": "tracker", "values": ["clips_kept"], "unit": "clips kept",
                 "reference_line": {"value": 40, "label": "goal: 40 of 52"}},
    }


def _print_trackers(report: dict[str, Any]) -> None:
    print(f"robot {report['robot']}  ({report['wall_s']:.0f} s)")
    for variant, row in report["per_variant"].items():
        def fmt(value: float | None, digits: int = 1) -> str:
            return "-" if value is None else f"{value:.{digits}f}"

        print(
            f"  {variant:<22} kept {row['kept']:2d}/{row['clips']}  first fall median {fmt(row['fall_time_s_median'])} s  "
            f"MPJPE {fmt(row['mpjpe_mm_median_kept'], 0)} mm  drift {fmt(row['root_drift_final_m_median_kept'], 2)} m  "
            f"J-limit {100 * row['joint_limit_share']:.1f} %  τ-sat {100 * row['torque_saturation_share']:.1f} %  "
            f"{fmt(row['realtime_factor_per_core'])}x real time per core"
        )


# --------------------------------------------------------------------------- QP solvers


def run_qp_solvers(args: argparse.Namespace) -> dict[str, Any]:
    """Record the wbc tracker's QPs on real clips, then solve each with every solver (speed, failures, accuracy)."""
    from omg_core.sim.executor import Executor
    from omg_core.sim.wbc import SOLVERS, WBCTracker, solve_qp
    from omg_core.sim.wbc import tracker as wbc_tracker

    clips = _clips(args.clips, args.seconds)
    executor = Executor(_robot(args.robot))
    problems: list[Any] = []
    original = wbc_tracker.WholeBodyQP.build

    def recording_build(self, *a, **k):  # type: ignore[no-untyped-def]
        problem, layout = original(self, *a, **k)
        problems.append(problem)
        return problem, layout

    wbc_tracker.WholeBodyQP.build = recording_build  # type: ignore[method-assign]
    try:
        for _, qpos, fps in clips:
            executor.run(qpos, fps, WBCTracker())
    finally:
        wbc_tracker.WholeBodyQP.build = original  # type: ignore[method-assign]
    reference = [solve_qp(problem, "daqp") for problem in problems]
    results: dict[str, Any] = {}
    for solver in SOLVERS:
        times, failures, violation, objective_gap = [], 0, 0.0, []
        for problem, ref in zip(problems, reference, strict=True):
            solution = solve_qp(problem, solver)
            times.append(solution.solve_time_s)
            if not solution.ok:
                failures += 1
                continue
            x = solution.x
            violation = max(violation, float(np.max(problem.G @ x - problem.h, initial=0.0)),
                            float(np.max(np.abs(problem.A @ x - problem.b), initial=0.0)))
            if ref.ok:
                def value(y: np.ndarray) -> float:
                    return float(0.5 * y @ problem.P @ y + problem.q @ y)

                objective_gap.append(abs(value(x) - value(ref.x)) / max(1.0, abs(value(ref.x))))
        results[solver] = {
            "problems": len(problems),
            "failures": failures,
            "solve_ms_median": 1000 * statistics.median(times),
            "solve_ms_p95": 1000 * float(np.percentile(times, 95)),
            "max_constraint_violation": violation,
            "objective_rel_gap_vs_daqp_max": max(objective_gap) if objective_gap else None,
        }
    sizes = [problem.size for problem in problems]
    return {
        "benchmark": "wbc-qp-solvers",
        "clips": [name for name, _, _ in clips],
        "seconds_per_clip": args.seconds,
        "variables_median": float(np.median(sizes)),
        "inequalities_median": float(np.median([problem.G.shape[0] for problem in problems])),
        "solvers": results,
    }


def _print_qp(report: dict[str, Any]) -> None:
    print(f"{report['solvers']['daqp']['problems']} QPs from {report['clips']} "
          f"(median {report['variables_median']:.0f} variables, {report['inequalities_median']:.0f} inequalities)")
    for solver, row in report["solvers"].items():
        gap = row["objective_rel_gap_vs_daqp_max"]
        print(f"  {solver:<7} median {row['solve_ms_median']:.2f} ms  p95 {row['solve_ms_p95']:.2f} ms  "
              f"failures {row['failures']}  max violation {row['max_constraint_violation']:.1e}  "
              f"objective gap vs daqp {'-' if gap is None else f'{gap:.1e}'}")


# --------------------------------------------------------------------------- feasibility


def _auc(positive: np.ndarray, negative: np.ndarray) -> float:
    """P(score of an edited clip > score of a real clip), ties counted half."""
    greater = (positive[:, None] > negative[None, :]).mean()
    ties = (positive[:, None] == negative[None, :]).mean()
    return float(greater + 0.5 * ties)


def run_feasibility(args: argparse.Namespace) -> dict[str, Any]:
    from omg_core.sim.feasibility import feasibility
    from omg_core.sim.perturb import edit_envelope, floated, leaned
    from omg_core.sim.scene import build_scene

    clips = _clips(args.clips, args.seconds)
    scene = build_scene(_robot(args.robot), timestep=0.002)
    edits = {"real": lambda q, fps: q, "floated": floated, "leaned": leaned}
    scores: dict[str, list[float]] = {name: [] for name in edits}
    frame_residuals: dict[str, list[np.ndarray]] = {name: [] for name in edits}
    rows = []
    start = time.perf_counter()
    for clip_name, qpos, fps in clips:
        inside = edit_envelope(len(qpos), fps) > 0.99  # frames where an edit is at full strength
        row: dict[str, Any] = {"clip": clip_name}
        for edit_name, edit in edits.items():
            report = feasibility(edit(qpos, fps), fps, scene=scene)
            summary = report.summary()
            scores[edit_name].append(summary["score_pct_bw"])
            frame_residuals[edit_name].append(100.0 * report.residual_bw[inside])
            row[edit_name] = summary["score_pct_bw"]
        rows.append(row)
    wall = time.perf_counter() - start
    real = np.asarray(scores["real"])
    real_frames = np.concatenate(frame_residuals["real"])
    frame_threshold = float(np.percentile(real_frames, 95))
    per_edit = {}
    for name in edits:
        values = np.asarray(scores[name])
        frames = np.concatenate(frame_residuals[name])
        per_edit[name] = {
            "score_pct_bw_min": float(values.min()),
            "score_pct_bw_median": float(np.median(values)),
            "score_pct_bw_max": float(values.max()),
            "frames_above_real_p95": float((frames > frame_threshold).mean()),
        }
        if name != "real":
            per_edit[name]["clip_auc_vs_real"] = _auc(values, real)
            per_edit[name]["clips_above_real_max"] = float((values > real.max()).mean())
    return {
        "benchmark": "sim-feasibility",
        "robot": str(scene.robot.mjcf_path),
        "clips": len(clips),
        "seconds_per_clip": args.seconds,
        "frame_threshold_pct_bw": frame_threshold,
        "wall_s": wall,
        "per_edit": per_edit,
        "per_clip": rows if args.per_clip else None,
    }


def _print_feasibility(report: dict[str, Any]) -> None:
    print(f"{report['clips']} clips, robot {report['robot']} ({report['wall_s']:.0f} s)")
    print(f"  per-frame threshold = p95 of real frames = {report['frame_threshold_pct_bw']:.1f} % bw")
    for name, row in report["per_edit"].items():
        extra = ""
        if "clip_auc_vs_real" in row:
            above = 100 * row["clips_above_real_max"]
            extra = f"  AUC vs real {row['clip_auc_vs_real']:.3f}, above real max {above:.0f} %"
        print(
            f"  {name:<8} score min/median/max {row['score_pct_bw_min']:6.1f} / {row['score_pct_bw_median']:6.1f} / "
            f"{row['score_pct_bw_max']:6.1f} % bw  "
            f"frames > threshold {100 * row['frames_above_real_p95']:5.1f} %{extra}"
        )


def _print_speed(report: dict[str, Any]) -> None:
    print(f"{report['clips']} clips, {report['motion_seconds']:.1f} s of motion, robot {report['robot']}")
    for mode, row in report["modes"].items():
        print(
            f"  {mode:<11} workers={row['workers']}  wall {row['wall_s']:6.2f} s  "
            f"{row['realtime_factor']:6.1f}x real time  ({row['realtime_factor_per_worker']:.1f}x per worker, "
            f"best run {row['realtime_factor_best']:.1f}x, {row['realtime_factor_per_cpu_second']:.1f}x per CPU second)"
        )


def _print_keep(report: dict[str, Any]) -> None:
    print(f"robot {report['robot']}  ({report['wall_s']:.0f} s)")
    for cap, row in report["per_cap"].items():
        falls = row["fall_time_s_range"]
        fall_text = (
            ""
            if falls is None
            else f"  falls at {falls[0]:.1f}-{falls[1]:.1f} s (median {row['fall_time_s_median']:.1f})"
        )
        print(
            f"  assist cap {float(cap):4.2f} bw: kept {row['kept']:2d}/{row['clips']}  "
            f"mean assist {100 * row['assist_force_mean_bw']:5.1f} % bw{fall_text}"
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    speed = sub.add_parser("speed", help="seconds of motion executed per wall second")
    speed.add_argument("--clips", type=int, default=6)
    speed.add_argument("--seconds", type=float, default=8.0, help="first SECONDS of each clip")
    speed.add_argument("--repeats", type=int, default=3)
    keep = sub.add_parser("keep-rate", help="real clips kept by the PD tracker, with and without root assist")
    keep.add_argument("--caps", default="0,0.05,0.1,0.2,0.3,0.5", help="assist caps (fraction of body weight)")
    keep.add_argument("--clips", type=int, default=None, help="only this many clips (default: all 52)")
    keep.add_argument("--seconds", type=float, default=None, help="only the first SECONDS of each clip")
    keep.add_argument("--per-clip", action="store_true", help="include one row per clip and cap in --json")
    trackers = sub.add_parser("trackers", help="real clips kept by each tracker (pd, assist, wbc, holosoma, ...)")
    trackers.add_argument("--variants", default=DEFAULT_VARIANTS, help=f"comma list of {', '.join(TRACKER_VARIANTS)}")
    trackers.add_argument("--clips", type=int, default=None, help="only this many clips (default: all 52)")
    trackers.add_argument("--seconds", type=float, default=None, help="only the first SECONDS of each clip")
    trackers.add_argument("--out", default=None, help="also write the full report (per clip) to this JSON file")
    qp = sub.add_parser("qp-solvers", help="the wbc tracker's QPs solved by daqp, proxqp and osqp")
    qp.add_argument("--clips", type=int, default=4)
    qp.add_argument("--seconds", type=float, default=5.0, help="first SECONDS of each clip")
    feasible = sub.add_parser("feasibility", help="tracker-free feasibility of real clips vs impossible edits")
    feasible.add_argument("--clips", type=int, default=None, help="only this many clips (default: all 52)")
    feasible.add_argument("--seconds", type=float, default=20.0, help="only the first SECONDS of each clip")
    feasible.add_argument("--per-clip", action="store_true")
    for command in (speed, keep, trackers, qp, feasible):
        command.add_argument("--workers", type=int, default=2)
        command.add_argument("--robot", default=None, help="MJCF (default: the G1 shipped with omg)")
        command.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    runners = {"speed": (run_speed, _print_speed), "keep-rate": (run_keep_rate, _print_keep)}
    runners["feasibility"] = (run_feasibility, _print_feasibility)
    runners["trackers"] = (run_trackers, _print_trackers)
    runners["qp-solvers"] = (run_qp_solvers, _print_qp)
    run, show = runners[args.command]
    report = run(args)
    if getattr(args, "out", None):
        Path(args.out).write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        show(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
