"""Every loader of user files, with a valid seed file, for byte-mutation fuzzing (tests and benchmarks/faults.py).

A target writes its seed files into a folder and returns the file to mutate and
how to load it. The property fuzzing checks: loading a mutated file either
works or raises an :class:`~omg_core.errors.OMGError` (a one-line message) —
never another exception, a hang or a runaway allocation (the bounds are
lowered while fuzzing, see :data:`FUZZ_LIMITS`).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

FUZZ_LIMITS = {
    "OMG_MAX_DECOMPRESSED_BYTES": str(64 << 20),
    "OMG_MAX_FILE_BYTES": str(64 << 20),
    "OMG_MAX_JSON_BYTES": str(8 << 20),
    "OMG_MAX_AUDIO_SECONDS": "120",
    "OMG_MAX_IMAGE_PIXELS": "4000000",
    "OMG_MAX_MOTION_FRAMES": "200000",
}
"""Bounds while fuzzing: a mutation can never make a loader allocate more than ~64 MiB per array."""

STAND = np.r_[0, 0, 0.8, 1, 0, 0, 0, np.zeros(29)].astype(np.float32)


@dataclass
class Target:
    name: str
    setup: Callable[[Path, Path], tuple[Path, Callable[[], Any]]]  # (work dir, dataset) -> (file, load)


def _qpos(frames: int = 40) -> np.ndarray:
    rng = np.random.default_rng(0)
    qpos = np.tile(STAND, (frames, 1))
    qpos[:, 7:] += rng.normal(0, 0.05, (frames, 29)).astype(np.float32)
    return qpos


def _motion_npz(work: Path, _: Path) -> tuple[Path, Callable[[], Any]]:
    from omg_core.motion.io import Motion, load_motion, save_motion

    path = save_motion(work / "motion.npz", Motion(_qpos(), 30.0, meta={"text": "a wave"}))
    return path, lambda: load_motion(path)


def _qpos_npz_compressed(work: Path, _: Path) -> tuple[Path, Callable[[], Any]]:
    from omg_core.motion.io import load_motion

    path = work / "qpos.npz"
    np.savez_compressed(path, qpos=_qpos(), fps=np.float64(60.0))
    return path, lambda: load_motion(path)


def _g1_csv(work: Path, _: Path) -> tuple[Path, Callable[[], Any]]:
    from omg_core.motion.io import load_motion

    path = work / "clip.csv"
    qpos = _qpos(30).astype(np.float64)
    rows = qpos[:, [0, 1, 2, 4, 5, 6, 3, *range(7, 36)]]  # wxyz -> the file's xyzw
    path.write_text("\n".join(",".join(f"{v:.6f}" for v in row) for row in rows) + "\n")
    return path, lambda: load_motion(path)


def _human_npy(work: Path, _: Path) -> tuple[Path, Callable[[], Any]]:
    from omg_modalities.human_ref import g1_proxy_human_joints
    from omg_modalities.human_ref.reference import load_human_reference

    path = work / "human.npy"
    np.save(path, g1_proxy_human_joints(_qpos(20).astype(np.float64)).astype(np.float32))
    return path, lambda: load_human_reference(path, fps=30.0)


def _audio(fmt: str) -> Callable[[Path, Path], tuple[Path, Callable[[], Any]]]:
    def setup(work: Path, _: Path) -> tuple[Path, Callable[[], Any]]:
        import soundfile

        from omg_modalities.audio.io import read_audio

        path = work / f"sound.{fmt.lower()}"
        t = np.arange(int(0.25 * 8000)) / 8000.0
        soundfile.write(path, (0.3 * np.sin(2 * np.pi * 440 * t)).astype(np.float32), 8000, format=fmt)
        return path, lambda: read_audio(path)

    return setup


def _png(work: Path, _: Path) -> tuple[Path, Callable[[], Any]]:
    from PIL import Image

    from omg_modalities.vision.preprocess import load_image

    path = work / "frame.png"
    pixels = (np.random.default_rng(0).random((24, 32, 3)) * 255).astype(np.uint8)
    Image.fromarray(pixels).save(path)
    return path, lambda: load_image(path)


def _dataset_file(name: str, verify: str) -> Callable[[Path, Path], tuple[Path, Callable[[], Any]]]:
    def setup(work: Path, dataset: Path) -> tuple[Path, Callable[[], Any]]:
        from omg_core.data.store import DatasetStore

        copy = work / "dataset"
        shutil.copytree(dataset, copy)

        def load() -> Any:
            store = DatasetStore.open(copy, verify=verify)  # type: ignore[arg-type]
            store.summary()
            return store.normalizer

        return copy / name, load

    return setup


def _eval_manifest(work: Path, _: Path) -> tuple[Path, Callable[[], Any]]:
    from omg_core.eval.runner import read_motions_manifest
    from omg_core.motion.io import Motion, save_motion

    folder = work / "motions"
    save_motion(folder / "a.npz", Motion(_qpos(), 30.0))
    manifest = {"format": "omg-eval-manifest", "format_version": 1, "seed": 0, "split": "val",
                "samples": [{"clip": "moves/a", "start": 0, "file": "a.npz", "index": 0}]}
    (folder / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return folder / "manifest.json", lambda: read_motions_manifest(folder)


def _train_config(work: Path, _: Path) -> tuple[Path, Callable[[], Any]]:
    from omg_core.train.config import TrainConfig, load_config_file

    path = work / "train.yaml"
    path.write_text("preset: tiny\nsteps: 10\nbatch_size: 4\noptimizer:\n  lr: 0.001\nmodalities: [human_ref]\n")
    return path, lambda: TrainConfig.from_dict(load_config_file(path))


def _model(name: str, sealed: bool) -> Callable[[Path, Path], tuple[Path, Callable[[], Any]]]:
    def setup(work: Path, _: Path) -> tuple[Path, Callable[[], Any]]:
        import torch

        from omg_core.model.denoiser import OMGDenoiser
        from omg_core.plugins import resolve_modalities
        from omg_core.model.pretrained import load_pretrained, save_pretrained
        from omg_core.motion.normalizer import Normalizer

        torch.manual_seed(0)
        folder = save_pretrained(OMGDenoiser("tiny", resolve_modalities(["human_ref"])), work / "model",
                                 normalizer=Normalizer(np.zeros(125), np.ones(125)))
        if not sealed:  # no hashes: the parsers behind them are what is fuzzed
            (folder / "SHA256SUMS").unlink()
        return folder / name, lambda: load_pretrained(folder)

    return setup


def _normalizer(work: Path, _: Path) -> tuple[Path, Callable[[], Any]]:
    from omg_core.motion.normalizer import Normalizer

    path = Normalizer(np.linspace(0, 1, 125), np.linspace(1, 2, 125), count=10,
                      low=np.full(125, -3.0), high=np.full(125, 3.0)).save(work / "normalizer.safetensors")
    return path, lambda: Normalizer.load(path, num_channels=125)


def _training_checkpoint(name: str, sealed: bool) -> Callable[[Path, Path], tuple[Path, Callable[[], Any]]]:
    def setup(work: Path, dataset: Path) -> tuple[Path, Callable[[], Any]]:
        from omg_core.model.pretrained import load_pretrained
        from omg_core.train.checkpointing import load_training_checkpoint

        checkpoint = work / "run" / "checkpoints" / "step-00000002"
        shutil.copytree(_seed_run(dataset) / "checkpoints" / "step-00000002", checkpoint)
        if not sealed:
            (checkpoint / "SHA256SUMS").unlink()
            (checkpoint / "model" / "SHA256SUMS").unlink()

        def load() -> Any:  # what resuming reads (load_latest_good_checkpoint), without moving damage aside
            found = load_training_checkpoint(checkpoint)
            load_pretrained(found.model_dir)
            found.optimizer_state_dict()
            return found

        return checkpoint / name, load

    return setup


_RUNS: dict[Path, Path] = {}


def _seed_run(dataset: Path) -> Path:
    """A 2-step tiny training run on ``dataset`` (made once per process)."""
    if dataset not in _RUNS:
        import tempfile

        from omg_core.train.config import TrainConfig
        from omg_core.train.trainer import Trainer

        run = Path(tempfile.mkdtemp(prefix="omg-fuzz-run-")) / "run"
        config = TrainConfig.from_dict({
            "preset": "tiny", "steps": 2, "batch_size": 4, "precision": "fp32", "data": {"path": str(dataset)},
            "checkpoint": {"every": 2}, "logging": {"progress": False}, "validation": {"max_batches": 1},
            "ema": {"enabled": True},
        })
        Trainer(config, run).fit()
        _RUNS[dataset] = run
    return _RUNS[dataset]


TARGETS: dict[str, Target] = {
    target.name: target
    for target in (
        Target("motion-npz", _motion_npz),
        Target("qpos-npz-deflate", _qpos_npz_compressed),
        Target("g1-csv", _g1_csv),
        Target("human-npy", _human_npy),
        Target("wav", _audio("WAV")),
        Target("ogg", _audio("OGG")),
        Target("png", _png),
        Target("manifest-json", _dataset_file("manifest.json", "once")),
        Target("clips-json", _dataset_file("clips.json", "none")),
        Target("segments-npy", _dataset_file("segments.npy", "none")),
        Target("shard-npy", _dataset_file("shards/qpos-00000.npy", "none")),
        Target("dataset-normalizer", _dataset_file("normalizer.safetensors", "none")),
        Target("eval-manifest-json", _eval_manifest),
        Target("train-config-yaml", _train_config),
        Target("normalizer-safetensors", _normalizer),
        Target("model-safetensors", _model("model.safetensors", sealed=False)),
        Target("model-safetensors-sealed", _model("model.safetensors", sealed=True)),
        Target("model-config-json", _model("config.json", sealed=True)),
        Target("ckpt-state-json", _training_checkpoint("state.json", sealed=False)),
        Target("ckpt-optimizer", _training_checkpoint("optimizer.safetensors", sealed=False)),
        Target("ckpt-ema-sealed", _training_checkpoint("ema.safetensors", sealed=True)),
    )
}


def mutate(data: bytes, operations: list[tuple[str, str, int, Any]]) -> bytes:
    """Apply byte ``operations``: (kind, where, position, arg); where: head | tail | any (positions wrap)."""
    buffer = bytearray(data)
    for kind, where, position, arg in operations:
        size = len(buffer)
        if size == 0:
            buffer.extend(b"\0")
            size = 1
        index = {"head": position % min(size, 1024), "tail": size - 1 - position % min(size, 1024)}.get(
            where, position % size
        )
        if kind == "flip":
            buffer[index] ^= 1 << (arg % 8)
        elif kind == "set":
            buffer[index] = arg % 256
        elif kind == "truncate":
            del buffer[index:]
        elif kind == "insert":
            buffer[index:index] = arg
        elif kind == "delete":
            del buffer[index : index + max(1, arg)]
        elif kind == "digits":  # numbers in text formats: make one huge, negative or not a number
            buffer[index:index] = arg
    return bytes(buffer)


@contextmanager
def fuzz_environment() -> Iterator[None]:
    """Lowered bounds while fuzzing (restored afterwards)."""
    import os

    saved = {key: os.environ.get(key) for key in FUZZ_LIMITS}
    os.environ.update(FUZZ_LIMITS)
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def check_one(path: Path, seed: bytes, load: Callable[[], Any], data: bytes) -> str:
    """Write ``data`` to ``path``, load it: "ok" or "error" (an OMGError), "same" for a no-op mutation.

    Any other exception propagates: that is a bug.
    """
    from omg_core.errors import OMGError

    if data == seed:
        return "same"
    path.write_bytes(data)
    try:
        load()
    except OMGError:
        return "error"
    finally:
        path.write_bytes(seed)
    return "ok"
