"""Data pipeline benchmarks: build time, and training windows per second through a DataLoader.

    python benchmarks/data.py [--dataset DIR] [--batch-size 256] [--workers 0,2] [--batches 60] [--json]

Without ``--dataset`` it first builds all 52 g1-moves clips into a temporary
folder (and reports the build time). Then, for each worker count, it times
``DataLoader(WindowDataset(...), batch_size, shuffle=True)`` over the train
split with the batched path (``__getitems__`` + vectorized canonicalization
of stored world features), and — as the alternative the storage format was
chosen against — the same batches canonicalized with ``features.encode``
(forward kinematics per window, ``--mode encode``).

Shared machines are noisy (other jobs steal CPU): each figure is the median
of per-batch times over ``--batches`` batches after ``--warmup`` batches,
with the best batch alongside; the load average is printed with them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("OMG_SHARED", REPO.parent / "shared"))
G1_MOVES = SHARED / "data" / "g1-moves"


def _build(out: Path) -> float:
    from omg_core.data import BuildOptions, build_dataset

    if not G1_MOVES.is_dir():
        sys.exit(f"error: no g1-moves clips in {G1_MOVES} (set OMG_SHARED)")
    start = time.perf_counter()
    build_dataset([G1_MOVES], out, BuildOptions(format="g1-csv", captions=G1_MOVES / "captions.json"))
    return time.perf_counter() - start


class _EncodeDataset(torch.utils.data.Dataset):
    """The same windows, canonicalized by ``features.encode`` (FK on every window) instead of stored world features."""

    def __init__(self, dataset: Any) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitems__(self, indices: list[int]) -> dict[str, Any]:
        from omg_core.data.windows import gather_rows, window_rows
        from omg_core.motion import features
        from omg_core.motion.g1 import G1

        store = self.dataset.store
        clip, start, segment = self.dataset.locate(indices)
        qpos = gather_rows(store, "qpos", store.clip_shard[clip], window_rows(store, segment, start))
        history = store.history
        x = self.dataset.normalizer.normalize(features.encode(qpos, history - 1, G1.load()))  # (B, L, 125)
        return {"history": x[:, :history], "future": x[:, history:], "qpos": qpos}


def _time_loader(dataset: Any, batch_size: int, workers: int, batches: int, warmup: int) -> dict[str, Any]:
    from omg_core.data import collate_windows

    loader = torch.utils.data.DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=True,
        num_workers=workers,
        collate_fn=collate_windows,
        persistent_workers=workers > 0,
        generator=torch.Generator().manual_seed(0),
    )
    times: list[float] = []
    iterator = iter(loader)
    begin = time.perf_counter()
    last = begin
    for step in range(warmup + batches):
        batch = next(iterator)
        now = time.perf_counter()
        if step >= warmup:
            times.append(now - last)
        else:
            begin = now
        last = now
        assert batch["future"].shape[0] == batch_size
    total = time.perf_counter() - begin
    del iterator
    median = statistics.median(times)
    return {
        "workers": workers,
        "batch_size": batch_size,
        "batches": batches,
        "median_batch_s": median,
        "windows_per_s_median": batch_size / median,
        "windows_per_s_best": batch_size / min(times),
        "windows_per_s_overall": batch_size * batches / total,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", type=Path, help="A built dataset (default: build g1-moves into a temp folder).")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--workers", default="0,2", help="Comma-separated DataLoader worker counts.")
    parser.add_argument("--batches", type=int, default=60)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--mode", default="fast,encode", help="fast (stored world features), encode (FK per window).")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads in the main process.")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    from omg_core.data import WindowDataset

    result: dict[str, Any] = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_average": os.getloadavg()},
        "torch_threads": args.threads,
    }
    with tempfile.TemporaryDirectory() as scratch:
        path = args.dataset
        if path is None:
            path = Path(scratch) / "g1-moves"
            result["build_s"] = _build(path)
        dataset = WindowDataset(path, split="train")
        result["dataset"] = {"path": str(path), "train_windows": len(dataset)}
        runs = []
        for mode in args.mode.split(","):
            target = dataset if mode == "fast" else _EncodeDataset(dataset)
            batches = args.batches if mode == "fast" else max(3, args.batches // 10)  # encode is ~100x slower
            for workers in (int(w) for w in args.workers.split(",")):
                run = _time_loader(target, args.batch_size, workers, batches, min(args.warmup, batches))
                runs.append({"mode": mode, **run})
                if not args.json:
                    print(
                        f"{mode:>6}  workers={workers}  batch={args.batch_size}: "
                        f"{run['windows_per_s_median']:>9.0f} windows/s median, "
                        f"{run['windows_per_s_best']:>9.0f} best, {run['windows_per_s_overall']:>9.0f} overall",
                        flush=True,
                    )
        result["runs"] = runs
    result["machine"]["load_average_after"] = os.getloadavg()
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        if "build_s" in result:
            print(f"build of the 52 g1-moves clips: {result['build_s']:.1f} s")
        machine = result["machine"]
        print(f"load average before/after: {machine['load_average']} / {machine['load_average_after']}")


if __name__ == "__main__":
    main()
