"""Batched torch FK vs a per-frame MuJoCo loop on real G1 motion.

Concatenates g1-moves clips (30 FPS) to ``--frames`` frames, computes the 30
body positions with ``mujoco.mj_kinematics`` frame by frame and with
``G1.fk`` in one batched call, checks that both agree, and reports timings
(median over ``--repeats`` interleaved runs in rotating order, after a warm-up
of each; shared machines are noisy). Both
wall-clock and process CPU time are reported: on a machine shared with other
jobs, CPU time is the steadier measure (it leaves out time spent descheduled).

    python benchmarks/fk.py                  # table
    python benchmarks/fk.py --json           # machine-readable
    python benchmarks/fk.py --threads 1,2    # a row per torch thread count
    python benchmarks/fk.py --frames 20000 --mjcf ../shared/g1/g1_29dof.xml
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import mujoco
import numpy as np
import torch

from omg_core.motion import BODY_NAMES, G1

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = (
    Path(os.environ.get("OMG_SHARED", REPO_ROOT.parent / "shared"))
    / "data"
    / "g1-moves"
)
FLOAT64_TOLERANCE_M = 1e-5


def load_motion(data_dir: Path, num_frames: int) -> np.ndarray:
    """qpos36 (num_frames, 36) at 30 FPS from the g1-moves CSVs (60 FPS, root quaternion xyzw)."""
    clips = sorted(data_dir.glob("*.csv"))
    if not clips:
        raise SystemExit(
            f"no g1-moves CSVs in {data_dir} (set OMG_SHARED or pass --data)"
        )
    parts, total = [], 0
    for path in clips:
        rows = np.loadtxt(path, delimiter=",", dtype=np.float64)[::2]
        parts.append(
            np.concatenate([rows[:, :3], rows[:, [6, 3, 4, 5]], rows[:, 7:]], axis=1)
        )
        total += rows.shape[0]
        if total >= num_frames:
            break
    motion = np.concatenate(parts)
    if motion.shape[0] < num_frames:
        reps = -(-num_frames // motion.shape[0])
        motion = np.tile(motion, (reps, 1))
    return np.ascontiguousarray(motion[:num_frames])


def mujoco_loop(robot: G1, qpos: np.ndarray) -> Callable[[], np.ndarray]:
    """The baseline: one mj_kinematics call per frame, positions copied out."""
    model = robot.mj_model
    data = mujoco.MjData(model)
    mj_qpos = robot.qpos_to_mujoco(qpos)
    body_ids = np.array([model.body(name).id for name in BODY_NAMES])
    out = np.empty((qpos.shape[0], len(BODY_NAMES), 3))

    def run() -> np.ndarray:
        for i in range(mj_qpos.shape[0]):
            data.qpos[:] = mj_qpos[i]
            mujoco.mj_kinematics(model, data)
            out[i] = data.xpos[body_ids]
        return out

    return run


def timed(fn: Callable[[], object]) -> tuple[float, float]:
    """(wall-clock seconds, process CPU seconds) of one call."""
    start, start_cpu = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - start, time.process_time() - start_cpu


def with_threads(fn: Callable[[], object], threads: int) -> Callable[[], object]:
    """``fn`` run with ``threads`` torch intra-op threads (restored afterwards)."""

    def run() -> object:
        before = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            return fn()
        finally:
            torch.set_num_threads(before)

    return run


def parse_threads(text: str) -> list[int]:
    try:
        counts = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--threads: expected counts like 1 or 1,2, got {text!r}"
        ) from None
    if not counts or min(counts) < 1:
        raise argparse.ArgumentTypeError(
            f"--threads: counts must be >= 1, got {text!r}"
        )
    return counts


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--frames",
        type=int,
        default=10_000,
        help="frames of real motion (default 10000)",
    )
    parser.add_argument(
        "--mjcf",
        type=Path,
        default=None,
        help="robot MJCF (default: G1.load()'s choice)",
    )
    parser.add_argument(
        "--data", type=Path, default=DEFAULT_DATA, help="g1-moves folder"
    )
    parser.add_argument(
        "--repeats", type=int, default=15, help="timed runs per method (default 15)"
    )
    parser.add_argument(
        "--threads",
        type=parse_threads,
        default=[1],
        help="torch intra-op thread counts, one row each, e.g. 1,2 (default 1; MuJoCo is single-threaded)",
    )
    parser.add_argument(
        "--device", default="cpu", help="torch device for the batched FK (default cpu)"
    )
    parser.add_argument(
        "--json", action="store_true", help="print one JSON object instead of a table"
    )
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")

    robot = G1.load(args.mjcf)
    qpos = load_motion(args.data, args.frames)
    baseline = mujoco_loop(robot, qpos)
    reference = baseline().copy()  # also the MuJoCo side's warm-up

    methods: dict[str, Callable[[], object]] = {"mujoco loop": baseline}
    errors: dict[str, float] = {"mujoco loop": 0.0}
    for dtype in (torch.float64, torch.float32):
        tensor = torch.from_numpy(qpos).to(device=args.device, dtype=dtype)

        def run(tensor: torch.Tensor = tensor) -> torch.Tensor:
            out = robot.fk(tensor)
            if out.device.type == "cuda":
                torch.cuda.synchronize()
            return out

        name = f"torch {str(dtype).removeprefix('torch.')}"
        error = float(np.abs(run().double().cpu().numpy() - reference).max())
        for threads in args.threads:
            label = name if args.threads == [1] else f"{name} ({threads} thr)"
            methods[label] = with_threads(run, threads)
            errors[label] = error
            methods[label]()  # warm-up

    # Interleaved, so load changes hit every method alike; the order rotates so none always runs
    # right after the same neighbour (caches, frequency). No garbage collection while timing.
    names = list(methods)
    times: dict[str, list[tuple[float, float]]] = {name: [] for name in names}
    load_before = os.getloadavg()
    gc.collect()
    gc.disable()
    try:
        for repeat in range(args.repeats):
            shift = repeat % len(names)
            for name in names[shift:] + names[:shift]:
                times[name].append(timed(methods[name]))
    finally:
        gc.enable()
    load_after = os.getloadavg()

    base_median = statistics.median(wall for wall, _ in times["mujoco loop"])
    base_cpu_median = statistics.median(cpu for _, cpu in times["mujoco loop"])
    rows = []
    for name, samples in times.items():
        walls = [wall for wall, _ in samples]
        cpus = [cpu for _, cpu in samples]
        median, cpu_median = statistics.median(walls), statistics.median(cpus)
        rows.append(
            {
                "method": name,
                "median_ms": 1e3 * median,
                "min_ms": 1e3 * min(walls),
                "us_per_frame": 1e6 * median / args.frames,
                "speedup": base_median / median,
                "cpu_median_ms": 1e3 * cpu_median,
                "cpu_speedup": base_cpu_median / cpu_median,
                "max_error_m": errors[name],
            }
        )
    result = {
        "benchmark": "fk",
        "frames": args.frames,
        "repeats": args.repeats,
        "mjcf": str(robot.mjcf_path),
        "device": args.device,
        "machine": {
            "cpu": cpu_name(),
            "cores": os.cpu_count(),
            "torch_threads": args.threads,
            "load_average_1min": [round(load_before[0], 2), round(load_after[0], 2)],
            "torch": torch.__version__,
            "mujoco": mujoco.__version__,
            "python": platform.python_version(),
        },
        "results": rows,
    }
    float64_error = errors[
        "torch float64"
        if args.threads == [1]
        else f"torch float64 ({args.threads[0]} thr)"
    ]
    ok = float64_error < FLOAT64_TOLERANCE_M
    result["agrees_with_mujoco"] = ok

    if args.json:
        print(json.dumps(result, indent=2))
    else:
        m = result["machine"]
        print(
            f"FK of {args.frames} real frames, {robot.mjcf_path.name}, {args.repeats} interleaved runs (median)"
        )
        load = m["load_average_1min"]
        print(
            f"{m['cpu']}, {m['cores']} cores, load {load[0]:.2f}-{load[1]:.2f}, torch {m['torch']}, ",
            end="",
        )
        print(f"mujoco {m['mujoco']}")
        print(
            f"{'method':<24}{'median ms':>11}{'min ms':>9}{'us/frame':>10}{'speedup':>9}"
            f"{'cpu ms':>9}{'cpu speedup':>13}{'max |dpos| m':>14}"
        )
        for row in rows:
            print(
                f"{row['method']:<24}{row['median_ms']:>11.2f}{row['min_ms']:>9.2f}{row['us_per_frame']:>10.3f}"
                f"{row['speedup']:>8.1f}x{row['cpu_median_ms']:>9.2f}{row['cpu_speedup']:>12.1f}x"
                f"{row['max_error_m']:>14.2e}"
            )
        if not ok:
            print(
                f"MISMATCH: float64 FK differs from MuJoCo by {float64_error:.3e} m",
                file=sys.stderr,
            )
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
