"""`omg generate` and `omg bench` end to end (tiny model, real audio)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from plugin_fixtures import constant_plugin_module
from test_runtime_pipeline import build_checkpoint

from omg_core.cli.main import main
from omg_core.motion.io import load_motion
from omg_core.runtime.bench import BenchReport, format_report
from omg_core.testing import registered_plugin


@pytest.fixture(scope="module")
def plugin():
    with registered_plugin(constant_plugin_module(), name="omg-constant-runtime-cli"):
        yield


@pytest.fixture(scope="module")
def run_dir(plugin, tmp_path_factory, g1_models_dir):
    return build_checkpoint(tmp_path_factory.mktemp("run") / "tiny", g1_models_dir / "stats" / "g1_125d_stats.json")


def _run_json(capsys, argv):
    code = main(argv)
    captured = capsys.readouterr()
    assert code == 0, captured.err
    return json.loads(captured.out)


def test_generate_writes_a_motion_file(run_dir, tmp_path, capsys, audio_dir):
    out = tmp_path / "dance.npz"
    music = audio_dir / "trumpet_loop_90bpm.ogg"
    summary = _run_json(capsys, [
        "generate", "--model", str(run_dir), "--out", str(out), "--audio", str(music), "--input", "tag=dance",
        "--guidance", "audio=1.5,tag=3", "--seconds", "2.5", "--steps", "3", "--seed", "7", "--json",
    ])
    assert summary["frames"] == 75 and summary["fps"] == 30.0 and len(summary["plans"]) == 2
    assert summary["conditions"] == {"tag": "dance", "audio": str(music)}
    assert summary["guidance"]["scales"] == {"audio": 1.5, "tag": 3.0}
    motion = load_motion(out)
    assert motion.qpos.shape == (75, 36) and motion.body_pos.shape == (75, 30, 3)
    assert motion.meta["seed"] == 7 and motion.meta["steps"] == 3 and motion.meta["model"]["source"] == str(run_dir)

    # continuing from the written motion: its last frame is the first plan's anchor
    again = tmp_path / "more.npz"
    main(["generate", "--model", str(run_dir), "--out", str(again), "--history", str(out), "--seconds", "0.5",
          "--steps", "2", "--bf16", "--dit-cache", "1.0"])
    text = capsys.readouterr().out
    assert "wrote" in text and "bf16" in text and "dit-cache(1)" in text
    continued = load_motion(again)
    assert continued.meta["history"] == "given (10 frames)" and continued.qpos.shape == (15, 36)
    assert np.isfinite(continued.qpos).all()


def test_generate_errors_are_one_line_messages(run_dir, tmp_path, capsys):
    cases = [
        (["--text", "a person waves"], "'text' is not a modality of this model"),
        (["--input", "tag=dance", "--guidance", "tag=x"], "is not a number"),
        (["--input", "tagdance"], "expected NAME=VALUE"),
        (["--input", "tag=walk", "--input", "tag=run"], "given twice"),
        (["--human-ref-fps", "30"], "--human-ref-fps needs --human-ref"),
    ]
    for extra, message in cases:
        code = main(["generate", "--model", str(run_dir), "--out", str(tmp_path / "x.npz"), *extra])
        captured = capsys.readouterr()
        assert code == 2, (extra, captured.err)
        assert message in captured.err and "Traceback" not in captured.err, (extra, captured.err)
    assert not (tmp_path / "x.npz").exists()


def test_generate_without_model_needs_a_shipped_default(tmp_path, capsys, monkeypatch):
    from omg_core.runtime import pipeline

    monkeypatch.setattr(pipeline, "DEFAULT_MODEL_DIR", tmp_path / "no-default-here")
    code = main(["generate", "--out", str(tmp_path / "x.npz"), "--text", "a person waves"])
    captured = capsys.readouterr()
    assert code == 2 and "no default model shipped yet" in captured.err


@pytest.mark.render
def test_generate_renders(run_dir, tmp_path, capsys):
    from omg_core.sim.render import RenderError, available_backend

    try:
        available_backend()
    except RenderError as exc:
        pytest.skip(f"no OpenGL backend: {exc}")
    picture = tmp_path / "pose.png"
    summary = _run_json(capsys, ["generate", "--model", str(run_dir), "--out", str(tmp_path / "m.npz"),
                                 "--input", "tag=walk", "--seconds", "0.5", "--steps", "2",
                                 "--render", str(picture), "--json"])
    assert summary["render"] == str(picture) and picture.stat().st_size > 0


def test_bench_reports_every_row_against_the_naive_one(capsys):
    report = BenchReport.model_validate(_run_json(capsys, [
        "bench", "--preset", "tiny", "--steps", "3", "--repeats", "1", "--warmup", "0",
        "--rows", "batched_cfg,context_cache,bf16,dit_cache", "--dit-cache", "0.5", "--threads", "1", "--json",
    ]))
    names = [row.name for row in report.rows]
    assert names == ["eager", "batched_cfg", "context_cache", "bf16", "dit_cache"]  # eager is always the reference
    eager, batched, cached, bf16, cache = report.rows
    assert report.random_init and report.frames == 60 and report.steps == 3
    assert report.guidance == {"mode": "global", "scale": 2.5} and report.context_tokens == 60
    assert (eager.nfe, eager.backend_calls) == (6, 6)  # 2 branches x 3 steps, one call each
    assert (batched.nfe, batched.backend_calls) == (6, 3)  # CFG parallelism
    assert eager.speedup == pytest.approx(1.0) and eager.max_abs_dev == 0.0
    for row in (batched, cached):
        assert row.max_abs_dev < 1e-4  # exact up to float rounding
    assert 0 < bf16.max_abs_dev < 0.5  # bf16: reported, not exact
    assert cache.nfe <= 6 and all(row.sampling_ms > 0 and row.speedup > 0 for row in report.rows)
    assert report.machine.torch_threads == 1 and report.machine.logical_cores >= 1
    table = format_report(report)
    assert "+ context caching" in table and "NFE (calls)" in table and "random init" in table


def test_bench_rejects_unknown_rows(capsys):
    code = main(["bench", "--preset", "tiny", "--rows", "warp_drive"])
    assert code == 2 and "unknown bench rows ['warp_drive']" in capsys.readouterr().err


def test_generate_with_a_few_step_sampler_and_int8(run_dir, tmp_path, capsys):
    out = tmp_path / "fast.npz"
    summary = _run_json(capsys, [
        "generate", "--model", str(run_dir), "--out", str(out), "--input", "tag=walk", "--guidance", "2.5",
        "--seconds", "0.5", "--sampler", "dpmpp_2m-4:official@0-700", "--int8", "--json",
    ])
    assert summary["steps"] == 4 and summary["sampler"]["name"] == "dpmpp_2m"
    assert summary["sampler"]["guidance_interval"] == [0, 700] and "int8" in summary["acceleration"]
    assert summary["plans"][0]["nfe"] == 3 * 2 + 1  # CFG (2 branches) at 666, 333 and 0; 999 runs one branch
    assert load_motion(out).meta["sampler"]["timestep_spacing"] == "official"
    code = main(["generate", "--model", str(run_dir), "--out", str(out), "--sampler", "euler-4"])
    assert code != 0 and "unknown sampler 'euler'" in capsys.readouterr().err
    code = main(["generate", "--model", str(run_dir), "--out", str(out), "--bf16", "--int8"])
    assert code != 0 and "--bf16 or --int8" in capsys.readouterr().err


def test_bench_marks_the_auto_choice_and_times_sampler_rows(capsys):
    report = BenchReport.model_validate(_run_json(capsys, [
        "bench", "--preset", "tiny", "--steps", "4", "--repeats", "1", "--warmup", "0", "--threads", "1",
        "--rows", "context_cache,int8,auto", "--samplers", "dpmpp_2m-4,ddim-4:official@0-500", "--json",
    ]))
    names = [row.name for row in report.rows]
    assert names == ["eager", "context_cache", "int8", "auto", "sampler:dpmpp_2m-4", "sampler:ddim-4:official@0-500"]
    rows = {row.name: row for row in report.rows}
    assert report.auto is not None and report.auto.chosen == "torch-fp32"  # OMG_AUTOTUNE=0 in the tests
    assert rows["auto"].auto and rows["context_cache"].auto and not rows["int8"].auto and not rows["eager"].auto
    assert rows["auto"].max_abs_dev < 1e-4  # fp32 eager with the exact accelerations
    assert rows["sampler:dpmpp_2m-4"].nfe == 8 and rows["sampler:ddim-4:official@0-500"].nfe == 6
    table = format_report(report)
    assert "<- auto" in table and "auto: torch-fp32" in table
    code = main(["bench", "--preset", "tiny", "--data", "somewhere"])
    assert code != 0 and "needs a trained model" in capsys.readouterr().err


def test_doctor_reports_the_machine_and_cached_decisions(capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("OMG_CACHE_DIR", str(tmp_path))
    payload = _run_json(capsys, ["doctor", "--json"])
    assert payload["machine"]["torch"] and payload["cache"].startswith(str(tmp_path)) and payload["cached"] == []
    assert isinstance(payload["machine"]["kernel_flags"], list)
