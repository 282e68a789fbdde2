"""``omg serve`` and ``omg generate --condition-sequence`` on the command line."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from serve_fixtures import OFFICIAL, STEPS, monkeypatch_module, serve_pipe, stand_history  # noqa: F401 (fixtures)

from omg_core.cli.main import main
from omg_core.motion.io import load_motion
from omg_core.serve.client import PlanClient, PlanTimeout

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_serve_process_answers_and_stops_on_sigterm(serve_pipe):
    port = _free_port()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HF_HUB_OFFLINE": "1"}
    command = [
        sys.executable, "-m", "omg_core.cli.main", "serve", "--model", serve_pipe.source,
        "--bind", f"tcp://127.0.0.1:{port}", "--mode", "async", "--steps", str(STEPS), "--text", "walk forward",
        "--run-seconds", "120", "--verbose",
    ]
    process = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        with PlanClient(f"tcp://127.0.0.1:{port}", timeout_s=5) as client:
            deadline = time.monotonic() + 240  # a cold start (torch import, model load) on a loaded 2-core host
            plan = None
            while plan is None and time.monotonic() < deadline and process.poll() is None:
                try:
                    plan = client.request(stand_history(serve_pipe), history_fps=30.0, tracker_frame=0)
                except PlanTimeout:
                    continue
        assert plan is not None, "the server never answered"
        assert plan.plan_id == 0 and plan.prompt == "walk forward" and plan.metadata["omg"]["mode"] == "async"
    finally:
        process.send_signal(signal.SIGTERM)
        output, _ = process.communicate(timeout=60)
    assert process.returncode == 0, output
    assert f"async planner on tcp://127.0.0.1:{port}" in output
    assert "[plan 0000]" in output and "stopped (plans=1" in output


def test_offline_track_writes_the_plan_and_its_execution(serve_pipe, tmp_path, capsys):
    out = tmp_path / "run"
    code = main([
        "serve", "--mode", "offline-track", "--model", serve_pipe.source, "--steps", str(STEPS),
        "--condition-sequence", "text[1]: walk forward | text: turn around", "--out", str(out), "--json",
    ])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["plans"] == 2 and summary["frames"] == 120 and summary["tracker"] == "pd"
    plan = load_motion(out / "plan.npz", fps=None)
    tracked = load_motion(out / "tracked.npz", fps=None)
    assert plan.qpos.shape == (120, 36) and plan.meta["conditions"]["condition_sequence"].startswith("text[1]")
    assert [p["conditions"] for p in plan.meta["plans"]] == [["text"], ["text"]]
    assert 1 <= tracked.num_frames <= 120 and tracked.meta["sim"]["tracker"] == "pd"
    assert json.loads((out / "summary.json").read_text())["sim"]["frames"] == 120
    assert main(["serve", "--mode", "offline-track", "--model", serve_pipe.source]) == 2  # no --out


def test_generate_with_a_condition_sequence(serve_pipe, tmp_path, capsys):
    clip = OFFICIAL / "condition_sequence" / "files" / "clip.wav"
    out = tmp_path / "motion.npz"
    code = main([
        "generate", "--model", serve_pipe.source, "--steps", str(STEPS), "--out", str(out), "--json",
        "--condition-sequence", f"walk forward | text+audio: dance+{clip}",
    ])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 180 and len(summary["plans"]) == 3  # 1 text plan + 2 plans of the 2.5 s clip
    motion = load_motion(out, fps=None)
    assert [sorted(p["conditions"]) for p in motion.meta["plans"]] == [["text"], ["audio", "text"], ["audio", "text"]]
    assert np.isfinite(motion.qpos).all()
    assert main(["generate", "--model", serve_pipe.source, "--out", str(out), "--text", "x",
                 "--condition-sequence", "walk"]) == 2
    assert main(["generate", "--model", serve_pipe.source, "--out", str(out), "--condition-sequence", "video: x"]) == 2
    assert "Unsupported condition sequence modality 'video'" in capsys.readouterr().err


def test_serve_rejects_bad_options(serve_pipe, capsys):
    assert main(["serve", "--model", serve_pipe.source, "--mode", "batch"]) == 2
    assert "--mode must be sync, async or offline-track" in capsys.readouterr().err
    assert main(["serve", "--model", serve_pipe.source, "--bind", "localhost:5555", "--run-seconds", "0"]) == 2
    assert "ZeroMQ endpoint" in capsys.readouterr().err
