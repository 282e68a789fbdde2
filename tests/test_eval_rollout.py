"""``omg eval --task rollout``: long replanning rollouts stay upright and finite (omg_core.eval.rollout).

Known answers on hand-made and real g1-moves motion for the metrics, then the
task end to end with an untrained tiny text model on a dataset built from
real clips (this checks the protocol, not a model's quality).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from text_fixtures import build_tiny_t5, g1_moves_captions

from omg_core.cli.main import main
from omg_core.eval.report import TASK_COLUMNS
from omg_core.eval.rollout import (
    UprightCriteria,
    rollout_metrics,
    torso_tilt_deg,
    upright_frames,
)
from omg_core.eval.runner import EvalConfig, run_eval
from omg_core.motion.g1 import G1
from omg_core.motion.io import load_motion
from omg_core.plugins import resolve_modalities
from omg_core.model.pretrained import save_pretrained

FPS = 30.0
CLIPS = ("B_HandsUp", "M_ShortMove14")


@pytest.fixture(autouse=True)
def _offline(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("TRANSFORMERS_OFFLINE", "1")


@pytest.fixture(scope="module")
def g1() -> G1:
    return G1.load()


def _standing(g1: G1, frames: int = 60) -> np.ndarray:
    return np.repeat(np.asarray(g1.stand_qpos, dtype=np.float64)[None], frames, axis=0)  # (T, 36)


# ----------------------------------------------------------------------------- metrics


def test_standing_still_is_upright_finite_and_jerk_free(g1):
    stand = _standing(g1)
    metrics, details = rollout_metrics([stand, stand], g1, FPS, expected_frames=60)
    assert metrics["finite_rate"] == 1.0 and metrics["upright_rate"] == 1.0
    assert metrics["min_pelvis_height_m"] == pytest.approx(float(g1.stand_qpos[2]))
    assert metrics["max_torso_tilt_deg"] < 10.0
    assert metrics["jerk"] == 0.0 and metrics["frames"] == 60.0
    assert details["first_non_upright_frame"] == [None, None]


def test_sinking_tipping_diverging_and_short_rollouts_fail(g1):
    stand = _standing(g1)
    sinking = stand.copy()
    sinking[:, 2] = np.linspace(0.79, 0.10, 60)  # pelvis to the floor
    first_low = int(np.flatnonzero(sinking[:, 2] < 0.45)[0])
    tipped = stand.copy()
    tipped[30:, 3:7] = [np.cos(np.radians(60)), np.sin(np.radians(60)), 0.0, 0.0]  # 120° about x: upside down-ish
    diverged = stand.copy()
    diverged[40:] = np.nan
    metrics, details = rollout_metrics([sinking, tipped, diverged, stand[:30]], g1, FPS, expected_frames=60)
    assert details["upright"] == [False, False, False, False]
    assert details["finite"] == [True, True, False, False]  # the last one stopped early
    assert details["first_non_upright_frame"][:3] == [first_low, 30, 40]
    assert metrics["finite_rate"] == 0.5 and metrics["upright_rate"] == 0.0
    assert metrics["min_pelvis_height_m"] == pytest.approx(0.10)
    assert metrics["max_pelvis_height_m"] == pytest.approx(0.79)  # the sinking one's first frame
    floating = stand.copy()
    floating[:, 2] += np.linspace(0.0, 1.0, 60)  # rises a metre, still "upright": the max height shows it
    lifted, lifted_details = rollout_metrics([floating], g1, FPS)
    assert lifted["upright_rate"] == 1.0
    assert lifted["max_pelvis_height_m"] == pytest.approx(float(g1.stand_qpos[2]) + 1.0)
    assert lifted_details["max_pelvis_height_m"] == [pytest.approx(float(g1.stand_qpos[2]) + 1.0)]
    assert metrics["max_torso_tilt_deg"] == pytest.approx(120.0, abs=15.0)  # torso ≈ pelvis tilt + its pitch
    assert details["max_torso_tilt_deg"][2] < 10.0  # NaN frames are left out, not counted as tilt
    # A stricter height threshold makes the standing pose itself fail.
    strict = UprightCriteria(pelvis_height_min_m=0.9)
    assert not upright_frames(stand, g1, strict).any()


def test_every_frame_of_real_clips_is_upright(g1, g1_moves_dir):
    # M_Move8 holds the deepest bow of g1-moves (torso tilt 98.5°): the default thresholds keep it upright.
    for clip in ("M_Move8", "B_HandsUp", "J_Dance9_PeaceMaker"):
        qpos = load_motion(g1_moves_dir / f"{clip}.csv").qpos.astype(np.float64)
        assert upright_frames(qpos, g1).all(), clip
    tilt = torso_tilt_deg(load_motion(g1_moves_dir / "M_Move8.csv").qpos.astype(np.float64), g1)
    assert 90.0 < np.nanmax(tilt) < 100.0


def test_pooled_jerk_weights_sequences_by_their_terms(g1):
    # A linear drift has no jerk; a cubic one a constant jerk: pooled, the mean over every term.
    stand = _standing(g1, 40)
    cubic = stand.copy()
    t = np.arange(40) / FPS
    cubic[:, 0] += 0.5 * t**3  # third derivative 3 m/s³ on every body
    short = cubic[:20]
    metrics, _ = rollout_metrics([cubic, short, stand], g1, FPS)
    assert metrics["jerk"] == pytest.approx(3.0 * (37 + 17) / (37 + 17 + 37), rel=1e-6)


# ----------------------------------------------------------------------------- the task


@pytest.fixture(scope="module")
def work(tmp_path_factory, g1_moves_dir, g1_models_dir) -> dict[str, Path]:
    from omg_core.data import BuildOptions, build_dataset
    from omg_core.model.denoiser import OMGDenoiser
    from omg_core.motion.normalizer import Normalizer
    from omg_modalities.text import TextConfig

    root = tmp_path_factory.mktemp("rollout")
    source = root / "moves"
    source.mkdir()
    for clip in CLIPS:
        (source / f"{clip}.csv").symlink_to(g1_moves_dir / f"{clip}.csv")
    dataset = root / "dataset"
    build_dataset([source], dataset, BuildOptions(format="g1-csv", captions=g1_moves_dir / "captions.json", val_fraction=0.0))
    encoder = build_tiny_t5(root / "tiny-t5", g1_moves_captions(g1_moves_dir))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = OMGDenoiser("tiny", resolve_modalities([TextConfig(encoder=str(encoder), embed_dim=32)]))
    stats = g1_models_dir / "stats" / "g1_125d_stats.json"
    run = save_pretrained(model, root / "run", normalizer=Normalizer.from_official_stats(stats))
    return {"root": root, "dataset": dataset, "run": run}


def test_rollout_task_table_json_and_motions(work, capsys):
    out = work["root"] / "out"
    args = ["eval", "--model", str(work["run"]), "--data", str(work["dataset"]), "--task", "rollout", "--split",
            "train", "-n", "2", "--rollout-seconds", "2", "--execute-seconds", "0.5", "--steps", "1",
            "--out", str(out), "--json"]
    assert main(args) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["task"] == "rollout" and payload["num_samples"] == 2
    assert [row["key"] for row in payload["columns"]] == [column.key for column in TASK_COLUMNS["rollout"]]
    metrics, reference, baseline = payload["metrics"], payload["reference"], payload["baseline"]["metrics"]
    for key in ("finite_rate", "upright_rate", "jerk", "jerk_ratio", "target_j_limit_rate", "fall_rate"):
        assert metrics[key] is not None, key
    assert 0.0 <= metrics["upright_rate"] <= metrics["finite_rate"] <= 1.0
    assert payload["details"]["frames"] == 60 and payload["timings"]["plans"] == 2 * 4  # 2 s in 0.5 s replans
    rollout = payload["details"]["rollout"]
    assert rollout["upright_criteria"] == {"pelvis_height_min_m": 0.45, "torso_tilt_max_deg": 100.0}
    assert all(frames <= 60 for frames in rollout["real_frames"])  # the real clip continues, up to its end
    # The real continuations and the held last frame are upright and finite; the held pose has no jerk.
    assert reference["finite_rate"] == 1.0 and reference["upright_rate"] == 1.0
    assert baseline["upright_rate"] == 1.0 and baseline["jerk"] == 0.0 and baseline["jerk_ratio"] == 0.0
    assert set(payload["details"]["quality_bar"]) >= {"all_finite", "all_upright", "jerk_within_2x"}

    manifest = json.loads((out / "manifest.json").read_text())
    for sample in manifest["samples"]:
        motion = load_motion(out / sample["file"])
        assert motion.num_frames == 60 and sample["text"]  # conditioned on the window's caption
    # The folder evaluates to the same numbers, without the simulator here.
    assert main(["eval", "--motions", str(out), "--data", str(work["dataset"]), "--task", "rollout", "--rollout-seconds",
                 "2", "--no-sim", "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert "fall_rate" not in again["metrics"]
    for key in ("finite_rate", "upright_rate", "min_pelvis_height_m", "jerk", "c_slide"):
        assert again["metrics"][key] == pytest.approx(metrics[key], rel=1e-5), key

    assert main(["eval", "--model", str(work["run"]), "--data", str(work["dataset"]), "--task", "rollout", "--split",
                 "train", "-n", "2", "--rollout-seconds", "1", "--steps", "1", "--no-sim"]) == 0
    printed = capsys.readouterr().out
    assert "Upright" in printed and "Min pelvis height" in printed and "repeat-last" in printed


def test_a_rollout_that_goes_non_finite_counts_as_neither_finite_nor_upright(work, monkeypatch, tmp_path):
    from omg_core.runtime import OMG

    pipe = OMG.from_pretrained(work["run"])
    original = pipe.generate

    def diverging(*args, **kwargs):
        motion = original(*args, **kwargs)
        qpos = motion.qpos[:35].copy()
        qpos[-5:] = np.nan  # the pipeline stops replanning after a non-finite plan
        return dataclasses.replace(motion, qpos=qpos)

    monkeypatch.setattr(pipe, "generate", diverging)
    config = EvalConfig(task="rollout", num_samples=2, split="train", steps=1, rollout_seconds=2.0, simulate=True)
    out = tmp_path / "diverged"
    result = run_eval(config, work["dataset"], model=pipe, out_dir=out)
    assert result.metrics["finite_rate"] == 0.0 and result.metrics["upright_rate"] == 0.0
    assert result.metrics["fall_rate"] == 1.0  # not executed: a diverged rollout has fallen
    assert result.details["rollout"]["per_sample"]["model"]["first_non_upright_frame"] == [30, 30]
    assert result.details["quality_bar"]["all_finite"] is False
    # Its files keep the 30 finite frames; read back, the folder evaluates to the same rollout numbers.
    assert load_motion(out / result.samples[0].file).num_frames == 30
    again = run_eval(config.model_copy(update={"simulate": False}), work["dataset"], motions_dir=out)
    assert again.metrics["finite_rate"] == 0.0 and again.metrics["jerk"] == pytest.approx(result.metrics["jerk"])


def test_closed_loop_rollouts_are_executed_and_compared_with_executed_real_clips(work):
    """--closed-loop: the tracker executes every plan (one continuous simulation), the stream replans from it."""
    config = EvalConfig(task="rollout", num_samples=2, split="train", steps=1, rollout_seconds=2.0,
                        execute_seconds=1.0, closed_loop=True, tracker="pd")
    result = run_eval(config, work["dataset"], model=work["run"])
    metrics, reference = result.metrics, result.reference
    # The plain PD executor cannot hold even a real clip: both the rollouts and the real continuations fall,
    # and the upright columns are computed on what physics did (the real clips stand upright kinematically).
    assert metrics["fall_rate"] == 1.0 and reference["fall_rate"] == 1.0
    assert reference["upright_rate"] == 0.0 and reference["min_pelvis_height_m"] < 0.45
    assert result.config.closed_loop and result.timings["plans"] == 2 * 2
