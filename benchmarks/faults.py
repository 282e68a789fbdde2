"""Fault injection, longer than CI: fuzz every loader, kill -9 real commands, zip bombs, full disks, races.

    python benchmarks/faults.py [all|fuzz|kill|bomb|disk|race] [--examples 300] [--kills 10] [--json OUT]

The same targets and harnesses as tests/reliability (which run a few of each):

- ``fuzz``: every loader in tests/reliability/fuzz_targets.py gets ``--examples`` random byte mutations
  (hypothesis, random seed); counted: examples, loaded, refused with an omg error, anything else (a bug).
  Peak RSS is sampled per target against ``--memory-cap`` MiB.
- ``kill``: ``--kills`` SIGKILLs at random moments of ``omg data build``, ``omg train`` (resumed each time),
  ``omg export onnx`` and an atomic writer; then the resumed result is compared with an uninterrupted run.
- ``bomb``: a real 4 MB -> 4.3 GB zip-bomb .npz, a 10^12-frame header and /dev/zero, with the default bounds:
  refused, and how much memory that took.
- ``disk``: ``omg data build`` onto tmpfs mounts of several sizes (needs ``unshare -rm``): each fails with
  the one-line disk-full error or succeeds, never a traceback or SIGBUS.
- ``race``: two ``omg data build`` and two ``omg train`` on the same --out at once, and two processes
  saving one MOTION.npz in a loop: one wins, the other is told, the file is always whole.

Run it with ``nice -n 10`` on a shared machine; results go to benchmarks/results/faults.json by default.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import resource
import shutil
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("OMG_SHARED", REPO.parent / "shared"))
G1_MOVES = SHARED / "data" / "g1-moves"
sys.path[:0] = [str(REPO), str(REPO / "tests" / "reliability")]

CLIPS = ("M_ShortMove14", "M_ShortMove15", "B_HandsUp", "M_ShortMove16", "B_Fence2")


def _source(work: Path) -> Path:
    folder = work / "moves"
    folder.mkdir(parents=True, exist_ok=True)
    for clip in CLIPS:
        shutil.copy(G1_MOVES / f"{clip}.csv", folder / f"{clip}.csv")
    return folder


def _dataset(work: Path) -> Path:
    from omg_core.data import BuildOptions, build_dataset

    out = work / "dataset"
    if not out.exists():
        build_dataset([_source(work)], out, BuildOptions(captions=G1_MOVES / "captions.json", val_fraction=0.3, seed=3))
    return out


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


# --------------------------------------------------------------------------- fuzz


def fuzz(work: Path, examples: int, memory_cap: float) -> dict[str, Any]:
    from fuzz_targets import TARGETS, check_one, fuzz_environment, mutate
    from hypothesis import HealthCheck, given, settings
    from test_fuzz import MUTATIONS

    dataset = _dataset(work)
    results: dict[str, Any] = {}
    for name, target in sorted(TARGETS.items()):
        folder = work / f"fuzz-{name}"
        folder.mkdir(parents=True, exist_ok=True)
        path, load = target.setup(folder, dataset)
        seed = Path(path).read_bytes()
        counts = {"examples": 0, "ok": 0, "error": 0, "same": 0, "crash": 0}
        crashes: list[str] = []
        begin, peak_before = time.perf_counter(), _peak_mib()

        @settings(max_examples=examples, deadline=None, database=None, suppress_health_check=list(HealthCheck))
        @given(MUTATIONS)
        def run(operations):
            counts["examples"] += 1
            try:
                counts[check_one(path, seed, load, mutate(seed, operations))] += 1
            except Exception as exc:  # the property is broken: record it, keep fuzzing
                counts["crash"] += 1
                if len(crashes) < 5:
                    crashes.append(f"{type(exc).__name__}: {str(exc)[:200]}")
                Path(path).write_bytes(seed)

        with fuzz_environment():
            run()
        grew = _peak_mib() - peak_before
        results[name] = {**counts, "crashes": crashes, "seconds": round(time.perf_counter() - begin, 1),
                         "peak_rss_growth_mib": round(grew, 1), "within_memory_cap": grew < memory_cap}
        print(f"fuzz {name:26s} {counts} peak +{grew:.0f} MiB", flush=True)
    total = {key: sum(r[key] for r in results.values()) for key in ("examples", "ok", "error", "same", "crash")}
    return {"targets": results, "total": total, "memory_cap_mib": memory_cap}


# --------------------------------------------------------------------------- kill


def kill(work: Path, kills: int, seed: int) -> dict[str, Any]:
    import numpy as np
    import torch
    from kill_harness import atomic_writer, data_build, export_onnx, train

    rng = random.Random(seed)
    reports = []
    for name, make in (
        ("data build", lambda w: data_build(w, _source(w), G1_MOVES / "captions.json", kills, rng)),
        ("train", lambda w: train(w, _dataset(work), kills, rng)),
        ("atomic write", lambda w: atomic_writer(w, kills, rng)),
    ):
        folder = work / f"kill-{name.replace(' ', '-')}"
        folder.mkdir(parents=True, exist_ok=True)
        reports.append(make(folder).to_dict())
        print(f"kill {reports[-1]}", flush=True)
    import importlib.util

    if importlib.util.find_spec("onnxruntime") is not None:
        from omg_core.model.denoiser import OMGDenoiser
        from omg_core.model.pretrained import save_pretrained
        from omg_core.motion.normalizer import Normalizer

        folder = work / "kill-export"
        folder.mkdir(parents=True, exist_ok=True)
        torch.manual_seed(0)
        model = save_pretrained(OMGDenoiser("tiny"), folder / "model", normalizer=Normalizer(np.zeros(125), np.ones(125)))
        reports.append(export_onnx(folder, Path(model), max(2, kills // 2), rng).to_dict())
        print(f"kill {reports[-1]}", flush=True)
    return {
        "scenarios": reports,
        "kills": sum(r["kills"] for r in reports),
        "killed_while_running": sum(r["killed_while_running"] for r in reports),
        "survived": sum(r["survived"] for r in reports),
        "bytes_lost": sum(r["bytes_lost"] for r in reports),
    }


# --------------------------------------------------------------------------- bombs


_PEAK = (
    "import resource, runpy, sys\n"
    "sys.argv = ['omg'] + sys.argv[1:]\n"
    "try:\n    runpy.run_module('omg_core.cli.main', run_name='__main__')\n"
    "finally:\n    print('PEAK_RSS_KIB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)\n"
)


def _measure(args: list[str], timeout: float = 300) -> dict[str, Any]:
    """Run ``omg ARGS``: exit status, seconds, its own peak RSS and its last message line."""
    begin = time.monotonic()
    process = subprocess.Popen([sys.executable, "-c", _PEAK, *args], env=_env(), stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE)
    try:
        _, err = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        _, err = process.communicate()
    lines = err.decode(errors="replace").strip().splitlines()
    peak = next((int(line.split()[1]) for line in lines if line.startswith("PEAK_RSS_KIB")), 0)
    messages = [line for line in lines if not line.startswith("PEAK_RSS_KIB")]
    return {"rc": process.returncode, "seconds": round(time.monotonic() - begin, 1),
            "peak_rss_mib": round(peak / 1024, 1), "message": messages[-1][:300] if messages else ""}


def _env() -> dict[str, str]:
    from kill_harness import env

    return env()


def bomb(work: Path) -> dict[str, Any]:
    import numpy as np

    omg: list[str] = []
    bomb_path = work / "bomb.npz"
    frames = 30_000_000  # (T, 36) float32: 4.3 GB once inflated
    with zipfile.ZipFile(bomb_path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=9) as archive:
        with archive.open("qpos.npy", "w", force_zip64=True) as handle:
            np.lib.format.write_array_header_1_0(handle, {"descr": "<f4", "fortran_order": False,
                                                          "shape": (frames, 36)})
            chunk, left = b"\0" * (1 << 24), frames * 36 * 4
            while left:
                handle.write(chunk[: min(left, len(chunk))])
                left -= min(left, len(chunk))
    header = work / "header.npz"
    with zipfile.ZipFile(header, "w") as archive:
        with archive.open("qpos.npy", "w") as handle:
            np.lib.format.write_array_header_1_0(handle, {"descr": "<f4", "fortran_order": False,
                                                          "shape": (10**12, 36)})
            handle.write(b"\0" * 4096)
    zero = work / "zero.csv"
    if not zero.exists():
        zero.symlink_to("/dev/zero")
    results = {
        "zip_bomb": {"file_mib": round(bomb_path.stat().st_size / 2**20, 2), "inflated_gib": round(frames * 144 / 2**30, 2),
                     **_measure(omg + ["motion", "info", str(bomb_path)])},
        "header_1e12_frames": _measure(omg + ["motion", "info", str(header)]),
        "dev_zero": _measure(omg + ["motion", "info", str(zero)], timeout=60),
        "generate_1e9_seconds": _measure(omg + ["generate", "--text", "a kick", "--seconds", "1e9", "--out",
                                                str(work / "x.npz")]),
    }
    for name, result in results.items():
        print(f"bomb {name}: {result}", flush=True)
    return results


# --------------------------------------------------------------------------- disk


def disk(work: Path) -> dict[str, Any]:
    if shutil.which("unshare") is None:
        return {"skipped": "no unshare"}
    source = _source(work)
    results = {}
    for size in ("32k", "128k", "512k", "1m", "2m", "16m"):
        mount = work / f"tmpfs-{size}"
        mount.mkdir(exist_ok=True)
        build = " ".join([sys.executable, "-m", "omg_core.cli.main", "data", "build", str(source), "--out",
                          str(mount / "ds"), "--captions", str(G1_MOVES / "captions.json")])
        script = f"mount -t tmpfs -o size={size} tmpfs {mount} && {build}"
        result = subprocess.run(["unshare", "-rm", "sh", "-c", script], env=_env(), capture_output=True,
                                text=True, timeout=600, check=False)
        lines = result.stderr.strip().splitlines()
        results[size] = {"rc": result.returncode, "traceback": "Traceback" in result.stderr,
                         "sigbus": result.returncode in (-7, 135), "message": lines[-1][:200] if lines else ""}
        print(f"disk {size}: {results[size]}", flush=True)
    return results


# --------------------------------------------------------------------------- races


def race(work: Path) -> dict[str, Any]:
    from kill_harness import env, omg

    source, dataset = _source(work), _dataset(work)
    results: dict[str, Any] = {}
    builds = [subprocess.Popen(omg("data", "build", source, "--out", work / "raced", "--captions",
                                   G1_MOVES / "captions.json"), env=env(), stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outcomes = [(p.wait(), p.stderr.read()) for p in builds]
    results["two data builds"] = {"rcs": sorted(rc for rc, _ in outcomes),
                                  "told": any("another omg process" in err or "already exists" in err
                                              for _, err in outcomes)}
    trains = [subprocess.Popen(omg("train", "--data", dataset, "--out", work / "raced-run", "--preset", "tiny",
                                   "--steps", "20", "--batch-size", "4", "--set", "logging.progress=false",
                                   "--set", "precision=fp32"), env=env(), stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outcomes = [(p.wait(), p.stderr.read()) for p in trains]
    results["two trains"] = {"rcs": sorted(rc for rc, _ in outcomes),
                             "told": any("another omg process" in err or "already holds" in err for _, err in outcomes)}
    writer = (
        "import sys, numpy as np\nfrom omg_core.motion.io import Motion, save_motion\n"
        "q = np.tile(np.r_[0,0,0.8,1,0,0,0,np.zeros(29)].astype('f4'), (3000, 1))\n"
        "q[:, 0] = float(sys.argv[2])\n"
        "for i in range(40): save_motion(sys.argv[1], Motion(q, 30.0))\n"
    )
    path = work / "shared.npz"
    writers = [subprocess.Popen([sys.executable, "-c", writer, str(path), str(k)], env=env()) for k in (1, 2)]
    codes = [w.wait() for w in writers]
    from omg_core.motion.io import load_motion

    motion = load_motion(path, fps=None)
    results["two writers of one MOTION.npz"] = {"rcs": codes, "whole": motion.num_frames == 3000,
                                                "one writer's version": float(motion.qpos[0, 0]) in (1.0, 2.0)}
    print(f"race {results}", flush=True)
    return results


def as_result(details: dict[str, Any]) -> dict[str, Any]:
    """The benchmarks/results schema (see plot_results.py): one row per fuzz target and kill scenario."""
    import datetime

    rows = []
    for name, target in sorted(details.get("fuzz", {}).get("targets", {}).items()):
        rows.append([f"fuzz {name}", target["examples"], target["examples"] - target["crash"], target["crash"]])
    for scenario in details.get("kill", {}).get("scenarios", []):
        failures = len(scenario["problems"]) + scenario["bytes_lost"]
        rows.append([f"kill -9 {scenario['scenario']}", scenario["kills"], scenario["survived"], failures])
    return {
        "benchmark": "faults",
        "title": "Fault injection: byte-mutated inputs per loader and kill -9 per command (handled = omg error or ok)",
        "command": "nice -n 10 python benchmarks/faults.py all --examples 400 --kills 10",
        "date": datetime.date.today().isoformat(),
        "machine": {"cpu": _cpu_model(), "cores": os.cpu_count(), "shared": True,
                    "python": platform.python_version()},
        "source": "docs/reliability.md#figures",
        "columns": ["check", "trials", "handled", "failures"],
        "rows": rows,
        "plot": {"kind": "barh", "label": "check", "values": ["trials", "handled"], "unit": "inputs / kills"},
        "details": details,
    }


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", nargs="?", default="all", choices=["all", "fuzz", "kill", "bomb", "disk", "race"])
    parser.add_argument("--examples", type=int, default=300, help="Mutations per fuzz target.")
    parser.add_argument("--kills", type=int, default=10, help="SIGKILLs per kill scenario.")
    parser.add_argument("--memory-cap", type=float, default=512.0, help="MiB of peak-RSS growth allowed per target.")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=REPO / "benchmarks" / "results" / "faults.json")
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    results: dict[str, Any] = {}
    if args.json.is_file():
        results.update(json.loads(args.json.read_text()).get("details", {}))
    with tempfile.TemporaryDirectory(prefix="omg-faults-") as tmp:
        work = Path(tmp)
        steps = ["fuzz", "kill", "bomb", "disk", "race"] if args.what == "all" else [args.what]
        for step in steps:
            begin = time.perf_counter()
            if step == "fuzz":
                results["fuzz"] = fuzz(work, args.examples, args.memory_cap)
            elif step == "kill":
                results["kill"] = kill(work, args.kills, args.seed)
            elif step == "bomb":
                results["bomb"] = bomb(work)
            elif step == "disk":
                results["disk"] = disk(work)
            else:
                results["race"] = race(work)
            results[step]["wall_seconds"] = round(time.perf_counter() - begin, 1)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(as_result(results), indent=1) + "\n")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
