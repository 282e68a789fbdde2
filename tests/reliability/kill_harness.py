"""SIGKILL a real omg command at random moments, rerun it, and check nothing was lost or half-written.

Used by tests/reliability/test_kill9.py (a few kills) and benchmarks/faults.py (many).
Each scenario runs the command once uninterrupted for reference, then, for every
kill, starts it, sends SIGKILL after a random delay within the reference's
duration, checks the invariant of what is on disk (never a half-written output
under its final name), and finally reruns it to completion and compares with
the reference (bit for bit).
"""

from __future__ import annotations

import hashlib
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def env() -> dict[str, str]:
    value = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    value.pop("OMG_DEBUG", None)
    return value


def omg(*args: object) -> list[str]:
    return [sys.executable, "-m", "omg_core.cli.main", *[str(a) for a in args]]


def tree_digest(root: Path, skip: Callable[[Path], bool] = lambda p: False) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and not skip(p.relative_to(root))
    }


@dataclass
class KillReport:
    scenario: str
    kills: int = 0
    killed_while_running: int = 0
    survived: int = 0
    bytes_lost: int = 0
    problems: list[str] = field(default_factory=list)
    reference_seconds: float = 0.0

    def to_dict(self) -> dict[str, object]:
        return dict(self.__dict__)


def _run(command: list[str], timeout: float = 900) -> tuple[int, float, str]:
    begin = time.monotonic()
    result = subprocess.run(command, env=env(), capture_output=True, text=True, timeout=timeout, check=False)
    return result.returncode, time.monotonic() - begin, result.stderr


def _kill_after(command: list[str], delay: float) -> bool:
    """Start ``command``, SIGKILL it after ``delay`` s; True when it was still running."""
    process = subprocess.Popen(command, env=env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        process.wait(timeout=delay)
        return False
    except subprocess.TimeoutExpired:
        os.kill(process.pid, signal.SIGKILL)
        process.wait()
        return True


def data_build(work: Path, source: Path, captions: Path, kills: int, rng: random.Random) -> KillReport:
    """Kill ``omg data build`` at random; the resumed build must equal a clean one byte for byte."""
    report = KillReport("data build")
    reference = work / "reference"
    args = ("--captions", captions, "--val-fraction", "0.3", "--seed", "3")
    code, seconds, err = _run(omg("data", "build", source, "--out", reference, *args))
    assert code == 0, err
    report.reference_seconds = seconds
    expected = tree_digest(reference)
    out = work / "killed"
    for _ in range(kills):
        report.kills += 1
        report.killed_while_running += _kill_after(omg("data", "build", source, "--out", out, *args),
                                                   rng.uniform(0.0, seconds))
        if out.exists() and tree_digest(out) != expected:  # under its final name: complete or absent
            report.problems.append("a killed build left an incomplete dataset under --out")
        if out.exists():
            shutil.rmtree(out)  # killed after the final rename: start the next round from the cache again
    code, _, err = _run(omg("data", "build", source, "--out", out, *args))
    if code != 0:
        report.problems.append(f"the resumed build failed: {err.strip().splitlines()[-1:]}")
    elif tree_digest(out) != expected:
        report.problems.append("the resumed build differs from a clean build")
        report.bytes_lost += sum(1 for _ in expected)
    else:
        report.survived = report.kills
    return report


def train(work: Path, dataset: Path, kills: int, rng: random.Random, steps: int = 12) -> KillReport:
    """Kill ``omg train`` at random, resume each time; the final weights must equal an uninterrupted run's."""
    report = KillReport("train")
    args = ("--data", dataset, "--preset", "tiny", "--steps", steps, "--batch-size", "4",
            "--set", "checkpoint.every=2", "--set", "checkpoint.keep_last=2", "--set", "precision=fp32",
            "--set", "logging.progress=false", "--set", "validation.max_batches=1", "--set", "ema.enabled=true",
            "--set", "lr_schedule.warmup_steps=2")
    reference = work / "reference"
    code, seconds, err = _run(omg("train", "--out", reference, *args))
    assert code == 0, err
    report.reference_seconds = seconds
    skip = _run_skip
    expected = tree_digest(reference / "final", skip)
    run = work / "killed"
    for _ in range(kills):
        report.kills += 1
        report.killed_while_running += _kill_after(omg("train", "--out", run, *args, "--resume"),
                                                   rng.uniform(0.0, seconds))
        partial = [p for p in (run / "checkpoints").glob("step-*") if not (p / "state.json").is_file()] if (
            run / "checkpoints").is_dir() else []
        if partial:
            report.problems.append(f"half-written checkpoint under its final name: {partial[0].name}")
    code, _, err = _run(omg("train", "--out", run, *args, "--resume"))
    if code != 0:
        report.problems.append(f"the resumed run failed: {err.strip().splitlines()[-1:]}")
    elif tree_digest(run / "final", skip) != expected:
        report.problems.append("the resumed run's export differs from the uninterrupted run's")
    else:
        report.survived = report.kills
    return report


def _run_skip(path: Path) -> bool:
    return path.name == "config.json"  # its metadata records where the run resumed from; the weights must match


def export_onnx(work: Path, model: Path, kills: int, rng: random.Random) -> KillReport:
    """Kill ``omg export onnx`` at random over an existing export: OUT is always the old file or a whole new one."""
    report = KillReport("export onnx")
    out = work / "model.onnx"
    code, seconds, err = _run(omg("export", "onnx", "--model", model, "--out", out, "--no-verify"))
    assert code == 0, err
    report.reference_seconds = seconds
    good = hashlib.sha256(out.read_bytes()).hexdigest()
    for _ in range(kills):
        report.kills += 1
        report.killed_while_running += _kill_after(
            omg("export", "onnx", "--model", model, "--out", out, "--no-verify"), rng.uniform(0.0, seconds)
        )
        if not out.is_file():
            report.problems.append("the previous export disappeared")
            report.bytes_lost += 1
        elif hashlib.sha256(out.read_bytes()).hexdigest() != good:
            report.problems.append("the export changed or is half-written")
    leftovers = [p.name for p in work.iterdir() if p.name.startswith(".model")]
    if leftovers:
        report.problems.append(f"temporary files left: {leftovers[:3]} (harmless, hidden)")
    report.survived = report.kills - len([p for p in report.problems if "temporary" not in p])
    return report


WRITER = """
import sys, numpy as np
from omg_core.fileio import atomic_write
path, size = sys.argv[1], int(sys.argv[2])
version = 0
while True:
    version += 1
    payload = np.full(size, version % 251, dtype=np.uint8).tobytes()
    with atomic_write(path) as handle:
        for start in range(0, size, 1 << 16):
            handle.write(payload[start:start + (1 << 16)])
"""


def atomic_writer(work: Path, kills: int, rng: random.Random, size: int = 4 << 20) -> KillReport:
    """Kill a process that rewrites one file in a loop: the file is always one whole version."""
    report = KillReport("atomic write")
    path = work / "file.bin"
    for _ in range(kills):
        report.kills += 1
        report.killed_while_running += _kill_after([sys.executable, "-c", WRITER, str(path), str(size)],
                                                   rng.uniform(0.3, 1.5))
        if not path.is_file():
            continue  # killed before the first version landed
        data = path.read_bytes()
        if len(data) != size or data.count(data[:1]) != size:
            report.problems.append(f"torn file: {len(data)} bytes")
            report.bytes_lost += size - len(data)
    report.survived = report.kills - len(report.problems)
    return report
