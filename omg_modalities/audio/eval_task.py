"""``omg eval --task audio``: music-to-dance (BeatAlign, FID_k, FID_g, PFC) and the shared columns.

Windows qualify when the dataset stores audio features over their whole future;
the model is conditioned on those 35-D features. Music beats are tracked over
each clip's whole audio (a steadier tempo than 2 s give), then cut to the window.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from omg_core.plugins.eval_columns import Column
from omg_core.plugins.eval_task import EvalTask, TaskContext, TaskMetrics

__all__ = ["AudioTask"]


class AudioTask(EvalTask):
    name = "audio"
    modality = "audio"
    num_samples = 512
    condition = "audio features over the whole future"
    own_columns = (
        Column("beat_align", "BeatAlign", "higher"),
        Column("fid_k", "FID_k", "lower"),
        Column("fid_g", "FID_g", "lower"),
        Column("pfc", "PFC", "lower"),
    )

    # which windows qualify and the inputs (the stored (H, 35) features) are EvalTask's defaults for a signal

    def prepare(self, context: TaskContext) -> list[np.ndarray]:
        return music_beats_per_window(context.dataset, context.samples, context.config.music_beats)

    def metrics(self, motions: np.ndarray, context: TaskContext, state: list[np.ndarray]) -> TaskMetrics:
        from omg_modalities.audio.metrics import audio_metrics

        config = context.config
        result = audio_metrics(
            motions, context.truth, state, fps=context.fps, g1=context.g1, fid_std_floor=config.fid_std_floor
        )
        values = {"beat_align": result.beat_align, "fid_k": result.fid_k, "fid_g": result.fid_g, "pfc": result.pfc}
        reference = {"beat_align": result.real_beat_align, "pfc": result.real_pfc}
        floor = config.fid_std_floor
        details = {
            "num_with_music_beats": result.num_with_music_beats,
            "music_beats_per_window": float(np.mean([len(b) for b in state])),
            "beat_method": config.music_beats,
            "fid": "literature (std + 1e-10)" if floor is None else f"std floor {floor:g} x median",
        }
        return TaskMetrics(values, reference, {"audio": details})


def music_beats_per_window(dataset: Any, samples: Sequence[Any], method: str) -> list[np.ndarray]:
    """Each window's music beats (s from the window's first future frame), tracked over its clip's whole audio."""
    from omg_modalities.audio.metrics import music_beats

    store = dataset.store
    fps, history, horizon = store.fps, store.history, store.future
    clip_beats: dict[str, np.ndarray] = {}
    music = []
    for sample in samples:
        if sample.clip not in clip_beats:
            features = np.asarray(store.clip_array("audio", sample.clip), dtype=np.float64)
            mask = np.asarray(store.clip_array("audio_mask", sample.clip), dtype=bool)
            valid = np.flatnonzero(mask)
            first, last = (int(valid[0]), int(valid[-1]) + 1) if valid.size else (0, 0)
            beats = music_beats(features[first:last], fps=fps, method=method) if last > first else np.empty(0)
            clip_beats[sample.clip] = beats + first / fps
        window_start = (sample.start + history) / fps
        beats = clip_beats[sample.clip] - window_start
        music.append(beats[(beats >= 0) & (beats < horizon / fps)])
    return music
