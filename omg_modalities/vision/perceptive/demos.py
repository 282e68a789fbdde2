"""``omg data perceptive-demos``: the perceptive-locomotion demonstration data set, generated in physics, resumable.

Episode ``j`` (0 ≤ j < 3·N for N episodes per colour) commands colour
``colors[j % 3]`` in layout ``layout_seeds(seed, 3N)[j]`` (its own seeded
draw of colour order, positions, spacing and start heading) and is executed
by :func:`~omg_modalities.vision.perceptive.controller.run_demo_episode`.
It is kept only if the pelvis ends inside the commanded square (and the
robot did not fall). The output folder::

    OUT/
      demos.json           generation config, counts, discard rate, episodes/minute (rewritten as it goes)
      episodes/eNNNNN.json one record per attempted episode (layout, command, kept, outcome): the resume log
      motions/eNNNNN.npz   kept episodes' 30 Hz qpos36 (``qpos-npz``: ``qpos`` (T, 36) wxyz, ``fps``)
      vision/eNNNNN.npy    kept episodes' egocentric frames (T, 64, 64, 3) uint8, row i = motion frame i
      vision/index.json    {episode: {"command": colour, "frames": T, "layout": {...}}}
      dataset/             the normal OMG data set built from motions/ (``omg data build``), whole clips

The images are the vision modality's own data: the motion data set knows
nothing of them; :class:`DemoVision` adds, to each training window, the
frame of its anchor (the last history frame: the "current camera image")
and the episode's command, as the ``vision`` input the trainer preprocesses.

Rerunning with the same arguments continues where it stopped (episodes
already recorded are skipped); a different seed or episode config is
refused, naming what changed.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from omg_core.errors import ConfigError
from omg_modalities.vision.perceptive.controller import FPS, EpisodeConfig, run_demo_episode
from omg_modalities.vision.perceptive.layout import LayoutConfig, layout_seeds, sample_layout

__all__ = ["DemoConfig", "DemoVision", "generate_demos", "load_demo_index"]

DEMOS_FILE = "demos.json"
EPISODES_DIR = "episodes"
MOTIONS_DIR = "motions"
VISION_DIR = "vision"
DATASET_DIR = "dataset"
INDEX_FILE = "index.json"
MAX_EPISODES_PER_COLOR = 100_000


class DemoConfig(BaseModel):
    """Everything that decides the episodes (recorded in demos.json; a resume must match it)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    episodes_per_color: int = Field(300, ge=1, le=MAX_EPISODES_PER_COLOR)
    seed: int = Field(0, ge=0, le=2**31 - 1)
    layout: LayoutConfig = Field(default_factory=LayoutConfig)
    episode: EpisodeConfig = Field(default_factory=EpisodeConfig)


def _name(index: int) -> str:
    return f"e{index:05d}"


def _check_resume(out: Path, config: DemoConfig) -> None:
    path = out / DEMOS_FILE
    if not path.exists():
        return
    try:
        saved = json.loads(path.read_text())["config"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"{path}: unreadable demonstration record ({exc}); remove {out} to start over") from exc
    wanted = json.loads(config.model_dump_json())
    for key in ("seed", "layout", "episode"):
        if saved.get(key) != wanted[key]:
            raise ConfigError(
                f"{path}: these demonstrations were made with {key}={saved.get(key)!r}, not {wanted[key]!r}; "
                "use another --out or the same options to continue"
            )


def _write_index(out: Path, records: list[dict[str, Any]]) -> None:
    from omg_core.fileio import write_json_atomic

    index = {
        record["episode"]: {"command": record["command"], "frames": record["frames"], "layout": record["layout"]}
        for record in records
        if record["kept"]
    }
    write_json_atomic(out / VISION_DIR / INDEX_FILE, index)


def generate_demos(
    out: str | Path,
    config: DemoConfig | None = None,
    *,
    build: bool = True,
    progress: Callable[[int, int], None] | None = None,
    robot: Any = None,
) -> dict[str, Any]:
    """Generate (or continue) the demonstrations in ``out`` and build its data set; returns the demos.json report."""
    from omg_core.fileio import write_json_atomic, write_npy_atomic

    config = config or DemoConfig()
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"perceptive demos: --out {out} exists and is not a folder")
    _check_resume(out, config)
    for folder in (EPISODES_DIR, MOTIONS_DIR, VISION_DIR):
        (out / folder).mkdir(parents=True, exist_ok=True)
    colors = config.layout.colors
    total = config.episodes_per_color * len(colors)
    seeds = layout_seeds(config.seed, total, split="train")
    records: list[dict[str, Any]] = []
    fresh, fresh_seconds, started = 0, 0.0, time.perf_counter()

    def report(done: bool) -> dict[str, Any]:
        kept = sum(1 for r in records if r["kept"])
        per_color = {c: sum(1 for r in records if r["kept"] and r["command"] == c) for c in colors}
        result = {
            "config": json.loads(config.model_dump_json()),
            "attempted": len(records),
            "kept": kept,
            "discarded": len(records) - kept,
            "discard_rate": (len(records) - kept) / len(records) if records else 0.0,
            "kept_per_color": per_color,
            "fell": sum(1 for r in records if r["fell"]),
            "episodes_per_minute": (60.0 * fresh / fresh_seconds) if fresh_seconds > 0 else None,
            "generated_this_run": fresh,
            "complete": done,
            "dataset": str(out / DATASET_DIR) if done and build else None,
        }
        write_json_atomic(out / DEMOS_FILE, result)
        return result

    for index in range(total):
        name = _name(index)
        record_path = out / EPISODES_DIR / f"{name}.json"
        if record_path.exists():
            try:
                records.append(json.loads(record_path.read_text()))
            except ValueError:
                record_path.unlink()  # a torn record (cannot happen with atomic writes, but never trust it)
            else:
                if progress:
                    progress(index + 1, total)
                continue
        color = colors[index % len(colors)]
        layout = sample_layout(seeds[index], config.layout)
        t0 = time.perf_counter()
        episode = run_demo_episode(layout, color, config.episode, robot=robot)
        if episode.kept:  # arrays first, the record last: a record means the episode is complete
            write_npy_atomic(out / MOTIONS_DIR / f"{name}.qpos.npy", episode.qpos)
            write_npy_atomic(out / VISION_DIR / f"{name}.npy", episode.images)
        record = {"episode": name, **episode.summary()}
        write_json_atomic(record_path, record)
        records.append(record)
        fresh += 1
        fresh_seconds += time.perf_counter() - t0
        if progress:
            progress(index + 1, total)
        if fresh % 25 == 0:
            report(False)
    _write_index(out, records)
    if build:
        build_demo_dataset(out, records)
    result = report(True)
    result["seconds_this_run"] = round(time.perf_counter() - started, 2)
    return result


def build_demo_dataset(out: Path, records: list[dict[str, Any]]) -> Path:
    """The normal OMG data set of the kept episodes (whole clips, one segment each) at ``out/dataset``."""
    from omg_core.data import BuildOptions, build_dataset
    from omg_core.data.options import SegmentOptions
    from omg_core.fileio import atomic_path

    kept = [r for r in records if r["kept"]]
    if not kept:
        raise ConfigError(f"perceptive demos: no episode of {len(records)} ended inside its square; nothing to build")
    source = out / MOTIONS_DIR / "clips"
    source.mkdir(parents=True, exist_ok=True)
    for record in kept:  # qpos-npz clips, written from the per-episode arrays (cheap, idempotent)
        target = source / f"{record['episode']}.npz"
        if target.exists():
            continue
        qpos = np.load(out / MOTIONS_DIR / f"{record['episode']}.qpos.npy", allow_pickle=False)
        with atomic_path(target) as temp:
            with open(temp, "wb") as handle:
                np.savez(handle, qpos=qpos, fps=np.float64(FPS))
    options = BuildOptions(format="qpos-npz", fps=FPS, segment=SegmentOptions(mode="clip"))
    build_dataset([source], out / DATASET_DIR, options, overwrite=(out / DATASET_DIR).exists())
    return out / DATASET_DIR


def load_demo_index(demos: str | Path) -> dict[str, dict[str, Any]]:
    """``vision/index.json`` of a demonstrations folder: {episode: {command, frames, layout}}."""
    path = Path(demos) / VISION_DIR / INDEX_FILE
    if not path.is_file():
        raise ConfigError(f"{demos}: not a perceptive-demos folder (no {VISION_DIR}/{INDEX_FILE}); run omg data perceptive-demos")
    try:
        index = json.loads(path.read_text())
    except ValueError as exc:
        raise ConfigError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(index, dict):
        raise ConfigError(f"{path}: expected an object {{episode: {{command, frames, layout}}}}")
    return index


class DemoVision:
    """A ``batch_transform`` for the trainer: each window's anchor-frame image + the episode's command as ``vision``.

    ``demos``: the perceptive-demos folder; the batch's ``clip`` ids (``clips/eNNNNN``) name the episodes and
    ``start`` (the window's unclamped first history frame) with ``history_len`` gives the anchor frame.
    ``blank_images`` replaces every image by black (the blank-image ablation).
    """

    def __init__(self, demos: str | Path, *, history_len: int = 10, blank_images: bool = False) -> None:
        self.root = Path(demos)
        self.index = load_demo_index(self.root)
        self.history_len = int(history_len)
        self.blank_images = blank_images
        self._images: dict[str, np.ndarray] = {}

    def images(self, episode: str) -> np.ndarray:
        if episode not in self._images:
            if episode not in self.index:
                raise ConfigError(f"{self.root}: episode {episode!r} is in the data set but not in {VISION_DIR}/{INDEX_FILE}")
            path = self.root / VISION_DIR / f"{episode}.npy"
            frames = np.load(path, mmap_mode="r", allow_pickle=False)
            expected = int(self.index[episode]["frames"])
            if frames.ndim != 4 or frames.shape[0] != expected or frames.shape[3] != 3 or frames.dtype != np.uint8:
                raise ConfigError(f"{path}: expected ({expected}, S, S, 3) uint8 frames, got {frames.shape} {frames.dtype}")
            self._images[episode] = frames
        return self._images[episode]

    def __call__(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        out = dict(batch)
        starts = batch["start"].tolist()
        vision = []
        for clip, start in zip(batch["clip"], starts):
            episode = str(clip).rsplit("/", 1)[-1]
            frames = self.images(episode)
            anchor = int(min(max(start + self.history_len - 1, 0), frames.shape[0] - 1))
            image = np.zeros_like(frames[anchor]) if self.blank_images else np.asarray(frames[anchor])
            vision.append({"image": image, "command": self.index[episode]["command"]})
        out["vision"] = vision
        out.pop("text", None)  # text disabled: the task's only conditions are the image and the command
        out.pop("text_mask", None)
        return out
