"""``omg eval`` end to end: a dataset built from real g1-moves clips, a tiny model, every task, folders of motions.

The dataset has captions (g1-moves ``captions.json``), the paper's 35-D
features of a real recording as its audio, and the 22-joint human *proxy*
computed by FK from each clip as its human reference (there is no paired
human or music data; see ../shared/data/README.md). The model is an
untrained tiny checkpoint: these tests check the protocol and the table, not
a model's quality.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from text_fixtures import build_tiny_t5, g1_moves_captions

from omg_core.cli.main import main
from omg_core.eval.report import TASK_COLUMNS
from omg_core.motion.proxy_devices import proxy_device_poses as pico_proxy_keypoints
from omg_core.eval.runner import EvalConfig, run_eval
from omg_core.motion.g1 import G1
from omg_core.motion.io import load_motion
from omg_core.plugins import resolve_modalities
from omg_core.model.pretrained import save_pretrained

CLIPS = ("M_ShortMove14", "M_ShortMove15", "B_HandsUp")


@pytest.fixture(autouse=True)
def _offline(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("TRANSFORMERS_OFFLINE", "1")


@pytest.fixture(scope="module")
def work(tmp_path_factory, g1_moves_dir, audio_dir, g1_models_dir) -> dict[str, Path]:
    from omg_core.data import BuildOptions, build_dataset
    from omg_core.model.denoiser import OMGDenoiser
    from omg_core.motion.normalizer import Normalizer
    from omg_modalities.audio.features import extract_features
    from omg_modalities.audio.io import read_audio
    from omg_modalities.human_ref.proxy import g1_proxy_human_joints
    from omg_modalities.text import TextConfig

    root = tmp_path_factory.mktemp("eval")
    source = root / "moves"
    source.mkdir()
    signal, rate = read_audio(audio_dir / "vibe_ace.ogg")
    music = extract_features(signal, rate, fps=30.0)  # (1845, 35)
    g1 = G1.load()
    for clip in CLIPS:
        (source / f"{clip}.csv").symlink_to(g1_moves_dir / f"{clip}.csv")
        native = load_motion(g1_moves_dir / f"{clip}.csv", fps=None)  # 60 FPS
        np.save(source / f"{clip}.human.npy", g1_proxy_human_joints(native.qpos.astype(np.float64), g1).astype(np.float32))
        np.save(source / f"{clip}.audio.npy", music[: native.num_frames // 2 + 2])
        sidecar = {
            "audio": {"path": str(audio_dir / "vibe_ace.ogg"), "features": f"{clip}.audio.npy"},
            "human_ref": {"path": f"{clip}.human.npy", "fps": 60.0},
        }
        (source / f"{clip}.sidecar.json").write_text(json.dumps(sidecar))
    dataset = root / "dataset"
    build_dataset([source], dataset, BuildOptions(format="g1-csv", captions=g1_moves_dir / "captions.json", val_fraction=0.0))
    encoder = build_tiny_t5(root / "tiny-t5", g1_moves_captions(g1_moves_dir))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = OMGDenoiser("tiny", resolve_modalities([TextConfig(encoder=str(encoder), embed_dim=32), "audio", "human_ref", "pico"]))
    run = save_pretrained(model, root / "run", normalizer=Normalizer.from_official_stats(g1_models_dir / "stats" / "g1_125d_stats.json"))
    return {"root": root, "dataset": dataset, "encoder": encoder, "run": run}


@pytest.fixture(scope="module")
def evaluator(work) -> Path:
    out = work["root"] / "evaluator"
    code = main(
        [
            "eval", "train-evaluator", "--data", str(work["dataset"]), "--text-encoder", str(work["encoder"]),
            "--out", str(out), "--preset", "small", "--steps", "8", "--batch-size", "8", "--split", "train", "--json",
        ]
    )
    assert code == 0
    return out


def _json_output(capsys) -> dict:
    return json.loads(capsys.readouterr().out)


def test_train_evaluator_writes_a_loadable_evaluator(evaluator):
    from omg_core.eval.evaluator import TextMotionEvaluator

    loaded = TextMotionEvaluator.from_pretrained(evaluator)
    assert loaded.config.hidden_dim == 128 and loaded.config.num_layers == 2
    assert loaded.metadata["steps"] == 8 and loaded.metadata["windows"] > 0
    assert loaded.metadata["retrieval"]["chance_r1"] == pytest.approx(1 / 3)  # three captioned clips


def test_text_table_manifest_plot_and_motions_round_trip(work, evaluator, capsys):
    out = work["root"] / "text"
    args = ["eval", "--model", str(work["run"]), "--data", str(work["dataset"]), "--task", "text", "--split", "train",
            "--evaluator", str(evaluator), "-n", "6", "--steps", "2", "--seed", "3", "--out", str(out), "--json"]
    assert main(args) == 0
    payload = _json_output(capsys)
    assert payload["task"] == "text" and payload["num_samples"] == 6
    columns = {row["key"]: row for row in payload["columns"]}
    assert list(columns) == [column.key for column in TASK_COLUMNS["text"]]
    for key in ("fid", "matching", "r1", "r2", "r3", "diversity", "c_slide", "jerk", "track_mpjpe_mm",
                "track_g_mpjpe_mm", "track_e_vel_mm", "track_e_acc_mm", "fall_rate", "j_limit_rate"):
        assert columns[key]["model"] is not None, key
    assert 0.0 <= columns["r1"]["model"] <= columns["r3"]["model"] <= 1.0
    # Ground-truth reconstruction over the whole horizon and the repeat-last baseline, by the same code.
    for key in ("mpjpe_mm", "g_mpjpe_mm", "jerk_ratio"):
        assert columns[key]["model"] is not None and columns[key]["model"] > 0.0, key
    assert payload["baseline"]["name"] == "repeat-last"
    baseline = payload["baseline"]["metrics"]
    assert set(baseline) == set(payload["metrics"])  # every column, the text ones included
    assert baseline["jerk"] == 0.0 and baseline["jerk_ratio"] == 0.0  # a held pose does not move
    assert baseline["mpjpe_mm"] > 0.0 and columns["mpjpe_mm"]["baseline"] == baseline["mpjpe_mm"]
    assert "fallen" in payload["details"] and "baseline_fallen" in payload["details"]
    bar = payload["details"]["quality_bar"]
    assert bar["beats_baseline_gt_mpjpe"] == (payload["metrics"]["mpjpe_mm"] < baseline["mpjpe_mm"])
    assert bar["jerk_ratio"] == payload["metrics"]["jerk_ratio"]
    assert columns["r3"]["model_display"] == f"{100 * columns['r3']['model']:.2f}"  # percent, as the paper shows
    assert payload["details"]["text"]["r_precision_batch"] == 6

    manifest = json.loads((out / "manifest.json").read_text())
    assert [s["index"] for s in manifest["samples"]] == list(range(6))
    assert all(s["text"] and s["clip"].split("/")[-1] in CLIPS for s in manifest["samples"])
    for sample in manifest["samples"]:
        motion = load_motion(out / sample["file"])
        assert motion.num_frames == 60 and motion.meta["eval_sample"]["start"] == sample["start"]
    from PIL import Image

    with Image.open(out / "eval.png") as image:
        assert image.format == "PNG" and image.size[1] > 200
    assert json.loads((out / "results.json").read_text())["metrics"] == payload["metrics"]

    # The folder evaluates to the same numbers (its manifest names the split and the seed of the metrics).
    assert main(["eval", "--motions", str(out), "--data", str(work["dataset"]), "--task", "text",
                 "--evaluator", str(evaluator), "--json"]) == 0
    again = _json_output(capsys)
    assert again["metrics"] == pytest.approx(payload["metrics"])
    assert again["motions_dir"] == str(out) and again["model"] is None


def test_audio_human_ref_and_pico_tables(work, capsys):
    common = ["--model", str(work["run"]), "--data", str(work["dataset"]), "--split", "train", "--steps", "1", "--json"]
    assert main(["eval", "--task", "audio", "-n", "6", *common]) == 0
    audio = _json_output(capsys)
    for key in ("beat_align", "fid_k", "fid_g", "pfc", "c_slide", "jerk", "fall_rate", "j_limit_rate"):
        assert audio["metrics"][key] is not None, key
    assert audio["details"]["audio"]["num_with_music_beats"] >= 1
    assert 0.0 <= audio["metrics"]["beat_align"] <= 1.0
    assert audio["reference"]["beat_align"] is not None  # the real windows against the same music

    assert main(["eval", "--task", "human_ref", "-n", "4", "--no-sim", *common]) == 0
    human = _json_output(capsys)
    for key in ("mpjpe_mm", "g_mpjpe_mm", "ee_error_mm", "e_vel_mm", "e_acc_mm", "c_slide", "jerk"):
        assert human["metrics"][key] is not None and human["metrics"][key] >= 0.0, key
    assert "fall_rate" not in human["metrics"]  # no tracker without simulation
    assert human["metrics"]["ee_error_mm"] > 0.0

    assert main(["eval", "--task", "pico", "-n", "4", "--no-sim", "--baseline", "none", *common]) == 0
    pico = _json_output(capsys)
    assert pico["metrics"]["kp_error_mm"] > 0.0 and pico["metrics"]["mpjpe_mm"] > 0.0
    assert pico["baseline"] is None and all(row["baseline"] is None for row in pico["columns"])


def test_the_table_prints_and_errors_are_one_line(work, evaluator, capsys):
    assert main(["eval", "--model", str(work["run"]), "--data", str(work["dataset"]), "--task", "pico", "--split",
                 "train", "-n", "3", "--steps", "1", "--no-sim"]) == 0
    printed = capsys.readouterr().out
    assert "KP Error" in printed and "g-MPJPE" in printed and "real (GT)" in printed

    # Without an evaluator the text task still runs; its evaluator columns are skipped with a note.
    assert main(["eval", "--model", str(work["run"]), "--data", str(work["dataset"]), "--task", "text", "--split",
                 "train", "-n", "3", "--steps", "1", "--no-sim"]) == 0
    printed = capsys.readouterr().out
    assert "GT MPJPE" in printed and "repeat-last" in printed and "Jerk / real" in printed
    assert "FID" not in printed.split("note:")[0] and "no text-motion evaluator" in printed
    assert main(["eval", "--data", str(work["dataset"]), "--task", "pico", "--baseline", "zero", "--model",
                 str(work["run"])]) == 2
    assert "--baseline must be one of" in capsys.readouterr().err
    assert main(["eval", "--motions", str(work["root"]), "--data", str(work["dataset"]), "--task", "pico",
                 "--split", "train"]) == 2
    assert "no manifest.json" in capsys.readouterr().err
    assert main(["eval", "--data", str(work["dataset"]), "--task", "dance"]) == 2
    assert "unknown eval task 'dance'" in capsys.readouterr().err
    assert main(["eval", "--data", str(work["dataset"]), "--task", "pico"]) == 2  # no model, no motions
    assert "exactly one of a model" in capsys.readouterr().err
    # The default split is val: this dataset has none.
    assert main(["eval", "--model", str(work["run"]), "--data", str(work["dataset"]), "--task", "pico", "-n", "2"]) == 2
    assert "has no window" in capsys.readouterr().err


def test_manifest_only_and_seeded_selection(work, tmp_path):
    for seed in (0, 0, 1):
        assert main(["eval", "--data", str(work["dataset"]), "--task", "human_ref", "--split", "train", "-n", "5",
                     "--seed", str(seed), "--manifest-only", "--out", str(tmp_path / f"m{seed}")]) == 0
    first = json.loads((tmp_path / "m0" / "manifest.json").read_text())["samples"]
    other = json.loads((tmp_path / "m1" / "manifest.json").read_text())["samples"]
    assert len(first) == 5 and all(s["file"] is None for s in first)
    assert [(s["clip"], s["start"]) for s in first] != [(s["clip"], s["start"]) for s in other]


def test_pico_proxy_matches_the_pico_plugin(work):
    from omg_modalities.pico.proxy import g1_proxy_pico_keypoints

    g1 = G1.load()
    qpos = load_motion(Path(work["root"]) / "moves" / "B_HandsUp.csv").qpos[:30].astype(np.float64)
    ours = pico_proxy_keypoints(qpos, g1)
    positions, quaternions = g1_proxy_pico_keypoints(qpos, g1)
    np.testing.assert_allclose(ours[..., :3], positions, atol=1e-9)
    np.testing.assert_allclose(ours[..., 3:], quaternions, atol=1e-9)


def test_repeat_last_baseline_is_evaluated_like_a_motions_folder(work, tmp_path):
    """The baseline row equals evaluating a folder of repeat-last motions, and its GT MPJPE is the known answer."""
    from omg_core.data import WindowDataset
    from omg_core.eval import metrics as M
    from omg_core.eval.runner import repeat_last_baseline, write_json_atomic
    from omg_core.motion.io import Motion, save_motion

    config = EvalConfig(task="human_ref", num_samples=3, split="train", steps=1, simulate=False)
    result = run_eval(config, work["dataset"], model=work["run"], out_dir=tmp_path / "model")
    dataset = WindowDataset(work["dataset"], split="train", normalize=False)
    windows = dataset.get_batch([sample.window for sample in result.samples])
    qpos = windows["qpos"].numpy().astype(np.float64)  # (3, 70, 36)
    held = repeat_last_baseline(qpos[:, :10], 60)
    assert held.shape == (3, 60, 36) and np.array_equal(held[:, 17], qpos[:, 9])

    g1 = G1.load()
    expected = M.mpjpe(g1.fk(held), g1.fk(qpos[:, 10:]))
    assert result.baseline["mpjpe_mm"] == pytest.approx(expected, rel=1e-6)

    folder = tmp_path / "repeat_last"
    manifest = json.loads((tmp_path / "model" / "manifest.json").read_text())
    for sample, motion in zip(manifest["samples"], held):
        sample["file"] = f"m{sample['index']}.npz"
        save_motion(folder / sample["file"], Motion(qpos=motion.astype(np.float32), fps=30.0))
    write_json_atomic(folder / "manifest.json", manifest)
    again = run_eval(config.model_copy(update={"baseline": "none"}), work["dataset"], motions_dir=folder)
    assert again.baseline is None
    for key, value in result.baseline.items():
        assert again.metrics[key] == pytest.approx(value, rel=1e-5, abs=1e-9), key


def test_several_draws_per_window_add_best_and_mean_of_k(work, tmp_path, capsys):
    """K draws per window: draw 0 is the one-draw run, the others are seeded apart, and the K-draw columns
    are computed from exactly those motions (the baseline's K copies give best = mean = its MPJPE, APD 0)."""
    from omg_core.eval import metrics as M
    from omg_core.runtime import OMG

    single = EvalConfig(task="human_ref", num_samples=3, split="train", steps=2, simulate=False, seed=5)
    one = run_eval(single, work["dataset"], model=work["run"])
    args = ["eval", "--model", str(work["run"]), "--data", str(work["dataset"]), "--task", "human_ref", "--split",
            "train", "-n", "3", "--steps", "2", "--seed", "5", "--no-sim", "--samples-per-window", "3",
            "--out", str(tmp_path / "k3"), "--json"]
    assert main(args) == 0
    payload = _json_output(capsys)
    metrics, baseline = payload["metrics"], payload["baseline"]["metrics"]
    assert payload["details"]["samples_per_window"] == 3 and payload["config"]["samples_per_window"] == 3
    for key, value in one.metrics.items():  # every one-draw column is draw 0's
        assert metrics[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key
    keys = [column["key"] for column in payload["columns"]]
    assert keys[-5:] == ["draws_mpjpe_mm", "best_of_k_mpjpe_mm", "best_of_k_final_mm", "mean_of_k_mpjpe_mm", "apd_mm"]

    # Recompute the K-draw columns from the motions the seeds promise: draw k of sample i is seed + i + k * N.
    g1 = G1.load()
    pipe = OMG.from_pretrained(work["run"], robot=g1)
    from omg_core.data import WindowDataset
    from omg_core.eval.tasks import TaskContext, get_eval_task

    dataset = WindowDataset(work["dataset"], split="train", normalize=False)
    task = get_eval_task("human_ref")
    context = TaskContext(dataset, one.samples, np.zeros(0), g1, 30.0, one.config)
    windows = dataset.get_batch([sample.window for sample in one.samples])
    qpos = windows["qpos"].numpy().astype(np.float64)
    draws = np.stack([
        np.stack([
            pipe.generate(history=qpos[i, :10], seconds=2.0, seed=5 + i + k * 3, steps=2,
                          **task.inputs(sample, context, qpos[i, 10:])).qpos[:60]
            for k in range(3)
        ])
        for i, sample in enumerate(one.samples)
    ])  # (3, 3, 60, 36)
    assert not np.allclose(draws[:, 0], draws[:, 1])  # the draws differ
    expected = M.multi_draw_metrics(g1.fk(draws), g1.fk(qpos[:, 10:]))
    for key, value in expected.items():
        assert metrics[key] == pytest.approx(value, rel=1e-5), key
    assert metrics["best_of_k_mpjpe_mm"] <= metrics["draws_mpjpe_mm"] and metrics["apd_mm"] > 0.0
    assert baseline["best_of_k_mpjpe_mm"] == pytest.approx(baseline["mpjpe_mm"])
    assert baseline["mean_of_k_mpjpe_mm"] == pytest.approx(baseline["mpjpe_mm"]) and baseline["apd_mm"] == 0.0
    assert len(list((tmp_path / "k3" / "motions").glob("*.npz"))) == 3  # the first draws, in manifest order


def test_several_draws_per_window_are_refused_where_they_mean_nothing(work, tmp_path):
    from omg_core.errors import ConfigError

    with pytest.raises(ConfigError, match="rollout task"):
        run_eval(EvalConfig(task="rollout", num_samples=2, samples_per_window=2, simulate=False),
                 work["dataset"], model=work["run"])
    with pytest.raises(ConfigError, match="--motions"):
        run_eval(EvalConfig(task="human_ref", num_samples=2, samples_per_window=2), work["dataset"],
                 motions_dir=tmp_path)


def test_shuffled_pairing_gives_each_window_another_windows_condition(work):
    from omg_core.eval.runner import shuffled_pairing

    for count in (2, 3, 17):
        pairing = shuffled_pairing(count, seed=4)
        assert sorted(pairing.tolist()) == list(range(count)) and (pairing != np.arange(count)).all()
    assert shuffled_pairing(17, 4).tolist() == shuffled_pairing(17, 4).tolist()  # seeded
    common = dict(task="audio", num_samples=4, split="train", steps=1, simulate=False)
    matched = run_eval(EvalConfig(**common), work["dataset"], model=work["run"])
    shuffled = run_eval(EvalConfig(**common, pairing="shuffled"), work["dataset"], model=work["run"])
    assert [s.window for s in matched.samples] == [s.window for s in shuffled.samples]  # same windows, scored alike
    sources = shuffled.details["pairing"]["conditions_from"]
    assert sorted(sources) == [s.index for s in matched.samples] and "pairing" not in matched.details
    assert all(source != sample.index for source, sample in zip(sources, shuffled.samples))
    floored = run_eval(EvalConfig(**common, fid_std_floor=0.3), work["dataset"], model=work["run"])
    assert floored.details["audio"]["fid"] == "std floor 0.3 x median"
    assert matched.details["audio"]["fid"] == "literature (std + 1e-10)"


def test_run_eval_python_api_without_simulation(work):
    result = run_eval(EvalConfig(task="human_ref", num_samples=3, split="train", steps=1, simulate=False),
                      work["dataset"], model=work["run"])
    assert len(result.samples) == 3 and result.metrics["mpjpe_mm"] is not None
    assert set(result.timings) >= {"setup_s", "generate_s", "metrics_s", "total_s"}


def test_eval_runs_one_cpu_thread_unless_told(monkeypatch):
    """Batch-1 sampling on a few shared cores: one intra-op thread is the default on CPU (docs/evaluation.md)."""
    from omg_core.cli import eval as eval_cli

    calls: list[int] = []
    monkeypatch.setattr(torch, "set_num_threads", calls.append)
    eval_cli._eval_threads(None, "cpu")
    eval_cli._eval_threads(3, "cpu")
    eval_cli._eval_threads(None, "cuda:0")  # an accelerator: torch's default stays
    assert calls == [1, 3]
