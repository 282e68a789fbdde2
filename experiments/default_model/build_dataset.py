"""The default model's training data: g1-moves with captions, a human_ref proxy and proxy-paired music.

    python experiments/default_model/build_dataset.py WORK      # -> WORK/dataset, WORK/audio-proxy.json

1. Every g1-moves clip at 30 FPS, its two captions, and 22 human-reference
   joints placed on the G1 itself (``g1_proxy_human_joints``; g1-moves has
   no paired human motion), split by clip (10 % held out) — the dataset of
   ``experiments/pico_finetune.py``.
2. For every *dance* clip a retimed copy that dances to real music
   (:mod:`audio_proxy`: the clip's own mocap replayed at a smoothly varying
   speed so that its kinematic beats land on the music's beats), with the
   music's 35-D features as its audio and its own human_ref proxy. A copy
   shares its clip's split (sidecar ``group``). Train copies hear
   ``audio_proxy.TRAIN_MUSIC``; held-out copies ``audio_proxy.HELDOUT_MUSIC``,
   music no training clip hears. ``WORK/audio-proxy.json`` reports each copy
   (music, offset, speed range, beat pairs, BeatAlign of the copy and of the
   original clip against the copy's music).

Pico keypoints need no files: training derives them from each window's
motion (the devices a G1 would wear).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
SHARED = Path(os.environ.get("OMG_SHARED", REPO.parent / "shared"))
G1_MOVES = SHARED / "data" / "g1-moves"
MUSIC = SHARED / "data" / "audio"
SOURCE = "g1-moves"
COPY_SUFFIX = "_OnMusic"
sys.path.insert(0, str(HERE))

from audio_proxy import HELDOUT_MUSIC, TRAIN_MUSIC, retime_clip  # noqa: E402


def _write_g1_csv(path: Path, qpos_wxyz: np.ndarray) -> None:
    """qpos (T, 36) wxyz -> a g1-csv file (60 FPS rows, quaternion xyzw)."""
    rows = np.concatenate([qpos_wxyz[:, :3], qpos_wxyz[:, [4, 5, 6, 3]], qpos_wxyz[:, 7:]], axis=1)
    np.savetxt(path, rows, delimiter=",", fmt="%.9g")


def _human_sidecar(source: Path, name: str, qpos: np.ndarray, fps: float) -> dict:
    from omg_modalities.human_ref import g1_proxy_human_joints

    joints = g1_proxy_human_joints(qpos.astype(np.float64)).astype(np.float32)  # (T, 22, 3)
    np.save(source / f"{name}.human.npy", joints, allow_pickle=False)
    return {"path": f"{name}.human.npy", "fps": fps}


def build(work: Path) -> Path:
    from omg_core.data import BuildOptions, build_dataset
    from omg_core.data.ingest import split_of
    from omg_core.motion.g1 import G1
    from omg_core.motion.io import load_motion

    out = work / "dataset"
    if (out / "manifest.json").exists():
        return out
    source = work / SOURCE
    source.mkdir(parents=True, exist_ok=True)
    options = BuildOptions(format="g1-csv", captions=work / "captions.json")
    captions = json.loads((G1_MOVES / "captions.json").read_text())
    categories = json.loads((G1_MOVES / "manifest.json").read_text())["clips"]
    g1 = G1.load()
    report = {}
    for csv in sorted(G1_MOVES.glob("*.csv")):
        clip = csv.stem
        link = source / csv.name
        if not link.exists():
            os.symlink(csv, link)
        motion = load_motion(csv, fps=None)  # 60 FPS, wxyz
        sidecar = {"human_ref": _human_sidecar(source, clip, motion.qpos, motion.fps)}
        (source / f"{clip}.sidecar.json").write_text(json.dumps(sidecar))
        if categories.get(clip, {}).get("category") != "dance":
            continue
        split = split_of(f"{SOURCE}/{clip}", options.seed, options.val_fraction)
        music = TRAIN_MUSIC if split == "train" else HELDOUT_MUSIC
        copy = retime_clip(clip, motion.qpos.astype(np.float64), MUSIC, music, g1=g1)
        name = clip + COPY_SUFFIX
        _write_g1_csv(source / f"{name}.csv", copy.qpos60)
        np.save(source / f"{name}.audio.npy", copy.features, allow_pickle=False)
        sidecar = {
            "group": clip,
            "human_ref": _human_sidecar(source, name, copy.qpos60, 60.0),
            "audio": {"features": f"{name}.audio.npy"},
        }
        (source / f"{name}.sidecar.json").write_text(json.dumps(sidecar))
        captions[name] = captions[clip]
        report[name] = {
            "split": split,
            "music": copy.music,
            "music_start_s": round(copy.start_s, 3),
            "frames_30fps": int(copy.features.shape[0]),
            "beat_pairs": copy.pairs,
            "music_beats": copy.music_beats,
            "speed_range": [round(v, 3) for v in copy.speed_range],
            "beat_align_copy": round(copy.beat_align_copy, 4),
            "beat_align_original": round(copy.beat_align_original, 4),
        }
        print(name, json.dumps(report[name]), flush=True)
    (work / "captions.json").write_text(json.dumps(captions, indent=1))
    summary = {
        split: {
            "copies": len(rows),
            "beat_align_copy": float(np.mean([r["beat_align_copy"] for r in rows])),
            "beat_align_original": float(np.mean([r["beat_align_original"] for r in rows])),
        }
        for split in ("train", "val")
        if (rows := [r for r in report.values() if r["split"] == split])
    }
    (work / "audio-proxy.json").write_text(json.dumps({"summary": summary, "copies": report}, indent=1) + "\n")
    build_dataset([source], out, options)
    return out


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    print(build(Path(sys.argv[1])))
